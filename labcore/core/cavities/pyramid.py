"""The pyramid family: a square-based pyramid, θ = (c, b1, b2, h), in six orientations
(the variants of the fit), and the exact point–triangle distance its ``sdf`` uses."""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:
    import trimesh

from .base import (AXES, FIT_LIMIT, FIT_MIN, HALF_SIDE, MIN_HALF, SIDE, W_MIN, AxisClamp, BatchedDistance, Cavity,
                   CavitySyntaxError, as_points, fmt, other_axes, rounded, syntax_number, syntax_positive,
                   wall_constraints)

PYRAMID_ORIENTATIONS = [(axis, sign) for axis in range(3) for sign in (1, -1)]


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray, return_weights: bool = False):
    """Exact distances (n, m) from n points to m triangles (m, 3, 3).

    Written out (Ericson, Real-Time Collision Detection, §5.1.5) over the whole (n, m) grid
    because the stage-2 fit calls it thousands of times on a handful of points and six
    triangles, where trimesh's one-pair-per-row routine spends its time on set-up.

    With ``return_weights`` also return the barycentric weights (n, m, 3) of each closest
    point on the triangle's vertices (a, b, c): the stage-2 Jacobian needs them (envelope
    theorem: the distance moves with the triangle as if the weights were held fixed).
    """
    a, ab, ac = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    ap = points[:, None, :] - a[None]  # (n, m, 3)
    # Ericson's six dot products from two: ab·bp = ab·ap − ab·ab, ac·bp = ac·ap − ab·ac, …
    d1, d2 = np.einsum("nmi,mi->nm", ap, ab), np.einsum("nmi,mi->nm", ap, ac)
    ab_ab, ab_ac, ac_ac = (ab * ab).sum(axis=1), (ab * ac).sum(axis=1), (ac * ac).sum(axis=1)
    d3, d4, d5, d6 = d1 - ab_ab, d2 - ab_ac, d1 - ab_ac, d2 - ac_ac
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        # Each region is a (weight_b, weight_c) pair of the closest point a + wb·ab + wc·ac.
        # Start from the face and overwrite with the Voronoi regions in reverse order, so the
        # first match of (vertices, then edges, then the face) wins.
        denom = 1.0 / (va + vb + vc)
        wb, wc = vb * denom, vc * denom
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        regions = [
            ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), 1 - t_bc, t_bc),  # edge bc
            ((vb <= 0) & (d2 >= 0) & (d6 <= 0), 0.0, d2 / (d2 - d6)),  # edge ac
            ((vc <= 0) & (d1 >= 0) & (d3 <= 0), d1 / (d1 - d3), 0.0),  # edge ab
            ((d6 >= 0) & (d5 <= d6), 0.0, 1.0),  # vertex c
            ((d3 >= 0) & (d4 <= d3), 1.0, 0.0),  # vertex b
            ((d1 <= 0) & (d2 <= 0), 0.0, 0.0),  # vertex a
        ]
        for inside, region_b, region_c in regions:
            wb, wc = np.where(inside, region_b, wb), np.where(inside, region_c, wc)
    diff = ap - wb[..., None] * ab - wc[..., None] * ac  # p − closest point
    dist = np.sqrt(np.einsum("nmi,nmi->nm", diff, diff))
    if return_weights:
        return dist, np.stack([1.0 - wb - wc, wb, wc], axis=-1)
    return dist


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise cross product; np.cross costs more in set-up than in arithmetic on 3-vectors."""
    return np.stack([u[..., 1] * v[..., 2] - u[..., 2] * v[..., 1],
                     u[..., 2] * v[..., 0] - u[..., 0] * v[..., 2],
                     u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]], axis=-1)


@functools.cache
def _pyramid_faces(axis: int, sign: int) -> np.ndarray:
    verts = Pyramid(0.0, 1.0, 1.0, 1.0, axis, sign).vertices()
    faces = Pyramid._TRIANGLES.copy()
    tri = verts[faces]
    normals = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = ((verts.mean(axis=0) - tri[:, 0]) * normals).sum(axis=1) > 0
    faces[inward] = faces[inward][:, ::-1]
    faces.setflags(write=False)
    return faces



@dataclass(frozen=True)
class Pyramid(Cavity):
    """Square-based pyramid: base centre at coordinate ``c`` along ``axis``, base half-sides
    ``b1``, ``b2`` along the two other axes (in increasing order), apex at distance ``h`` from
    the base toward ``sign`` · axis. Centred on the other two axes."""

    c: float
    b1: float
    b2: float
    h: float
    axis: int = 1
    sign: int = 1

    family: ClassVar[str] = "pyramid"
    PARAMS: ClassVar[tuple[str, ...]] = ("c", "b1", "b2", "h")
    SYNTAX_KEYS: ClassVar[frozenset[str]] = frozenset({"base", "h", "offset", "apex"})
    SYNTAX_REQUIRED: ClassVar[frozenset[str]] = frozenset({"base", "h", "apex"})

    def __post_init__(self):
        if self.axis not in (0, 1, 2) or self.sign not in (-1, 1):
            raise ValueError(f"pyramid orientation must be axis 0..2 and sign ±1, got {self.axis}, {self.sign}")

    @property
    def orientation(self) -> str:
        return ("+" if self.sign > 0 else "-") + AXES[self.axis]

    _CORNER_SIGNS: ClassVar[np.ndarray] = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)

    def vertices(self) -> np.ndarray:
        """(5, 3): the four base corners and the apex."""
        u, v = other_axes(self.axis)
        verts = np.zeros((5, 3))
        verts[:4, self.axis] = self.c
        verts[:4, u] = self._CORNER_SIGNS[:, 0] * self.b1
        verts[:4, v] = self._CORNER_SIGNS[:, 1] * self.b2
        verts[4, self.axis] = self.c + self.sign * self.h
        return verts

    # Fixed topology: two base triangles and four sides. Whether the winding must be flipped
    # to face outward depends only on the orientation, so it is worked out once per (axis, sign).
    _TRIANGLES: ClassVar[np.ndarray] = np.array([[0, 2, 1], [0, 3, 2], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])

    def _faces(self) -> np.ndarray:
        """Six triangles with outward normals."""
        return _pyramid_faces(self.axis, self.sign)

    def _planes(self) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals n and offsets d of the five face planes (n·x = d)."""
        tri = self.vertices()[self._faces()[1:]]  # one base triangle and the four sides
        n = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.sqrt((n * n).sum(axis=1))[:, None]
        return n, (n * tri[:, 0]).sum(axis=1)

    def sdf(self, points) -> np.ndarray:
        p = as_points(points)
        shape = p.shape[:-1]
        p = p.reshape(-1, 3)
        normals, offsets = self._planes()
        plane_d = p @ normals.T - offsets  # (n, 5), > 0 outside that face's plane
        inside = plane_d.max(axis=1)
        # Outside a convex polytope the nearest point lies on a face; the plane maximum is
        # only a lower bound there, so measure to the six triangles exactly.
        outside_mask = inside > 0
        result = inside.copy()
        if outside_mask.any():
            tris = self.vertices()[self._faces()]
            result[outside_mask] = point_triangle_distance(p[outside_mask], tris).min(axis=1)
        return result.reshape(shape)

    def volume(self) -> float:
        return 4.0 * self.b1 * self.b2 * self.h / 3.0

    def surface_mesh(self) -> trimesh.Trimesh:
        import trimesh  # lazy: ~1 s to import, and only meshes need it

        return trimesh.Trimesh(self.vertices(), self._faces(), process=True)

    def bounds(self) -> np.ndarray:
        v = self.vertices()
        return np.stack([v.min(axis=0), v.max(axis=0)])

    def constraints(self, w_min: float = W_MIN) -> np.ndarray:
        lo, hi = self.bounds()
        sizes = MIN_HALF - np.array([self.b1, self.b2, self.h])
        return np.concatenate([sizes, wall_constraints(lo, hi, w_min)])

    def is_symmetric(self, axis: int) -> bool:
        return axis != self.axis

    def dimensions_mm(self) -> dict:
        return {"base": [2 * self.b1, 2 * self.b2], "h": self.h, "offset": self.c, "apex": self.orientation}

    def permuted(self, perm, signs) -> Pyramid:
        axis = perm[self.axis]
        sign = self.sign * signs[self.axis]
        u, v = other_axes(self.axis)
        b_new = {perm[u]: self.b1, perm[v]: self.b2}
        u2, v2 = other_axes(axis)
        return Pyramid(self.c * signs[self.axis] + 0.0, b_new[u2], b_new[v2], self.h, axis, sign)

    def shape_key(self, digits: int = 9) -> tuple:
        return ("pyramid", tuple(sorted(rounded(v, digits) for v in self.vertices())))

    # -- stage 2 ----------------------------------------------------------------------
    @classmethod
    def fit_templates(cls) -> list[Pyramid]:
        return [cls(0.0, 10.0, 10.0, 10.0, axis, sign) for axis, sign in PYRAMID_ORIENTATIONS]

    def fit_starts(self) -> list[np.ndarray]:
        out = []
        for frac in (0.5, 0.8):
            h = 2 * FIT_LIMIT * frac
            out.append(np.array([-self.sign * h / 2, FIT_LIMIT * frac, FIT_LIMIT * frac, h]))
        return out

    def fit_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.array([-HALF_SIDE, FIT_MIN, FIT_MIN, FIT_MIN, 0.0]),
                np.array([HALF_SIDE, HALF_SIDE, HALF_SIDE, SIDE, np.inf]))

    @classmethod
    def distance_model(cls, points, variants) -> PyramidModel:
        return PyramidModel(points, variants)

    # -- stage 3 ----------------------------------------------------------------------
    def scaled(self, scale, w_min: float = W_MIN):
        """Base sides and height scale with their axes; the offset is kept (the paper reports
        34–52 % error there)."""
        k = {a: scale.get(a, 1.0) for a in range(3)}  # the scale per axis
        u, v = other_axes(self.axis)
        lim = HALF_SIDE - w_min
        clamp = AxisClamp()
        b1 = clamp(self.b1 * k[u], u, lim)
        b2 = clamp(self.b2 * k[v], v, lim)
        # the apex must stay inside the wall: c + sign·h within ±lim
        h = clamp(self.h * k[self.axis], self.axis, lim - self.sign * self.c)
        return replace(self, b1=b1, b2=b2, h=h), clamp.pinned

    # -- reporting --------------------------------------------------------------------
    def dimension_vector(self) -> np.ndarray:
        """Both base sides, the height, and the base centre (its coordinate along the axis is
        the offset)."""
        base = np.zeros(3)
        base[self.axis] = self.c
        return np.r_[2 * self.b1, 2 * self.b2, self.h, base]

    def dimension_names(self) -> list[str]:
        return ["base1", "base2", "h", "base_cx", "base_cy", "base_cz"]

    def same_shape_kind(self, other: Cavity) -> bool:
        return other.family == self.family and (other.axis, other.sign) == (self.axis, self.sign)

    @classmethod
    def from_syntax(cls, kv, spec) -> Pyramid:
        sides = kv["base"].lower().split("x")
        if len(sides) not in (1, 2):
            raise CavitySyntaxError(f"{spec!r}: base must be like 40 or 40x36, got {kv['base']!r}")
        b = [syntax_positive(s, "base", spec) for s in sides]
        axis, sign = _parse_orientation(kv["apex"], spec)
        return cls(c=syntax_number(kv.get("offset", "0"), "offset", spec), b1=b[0] / 2, b2=b[-1] / 2,
                   h=syntax_positive(kv["h"], "h", spec), axis=axis, sign=sign)

    def syntax_parts(self) -> list[str]:
        base = fmt(2 * self.b1) if self.b1 == self.b2 else f"{fmt(2 * self.b1)}x{fmt(2 * self.b2)}"
        return [f"base={base}", f"h={fmt(self.h)}", f"offset={fmt(self.c)}", f"apex={self.orientation}"]


def _parse_orientation(text: str, spec: str) -> tuple[int, int]:
    t = text.strip().upper()
    if len(t) != 2 or t[0] not in "+-" or t[1] not in AXES:
        raise CavitySyntaxError(f"{spec!r}: apex must be one of +X, -X, +Y, -Y, +Z, -Z, got {text!r}")
    return AXES.index(t[1]), 1 if t[0] == "+" else -1


class PyramidModel(BatchedDistance):
    """Pyramids of fixed orientations (one per variant), θ = (c, b1, b2, h).

    The fit's hottest loop, so d_out is written in closed form rather than through the six
    triangles of Pyramid.sdf (tests/test_estimation_jacobian.py checks the two agree). In the
    pyramid's frame, u = |p_u|, v = |p_v| (the pyramid is symmetric in both, so the nearest
    point lies in the same quadrant as p) and w = sign·(p_axis − c), the height above the base
    toward the apex. The quadrant's surface is the base quarter [0, b1] × [0, b2] at w = 0,
    the halves of the +u and +v side faces, and their shared lateral edge from the corner
    (b1, b2, 0) to the apex (0, 0, h). Outside the pyramid d_out is the least distance to:
      - the base rectangle (clamp u, v to it);
      - the +u face plane u/b1 + w/h = 1, where the foot of the perpendicular lies on the face
        (the plane's normal has no v component, so the foot keeps v);
      - the +v face plane, likewise;
      - the lateral edge (nearest point of the segment).
    Every candidate is a point of the surface and the nearest one is among them (the base
    edges belong to the rectangle, the apex to the edge), so the least distance is exact.

    The gradient is the envelope theorem: d = |q − p| with q the nearest point, so holding q's
    position on its face fixed, ∂d/∂θ = (q − p)/d · (∂q/∂θ − ∂p/∂θ), where ∂p/∂c = −sign·e_w
    in this frame. For the face planes it is the derivative of the plane distance.
    """

    n_params = 4

    def __init__(self, points: np.ndarray, templates):
        templates = [templates] if isinstance(templates, Pyramid) else list(templates)
        self.sign = np.array([float(t.sign) for t in templates])
        # (K, 3, N): |p_u|, |p_v| and sign·p_axis per variant
        self.local = np.stack([
            np.stack([np.abs(points[:, u]), np.abs(points[:, v]), t.sign * points[:, t.axis]])
            for t in templates for u, v in [other_axes(t.axis)]
        ])

    def distances_batch(self, theta, variant):
        sign = self.sign[variant][:, None]
        local = self.local[variant]
        u, v = local[:, 0], local[:, 1]
        c, b1, b2, h = (theta[:, k, None] for k in range(4))
        w = local[:, 2] - sign * c  # (B, N)
        inside = (w >= 0) & (u / b1 + w / h <= 1) & (v / b2 + w / h <= 1)
        grads = []  # per candidate: distance and ∂/∂(c, b1, b2, h), each (B, N)

        # the base rectangle: q = (clamp(u, 0, b1), clamp(v, 0, b2), 0)
        du, dv = np.maximum(u - b1, 0.0), np.maximum(v - b2, 0.0)
        d = np.sqrt(du * du + dv * dv + w * w)
        inv = 1.0 / np.where(d > 0, d, np.inf)
        zero = np.zeros_like(d)
        grads.append((d, -sign * w * inv, -du * inv, -dv * inv, zero))

        # the two side face planes: σ = (s/b + w/h − 1)/n, n = √(b⁻² + h⁻²), s ∈ {u, v}
        for s, b, other, other_b, this_face in ((u, b1, v, b2, 0), (v, b2, u, b1, 1)):
            n = np.sqrt(1.0 / (b * b) + 1.0 / (h * h))
            f = s / b + w / h - 1.0
            sigma = f / n
            w_foot = w - sigma / (h * n)  # the foot of the perpendicular: on the face?
            on_face = (sigma > 0) & (w_foot >= 0) & (w_foot <= h) & (other <= other_b * (1.0 - w_foot / h))
            n3 = n**3
            d_b = -s / (b * b * n) + f / (b**3 * n3)  # ∂σ/∂b, with ∂n/∂b = −b⁻³/n
            d_h = -w / (h * h * n) + f / (h**3 * n3)
            d_b1, d_b2 = (d_b, zero) if this_face == 0 else (zero, d_b)
            grads.append((np.where(on_face, sigma, np.inf), zero - sign / (h * n), d_b1, d_b2, d_h))

        # the lateral edge q = ((1 − t)·b1, (1 − t)·b2, t·h), t ∈ [0, 1]
        eu, ev, ew = -b1, -b2, h
        t = np.clip(((u - b1) * eu + (v - b2) * ev + w * ew) / (b1 * b1 + b2 * b2 + h * h), 0.0, 1.0)
        ru, rv, rw = (1 - t) * b1 - u, (1 - t) * b2 - v, t * h - w  # q − p
        d = np.sqrt(ru * ru + rv * rv + rw * rw)
        inv = 1.0 / np.where(d > 0, d, np.inf)
        grads.append((d, sign * rw * inv, (1 - t) * ru * inv, (1 - t) * rv * inv, t * rw * inv))

        cand = np.array(grads)  # (candidates, 5, B, N): distance and gradient of each
        k = cand[:, 0].argmin(axis=0)
        best = np.take_along_axis(cand, k[None, None], axis=0)[0]  # (5, B, N)
        best[:, inside] = 0.0
        return best[0], np.moveaxis(best[1:], 0, -1)

    def volume_batch(self, theta):
        _, b1, b2, h = theta.T
        return 4.0 * b1 * b2 * h / 3.0, 4.0 / 3.0 * np.stack([np.zeros_like(h), b2 * h, b1 * h, b1 * b2], axis=-1)
