"""The ellipsoid family: an axis-aligned ellipsoid, θ = (a_x, a_y, a_z) semi-axes, written
``ellipsoid:x=40,y=30,z=36`` (full axes).

The distance to an ellipsoid's surface has no closed form. The nearest surface point of a
point y (taken in the first octant: the ellipsoid is symmetric in every axis) is
x_i = a_i² y_i / (t + a_i²), where t is the root of

    F(t) = Σ_i (a_i y_i / (t + a_i²))² − 1,

which is convex and decreasing on t > −min a_i² (Eberly, "Distance from a point to an
ellipse, an ellipsoid, or a hyperellipsoid", 2013). Outside the ellipsoid the root is t > 0
and Newton from t = 0 converges to it monotonically from below (F convex decreasing); inside
it lies in (−min a², 0] and is bracketed for bisection. A point on a principal plane whose
nearest point leaves that plane (the degenerate case) is nudged off it by 1e-9 of the axis,
which changes the distance by far less than that.

Gradient of d = |y − x| (stage 2): by the envelope theorem, with the surface point held at
fixed parameters u (x = a ⊙ u), ∂x/∂a_k = (x_k / a_k) e_k, so ∂d/∂a_k = −(y_k − x_k) x_k / (a_k d).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    import trimesh

from .base import (ThreeHalfLengths, MIN_HALF, W_MIN, BatchedDistance, Cavity, as_points, permute_half_lengths,
                   permute_point, rounded, wall_constraints)

_NEWTON_STEPS = 60
_BISECTION_STEPS = 110  # halves the bracket below float resolution of t
_DEGENERATE = 1e-9  # relative nudge off a principal plane


def _prepare(y: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|y| nudged off the principal planes, and (a_i y_i)²; shapes broadcast to (..., 3)."""
    y = np.maximum(np.abs(y), _DEGENERATE * a)
    return y, (a * y) ** 2


# The root is sought as s = t + min a² (the smallest denominator), so that near the
# degenerate case, where s is tiny, it does not cancel against a²: denominators are
# s + gap_i with gap_i = a_i² − min a² ≥ 0.
def _root_outside(ay2: np.ndarray, gap: np.ndarray, s0: np.ndarray) -> np.ndarray:
    """s ≥ s0 (t ≥ 0) with F = 0 for points outside (F(t=0) > 0): Newton, monotone from below."""
    s = s0.copy()
    for _ in range(_NEWTON_STEPS):
        q = ay2 / (s[..., None] + gap) ** 2
        f = q.sum(axis=-1) - 1.0
        df = -2.0 * (q / (s[..., None] + gap)).sum(axis=-1)
        step = -f / df
        s = s + step
        if np.all(np.abs(step) <= 1e-15 * s):
            break
    return s


def _root_inside(ay2: np.ndarray, gap: np.ndarray, s0: np.ndarray) -> np.ndarray:
    """s in (0, s0] (t ≤ 0) with F = 0 for points inside (F(t=0) ≤ 0): bisection."""
    lo, hi = np.zeros_like(s0), s0.copy()
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        f = (ay2 / (mid[..., None] + gap) ** 2).sum(axis=-1) - 1.0
        lo = np.where(f > 0, mid, lo)
        hi = np.where(f > 0, hi, mid)
    return 0.5 * (lo + hi)


def nearest_point(y: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest surface point x (first octant, |y| form) and whether y is outside."""
    y, ay2 = _prepare(y, a)
    a2 = np.broadcast_to(a * a, y.shape)
    s0 = a2.min(axis=-1)
    gap = a2 - s0[..., None]
    outside = ((y / a) ** 2).sum(axis=-1) > 1.0
    # each solver sees stand-ins on the other side's points (y = a outside, y = a/2 inside)
    s = np.where(outside, _root_outside(np.where(outside[..., None], ay2, a2 * a2), gap, s0),
                 _root_inside(np.where(outside[..., None], 0.25 * a2 * a2, ay2), gap, s0))
    return a2 * y / (s[..., None] + gap), outside


class EllipsoidModel(BatchedDistance):
    """Ellipsoid at the origin, θ = (a_x, a_y, a_z); d_out and ∂d_out/∂θ (module docstring)."""

    n_params = 3

    def __init__(self, points: np.ndarray):
        self.abs_p = np.abs(points)

    def distances_batch(self, theta, variant):
        a = theta[:, None, :]  # (B, 1, 3)
        y, _ = _prepare(self.abs_p[None], a)
        x, outside = nearest_point(y, a)
        r = y - x
        d = np.where(outside, np.sqrt((r * r).sum(axis=-1)), 0.0)
        grad = -(r * x / a) / np.where(d > 0, d, np.inf)[..., None]
        return d, np.where(outside[..., None], grad, 0.0)

    def volume_batch(self, theta):
        v = 4.0 / 3.0 * math.pi * np.prod(theta, axis=-1)
        return v, v[:, None] / theta


@dataclass(frozen=True)
class Ellipsoid(ThreeHalfLengths, Cavity):
    """Axis-aligned ellipsoid with semi-axes (ax, ay, az)."""

    ax: float
    ay: float
    az: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    family: ClassVar[str] = "ellipsoid"
    SMOOTH: ClassVar[bool] = True

    def sdf(self, points) -> np.ndarray:
        p = as_points(points) - np.asarray(self.center)
        a = self.half_lengths
        y, _ = _prepare(p, a)
        x, outside = nearest_point(y, a)
        d = np.linalg.norm(y - x, axis=-1)
        return np.where(outside, d, -d)

    def volume(self) -> float:
        return 4.0 / 3.0 * math.pi * self.ax * self.ay * self.az

    def surface_mesh(self, subdivisions: int = 4) -> trimesh.Trimesh:
        import trimesh  # lazy: ~1 s to import, and only meshes need it

        m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
        m.apply_scale(self.half_lengths)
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

    def permuted(self, perm, signs) -> Ellipsoid:
        return Ellipsoid(*permute_half_lengths(self.half_lengths, perm), permute_point(self.center, perm, signs))

    def shape_key(self, digits: int = 9) -> tuple:
        return ("ellipsoid", rounded(self.half_lengths, digits), rounded(self.center, digits))

    def feature_mm(self) -> float:
        # the tightest curvature radius is min(a)²/max(a); r/8 as for the sphere
        h = self.half_lengths
        return float(h.min() ** 2 / h.max()) / 8

    @classmethod
    def fit_templates(cls) -> list[Ellipsoid]:
        return [cls(10.0, 10.0, 10.0)]

    @classmethod
    def distance_model(cls, points, variants) -> EllipsoidModel:
        return EllipsoidModel(points)
