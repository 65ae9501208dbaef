"""Stage 2 — cavity family and size from measured depths (method.md §5).

Each measured jaw depth d_i becomes a ratio ρ_i = d_i / d_base,i against the homogeneous
depth. Every family is fitted by a robust (Huber) nonlinear least-squares fit of the influence
model ρ̂_i = 1 + ψ·exp(−d_out(p_i; θ)/λ_b), with pair terms on opposite jaws and a feasibility
penalty; BIC picks the family.

Our additions (method.md §7, each optional and documented in the README):
- ``footprint``: d_out averaged over the jaw face instead of its centre point only, so a flat
  wall under the jaw counts more than a curved one or a pyramid's apex.
- ``mass``: the weighed mass of the sample gives the cavity volume V = L³ − m/ρ, used as one
  more residual. At the six face centres a sphere of radius r and a cube with s = z = r have
  identical d_out, so six centred ratios alone cannot separate the two families; the volume can.

The solver (``EstimationSettings.solver``): "batched", our Levenberg–Marquardt on the same Huber
cost as least_squares, run on every start of every family variant at once in numpy (see
_solve_huber_batch); "scipy", least_squares(loss="huber") per start, as the paper did, kept for
comparison (tests/test_estimation_solver.py: batched reaches scipy's robust cost or lower).
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import least_squares

from .geometry import (
    HALF_SIDE,
    PYRAMID_ORIENTATIONS,
    SIDE,
    W_MIN,
    Cavity,
    CubeCavity,
    Cuboid,
    NoCavity,
    Pyramid,
    Sphere,
    other_axes,
)
from .locations import DENSITY_G_PER_MM3, Gripper, Location

FAMILY_ORDER = ("none", "sphere", "cube", "cuboid", "pyramid")


@dataclass(frozen=True)
class EstimationSettings:
    """Hyperparameters of method.md §5/§10 and our options."""

    lambda_b: float = 3.0  # spatial decay (mm)
    delta_e: float = 0.15  # Huber threshold
    omega_point: float = 0.30  # ω_i
    omega_cap: float = 3.0  # cap of ω_ij
    sigma_anti: float = 0.12  # antisymmetry scale of ω_ij
    beta: float = 25.0  # infeasibility penalty
    w_min: float = W_MIN
    # [choice] RSS floor that guards log(0): a fit is not better than the noise of a median
    # ratio (≈ 0.08 mm spread / √10 repetitions / 1.3 mm baseline ≈ 0.02–0.03).
    ratio_noise: float = 0.025
    # [ours] jaw-footprint sampling: 1 = the jaw centre (the paper), n = an n×n grid on the jaw
    footprint: int = 3
    # [ours] mass residual: relative uncertainty of the mass-derived volume (of L³)
    use_mass: bool = True
    volume_noise: float = 0.01
    density_g_mm3: float = DENSITY_G_PER_MM3
    families: tuple[str, ...] = FAMILY_ORDER
    max_nfev: int = 400  # per start
    # [ours] "batched": our Levenberg–Marquardt on all starts and variants of a family at once;
    # "scipy": least_squares per start (the paper's solver), kept for comparison
    solver: str = "batched"
    # [ours] pyramid orientations whose BIC lies within this of the best are a tie (the
    # influence model treats a flat base and a pointed apex alike); see _break_orientation_tie
    orientation_tie_bic: float = 0.5

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Observation:
    """One jaw: its location, median depth, homogeneous baseline depth and their ratio."""

    location: Location
    depth_mm: float
    baseline_mm: float

    @property
    def ratio(self) -> float:
        return self.depth_mm / self.baseline_mm


@dataclass
class FamilyFit:
    family: str
    cavity: Cavity
    psi: float
    energy: float
    energy_history: list[float]
    rss: float
    bic: float
    n: int
    q: int
    penalty: float
    huber_weights: dict[str, float]
    predicted: dict[str, float]
    volume_mm3: float
    success: bool = True
    message: str = ""

    def summary(self) -> dict:
        return {
            "family": self.family,
            "cavity": str(self.cavity),
            "psi": self.psi,
            "energy": self.energy,
            "rss": self.rss,
            "bic": self.bic,
            "q": self.q,
            "penalty": self.penalty,
        }


@dataclass
class EstimationResult:
    observations: list[Observation]
    fits: dict[str, FamilyFit]  # best fit per family (the pyramid: its best orientation)
    pyramid_fits: dict[str, FamilyFit] = field(default_factory=dict)  # per orientation, '+Y' …
    mass_volume_mm3: float | None = None
    orientation_tie: list[str] = field(default_factory=list)  # tied pyramid orientations, if any

    @property
    def best(self) -> FamilyFit:
        return min(self.fits.values(), key=lambda f: (f.bic, FAMILY_ORDER.index(f.family)))

    def bic_by_family(self) -> dict[str, float]:
        return {k: f.bic for k, f in self.fits.items()}


# -- observations ------------------------------------------------------------------------
def make_observations(depths: dict[Location, float], baseline: dict[Location, float]) -> list[Observation]:
    """Pair every measured jaw with its baseline depth (error if one is missing or not > 0)."""
    obs = []
    for loc in sorted(depths):
        if loc not in baseline:
            raise ValueError(f"no homogeneous baseline depth for {loc.name}: give a baseline for every measured location")
        if not baseline[loc] > 0:
            raise ValueError(f"baseline depth for {loc.name} must be positive, got {baseline[loc]}")
        obs.append(Observation(loc, float(depths[loc]), float(baseline[loc])))
    if not obs:
        raise ValueError("no measurements to estimate from")
    return obs


def analytic_baseline(locations, gripper: Gripper, e_mpa: float = 0.25, nu: float = 0.49) -> dict[Location, float]:
    """h_flat at the face centres (method.md §5); other locations need an FEM or measured baseline."""
    out = {}
    for loc in locations:
        if loc.kind != "center":
            raise ValueError(
                f"{loc.name} is not a face centre: the analytic h_flat baseline holds only at face centres; "
                "give a measured homogeneous sample (calibration) or an FEM baseline for the other locations"
            )
        out[loc] = gripper.h_flat(e_mpa, nu)
    return out


def mass_volume(mass_g: float, density_g_mm3: float = DENSITY_G_PER_MM3) -> float:
    """Cavity volume implied by the weighed mass: V = L³ − m/ρ (method.md §7)."""
    return SIDE**3 - mass_g / density_g_mm3


# -- the influence model -----------------------------------------------------------------
def footprint_points(obs: list[Observation], gripper: Gripper, n: int) -> np.ndarray:
    """(n_obs, n², 3) sample points on each jaw face (n = 1: the jaw centre only)."""
    if n <= 1:
        return np.stack([o.location.point(gripper) for o in obs])[:, None, :]
    t = (np.arange(n) + 0.5) / n * gripper.jaw_mm - gripper.jaw_mm / 2
    uu, vv = np.meshgrid(t, t, indexing="ij")
    pts = []
    for o in obs:
        u, v = (a for a in range(3) if a != o.location.axis)
        p = np.tile(o.location.point(gripper), (n * n, 1))
        p[:, u] += uu.ravel()
        p[:, v] += vv.ravel()
        pts.append(p)
    return np.stack(pts)


def influence(cavity: Cavity, psi: float, points: np.ndarray, lambda_b: float) -> np.ndarray:
    """ρ̂ = 1 + ψ · mean over the footprint of exp(−d_out / λ_b)."""
    if isinstance(cavity, NoCavity):
        return np.ones(points.shape[0])
    d = cavity.distance_outside(points.reshape(-1, 3)).reshape(points.shape[:2])
    return 1.0 + psi * np.exp(-d / lambda_b).mean(axis=1)


# -- one family ---------------------------------------------------------------------------
def _templates(family: str) -> list[Cavity]:
    """A parameterised cavity for each variant of a family (the pyramid: six orientations)."""
    if family == "sphere":
        return [Sphere(10.0)]
    if family == "cube":
        return [CubeCavity(10.0, 10.0)]
    if family == "cuboid":
        return [Cuboid(10.0, 10.0, 10.0)]
    if family == "pyramid":
        return [Pyramid(0.0, 10.0, 10.0, 10.0, axis, sign) for axis, sign in PYRAMID_ORIENTATIONS]
    raise ValueError(f"unknown family {family!r}")


def _starts(template: Cavity) -> list[np.ndarray]:
    """A few feasible initial θ per family: small, medium and large cavities [choice]."""
    limit = HALF_SIDE - W_MIN
    out = []
    fracs = (0.5, 0.8) if isinstance(template, Pyramid) else (0.4, 0.65, 0.85)
    for frac in fracs:
        if isinstance(template, Pyramid):
            h = 2 * limit * frac
            sign = template.sign
            out.append(np.array([-sign * h / 2, limit * frac, limit * frac, h]))
        else:
            out.append(np.full(len(template.PARAMS), limit * frac))
    return out


def _bounds(template: Cavity) -> tuple[np.ndarray, np.ndarray]:
    """Loose box bounds; feasibility proper is the penalty bc(θ) of method.md §5."""
    if isinstance(template, Pyramid):
        lo = np.array([-HALF_SIDE, 0.1, 0.1, 0.1, 0.0])
        hi = np.array([HALF_SIDE, HALF_SIDE, HALF_SIDE, SIDE, np.inf])
    else:
        n = len(template.PARAMS)
        lo = np.r_[np.full(n, 0.1), 0.0]
        hi = np.r_[np.full(n, HALF_SIDE), np.inf]
    return lo, hi


# -- fast d_out models: the fit's inner loop ------------------------------------------------
# The solver evaluates the residuals of every start and every variant of a family at once, so
# each model maps a batch of parameter vectors θ (B, p) to d_out (B, N) at the fixed footprint
# points and to ∂d_out/∂θ (B, N, p) in closed form. The arithmetic is that of the Cavity
# classes' sdf (tests/test_estimation_jacobian.py checks that they agree), without building a
# dataclass per call and without finite differences.
#
# ``variant`` (B,) says which variant of the family each row belongs to. Only the pyramid has
# variants that differ (its orientations: other vertex maps and face windings); the other
# models ignore it. ``distances(θ)`` and ``volume(θ)`` are the one-θ, one-variant case.
class _BatchedModel:
    n_params = 0

    def distances(self, theta):
        d, dd = self.distances_batch(np.asarray(theta, dtype=float)[None], np.zeros(1, dtype=int))
        return d[0], dd[0]

    def volume(self, theta):
        v, dv = self.volume_batch(np.asarray(theta, dtype=float)[None])
        return float(v[0]), dv[0]


class _NoneModel(_BatchedModel):
    """The homogeneous cube: no boundary, d_out = ∞ (ρ̂ = 1)."""

    n_params = 0

    def __init__(self, points: np.ndarray):
        self.n = len(points)

    def distances_batch(self, theta, variant):
        return np.full((len(theta), self.n), np.inf), np.zeros((len(theta), self.n, 0))

    def volume_batch(self, theta):
        return np.zeros(len(theta)), np.zeros((len(theta), 0))


class _SphereModel(_BatchedModel):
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


class _BoxModel(_BatchedModel):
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


class _PyramidModel(_BatchedModel):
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


def _distance_model(template, points: np.ndarray):
    """The fast model of a template, or of a list of variants of one family (the pyramid's
    orientations); spheres and boxes are centred at the origin, as fitted."""
    variants = list(template) if isinstance(template, (list, tuple)) else [template]
    template = variants[0]
    if isinstance(template, NoCavity):
        return _NoneModel(points)
    if isinstance(template, Pyramid):
        return _PyramidModel(points, variants)
    if len(set(variants)) > 1:
        raise ValueError("only pyramid variants (orientations) have distinct models")
    if any(getattr(template, "center", (0.0, 0.0, 0.0))):
        raise ValueError("the stage-2 models fit cavities centred at the origin")
    if isinstance(template, Sphere):
        return _SphereModel(points)
    if isinstance(template, CubeCavity):
        return _BoxModel(points, np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    if isinstance(template, Cuboid):
        return _BoxModel(points, np.eye(3))
    raise TypeError(f"no stage-2 model for {template!r}")


@functools.lru_cache(maxsize=None)
def _affine_constraints(template: Cavity, w_min: float) -> tuple[np.ndarray, np.ndarray]:
    """ζ(θ) = A·θ + b, read off the Cavity class.

    Every family's constraints are affine in θ as long as its sizes are positive (the bounding
    box is ±half-lengths, or c and c ± h along a pyramid's axis), which the fit's bounds keep.
    So evaluating the class at a positive θ₀ and at θ₀ + e_k gives A and b once per template
    (cached: the templates are fixed, and estimate() would otherwise redo this per call).
    """
    theta0 = _starts(template)[0] if template.PARAMS else np.zeros(0)
    z0 = template.with_params(theta0).constraints(w_min)
    cols = [template.with_params(theta0 + e).constraints(w_min) - z0 for e in np.eye(len(theta0))]
    A = np.stack(cols, axis=1) if cols else np.zeros((len(z0), 0))
    b = z0 - A @ theta0
    A.setflags(write=False)
    b.setflags(write=False)
    return A, b


class _Problem:
    """Residuals, analytic Jacobian and energy of one family variant on one set of observations.

    ``evaluate_batch`` evaluates many parameter vectors at once; with ``stack`` one problem
    covers several variants of a family (the pyramid's six orientations), so a single solver
    loop fits them all.
    """

    def __init__(self, template, obs, gripper, settings, target_volume):
        self.template, self.s = template, settings
        self.rho = np.array([o.ratio for o in obs])
        self.points = footprint_points(obs, gripper, settings.footprint)
        index = {o.location: i for i, o in enumerate(obs)}
        self.pairs = np.array(
            [(i, index[o.location.opposite()]) for i, o in enumerate(obs)
             if o.location.sign > 0 and o.location.opposite() in index], dtype=int
        ).reshape(-1, 2)
        self.pair_i, self.pair_j = self.pairs.T
        self.rho_diff = self.rho[self.pair_i] - self.rho[self.pair_j]
        self.omega_pair = np.minimum(settings.omega_cap, np.abs(self.rho_diff) / settings.sigma_anti)
        self.target_volume = target_volume
        # constant factors of the residual blocks
        self.w_point = math.sqrt(settings.omega_point)
        self.w_pair = np.sqrt(self.omega_pair)
        self.w_bc = math.sqrt(settings.beta)
        self.sigma_v = settings.volume_noise * SIDE**3
        self._set_template(template)

    def _set_template(self, template) -> None:
        """The template-dependent part: the d_out model and the constraints ζ = A·θ + b."""
        self.template = template
        self.model = _distance_model(template, self.points.reshape(-1, 3))
        self.bc_A, self.bc_b = _affine_constraints(template, self.s.w_min)
        self._bc_A, self._bc_b = self.bc_A[None], self.bc_b[None]  # (K, m, p), (K, m) by variant
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def for_template(self, template) -> _Problem:
        """The same observations with another template (shares the observation arrays)."""
        other = copy.copy(self)
        other._set_template(template)
        return other

    @staticmethod
    def stack(problems: list[_Problem]) -> _Problem:
        """One problem over the variants of ``problems`` (same observations and parameter count):
        row b of ``evaluate_batch(X, variant)`` is evaluated as ``problems[variant[b]]``."""
        out = copy.copy(problems[0])
        out.model = _distance_model([p.template for p in problems], out.points.reshape(-1, 3))
        out._bc_A = np.stack([p.bc_A for p in problems])
        out._bc_b = np.stack([p.bc_b for p in problems])
        out._cache = None
        # no single template or constraint set: use problems[k] for those (fails loudly)
        out.template = out.bc_A = out.bc_b = None
        return out

    def cavity(self, x) -> Cavity:
        return self.template.with_params(x[:-1])

    def predict(self, x) -> np.ndarray:
        return influence(self.cavity(x), x[-1], self.points, self.s.lambda_b)

    def volume_residual(self, cavity) -> np.ndarray:
        if self.target_volume is None:
            return np.zeros(0)
        # in ratio-noise units: one σ of volume weighs as much as one σ of a ratio
        return np.array([self.s.ratio_noise * (cavity.volume() - self.target_volume) / self.sigma_v])

    def predict_batch(self, X, variant=None) -> tuple[np.ndarray, np.ndarray]:
        """ρ̂ (B, n_obs) and ∂ρ̂/∂(θ, ψ) (B, n_obs, p + 1) for the rows of X = [θ, ψ]."""
        variant = np.zeros(len(X), dtype=int) if variant is None else variant
        theta, psi = X[:, :-1], X[:, -1]
        lam = self.s.lambda_b
        B, (n_obs, n_fp) = len(X), self.points.shape[:2]
        d, dd = self.model.distances_batch(theta, variant)
        e = np.exp(d * (-1.0 / lam)).reshape(B, n_obs, n_fp)
        mean_e = e.sum(axis=-1) * (1.0 / n_fp)
        # ∂ρ̂/∂θ = ψ · mean_f(−e/λ · ∂d/∂θ);  ∂ρ̂/∂ψ = mean_f e
        jac = np.empty((B, n_obs, theta.shape[1] + 1))
        jac[..., :-1] = (e[:, :, None, :] @ dd.reshape(B, n_obs, n_fp, -1))[:, :, 0]
        jac[..., :-1] *= (psi * (-1.0 / (lam * n_fp)))[:, None, None]
        jac[..., -1] = mean_e
        return 1.0 + psi[:, None] * mean_e, jac

    def evaluate_batch(self, X, variant=None) -> tuple[np.ndarray, np.ndarray]:
        """Residuals r (B, M) and their Jacobian (B, M, p + 1) for the rows of X."""
        variant = np.zeros(len(X), dtype=int) if variant is None else variant
        theta = X[:, :-1]
        pred, dpred = self.predict_batch(X, variant)
        i, j = self.pair_i, self.pair_j
        A, b = self._bc_A[variant], self._bc_b[variant]
        zeta = np.einsum("bmp,bp->bm", A, theta) + b
        active = (zeta > 0).astype(float)
        bc_jac = self.w_bc * active[..., None] * A
        r = [self.w_point * (self.rho - pred),
             self.w_pair * (self.rho_diff - (pred[:, i] - pred[:, j])),
             self.w_bc * np.maximum(zeta, 0.0)]
        jac = [-self.w_point * dpred,
               -self.w_pair[:, None] * (dpred[:, i] - dpred[:, j]),
               np.concatenate([bc_jac, np.zeros(bc_jac.shape[:2] + (1,))], axis=-1)]
        if self.target_volume is not None:
            v, dv = self.model.volume_batch(theta)
            k = self.s.ratio_noise / self.sigma_v
            r.append((k * (v - self.target_volume))[:, None])
            jac.append(np.concatenate([k * dv, np.zeros((len(X), 1))], axis=-1)[:, None, :])
        return np.concatenate(r, axis=1), np.concatenate(jac, axis=1)

    def _evaluate(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Residuals and their Jacobian at x, cached: least_squares asks for both at one x."""
        key = x.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1], self._cache[2]
        r, jac = self.evaluate_batch(x[None])
        self._cache = (key, r[0], jac[0])
        return r[0], jac[0]

    def residuals(self, x) -> np.ndarray:
        return self._evaluate(np.asarray(x, dtype=float))[0]

    def jacobian(self, x) -> np.ndarray:
        return self._evaluate(np.asarray(x, dtype=float))[1]

    def energy(self, x) -> float:
        """E_m(θ, ψ) of method.md §5 (plus the volume term when used), non-robust."""
        r = self.residuals(x)
        return float(r @ r)


def _huber_weights(r: np.ndarray, delta: float) -> np.ndarray:
    """φ_i = min(1, δ/|r_i|)."""
    a = np.abs(r)
    return np.where(a > delta, delta / np.maximum(a, 1e-300), 1.0)


def _huber_cost(r: np.ndarray, delta: float) -> np.ndarray:
    """scipy's robust cost per row of r: ½ δ² Σ ρ((r/δ)²), ρ(z) = z (z ≤ 1), 2√z − 1 otherwise."""
    a = np.abs(r) / delta
    return 0.5 * delta**2 * np.where(a <= 1.0, a * a, 2.0 * a - 1.0).sum(axis=-1)


def _bic(rss: float, n: int, q: int, penalty: float, noise: float) -> float:
    """BIC_m = n·log(RSS/n) + q·log(n) + bc, with RSS floored at the noise level."""
    return n * math.log(max(rss / n, noise**2)) + q * math.log(n) + penalty


# -- the batched robust solver ---------------------------------------------------------------
# Termination, in the spirit of least_squares (ftol = xtol = 1e-8 there), but tighter: the
# batched solver must reach scipy's cost or a lower one (tests/test_estimation_solver.py).
_FTOL = 1e-10  # relative decrease of the robust cost in an accepted, well-predicted step
_XTOL = 1e-10  # relative step length
_GTOL = 1e-10  # cosine between the weighted residual and any free Jacobian column
_EPS = np.finfo(float).eps  # least_squares' floor of the robust curvature scale
_LAMBDA_MAX = 1e16  # damping beyond which no step is left to try
_TIE_RTOL = 1e-12  # robust costs this close are a tie between starts


@dataclass
class _SolverResult:
    """What the fits keep of one start (the fields of scipy's OptimizeResult that we use)."""

    x: np.ndarray
    cost: float
    history: list[float]
    success: bool
    message: str
    nfev: int


def _solve_huber_batch(evaluate, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, delta: float,
                       max_nfev: int) -> list[_SolverResult]:
    """Minimise scipy's Huber cost ½ δ² Σ ρ((r/δ)²) from every row of x0 (B, P) at once.

    ``evaluate(X, rows)`` returns r (b, M) and ∂r/∂x (b, M, P) for the rows ``rows`` of the
    batch at the points X (b, P); every row is an independent least-squares problem. ``lo``
    and ``hi`` are bounds (P,) for all rows or (B, P) per row; lo = hi fixes a variable.

    Levenberg–Marquardt on the robust cost:
    - gradient: exactly g = Jᵀ φ r with the Huber weights φ = min(1, δ/|r|);
    - curvature: JᵀJ over the residuals inside the Huber threshold only, which is
      least_squares' exact robust scaling (for Huber, ρ'' cancels ρ' on the linear arms).
      The IRLS matrix JᵀΦJ works as well in general, but where the Huber arms leave a valley
      of equal cost (M_cuboid's cube fit: two residual pairs on the linear arms trade off
      exactly) the two stop at different points of it, with different unweighted RSS and so
      different BIC; with scipy's curvature we stop where least_squares does there (BIC of
      the example data within 1e-4 of the scipy path's);
    - damping: λ·diag(JᵀΦJ) with the running maximum of that diagonal (Marquardt's scaling,
      the analogue of x_scale="jac"; the IRLS diagonal, because the exact curvature is ~0 for
      a parameter that only outlying residuals see), λ by Nielsen's rule from the gain ratio.

    Bounds: a variable at a bound whose descent direction points outward is held for the step
    (active set), the others take the damped step, and the result is projected onto the box.
    The step actually taken enters the gain ratio, so a projection that spoils the step is
    rejected like any other poor step.

    All rows share one loop of numpy calls; a row leaves the loop when it has converged, so
    the batch costs about as many iterations as its slowest row.
    """
    B, P = x0.shape
    lo, hi = np.broadcast_to(lo, (B, P)), np.broadcast_to(hi, (B, P))  # per row, or one for all
    x = np.clip(x0, lo, hi)
    r, J = evaluate(x, np.arange(B))
    cost = _huber_cost(r, delta)
    history = [[float(e)] for e in (r * r).sum(axis=1)]
    lam, nu = np.full(B, 1e-3), np.full(B, 2.0)
    scale = np.zeros((B, P))
    nfev = np.ones(B, dtype=int)
    message = [""] * B
    success = np.zeros(B, dtype=bool)
    running = np.ones(B, dtype=bool)
    eye = np.eye(P, dtype=bool)

    def stop(rows, why, ok):
        for b in rows:
            running[b], success[b], message[b] = False, ok, why

    while running.any():
        a = np.flatnonzero(running)
        xa, ra, Ja, la, ha = x[a], r[a], J[a], lo[a], hi[a]
        inlier = np.abs(ra) <= delta
        phi = _huber_weights(ra, delta)
        Jt = Ja.transpose(0, 2, 1)
        g = (Jt @ (phi * ra)[..., None])[..., 0]  # the exact gradient of the Huber cost
        # the curvature with scipy's exact robust scaling: ρ'' cancels ρ' on Huber's linear arms
        H = Jt @ (Ja * np.where(inlier, 1.0, _EPS)[..., None])
        # active set: at a bound, with −g pointing out of the box (or fixed: lo = hi)
        free = ~(((xa <= la) & (g > 0)) | ((xa >= ha) & (g < 0))) & (la < ha)
        diag = np.maximum(scale[a], np.einsum("bmp,bm,bmp->bp", Ja, phi, Ja))
        scale[a] = diag
        diag = np.maximum(diag, 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300)

        # converged: no free Jacobian column correlates with the weighted residuals
        res_norm = np.sqrt((phi * ra * ra).sum(axis=1))
        cosine = np.abs(np.where(free, g, 0.0)) / np.sqrt(diag) / np.maximum(res_norm, 1e-300)[:, None]
        flat = (cosine.max(axis=1) <= _GTOL) | (cost[a] == 0.0)
        if flat.any():
            stop(a[flat], "the gradient vanishes (gtol)", True)
            continue  # the others again, without these rows

        # the damped step on the free variables (identity rows for the held ones)
        system = np.where(free[:, :, None] & free[:, None, :], H, 0.0)
        system[:, eye] += np.where(free, lam[a, None] * diag, 1.0)
        step = np.linalg.solve(system, np.where(free, -g, 0.0)[..., None])[..., 0]
        x_try = np.clip(xa + step, la, ha)
        step = x_try - xa
        predicted = -(g * step).sum(axis=1) - 0.5 * (step * (H @ step[..., None])[..., 0]).sum(axis=1)

        r_try, J_try = evaluate(x_try, a)
        nfev[a] += 1
        cost_try = _huber_cost(r_try, delta)
        actual = cost[a] - cost_try
        gain = actual / np.where(predicted > 0, predicted, np.inf)
        accept = actual > 0

        # Nielsen's damping update: shrink λ by how well the quadratic predicted the decrease,
        # and grow it geometrically over consecutive rejections.
        lam[a] = np.where(accept, lam[a] * np.maximum(1 / 3, 1 - (2 * gain - 1) ** 3), lam[a] * nu[a])
        nu[a] = np.where(accept, 2.0, 2.0 * nu[a])

        acc = a[accept]
        x[acc], r[acc], J[acc], cost[acc] = x_try[accept], r_try[accept], J_try[accept], cost_try[accept]
        for b, e in zip(acc, (r_try[accept] ** 2).sum(axis=1)):
            history[b].append(float(e))  # the energy per iteration, as least_squares' callback

        small_step = np.sqrt((step * step).sum(axis=1)) <= _XTOL * (_XTOL + np.sqrt((xa * xa).sum(axis=1)))
        for mask, why, ok in (
            (accept & (actual <= _FTOL * (cost_try + actual)) & (gain > 0.25), "the robust cost stopped decreasing (ftol)", True),
            (small_step, "the step became negligible (xtol)", True),
            (lam[a] > _LAMBDA_MAX, "no decreasing step left (damping limit)", True),
            (nfev[a] >= max_nfev, "the evaluation limit was reached", False),
        ):
            if mask.any():
                stop(a[mask & running[a]], why, ok)

    return [_SolverResult(x[b].copy(), float(cost[b]), history[b], bool(success[b]), message[b], int(nfev[b]))
            for b in range(B)]


# -- fitting a family ------------------------------------------------------------------------
def _fit_result(problem: _Problem, x: np.ndarray, history: list[float], obs, res) -> FamilyFit:
    s = problem.s
    cavity = problem.cavity(x)
    # the fast model (agrees with the Cavity class to 1e-12) instead of Cavity.sdf: cheaper
    r, _ = problem.evaluate_batch(x[None])
    pred = problem.predict_batch(x[None])[0][0]
    r_ratio = problem.rho - pred
    r_vol = problem.volume_residual(cavity)
    rss = float(r_ratio @ r_ratio + r_vol @ r_vol)
    n = len(obs) + len(r_vol)
    q = len(x)
    penalty = cavity.penalty(s.beta, s.w_min)
    phi = _huber_weights(math.sqrt(s.omega_point) * r_ratio, s.delta_e)
    return FamilyFit(
        family=cavity.family, cavity=cavity, psi=float(x[-1]), energy=float(r[0] @ r[0]),
        energy_history=history, rss=rss, bic=_bic(rss, n, q, penalty, s.ratio_noise), n=n, q=q,
        penalty=penalty,
        huber_weights={o.location.name: float(w) for o, w in zip(obs, phi)},
        predicted={o.location.name: float(p) for o, p in zip(obs, pred)},
        volume_mm3=cavity.volume(), success=bool(res.success), message=str(res.message),
    )


def _initial_points(problem: _Problem, template: Cavity, variant: int = 0) -> np.ndarray:
    """The starts of ``template`` (variant ``variant`` of ``problem``, which may be stacked)
    as rows [θ₀, ψ₀]; ψ₀ matches the largest ratio excess with the starting geometry."""
    theta0 = np.array(_starts(template))
    X = np.column_stack([theta0, np.ones(len(theta0))])
    excess = problem.predict_batch(X, np.full(len(X), variant))[0] - 1.0
    X[:, -1] = np.maximum(0.0, float(np.max(problem.rho - 1.0)) / np.maximum(excess.max(axis=1), 1e-6))
    return X


def _fit_batched(families: list[list[_Problem]], obs, settings) -> list[list[FamilyFit]]:
    """Fit every variant of every family from all its starts in one batch of the robust solver;
    keep each variant's start of lowest robust cost. ``families`` holds one list of variant
    problems per family; the result has the same shape.

    The rows of different families have different parameter counts and residual counts, so
    each row is padded to the largest: pad parameters are fixed (lo = hi = 0) and pad
    residuals are 0, which changes neither the cost nor the steps. One loop for all families
    pays the solver's per-iteration overhead once instead of once per family, which is most
    of the time at six locations.
    """
    blocks = []  # (stacked problem, first row, number of rows, parameter count, residual count)
    starts, variant, lo_rows, hi_rows = [], [], [], []
    for problems in families:
        stacked = _Problem.stack(problems) if len(problems) > 1 else problems[0]
        X = [_initial_points(stacked, p.template, k) for k, p in enumerate(problems)]
        lo, hi = _bounds(problems[0].template)
        n_rows = sum(len(x) for x in X)
        n_res = stacked.evaluate_batch(X[0][:1])[0].shape[1]
        blocks.append((stacked, sum(len(x) for x in starts), n_rows, len(lo), n_res))
        starts += X
        variant += [np.full(len(x), k) for k, x in enumerate(X)]
        lo_rows.append(np.tile(lo, (n_rows, 1)))
        hi_rows.append(np.tile(hi, (n_rows, 1)))
    P = max(b[3] for b in blocks)
    M = max(b[4] for b in blocks)

    def pad(arrays):
        return np.vstack([np.pad(a, ((0, 0), (0, P - a.shape[1]))) for a in arrays])

    x0, lo, hi, variant = pad(starts), pad(lo_rows), pad(hi_rows), np.concatenate(variant)
    family_of_row = np.concatenate([np.full(b[2], f) for f, b in enumerate(blocks)])

    def evaluate(X, rows):
        r, J = np.zeros((len(rows), M)), np.zeros((len(rows), M, P))
        fam = family_of_row[rows]
        for f, (stacked, _, _, n_params, n_res) in enumerate(blocks):
            sel = np.flatnonzero(fam == f)
            if len(sel):
                r[sel, :n_res], J[sel, :n_res, :n_params] = stacked.evaluate_batch(X[sel, :n_params], variant[rows[sel]])
        return r, J

    results = _solve_huber_batch(evaluate, x0, lo, hi, settings.delta_e, settings.max_nfev)
    fits = []
    for problems, (_, first, n_rows, n_params, _) in zip(families, blocks):
        fits.append([])
        for k, problem in enumerate(problems):
            best = None
            for row in range(first, first + n_rows):
                res = results[row]
                # A later start replaces an earlier one only if it is lower by more than
                # rounding: where the minimisers form a valley of equal cost (Huber's linear
                # arms can make one), the first start's stays, as with the scipy path's "<".
                if variant[row] == k and (best is None or res.cost < best.cost - _TIE_RTOL * abs(best.cost)):
                    best = res
            best.x = best.x[:n_params]
            fits[-1].append(_fit_result(problem, best.x, best.history, obs, best))
    return fits


def _fit_scipy(problem: _Problem, obs, settings) -> FamilyFit:
    """The reference path: scipy's least_squares (TRF, loss="huber") from each start in turn."""
    template = problem.template
    lo, hi = _bounds(template)
    best = None
    for x0 in _initial_points(problem, template):
        history: list[float] = [problem.energy(x0)]
        res = least_squares(
            problem.residuals, np.clip(x0, lo, hi), jac=problem.jacobian, bounds=(lo, hi), loss="huber",
            f_scale=settings.delta_e, max_nfev=settings.max_nfev, x_scale="jac",
            callback=lambda intermediate_result: history.append(problem.energy(intermediate_result.x)),
        )
        if best is None or res.cost < best[0].cost:
            best = (res, history)
    res, history = best
    return _fit_result(problem, res.x, history, obs, res)


def _fit_families(templates: list[list[Cavity]], base: _Problem, obs, settings) -> list[list[FamilyFit]]:
    """One fit per variant of each family (a list of templates per family), with the solver
    of ``settings.solver``."""
    problems = [[base.for_template(t) for t in family] for family in templates]
    if settings.solver == "scipy":
        return [[_fit_scipy(p, obs, settings) for p in family] for family in problems]
    if settings.solver == "batched":
        return _fit_batched(problems, obs, settings)
    raise ValueError(f"unknown solver {settings.solver!r}: use 'batched' or 'scipy'")


def fit_variant(template: Cavity, obs, gripper, settings, target_volume=None) -> FamilyFit:
    """Huber fit of one family variant from a few starts; keep the lowest robust cost."""
    base = _Problem(NoCavity(), obs, gripper, settings, target_volume)
    return _fit_families([[template]], base, obs, settings)[0][0]


def _fit_none(obs, gripper, settings, target_volume, base: _Problem | None = None) -> FamilyFit:
    """The homogeneous hypothesis has nothing to fit: ρ̂ = 1 (x holds only an unused ψ)."""
    problem = base if base is not None else _Problem(NoCavity(), obs, gripper, settings, target_volume)
    fit = _fit_result(problem, np.zeros(1), [], obs, _Converged())
    fit.q = 0
    fit.bic = _bic(fit.rss, fit.n, 0, 0.0, settings.ratio_noise)
    fit.energy_history = [fit.energy]
    return fit


class _Converged:
    success, message = True, "nothing to fit"


def estimate(obs: list[Observation], gripper: Gripper, settings: EstimationSettings | None = None,
             mass_g: float | None = None) -> EstimationResult:
    """Fit every family of ``settings.families`` and select by BIC (method.md §5)."""
    settings = settings or EstimationSettings()
    target = mass_volume(mass_g, settings.density_g_mm3) if (mass_g is not None and settings.use_mass) else None
    fits: dict[str, FamilyFit] = {}
    pyramid_fits: dict[str, FamilyFit] = {}
    base = _Problem(NoCavity(), obs, gripper, settings, target)  # the observation arrays, once
    fitted = [f for f in settings.families if f != "none"]
    all_variants = dict(zip(fitted, _fit_families([_templates(f) for f in fitted], base, obs, settings)))
    for family in settings.families:
        if family == "none":
            fits[family] = _fit_none(obs, gripper, settings, target, base)
            continue
        variants = all_variants[family]
        if family == "pyramid":
            pyramid_fits = {v.cavity.orientation: v for v in variants}
            fits[family], tie = _break_orientation_tie(variants, obs, settings.orientation_tie_bic)
        else:
            fits[family] = min(variants, key=lambda f: f.bic)
    return EstimationResult(obs, fits, pyramid_fits, target, orientation_tie=tie if "pyramid" in fits else [])


def _break_orientation_tie(variants: list[FamilyFit], obs: list[Observation], margin: float):
    """Choose among pyramid orientations whose BIC ties within ``margin``.

    With λ_b = 3 mm the influence model sees only the distance to the nearest cavity point,
    so a flat base and a pointed apex at the same wall thickness predict the same softening,
    and ±A fits of the same data tie. Physically a flat wall under a jaw yields far more than
    the tip of a pyramid (the measured M_pyramid: 5 mm over the base gives ratio 1.32, 5 mm
    over the apex 0.82), so among tied orientations we put the base toward the softer jaw:
    the apex points to the face with the smaller ratio along the pyramid's axis. Ties that
    rule cannot settle keep the BIC order. The tie is reported, never hidden.
    """
    best = min(variants, key=lambda f: f.bic)
    tied = [v for v in variants if v.bic - best.bic <= margin]
    if len(tied) == 1:
        return best, []
    rho = {(o.location.axis, o.location.sign): [] for o in obs}
    for o in obs:
        rho[(o.location.axis, o.location.sign)].append(o.ratio)

    def apex_side_softness(fit: FamilyFit) -> float:
        p = fit.cavity
        apex, base = rho.get((p.axis, p.sign), [np.nan]), rho.get((p.axis, -p.sign), [np.nan])
        return float(np.mean(apex) - np.mean(base))  # < 0: apex toward the stiffer face

    ranked = sorted(tied, key=lambda f: (np.nan_to_num(apex_side_softness(f), nan=0.0), f.bic))
    return ranked[0], [v.cavity.orientation for v in tied]


def with_settings(settings: EstimationSettings, **changes) -> EstimationSettings:
    return replace(settings, **changes)
