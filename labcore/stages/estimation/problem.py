"""The fit's problem for one family variant: the influence model ρ̂ = 1 + ψ·mean exp(−d_out/λ_b)
at the jaw footprints, the residual blocks (points, pairs, feasibility, volume) with their
analytic Jacobian (the Huber cost and the BIC are ``labcore.core.robust_fit``'s)."""

from __future__ import annotations

import copy
import functools
import math

import numpy as np

from ...core import weighing
from ...core.cavities import FAMILIES, BatchedDistance, Cavity, NoCavity
from ...core.locations import Gripper
from ...core.robust_fit import gaussian_under_huber
from .settings import Observation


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
# What a family means to the fit (its variants, starts, bounds and the fast d_out model of
# the inner loop) is defined on its class in labcore.core.cavities.
def _templates(family: str) -> list[Cavity]:
    """A parameterised cavity for each variant of a family (the pyramid: six orientations)."""
    cls = FAMILIES.get(family)
    templates = cls.fit_templates() if cls is not None else []
    if not templates:
        raise ValueError(f"unknown family {family!r} (fitted families: "
                         f"{', '.join(f for f, c in FAMILIES.items() if c.fit_templates())})")
    return templates


def _starts(template: Cavity) -> list[np.ndarray]:
    return template.fit_starts()


def _bounds(template: Cavity) -> tuple[np.ndarray, np.ndarray]:
    return template.fit_bounds()


def _distance_model(template, points: np.ndarray) -> BatchedDistance:
    """The fast model of a template, or of a list of variants of one family (the pyramid's
    orientations); cavities are centred at the origin, as fitted."""
    variants = list(template) if isinstance(template, (list, tuple)) else [template]
    first = variants[0]
    if len(set(variants)) > 1 and len(type(first).fit_templates()) < 2:
        raise ValueError("only a family with variants (the pyramid's orientations) has distinct models")
    if any(getattr(first, "center", (0.0, 0.0, 0.0))):
        raise ValueError("the stage-2 models fit cavities centred at the origin")
    return type(first).distance_model(points, variants)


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


class _FitProblem:
    """Residuals, analytic Jacobian and energy of one family variant on one set of observations.

    ``evaluate_batch`` evaluates many parameter vectors at once; with ``stack`` one problem
    covers several variants of a family (the pyramid's six orientations), so a single solver
    loop fits them all.
    """

    def __init__(self, template, obs, gripper, settings, target_volume):
        self.template, self.settings = template, settings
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
        self.sigma_v = volume_sigma(target_volume, settings)
        self._set_template(template)

    def _set_template(self, template) -> None:
        """The template-dependent part: the d_out model and the constraints ζ = A·θ + b."""
        self.template = template
        self.model = _distance_model(template, self.points.reshape(-1, 3))
        self.bc_A, self.bc_b = _affine_constraints(template, self.settings.w_min)
        self._bc_A, self._bc_b = self.bc_A[None], self.bc_b[None]  # (K, m, p), (K, m) by variant
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def for_template(self, template) -> _FitProblem:
        """The same observations with another template (shares the observation arrays)."""
        other = copy.copy(self)
        other._set_template(template)
        return other

    @staticmethod
    def stack(problems: list[_FitProblem]) -> _FitProblem:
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

    def for_samples(self, bases: list[_FitProblem]) -> _FitProblem:
        """This problem (one template or stacked variants) over the observations of several
        samples measured at the same jaws with the same settings (``bases``: one problem of
        each): ``evaluate_batch(X, variant, sample)`` reads row b's data from sample[b]. One
        solver loop then fits many samples, so numpy's per-call overhead, which dominates at
        six jaws, is paid once per iteration for all of them; each row's arithmetic is the
        same as alone (elementwise, reductions of the same length), so the fits are too."""
        out = copy.copy(self)
        out.rho = np.stack([b.rho for b in bases])
        out.rho_diff = np.stack([b.rho_diff for b in bases])
        out.w_pair = np.stack([b.w_pair for b in bases])
        if self.target_volume is not None:
            out.target_volume = np.array([b.target_volume for b in bases])
            out.sigma_v = np.array([b.sigma_v for b in bases])
        out._per_sample = True
        out._cache = None
        return out

    def cavity(self, x) -> Cavity:
        return self.template.with_params(x[:-1])

    def predict(self, x) -> np.ndarray:
        return influence(self.cavity(x), x[-1], self.points, self.settings.lambda_b)

    def volume_residual(self, cavity) -> np.ndarray:
        if self.target_volume is None:
            return np.zeros(0)
        # in ratio-noise units: one σ of volume weighs as much as one σ of a ratio; Gaussian
        g = self.settings.ratio_noise * (cavity.volume() - self.target_volume) / self.sigma_v
        return gaussian_under_huber(np.array([g]), self.settings.delta_e)[0]

    def predict_batch(self, X, variant=None) -> tuple[np.ndarray, np.ndarray]:
        """ρ̂ (B, n_obs) and ∂ρ̂/∂(θ, ψ) (B, n_obs, p + 1) for the rows of X = [θ, ψ]."""
        variant = np.zeros(len(X), dtype=int) if variant is None else variant
        theta, psi = X[:, :-1], X[:, -1]
        lam = self.settings.lambda_b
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

    _per_sample = False  # True: the observation arrays have one row per sample (for_samples)

    def evaluate_batch(self, X, variant=None, sample=None) -> tuple[np.ndarray, np.ndarray]:
        """Residuals r (B, M) and their Jacobian (B, M, p + 1) for the rows of X; ``sample``
        (B,): each row's sample, for a problem over several (``for_samples``)."""
        variant = np.zeros(len(X), dtype=int) if variant is None else variant
        theta = X[:, :-1]
        pred, dpred = self.predict_batch(X, variant)
        i, j = self.pair_i, self.pair_j
        rho, rho_diff, w_pair, target, sigma_v = self.rho, self.rho_diff, self.w_pair, self.target_volume, self.sigma_v
        if self._per_sample:
            rho, rho_diff, w_pair = rho[sample], rho_diff[sample], w_pair[sample]
            if target is not None:
                target, sigma_v = target[sample], sigma_v[sample]
        A, b = self._bc_A[variant], self._bc_b[variant]
        zeta = np.einsum("bmp,bp->bm", A, theta) + b
        active = (zeta > 0).astype(float)
        bc_jac = self.w_bc * active[..., None] * A
        r = [self.w_point * (rho - pred),
             w_pair * (rho_diff - (pred[:, i] - pred[:, j])),
             self.w_bc * np.maximum(zeta, 0.0)]
        jac = [-self.w_point * dpred,
               -w_pair[..., None] * (dpred[:, i] - dpred[:, j]),
               np.concatenate([bc_jac, np.zeros(bc_jac.shape[:2] + (1,))], axis=-1)]
        if target is not None:  # Gaussian, not Huber: the weighing's error is stated (robust_fit)
            v, dv = self.model.volume_batch(theta)
            k = self.settings.ratio_noise / sigma_v
            m, dm = gaussian_under_huber(k * (v - target), self.settings.delta_e)
            r.append(m[:, None])
            jac.append(np.concatenate([(np.asarray(k) * dm)[..., None] * dv, np.zeros((len(X), 1))],
                                      axis=-1)[:, None, :])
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


def volume_sigma(target_volume: float | None, settings) -> float:
    """σ of the mass-derived volume (``labcore.core.weighing.volume_sigma``: the density and the
    scale, or the fixed fraction ``settings.volume_noise`` of L³ when one is set)."""
    return weighing.volume_sigma(target_volume, settings.volume_noise, settings.density_g_mm3)
