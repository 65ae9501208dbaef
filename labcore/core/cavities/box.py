"""The box families: ``cube`` (θ = (s_h, a_z), half-lengths (s, s, z)) and ``cuboid``
(θ = (a_x, a_y, a_z))."""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    import trimesh

from .base import (ThreeHalfLengths, CENTER_KEYS, MIN_HALF, W_MIN, AxisClamp, BatchedDistance, Cavity, as_points, axis_limit,
                   center_parts, fmt, permute_half_lengths, permute_point, rounded, syntax_center, syntax_positive,
                   wall_constraints)


class BoxModel(BatchedDistance):
    """Box at the origin with half-lengths h = H·θ (the cube: (s, s, z); the cuboid: θ).

    Outside, d = |max(|p| − h, 0)| and ∂d/∂h_k = −max(|p_k| − h_k, 0)/d; inside d = 0.
    """

    def __init__(self, points: np.ndarray, half_length_map: np.ndarray):
        self.abs_p = np.abs(points)
        self.H = half_length_map  # (3, n_params) of 0/1, so H·θ is exact
        self.n_params = half_length_map.shape[1]

    def distances_batch(self, theta, variant):
        q = self.abs_p[None] - (theta @ self.H.T)[:, None, :]  # (B, N, 3)
        m = np.maximum(q, 0.0)
        outside = np.sqrt((m * m).sum(axis=-1))
        d = np.maximum(outside + np.minimum(q.max(axis=-1), 0.0), 0.0)
        grad_h = -m / np.where(d > 0, d, np.inf)[..., None]  # 0 where the point is inside
        return d, grad_h @ self.H

    def volume_batch(self, theta):
        full = 2.0 * (theta @ self.H.T)
        v = np.prod(full, axis=-1)
        # ∂V/∂h_j = 2 · Π_{i≠j} 2h_i  (sizes stay ≥ 0.1 within the bounds, so no 0/0)
        return v, (2.0 * v[:, None] / full) @ self.H


@dataclass(frozen=True)
class _Box(Cavity):
    """Shared geometry of the cube and cuboid families (an axis-aligned box)."""

    @property
    @abstractmethod
    def half_lengths(self) -> np.ndarray: ...

    def sdf(self, points) -> np.ndarray:
        q = np.abs(as_points(points) - np.asarray(self.center)) - self.half_lengths
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        return outside + inside

    def volume(self) -> float:
        return float(np.prod(2 * self.half_lengths))

    def surface_mesh(self) -> trimesh.Trimesh:
        import trimesh  # lazy: ~1 s to import, and only meshes need it

        m = trimesh.creation.box(extents=2 * self.half_lengths)
        m.apply_translation(self.center)
        return m

    def bounds(self) -> np.ndarray:
        c = np.asarray(self.center, dtype=float)
        return np.stack([c - self.half_lengths, c + self.half_lengths])

    def constraints(self, w_min: float = W_MIN) -> np.ndarray:
        lo, hi = self.bounds()
        return np.concatenate([MIN_HALF - self.params(), wall_constraints(lo, hi, w_min)])

    def is_symmetric(self, axis: int) -> bool:
        return self.center[axis] == 0.0

    def permuted(self, perm, signs) -> _Box:
        h = permute_half_lengths(self.half_lengths, perm)
        centre = permute_point(self.center, perm, signs)
        if isinstance(self, CubeCavity) and h[0] == h[1]:
            return CubeCavity(h[0], h[2], centre)
        return Cuboid(*h, centre)  # a rotated non-cubic "cube" is a general box

    def shape_key(self, digits: int = 9) -> tuple:
        return ("box", rounded(self.half_lengths, digits), rounded(self.center, digits))

    def feature_mm(self) -> float:
        return float(min(self.half_lengths))  # two elements across the thinnest side


@dataclass(frozen=True)
class CubeCavity(_Box):
    """The paper's cube family, θ = (s_h, a_z): half-lengths (s, s, z); s = z is a true cube."""

    s: float
    z: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    family: ClassVar[str] = "cube"
    PARAMS: ClassVar[tuple[str, ...]] = ("s", "z")
    SYNTAX_KEYS: ClassVar[frozenset[str]] = frozenset({"a", "z"}) | CENTER_KEYS
    SYNTAX_REQUIRED: ClassVar[frozenset[str]] = frozenset({"a"})

    @property
    def half_lengths(self) -> np.ndarray:
        return np.array([self.s, self.s, self.z])

    @classmethod
    def fit_templates(cls) -> list[CubeCavity]:
        return [cls(10.0, 10.0)]

    @classmethod
    def distance_model(cls, points, variants) -> BoxModel:
        return BoxModel(points, np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))

    def scaled(self, scale, w_min: float = W_MIN):
        """s_h spans X and Y: its scale is the geometric mean of theirs [choice]."""
        k = {a: scale.get(a, 1.0) for a in range(3)}  # the scale per axis
        clamp = AxisClamp()
        sh = clamp(self.s * math.sqrt(k[0] * k[1]), 0,
                   min(axis_limit(self.center, 0, w_min), axis_limit(self.center, 1, w_min)))
        if 0 in clamp.pinned:
            clamp.pinned.append(1)
        z = clamp(self.z * k[2], 2, axis_limit(self.center, 2, w_min))
        return replace(self, s=sh, z=z), clamp.pinned

    def dimensions_mm(self) -> dict:
        return {"a": 2 * self.s, "z": 2 * self.z}

    @classmethod
    def from_syntax(cls, kv, spec) -> CubeCavity:
        a = syntax_positive(kv["a"], "a", spec)
        z = syntax_positive(kv["z"], "z", spec) if "z" in kv else a
        return cls(a / 2, z / 2, syntax_center(kv, spec))

    def syntax_parts(self) -> list[str]:
        parts = [f"a={fmt(2 * self.s)}"]
        if self.z != self.s:
            parts.append(f"z={fmt(2 * self.z)}")
        return parts + center_parts(self.center)


@dataclass(frozen=True)
class Cuboid(ThreeHalfLengths, _Box):
    ax: float
    ay: float
    az: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    family: ClassVar[str] = "cuboid"

    @classmethod
    def fit_templates(cls) -> list[Cuboid]:
        return [cls(10.0, 10.0, 10.0)]

    @classmethod
    def distance_model(cls, points, variants) -> BoxModel:
        return BoxModel(points, np.eye(3))
