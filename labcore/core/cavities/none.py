"""The homogeneous cube: no cavity (the ``none`` family)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    import trimesh

from .base import W_MIN, BatchedDistance, Cavity, CavitySyntaxError, as_points


class NoneModel(BatchedDistance):
    """No boundary: d_out = ∞ (ρ̂ = 1)."""

    n_params = 0

    def __init__(self, points: np.ndarray):
        self.n = len(points)

    def distances_batch(self, theta, variant):
        return np.full((len(theta), self.n), np.inf), np.zeros((len(theta), self.n, 0))

    def volume_batch(self, theta):
        return np.zeros(len(theta)), np.zeros((len(theta), 0))


@dataclass(frozen=True)
class NoCavity(Cavity):
    """The homogeneous cube."""

    family: ClassVar[str] = "none"

    def sdf(self, points) -> np.ndarray:
        return np.full(as_points(points).shape[:-1], np.inf)

    def volume(self) -> float:
        return 0.0

    def surface_mesh(self) -> trimesh.Trimesh:
        import trimesh  # lazy: ~1 s to import, and only meshes need it

        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))

    def bounds(self) -> np.ndarray:
        return np.zeros((2, 3))

    def constraints(self, w_min: float = W_MIN) -> np.ndarray:
        return np.zeros(0)

    def permuted(self, perm, signs) -> NoCavity:
        return self

    def shape_key(self, digits: int = 9) -> tuple:
        return ("none",)

    def feature_mm(self) -> float:
        return float("inf")

    @classmethod
    def distance_model(cls, points, variants) -> NoneModel:
        return NoneModel(points)

    def dimensions_mm(self) -> dict:
        return {}

    def dimension_vector(self) -> np.ndarray:
        return np.zeros(0)

    def dimension_names(self) -> list[str]:
        return []

    def same_shape_kind(self, other: Cavity) -> bool:
        return False  # nothing to measure per dimension

    @classmethod
    def from_syntax(cls, kv, spec) -> NoCavity:
        if kv:
            raise CavitySyntaxError(f"{spec!r}: 'none' takes no parameters")
        return cls()

    def __str__(self) -> str:
        return "none"
