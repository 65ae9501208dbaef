"""What every cavity family is: the ``Cavity`` base class and the constants of the cube.

A family is one subclass of ``Cavity``, in its own module of this package, holding
everything the method needs of it (issue 7 §2):

- geometry: ``sdf`` (signed distance, exact), ``volume``, ``surface_mesh``, ``bounds``,
  ``constraints`` (feasibility), mirror symmetry, ``permuted`` (the cube's symmetries);
- stage 2: ``fit_templates`` (one per variant), ``fit_starts``, ``fit_bounds`` and
  ``distance_model``, the batched d_out with its closed-form ∂d/∂θ;
- stage 3: ``scaled``, the per-axis correction rule;
- reporting: ``dimensions_mm``, ``dimension_vector`` (metrics), the cavity syntax
  (``SYNTAX_KEYS``, ``from_syntax``, ``syntax_parts``);
- the FEM engine reads ``bounds``, ``feature_mm`` and ``SMOOTH`` (sim.mesh builds the OCC
  solid from the family name).

``labcore.core.cavities.FAMILIES`` registers the classes by family name.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, ClassVar

import numpy as np

if TYPE_CHECKING:  # meshes are built on demand: trimesh costs ~1 s to import
    import trimesh

SIDE = 50.0
HALF_SIDE = SIDE / 2
W_MIN = 1.25  # minimum wall [choice, method.md §2]
MIN_HALF = 0.5  # smallest half-length a cavity may have (1 mm full size)
AXES = "XYZ"
FIT_LIMIT = HALF_SIDE - W_MIN  # largest half-length of a centred cavity in the fit
FIT_MIN = 0.1  # loose lower bound of every fitted size (feasibility proper is the penalty)


class CavitySyntaxError(ValueError):
    """A cavity written in the cavity syntax could not be read."""


def as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have 3 coordinates in the last axis, got shape {p.shape}")
    return p


def other_axes(axis: int) -> tuple[int, int]:
    """The two axes perpendicular to ``axis``, in increasing order."""
    return tuple(a for a in range(3) if a != axis)  # type: ignore[return-value]


def wall_constraints(lo: np.ndarray, hi: np.ndarray, w_min: float) -> np.ndarray:
    """The cavity's bounding box must stay w_min inside every face of the cube."""
    limit = HALF_SIDE - w_min
    return np.concatenate([hi - limit, -limit - lo])


def axis_limit(center, axis: int, w_min: float) -> float:
    """Largest half-length a cavity centred at ``center`` may have along ``axis``."""
    return HALF_SIDE - w_min - abs(center[axis])


class AxisClamp:
    """Projects scaled sizes onto [MIN_HALF, hi] and remembers the axes held at a bound."""

    def __init__(self):
        self.pinned: list[int] = []

    def __call__(self, value: float, axis: int, hi: float) -> float:
        if value >= hi - 1e-9:
            self.pinned.append(axis)
            return hi
        if value <= MIN_HALF + 1e-9:
            self.pinned.append(axis)
            return MIN_HALF
        return value


class BatchedDistance:
    """Stage 2's inner loop: d_out (B, N) at fixed points for a batch of θ (B, p), and
    ∂d_out/∂θ (B, N, p) in closed form (``distances_batch``); the volume and ∂V/∂θ
    (``volume_batch``). ``variant`` (B,) says which variant of the family each row is
    (only the pyramid's orientations differ). tests/test_estimation_jacobian.py checks each
    model against its class's ``sdf`` and against finite differences."""

    n_params = 0

    def distances_batch(self, theta, variant):
        raise NotImplementedError

    def volume_batch(self, theta):
        raise NotImplementedError

    def distances(self, theta):
        d, dd = self.distances_batch(np.asarray(theta, dtype=float)[None], np.zeros(1, dtype=int))
        return d[0], dd[0]

    def volume(self, theta):
        v, dv = self.volume_batch(np.asarray(theta, dtype=float)[None])
        return float(v[0]), dv[0]


@dataclass(frozen=True)
class Cavity(ABC):
    """An axis-aligned cavity inside the cube."""

    family: ClassVar[str]
    #: names of the continuous parameters θ (half-lengths or positions, mm)
    PARAMS: ClassVar[tuple[str, ...]] = ()
    #: keys of the cavity syntax (``family:key=value,...``) and the required ones
    SYNTAX_KEYS: ClassVar[frozenset[str]] = frozenset()
    SYNTAX_REQUIRED: ClassVar[frozenset[str]] = frozenset()
    #: a smooth surface without corners (the mesher refines no edges on it)
    SMOOTH: ClassVar[bool] = False

    # -- parameters -------------------------------------------------------------
    def params(self) -> np.ndarray:
        return np.array([getattr(self, n) for n in self.PARAMS], dtype=float)

    def with_params(self, theta) -> Cavity:
        theta = np.asarray(theta, dtype=float).ravel()
        if theta.size != len(self.PARAMS):
            raise ValueError(f"{self.family} takes {len(self.PARAMS)} parameters, got {theta.size}")
        return replace(self, **{n: float(v) for n, v in zip(self.PARAMS, theta)})

    # -- geometry ---------------------------------------------------------------
    @abstractmethod
    def sdf(self, points) -> np.ndarray:
        """Signed distance (mm) to the cavity boundary: negative inside the cavity."""

    def distance_outside(self, points) -> np.ndarray:
        """d_out: distance from (surface) points to the nearest cavity boundary, ≥ 0."""
        return np.maximum(self.sdf(points), 0.0)

    @abstractmethod
    def volume(self) -> float: ...

    @abstractmethod
    def surface_mesh(self) -> trimesh.Trimesh:
        """A watertight triangle mesh of the cavity surface, outward normals."""

    @abstractmethod
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounding box, shape (2, 3): min and max corner."""

    @abstractmethod
    def constraints(self, w_min: float = W_MIN) -> np.ndarray:
        """Feasibility constraints ζ_k(θ) in mm; the cavity is feasible when all are ≤ 0."""

    def is_feasible(self, w_min: float = W_MIN) -> bool:
        return bool(np.all(self.constraints(w_min) <= 1e-9))

    def penalty(self, beta: float = 25.0, w_min: float = W_MIN) -> float:
        """bc(θ) = β Σ max(0, ζ_k)²  (method.md §5)."""
        z = np.maximum(self.constraints(w_min), 0.0)
        return float(beta * np.sum(z * z))

    def is_symmetric(self, axis: int) -> bool:
        """True when the cavity is its own mirror image about the plane x[axis] = 0."""
        return True

    @abstractmethod
    def permuted(self, perm: tuple[int, int, int], signs: tuple[int, int, int]) -> Cavity:
        """The cavity under x'[perm[i]] = signs[i]·x[i] (a rotation or mirror of the cube)."""

    @abstractmethod
    def shape_key(self, digits: int = 9) -> tuple:
        """Hashable description of the shape, rounded (equal shapes of two families compare
        equal: a cube and the cuboid of the same box)."""

    def feature_mm(self) -> float:
        """Largest element size the cavity's shape allows on its surface (mm)."""
        return float(min(np.ptp(self.bounds(), axis=0))) / 2

    # -- stage 2 ----------------------------------------------------------------------
    @classmethod
    def fit_templates(cls) -> list[Cavity]:
        """A cavity for each variant the fit tries (the pyramid: its six orientations)."""
        return []

    def fit_starts(self) -> list[np.ndarray]:
        """A few feasible initial θ: small, medium and large cavities [choice]."""
        return [np.full(len(self.PARAMS), FIT_LIMIT * frac) for frac in (0.4, 0.65, 0.85)]

    def fit_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Loose box bounds on (θ, ψ); feasibility proper is the penalty bc(θ) of method.md §5."""
        n = len(self.PARAMS)
        return np.r_[np.full(n, FIT_MIN), 0.0], np.r_[np.full(n, HALF_SIDE), np.inf]

    @classmethod
    def distance_model(cls, points: np.ndarray, variants: list[Cavity]) -> BatchedDistance:
        raise TypeError(f"no stage-2 model for the {cls.family} family")

    # -- stage 3 ----------------------------------------------------------------------
    def scaled(self, scale: dict[int, float], w_min: float = W_MIN) -> tuple[Cavity, list[int]]:
        """Per-axis scales applied within the family (method.md §6.4), projected onto the
        feasibility range; the cavity and the axes held at a bound."""
        return self, []

    # -- reporting --------------------------------------------------------------
    @abstractmethod
    def dimensions_mm(self) -> dict:
        """Full lengths keyed as in the cavity syntax."""

    def dimension_vector(self) -> np.ndarray:
        """Full dimensions plus the cavity origin [choice, method.md §8], mm."""
        dims = list(self.dimensions_mm().values())
        return np.r_[np.asarray(dims, dtype=float), np.asarray(self.center, dtype=float)]

    def dimension_names(self) -> list[str]:
        return list(self.dimensions_mm()) + ["cx", "cy", "cz"]

    def same_shape_kind(self, other: Cavity) -> bool:
        """Whether per-dimension errors against ``other`` make sense (same family and variant)."""
        return self.family == other.family

    @classmethod
    def from_syntax(cls, kv: dict[str, str], spec: str) -> Cavity:
        """The cavity from the key=value pairs of its syntax (checked against SYNTAX_KEYS)."""
        raise NotImplementedError

    def syntax_parts(self) -> list[str]:
        """The key=value parts of the cavity syntax (full lengths)."""
        return []

    def __str__(self) -> str:
        body = ",".join(self.syntax_parts())
        return f"{self.family}:{body}" if body else self.family


# -- the numbers of the syntax, shared by the families -----------------------------------------
CENTER_KEYS = frozenset({"cx", "cy", "cz"})


def fmt(v: float) -> str:
    s = repr(float(v))
    return s[:-2] if s.endswith(".0") else s


def center_parts(center) -> list[str]:
    return [f"c{AXES[i].lower()}={fmt(v)}" for i, v in enumerate(center) if v != 0.0]


def finite_float(text: str) -> float:
    """A finite number from text, or ValueError saying which of the two it is not."""
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"{text!r} is not finite")
    return v


def syntax_number(text: str, key: str, spec: str) -> float:
    try:
        return finite_float(text)
    except ValueError as exc:
        raise CavitySyntaxError(f"{spec!r}: {key}={exc}") from None


def syntax_positive(text: str, key: str, spec: str) -> float:
    v = syntax_number(text, key, spec)
    if v <= 0:
        raise CavitySyntaxError(f"{spec!r}: {key} must be positive, got {text}")
    return v


def syntax_center(kv: dict[str, str], spec: str) -> tuple[float, float, float]:
    return tuple(syntax_number(kv.get(k, "0"), k, spec) for k in ("cx", "cy", "cz"))  # type: ignore[return-value]


def rounded(x, digits: int) -> tuple:
    return tuple(round(float(v), digits) + 0.0 for v in np.atleast_1d(x))


def permute_point(p, perm, signs) -> tuple[float, float, float]:
    out = [0.0, 0.0, 0.0]
    for i in range(3):
        out[perm[i]] = signs[i] * float(p[i]) + 0.0
    return tuple(out)  # type: ignore[return-value]


def permute_half_lengths(h, perm) -> tuple[float, float, float]:
    out = [0.0, 0.0, 0.0]
    for i in range(3):
        out[perm[i]] = float(h[i])
    return tuple(out)  # type: ignore[return-value]


class ThreeHalfLengths:
    """What a cavity with three independent half-lengths ``ax, ay, az`` (the cuboid, the
    ellipsoid) means for stage 3, the report and the syntax: each length scales with its own
    axis, reports as a full length, and is written ``x=…,y=…,z=…``."""

    PARAMS = ("ax", "ay", "az")
    SYNTAX_KEYS = frozenset({"x", "y", "z"}) | CENTER_KEYS
    SYNTAX_REQUIRED = frozenset({"x", "y", "z"})

    @property
    def half_lengths(self) -> np.ndarray:
        return np.array([self.ax, self.ay, self.az])

    def scaled(self, scale, w_min: float = W_MIN):
        clamp = AxisClamp()
        vals = [clamp(h * scale.get(a, 1.0), a, axis_limit(self.center, a, w_min))
                for a, h in enumerate(self.half_lengths)]
        return replace(self, ax=vals[0], ay=vals[1], az=vals[2]), clamp.pinned

    def dimensions_mm(self) -> dict:
        return {"x": 2 * self.ax, "y": 2 * self.ay, "z": 2 * self.az}

    @classmethod
    def from_syntax(cls, kv, spec):
        x, y, z = (syntax_positive(kv[k], k, spec) for k in ("x", "y", "z"))
        return cls(x / 2, y / 2, z / 2, syntax_center(kv, spec))

    def syntax_parts(self) -> list[str]:
        return [f"x={fmt(2 * self.ax)}", f"y={fmt(2 * self.ay)}", f"z={fmt(2 * self.az)}"] + center_parts(self.center)
