"""The sphere family, θ = (r)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    import trimesh

from .base import (CENTER_KEYS, W_MIN, AxisClamp, BatchedDistance, Cavity, as_points, axis_limit, center_parts, fmt,
                   permute_point, rounded, syntax_center, syntax_positive, wall_constraints, MIN_HALF)


class SphereModel(BatchedDistance):
    """Sphere at the origin, θ = (r): d = max(|p| − r, 0), ∂d/∂r = −1 outside."""

    n_params = 1

    def __init__(self, points: np.ndarray):
        self.norm = np.linalg.norm(points, axis=-1)

    def distances_batch(self, theta, variant):
        sdf = self.norm[None] - theta[:, :1]
        return np.maximum(sdf, 0.0), -(sdf > 0)[..., None].astype(float)

    def volume_batch(self, theta):
        r = theta[:, 0]
        return 4.0 / 3.0 * math.pi * r**3, (4.0 * math.pi * r**2)[:, None]


@dataclass(frozen=True)
class Sphere(Cavity):
    r: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    family: ClassVar[str] = "sphere"
    PARAMS: ClassVar[tuple[str, ...]] = ("r",)
    SYNTAX_KEYS: ClassVar[frozenset[str]] = frozenset({"r"}) | CENTER_KEYS
    SYNTAX_REQUIRED: ClassVar[frozenset[str]] = frozenset({"r"})
    SMOOTH: ClassVar[bool] = True

    def sdf(self, points) -> np.ndarray:
        p = as_points(points) - np.asarray(self.center)
        return np.linalg.norm(p, axis=-1) - self.r

    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * self.r**3

    def surface_mesh(self, subdivisions: int = 4) -> trimesh.Trimesh:
        import trimesh  # lazy: ~1 s to import, and only meshes need it

        m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=self.r)
        m.apply_translation(self.center)
        return m

    def bounds(self) -> np.ndarray:
        c = np.asarray(self.center, dtype=float)
        return np.stack([c - self.r, c + self.r])

    def constraints(self, w_min: float = W_MIN) -> np.ndarray:
        lo, hi = self.bounds()
        return np.concatenate([[MIN_HALF - self.r], wall_constraints(lo, hi, w_min)])

    def is_symmetric(self, axis: int) -> bool:
        return self.center[axis] == 0.0

    def permuted(self, perm, signs) -> Sphere:
        return Sphere(self.r, permute_point(self.center, perm, signs))

    def shape_key(self, digits: int = 9) -> tuple:
        return ("sphere", rounded(self.r, digits), rounded(self.center, digits))

    def feature_mm(self) -> float:
        # straight-sided facets of size h lose a volume fraction ~(h/r)²/4: r/8 keeps the
        # faceted sphere within ~0.5 % of the true volume
        return float(self.r) / 8

    @classmethod
    def fit_templates(cls) -> list[Sphere]:
        return [cls(10.0)]

    @classmethod
    def distance_model(cls, points, variants) -> SphereModel:
        return SphereModel(points)

    def scaled(self, scale, w_min: float = W_MIN):
        """One radius: the geometric mean of the three axis scales."""
        mean = float(np.exp(np.mean([math.log(scale.get(a, 1.0)) for a in range(3)])))
        clamp = AxisClamp()
        r = clamp(self.r * mean, 0, min(axis_limit(self.center, a, w_min) for a in range(3)))
        return replace(self, r=r), (list(range(3)) if clamp.pinned else [])

    def dimensions_mm(self) -> dict:
        return {"r": self.r}

    @classmethod
    def from_syntax(cls, kv, spec) -> Sphere:
        return cls(syntax_positive(kv["r"], "r", spec), syntax_center(kv, spec))

    def syntax_parts(self) -> list[str]:
        return [f"r={fmt(self.r)}"] + center_parts(self.center)
