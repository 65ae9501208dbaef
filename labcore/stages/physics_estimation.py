"""Stage 2 on the physics: families and sizes from measured depths through the FEM surrogate.

For every family, θ is fitted so that the calibrated measurement model of the FEM response,

    reading_i(θ) = depth_FEM,i(θ; E, F_i) + δ₀ + c·F_i      (labcore.stages.measurement_model)

matches the measured depths, with the robust (Huber) loss of method.md §5 on relative
residuals r_i = (reading_i − d_i)/d_i. The FEM depths come from the surrogate table
(``labcore.stages.surrogate``). Unlike the influence model there is no free amplitude ψ: a 5 mm flat
wall under a whole jaw and 5 mm only under its centre read differently, as on the bench.

Every fit also carries the sample's own stiffness scale s (reading = δ₀ + s·depth_FEM), a
nuisance profiled out in closed form with the prior the calibration measured on held-out
samples (``sample_rel_error``): a cube that reads deeper all over is not forced into a cavity.

Selection (``PhysicsSettings.selection``): by default the BIC on the fit's own Huber loss,
self-scaled, BIC_m = n·log(2·Σρ(r_i)/n) + q_m·log n; Machado's (1993) robust BIC at the
model's fixed per-jaw σ (``"robust"``) and n·log(RSS/n) (``"gaussian"``) remain, measured
against it on the 50-cavity FEM study (the settings say by how much). The pyramid's BIC is
marginalised over its six orientations. Family probabilities are BIC weights exp(−BIC/2),
normalised; the six orientations get theirs too, and the result warns when the likeliest has
less than 0.9, when the chosen fit down-weights jaws, or when it sits on the edge of the table.

The fits stay inside the table's FEM support (its outermost nodes, ``support_hi``): beyond
them the table extrapolates with an error nobody measured.

Intervals per dimension: the Huber-weighted Gauss–Newton covariance s²(JᵀWJ)⁻¹ at the
solution, with s² the fit's residual variance but never below the variance of one reading
about the surrogate's prediction — the calibrated repetition noise, the per-jaw model error
the calibration measured on held-out samples (``MeasurementModel.model_rel_error``) and the
table's interpolation error (``surrogate_rel_error``), as independent per-jaw variances —
plus the share of the model error common to a sample's jaws (``sample_rel_error``, FEM vs
bench: a cube that reads uniformly 20 % off), propagated to θ by the delta method. So a
perfect fit of six numbers does not claim a perfect cavity (checked against a bootstrap in
bench/physics_estimate.py and by coverage on simulated held-out cavities in
bench/physics_coverage.py). Intervals stop at the feasible range; one that reaches the
table's top node runs on to the feasible bound (no FEM there excludes a larger cavity), and a
dimension the data do not see gets an infinite standard deviation and its whole range.

Degenerate fits (a dimension at the 0.5 mm minimum: no cavity of that family explains the
data) are flagged and cannot be selected, nor replayed in FEM by stage 3; a fit at the
table's edge is flagged ``at_bound``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import logsumexp, ndtri

from ..core.cavity_syntax import cavity_label
from ..core.geometry import (HALF_SIDE, MIN_HALF, PYRAMID_ORIENTATIONS, W_MIN, Cavity, CubeCavity, Cuboid, NoCavity,
                             Pyramid, Sphere)
from ..core.locations import F_MAX, Gripper
from .measurement_model import MeasurementModel
from .physics_settings import PHYSICS_FAMILIES, PhysicsSettings  # noqa: F401  (this module's names for them)
from ..core.robust_fit import (LMRule, bic, bic_weights, forward_difference, gaussian_under_huber, huber_rho,
                               huber_weights, lm_batch, robust_bic)
from .surrogate import SurrogateTable, pyramid_group
from ..core.ties import bic_key, orientation_rank
from .unexplained import UNEXPLAINED, FitTest, Unexplained
from ..core.weighing import NONE_RULED_OUT_Z, cavity_volume_mm3, rules_out_none, volume_sigma, void_z

Z95 = 1.959964
CHI2_1_95 = Z95**2  # the 95 % point of χ² with one degree of freedom
#: [choice] two points of θ count as distinct when some size differs by more than this: the
#: coarse search's starts (_coarse_starts) and the minima the fit reports (_other_minima)
DISTINCT_MM = 3.0
UPPER = HALF_SIDE - W_MIN
#: [measured] the G20 table against fresh FEM solves at cavities it was not built on (the
#: reference cubes, bench/surrogate_error.py, default mesh): RMS 2.1 % of the reading
#: depth_FEM + δ₀ (4.6 % of the FEM depth). Used when the table records no error of its own.
SURROGATE_REL_ERROR = 0.021
#: [choice] a decrease below this fraction of the cost ends a start's fit, whether made or
#: only promised by the Gauss–Newton model (MINPACK's ftol test): beyond it the steps change
#: no reported digit (on the 50 FEM-study samples the estimates, intervals and notes came out
#: identical with and without the promised-decrease test, in 15 % fewer surrogate reads)
FTOL = 1e-7
#: [choice] Levenberg–Marquardt iterations per start (each one surrogate read of its trial step)
LM_ITERATIONS = 40
#: [choice] the forward-difference step of the fit's Jacobian, mm: larger than the fine grid's
#: rounding and smaller than its cells' curvature
FD_STEP_MM = 0.02
#: How the fit's batched Levenberg–Marquardt (``labcore.core.robust_fit.lm_batch``) steps and
#: stops: IRLS curvature JᵀWJ with the damping λ·(its diagonal + 1e-9), λ from 1e-3, /3 after
#: an accepted step and ×4 after a rejected one. Active set: a parameter on its bound (within
#: 1e-9) whose descent direction leaves the box is held there, so the step of the others is
#: the Gauss–Newton step of the free problem (the clipped full step is not, and crept along a
#: bound for 40 iterations). Done: no move (1e-3 mm: a thousandth of what the depths
#: resolve), a negligible decrease, made or promised (FTOL), a vanishing gradient (1e-7 per
#: mm: a millimetre's move would change the cost by ~1/5000 of one jaw's noise variance — the
#: flat directions of a vanishing cavity; the step found there is still taken) or a perfect
#: fit (a cost of 1e-10: relative residuals of ~1e-5), or λ beyond 1e12. The promised
#: decrease is the solved step's, before its projection onto the box.
SURROGATE_LM = LMRule(cost="sum_rho", curvature="irls", damping="current", schedule=(3.0, 4.0), lam0=1e-3,
                      bound_tol=1e-9, predict_projected=False, gtol=0.0, gtol_abs=1e-7, last_step=True,
                      ftol=FTOL, ftol_min_gain=None, ftol_predicted=True, xtol=0.0, xtol_abs=1e-3,
                      cost_floor=1e-10, lam_max=1e12)


def surrogate_rel_error(table: SurrogateTable, family: str | None = None, groups=None) -> float:
    """The table's interpolation error for ``family``, relative to the reading: the RMS its
    ``validation`` block measured against fresh FEM off the grid (``SurrogateTable.model_error``;
    a fraction of the FEM depth, taken as a fraction of the reading, which is larger by δ₀: a
    slight overestimate), else its ``error.rms_rel_reading`` record, else
    ``SURROGATE_REL_ERROR``. ``groups``: the grasps read (a union of tables states the error
    of the parts that hold them). The solid cube is a node of every table: no interpolation
    error."""
    if family == "none":
        return 0.0
    measured = table.model_error(family, groups) if family is not None else None
    if measured is not None and math.isfinite(measured) and measured >= 0:
        return measured
    rec = table.data.get("error") if isinstance(table.data.get("error"), dict) else {}
    v = rec.get("rms_rel_reading")
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 else SURROGATE_REL_ERROR


@dataclass
class PhysicsFit:
    family: str
    cavity: Cavity
    theta: np.ndarray
    rss: float
    robust_cost: float
    bic: float
    n: int
    q: int
    residuals: dict[str, float]  # relative, per location
    predicted_mm: dict[str, float]
    huber_weights: dict[str, float]
    std: dict[str, float]  # per parameter (half-lengths, mm)
    interval95: dict[str, tuple[float, float]]
    extrapolated: bool = False
    degenerate: bool = False
    at_bound: list[str] = field(default_factory=list)
    probability: float = 0.0
    spec: "FamilySpec | None" = None  # how it was fitted (stage 3 steps θ through it)
    sigma_rel: float = 0.0  # relative std per reading behind the intervals (≥ noise + model + table)
    #: other cavities of this family (orientation) that fit the data as well (_other_minima)
    alternatives: list[str] = field(default_factory=list)
    #: the stated per-jaw relative σ (noise, model and table error: MeasurementModel.jaw_rel_sigma)
    noise_rel: float = 0.0
    #: Σ of the squared standardised residuals (jaws, the common scale's prior, the mass) and
    #: its degrees of freedom: the absolute test of fit (``misfit_test``)
    chi2: float = 0.0
    dof: int = 0
    #: with a mass: (V(θ) − V_mass)/σ_V, the volume's standardised residual
    mass_z: float | None = None
    #: correlation of the reported dimensions (``spec.report()``'s order), as their std came
    #: from one covariance: what ``labcore.stages.next_grasp`` draws its particles with
    report_corr: np.ndarray | None = None

    def summary(self) -> dict:
        return {"family": self.family, "cavity": str(self.cavity), "rss": self.rss, "bic": self.bic, "q": self.q,
                "probability": self.probability, "std": json_std(self.std),
                "interval95": {k: list(v) for k, v in self.interval95.items()}, "extrapolated": self.extrapolated,
                "degenerate": self.degenerate, "at_bound": self.at_bound, "residuals": self.residuals,
                "sigma_rel": self.sigma_rel, "alternatives": self.alternatives,
                "huber_weights": self.huber_weights, "noise_rel": self.noise_rel, "chi2": self.chi2, "dof": self.dof,
                "mass_z": self.mass_z}


def json_std(std: dict[str, float]) -> dict[str, float | None]:
    """Standard deviations for JSON: an unidentified dimension's (infinite) is null."""
    return {k: (v if math.isfinite(v) else None) for k, v in std.items()}


@dataclass
class PhysicsResult:
    observations: list
    fits: dict[str, PhysicsFit]
    model: MeasurementModel
    warnings: list[str] = field(default_factory=list)
    pyramid_fits: dict[str, PhysicsFit] = field(default_factory=dict)  # per orientation, '+Y' …
    #: with 'none' named: the largest sphere the data do not exclude (sphere_detection_limit)
    sphere_limit_mm: float | None = None
    #: set when the readings fail a test of the model (``labcore.stages.unexplained``): no family named
    unexplained: Unexplained | None = None
    #: the named family's absolute test of fit (``misfit_test``; None: the nominal model)
    fit_test: "FitTest | None" = None
    #: the weighed mass puts a void NONE_RULED_OUT_Z σ above zero: 'none' cannot be named
    none_ruled_out: bool = False

    @property
    def family(self) -> str:
        """What the result names: the best family, or 'unexplained' (the best is then the closest)."""
        return UNEXPLAINED if self.unexplained is not None else self.best.family

    @property
    def best(self) -> PhysicsFit:
        allowed = [f for f in self.fits.values() if not (self.none_ruled_out and f.family == "none")]
        ok = [f for f in allowed if not f.degenerate] or allowed or list(self.fits.values())
        order = list(PHYSICS_FAMILIES)  # ties go to the simpler, earlier family (labcore.core.ties)
        return min(ok, key=lambda f: bic_key(f.bic, order.index(f.family) if f.family in order else len(order)))

    def bic_by_family(self) -> dict[str, float]:
        return {k: f.bic for k, f in self.fits.items()}

    def probabilities(self) -> dict[str, float]:
        return {k: f.probability for k, f in self.fits.items()}

    def orientation_probabilities(self) -> dict[str, float]:
        """BIC weights of the pyramid's six orientations ('+Y' …), degenerate fits excluded."""
        return bic_weights({k: f.bic for k, f in self.pyramid_fits.items() if not f.degenerate})


# -- families on the surrogate's coordinates ------------------------------------------------
@dataclass(frozen=True)
class FamilySpec:
    """How one family (or one pyramid orientation) is fitted through the table.

    θ are the fitted parameters (mm), with box bounds; ``table_family`` and ``to_table`` map
    θ to the table's coordinates; ``view(group)`` maps a measured grasp to the table's
    grasp and jaw-sign flip; ``report`` gives the reported dimensions as a linear map of θ
    (for their intervals)."""

    family: str
    params: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    table_family: str
    axis: int = 1  # pyramid orientation
    sign: int = 1

    @property
    def batch(self) -> tuple:
        """What specs fitted in one batch share (``fit_specs``): family, table family, bounds."""
        return self.family, self.table_family, self.lo, self.hi

    @property
    def name(self) -> str:
        return self.family if self.family != "pyramid" else f"pyramid{'+' if self.sign > 0 else '-'}{'XYZ'[self.axis]}"

    def to_table(self, theta: np.ndarray) -> np.ndarray:
        if self.family == "sphere":
            return theta[:, :1]
        if self.family == "cube":
            return np.stack([theta[:, 0], theta[:, 0], theta[:, 1]], axis=1)
        return theta  # cuboid (ax, ay, az); pyramid (b, t_base, t_apex)

    def view(self, group: str, jaw_sign: int) -> tuple[str, int]:
        if self.family != "pyramid":
            return group, jaw_sign
        table_group, sign = pyramid_group(self.axis, self.sign, group)
        return table_group, jaw_sign * sign

    def cavity(self, theta) -> Cavity:
        t = [float(v) for v in theta]
        if self.family == "sphere":
            return Sphere(t[0])
        if self.family == "cube":
            return CubeCavity(t[0], t[1])
        if self.family == "cuboid":
            return Cuboid(*t)
        if self.family == "pyramid":
            b, tb, ta = t
            return Pyramid(c=self.sign * tb, b1=b, b2=b, h=max(ta - tb, MIN_HALF), axis=self.axis, sign=self.sign)
        return NoCavity()

    def sizes(self, theta) -> list[float]:
        """The half-lengths θ sets (the pyramid: b and its height), each of which must stay
        above ``PhysicsSettings.degenerate_mm`` for the cavity to have an FEM replay."""
        t = [float(v) for v in theta]
        sizes = [v for nm, v in zip(self.params, t) if not nm.startswith("t_")]
        return sizes + [t[2] - t[1]] if self.family == "pyramid" else sizes

    def degenerate(self, theta, limit_mm: float) -> bool:
        """A size of θ at or under ``limit_mm``: the cavity vanishes (no FEM replay)."""
        sizes = self.sizes(theta)
        return bool(sizes) and min(sizes) <= limit_mm

    def volume(self, theta: np.ndarray) -> np.ndarray:
        """Cavity volume (mm³) of a batch of θ (B, q)."""
        if self.family == "sphere":
            return 4.0 / 3.0 * math.pi * theta[:, 0] ** 3
        if self.family == "cube":
            return 8.0 * theta[:, 0] ** 2 * theta[:, 1]
        if self.family == "cuboid":
            return 8.0 * theta.prod(axis=1)
        if self.family == "pyramid":
            return 4.0 / 3.0 * theta[:, 0] ** 2 * np.maximum(theta[:, 2] - theta[:, 1], 0.0)
        return np.zeros(len(theta))

    def report_bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Range of each reported dimension the fit searches (the pyramid: b, c, h): the
        feasible range, its upper ends cut at the table's FEM support (``support_hi``)."""
        if self.family == "pyramid":
            return (self.lo[0], -UPPER, MIN_HALF), (self.hi[0], UPPER, 2 * UPPER)
        return self.lo, self.hi

    def feasible_report_hi(self) -> tuple[float, ...]:
        """Upper end of each reported dimension's feasible range (a 1.25 mm wall left)."""
        if self.family == "pyramid":
            return UPPER, UPPER, 2 * UPPER
        return (UPPER,) * len(self.params)

    def report(self) -> tuple[tuple[str, ...], np.ndarray]:
        """Reported dimensions (half-lengths; the pyramid: b, offset c, height h) as A·θ."""
        if self.family == "pyramid":
            return ("b", "c", "h"), np.array([[1.0, 0, 0], [0, self.sign, 0], [0, -1.0, 1.0]])
        return self.params, np.eye(len(self.params))


def support_hi(table: SurrogateTable, family: str, upper: tuple[float, ...]) -> tuple[float, ...]:
    """Upper bounds of a family's θ inside the table's FEM support: its outermost nodes.

    Beyond the top node the table's values are extrapolations with no FEM solve behind them
    and an error nobody measured; on the G20 pyramid they invert the physics (at t_base =
    −21.6 the jaw over the base reads 6.47 mm at the top node b = 20 and 1.08 mm at b = 23.75),
    and a fit there matched M_pyramid's inconsistent ±Y pair with the apex on the wrong side."""
    fam = table.families[table_family_of(family)]
    top = [float(lv[-1]) for lv in fam["levels"]]
    if family == "cube":
        top = [min(top[0], top[1]), top[2]]
    return tuple(min(u, t) for u, t in zip(upper, top))


def table_family_of(family: str) -> str:
    return "cuboid" if family in ("cube", "cuboid") else family


def family_specs(families, table: SurrogateTable) -> list[FamilySpec]:
    """Specs of the requested families that the table holds (the pyramid: six orientations),
    bounded to the table's FEM support (``support_hi``)."""
    out = []
    for fam in families:
        if fam == "none":
            out.append(FamilySpec("none", (), (), (), next(iter(table.families))))
        elif fam == "sphere" and "sphere" in table.families:
            out.append(FamilySpec("sphere", ("r",), (MIN_HALF,), support_hi(table, "sphere", (UPPER,)), "sphere"))
        elif fam == "cube" and "cuboid" in table.families:
            out.append(FamilySpec("cube", ("s", "z"), (MIN_HALF,) * 2, support_hi(table, "cube", (UPPER,) * 2), "cuboid"))
        elif fam == "cuboid" and "cuboid" in table.families:
            out.append(FamilySpec("cuboid", ("ax", "ay", "az"), (MIN_HALF,) * 3, support_hi(table, "cuboid", (UPPER,) * 3),
                                  "cuboid"))
        elif fam == "pyramid" and "pyramid" in table.families:
            hi = support_hi(table, "pyramid", (UPPER, UPPER - MIN_HALF, UPPER))
            lo = [max(v, float(lv[0])) for v, lv in zip((MIN_HALF, -UPPER, -UPPER + MIN_HALF),
                                                          table.families["pyramid"]["levels"])]
            lo[0] = MIN_HALF  # b: the zero node is the solid cube, the fit's floor is MIN_HALF
            for axis, sign in PYRAMID_ORIENTATIONS:
                out.append(FamilySpec("pyramid", ("b", "t_base", "t_apex"), tuple(lo), hi, "pyramid", axis, sign))
    return out


class _Forward:
    """Readings of every observation for a batch of θ of one family (the fit's inner loop).

    ``specs``: several specs of one table family and bounds read through one surrogate call
    (the pyramid's six orientations read the same two table grasps, only mapped to the jaws
    differently); a θ row's spec is its index in ``which`` (default: the first spec)."""

    def __init__(self, spec: FamilySpec, obs, table: SurrogateTable, model: MeasurementModel, forces,
                 target: tuple[float, float] | None = None, scale_prior: float | None = None,
                 specs: tuple[FamilySpec, ...] | None = None, mass_scale: float = 0.0, delta: float = 0.15):
        self.spec = spec
        self.specs = specs or (spec,)
        #: κ = σ_jaw / σ_s of the profiled common scale (None: no scale parameter)
        self.scale_prior = scale_prior
        self.target = target  # (volume the mass implies, its σ), mm³; None: no mass residual
        self.mass_scale = mass_scale  # the per-jaw σ: the volume's residual is in its units
        self.delta = delta  # the fit's Huber scale, under which the mass row stays Gaussian
        self.forces = np.asarray(forces, float)
        self.meas = np.array([o.depth_mm for o in obs])
        self.model = model
        views = [[sp.view(o.location.group.name, o.location.sign) for o in obs] for sp in self.specs]
        keys = [[(v[0], float(f)) for v, f in zip(vs, self.forces)] for vs in views]
        self.unique = sorted({k for ks in keys for k in ks})
        self.signs = np.array([[v[1] for v in vs] for vs in views])  # (specs, n)
        self.column = np.array([[self.unique.index(k) for k in ks] for ks in keys])  # -> evaluator column
        self.evals = table.multi_evaluator(spec.table_family, self.unique, model.e_mpa)
        self.ndim = self.evals.ndim
        self.zero_reading = model.measured_depth(0.0, self.forces[None, :])  # what an FEM depth of 0 reads

    def readings(self, theta: np.ndarray, shared: dict | None = None, key=None, which=None, repeat: int = 1):
        """θ (B, q) -> readings (B, n) in mm and extrapolation flags (B, n); ``which`` (B,):
        each row's spec. With ``shared`` and ``key``, the table's answers for this θ batch are
        kept in (or read from) ``shared``: the six pyramid orientations search the same coarse
        grid of the same table grasps, so it is evaluated once. ``repeat``: θ is that many
        copies of one batch (one coarse grid for several samples), the table read for one."""
        theta = np.atleast_2d(theta)
        one = theta[: theta.shape[0] // repeat]
        mkey = None if shared is None else (self.spec.table_family, tuple(self.unique), self.model.e_mpa, key)
        if mkey is not None and mkey in shared:
            dp, dm, fl = shared[mkey]
        else:
            coords = np.zeros((one.shape[0], self.ndim)) if self.spec.family == "none" else self.spec.to_table(one)
            dp, dm, fl = self.evals(coords)
            if mkey is not None:
                shared[mkey] = (dp, dm, fl)
        if repeat > 1:
            dp, dm, fl = (np.tile(a, (repeat, 1)) for a in (dp, dm, fl))
        which = np.zeros(theta.shape[0], int) if which is None else np.asarray(which)
        rows, cols = np.arange(theta.shape[0])[:, None], self.column[which]
        out = np.where(self.signs[which] > 0, dp[rows, cols], dm[rows, cols])
        return self.model.measured_depth(out, self.forces[None, :]), fl[rows, cols]

    def _rows(self, which):
        """(each row's spec, the measured depths, the mass target) of the rows ``which``
        names: this forward's own sample (``_SampleStack`` reads one per row)."""
        return which, self.meas, self.target

    def residuals(self, theta, shared: dict | None = None, key=None, which=None, repeat: int = 1):
        theta = np.atleast_2d(theta)
        which, meas, target = self._rows(which)
        reading, fl = self.readings(theta, shared, key, which, repeat)
        r = (reading - meas) / meas
        if self.scale_prior is not None:
            r = self._profile_scale(r, reading, meas)
        if target is not None:  # one more measurement, Gaussian, one σ worth a jaw's σ
            dv = (self.spec.volume(theta) - target[0]) / target[1]
            m, _ = gaussian_under_huber(self.mass_scale * dv, self.delta)
            r = np.concatenate([r, m[:, None]], axis=1)
        if self.spec.family == "pyramid":  # the apex must lie beyond the base: h ≥ MIN_HALF
            gap = np.maximum(0.0, MIN_HALF - (theta[:, 2] - theta[:, 1]))
            r = np.concatenate([r, 10.0 * gap[:, None]], axis=1)
        return r, fl

    def _profile_scale(self, r: np.ndarray, reading: np.ndarray, meas: np.ndarray) -> np.ndarray:
        """Residuals with the common scale s = 1 + u profiled out: the FEM part of every reading
        times s, u minimising Σ(rᵢ + u·aᵢ)² + (κu)² (aᵢ = FEM depthᵢ / measuredᵢ; closed form,
        the least-squares profile of one linear parameter), and κu appended as the prior's
        residual, so a family that needs a large scale pays for it."""
        a = (reading - self.zero_reading) / meas
        u = profiled_scale_offset(r, a, self.scale_prior)
        return np.concatenate([r + u * a, self.scale_prior * u], axis=1)


def profiled_scale_offset(r: np.ndarray, a: np.ndarray, kappa: float) -> np.ndarray:
    """u (B, 1) of the common scale s = 1 + u profiled out of relative residuals r (B, n),
    aᵢ = FEM depthᵢ / measuredᵢ: the minimiser of Σ(rᵢ + u·aᵢ)² + (κu)² (``_Forward``)."""
    return -np.sum(a * r, axis=1, keepdims=True) / (np.sum(a * a, axis=1, keepdims=True) + kappa**2)


def spec_readings(specs, obs, table: SurrogateTable, model: MeasurementModel, forces, theta: np.ndarray,
                  which=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(readings (B, n) in mm, extrapolation flags (B, n), what an FEM depth of 0 reads (n,))
    of the jaws of ``obs`` for a batch θ (B, q) of ``specs`` (one batch of one family, as
    ``fit_specs``; ``which``: each row's spec), through the forward model the fit uses, without
    the common scale or the mass: what ``labcore.stages.next_grasp`` predicts a grasp with."""
    fwd = _Forward(specs[0], obs, table, model, forces, specs=tuple(specs))
    reading, flags = fwd.readings(np.atleast_2d(theta), which=which)
    return reading, flags, fwd.zero_reading[0]


class _SampleStack(_Forward):
    """Forwards of several samples alike in all but their readings and mass (the same specs,
    table grasps, forces and measurement model: ``_stack_key``) as one, so one
    ``_solve_starts`` fits all their starts: the surrogate read and numpy's per-call overhead,
    most of a six-jaw fit's cost, are paid once per iteration for all of them. A row's
    ``which`` is sample·K + spec (K specs); every row's arithmetic is the one its own
    forward does (elementwise, sums over the same jaws), so the fits are the same."""

    def __init__(self, forwards: list[_Forward]):
        self.__dict__.update(forwards[0].__dict__)
        self.meas_rows = np.stack([f.meas for f in forwards])
        self.target_rows = None if self.target is None else np.array([f.target for f in forwards], float)

    def _rows(self, which):
        which = np.asarray(which)
        sample, spec = np.divmod(which, len(self.specs))
        target = None if self.target_rows is None else (self.target_rows[sample, 0], self.target_rows[sample, 1])
        return spec, self.meas_rows[sample], target


def _stack_key(fwd: _Forward) -> tuple:
    """What forwards must share to be fitted as one ``_SampleStack``."""
    return (id(fwd.evals), fwd.specs, fwd.forces.tobytes(), fwd.model, fwd.scale_prior, fwd.target is None,
            len(fwd.meas), fwd.mass_scale, fwd.delta)


def _answer(requests: list) -> list:
    """Answer the fitting steps' requests (``_fit_specs_steps``): ("coarse", fwd, settings,
    shared) with the seeds per spec, ("lm", fwd, X0, δ, which) with ``_solve_starts``'s (θ, cost,
    J); requests of alike forwards (``_stack_key``) are answered in one batch."""
    out: list = [None] * len(requests)
    coarse = [i for i, r in enumerate(requests) if r[0] == "coarse"]
    lm = [i for i, r in enumerate(requests) if r[0] == "lm"]
    groups: dict[tuple, list[int]] = {}
    for i in coarse:
        _, fwd, settings, shared = requests[i]
        groups.setdefault((_stack_key(fwd), id(settings), id(shared)), []).append(i)
    for members in groups.values():
        _, fwd, settings, shared = requests[members[0]]
        if len(members) == 1 or shared is None:
            for i in members:
                fwd = requests[i][1]
                out[i] = [_coarse_starts(fwd, settings, shared, k) for k in range(len(fwd.specs))]
            continue
        for i, seeds in zip(members, _coarse_starts_stacked([requests[i][1] for i in members], settings, shared)):
            out[i] = seeds
    for i, answer in zip(lm, _lm_requests([requests[i][1:] for i in lm])):
        out[i] = answer
    return out


def _lm_requests(pending: list) -> list:
    """Answer every pending ``_solve_starts`` request ((fwd, X0, delta, which)) with its (θ, cost,
    J), requests of alike forwards (``_stack_key``, same δ) in one batch."""
    groups: dict[tuple, list[int]] = {}
    for i, (fwd, _, delta, _) in enumerate(pending):
        groups.setdefault((_stack_key(fwd), delta), []).append(i)
    out: list = [None] * len(pending)
    for (_, delta), members in groups.items():
        if len(members) == 1:
            fwd, X0, _, which = pending[members[0]]
            out[members[0]] = _solve_starts(fwd, X0, delta, which)
            continue
        K = len(pending[members[0]][0].specs)
        stack = _SampleStack([pending[i][0] for i in members])
        X0 = np.vstack([pending[i][1] for i in members])
        which = np.concatenate([s * K + np.asarray(pending[i][3]) for s, i in enumerate(members)])
        X, cost, J = _solve_starts(stack, X0, delta, which)
        start = 0
        for i in members:
            n = len(pending[i][1])
            out[i] = (X[start:start + n], cost[start:start + n], J[start:start + n])
            start += n
    return out


def _drive(steps):
    """Run a generator of fitting steps alone: each request answered at once (``_answer``)."""
    try:
        request = next(steps)
        while True:
            request = steps.send(_answer([request])[0])
    except StopIteration as done:
        return done.value


def _coarse_grid(spec: FamilySpec, settings: PhysicsSettings) -> np.ndarray:
    """The coarse grid over a spec's feasible box (denser toward the top of a size)."""
    axes = []
    for lo, hi in zip(spec.lo, spec.hi):
        t = np.linspace(0, 1, settings.grid_points)
        axes.append(hi - (hi - lo) * (1 - t) ** 1.5 if lo > 0 else lo + (hi - lo) * t)
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))


def _coarse_starts(fwd: _Forward, settings: PhysicsSettings, shared: dict | None = None, k: int = 0) -> np.ndarray:
    """The best distinct points of a coarse grid over the feasible box (robust cost) for the
    forward's k-th spec; the table's answers on the grid shared between specs of one table
    family (``shared``)."""
    spec = fwd.specs[k]
    grid = _coarse_grid(spec, settings)
    r, _ = fwd.residuals(grid, shared, ("coarse", spec.lo, spec.hi, settings.grid_points), np.full(len(grid), k))
    return _distinct_best(grid, huber_rho(r, settings.huber_scale).sum(axis=1), settings)


def _coarse_starts_stacked(forwards: list[_Forward], settings: PhysicsSettings, shared: dict) -> list[list]:
    """``_coarse_starts`` of every spec of every forward of ``forwards`` (alike: ``_stack_key``)
    from one residual call per spec for all of them (``_SampleStack``, the grid's table
    answers read once): per forward, its seeds per spec."""
    stack, S = _SampleStack(forwards), len(forwards)
    K = len(stack.specs)
    out: list[list] = [[] for _ in forwards]
    for k, spec in enumerate(stack.specs):
        grid = _coarse_grid(spec, settings)
        which = np.repeat(np.arange(S) * K + k, len(grid))
        r, _ = stack.residuals(np.tile(grid, (S, 1)), shared, ("coarse", spec.lo, spec.hi, settings.grid_points),
                               which, repeat=S)
        cost = huber_rho(r, settings.huber_scale).sum(axis=1).reshape(S, len(grid))
        for s in range(S):
            out[s].append(_distinct_best(grid, cost[s], settings))
    return out


def _distinct_best(grid: np.ndarray, cost: np.ndarray, settings: PhysicsSettings) -> np.ndarray:
    """The ``settings.starts`` points of lowest cost that lie apart by more than DISTINCT_MM."""
    order = np.argsort(cost)
    picked = []
    for i in order:
        if all(np.max(np.abs(grid[i] - grid[j])) > DISTINCT_MM for j in picked):
            picked.append(i)
        if len(picked) >= settings.starts:
            break
    return grid[picked]


def _fun_and_jac(fwd: _Forward, step_mm: float = FD_STEP_MM, which: int = 0):
    """Residuals and their forward-difference Jacobian (of the forward's spec ``which``) from
    ONE batched surrogate call per point (θ and its q shifted copies), memoised so
    least_squares' fun(x) and jac(x) share it."""
    memo = {}
    hi = np.asarray(fwd.specs[which].hi)

    def both(x):
        k = x.tobytes()
        if k not in memo:
            memo.clear()
            r, J = forward_difference(lambda pts, row: fwd.residuals(pts, which=np.full(len(pts), which))[0],
                                      np.asarray(x, float)[None], step_mm, hi)
            memo[k] = (r[0], J[0])
        return memo[k]

    return (lambda x: both(x)[0]), (lambda x: both(x)[1])


def surrogate_jacobian(spec: FamilySpec, obs, table: SurrogateTable, model: MeasurementModel, forces):
    """θ -> ∂r/∂θ (n, q) of the relative residuals r of ``obs`` read through the table
    (forward differences, as the stage-2 fit's): the sensitivities stage 3
    (``labcore.stages.physics_correction``) steps θ with. The readings are the plain measurement
    model's (no common scale, no mass)."""
    _, jac = _fun_and_jac(_Forward(spec, obs, table, model, forces))
    n = len(obs)
    return lambda theta: jac(np.asarray(theta, float))[:n]


def _forward_for(spec: FamilySpec, obs, table: SurrogateTable, model: MeasurementModel, forces,
                 settings: PhysicsSettings, target: tuple[float, float] | None = None,
                 specs: tuple[FamilySpec, ...] | None = None):
    """The fit's forward model of one spec (or of ``specs`` alike, ``_Forward``), the table's
    error for its family and the number of residuals that count (jaws, plus the common
    scale's prior and the mass when used)."""
    surr = table_error(table, spec.family, settings, {o.location.group.name for o in obs})
    kappa = scale_prior(model, settings, surr)
    fwd = _Forward(spec, obs, table, model, forces, target, kappa, specs, mass_scale=model.jaw_rel_sigma(surr),
                   delta=settings.huber_scale)
    return fwd, surr, len(obs) + (kappa is not None) + (target is not None)


def table_error(table: SurrogateTable, family: str, settings: PhysicsSettings, groups=None) -> float:
    """The relative interpolation error per reading the fit states for ``family`` at the
    grasps ``groups`` (default: every group of the table): the settings' when they give one,
    else the table's measured one (``surrogate_rel_error``)."""
    if settings.surrogate_error is not None:
        return settings.surrogate_error
    return surrogate_rel_error(table, family, groups)


def scale_prior(model: MeasurementModel, settings: PhysicsSettings, table_rel_error: float) -> float | None:
    """κ = σ_jaw / σ_s of the sample's profiled common stiffness scale (``_Forward``), or
    None when no scale is profiled (switched off, or a calibration stating no per-sample error)."""
    if not (settings.common_scale and model.sample_rel_error > 0):
        return None
    return model.jaw_rel_sigma(table_rel_error) / model.sample_rel_error


def sphere_detection_limit(obs, table: SurrogateTable, model: MeasurementModel, forces, settings: PhysicsSettings,
                           target: tuple[float, float] | None = None, points: int = 400) -> float | None:
    """The largest sphere radius (mm) the data do not exclude: counted up from the smallest
    sphere, every radius whose readings fit within the 95 % profile level of the best
    sphere (2·Δ(robust cost)/σ² ≤ χ²₁(0.95), σ the stated per-jaw noise, as for the second
    minima). When no cavity is named, a spherical cavity up to this size is not excluded:
    what the grasps can see. None when the table has no sphere family, or when the data
    rule out the smallest sphere (they want a cavity)."""
    specs = family_specs(("sphere",), table)
    if not specs:
        return None
    spec = specs[0]
    fwd, surr, n = _forward_for(spec, obs, table, model, forces, settings, target)
    radii = np.linspace(spec.lo[0], spec.hi[0], points)
    r, _ = fwd.residuals(radii[:, None])
    cost = huber_rho(r[:, :n], settings.huber_scale).sum(axis=1)
    inside = _as_good(cost, cost.min(), model.jaw_rel_sigma(surr))
    if not inside[0]:
        return None
    last = len(radii) - 1 if inside.all() else int(np.argmin(inside)) - 1
    return float(radii[last])


def fit_specs(specs, obs, table: SurrogateTable, model: MeasurementModel, forces, settings: PhysicsSettings,
              target: tuple[float, float] | None = None, shared: dict | None = None) -> list[PhysicsFit]:
    """Huber least squares of specs of one family, table family and bounds (one family, or
    the pyramid's orientations) through the surrogate: a coarse search per spec seeds a
    bounded Levenberg–Marquardt fit of all their starts at once (``_solve_starts``; or scipy
    least_squares per start, loss='huber')."""
    return _drive(_fit_specs_steps(specs, obs, table, model, forces, settings, target, shared))


def _fit_specs_steps(specs, obs, table, model, forces, settings, target=None, shared=None):
    """``fit_specs`` as a generator: it yields its requests, ("coarse", …) for the seeds of
    the coarse search and ("lm", fwd, X0, δ, which) for ``_solve_starts``, and is sent each answer
    (``_answer``), so ``estimate_physics_many`` can serve many samples' requests in one batch."""
    specs = tuple(specs)
    if len({sp.batch for sp in specs}) != 1:
        raise ValueError("fit_specs: one batch needs specs of one family, table family and bounds")
    fwd, surr, n = _forward_for(specs[0], obs, table, model, forces, settings, target, specs)
    if not specs[0].params:
        r, fl = fwd.residuals(np.zeros((1, 0)))
        cost = float(huber_rho(r[0], settings.huber_scale).sum())
        return [_finish(specs[0], np.zeros(0), r[0][:n], fl[0], cost, np.zeros((n, 0)), obs, fwd, model, settings,
                        surr)]
    seeds = yield ("coarse", fwd, settings, shared)  # [_coarse_starts(fwd, settings, shared, k) for each spec]
    which = np.concatenate([np.full(len(x), k) for k, x in enumerate(seeds)])
    if settings.solver == "scipy":
        thetas, costs, jacs = _scipy_fits(fwd, np.vstack(seeds), which, settings.huber_scale)
    else:
        thetas, costs, jacs = yield ("lm", fwd, np.vstack(seeds), settings.huber_scale, which)
    out = []
    for k, spec in enumerate(specs):
        mine = np.flatnonzero(which == k)
        mine = mine[np.argsort(costs[mine], kind="stable")]  # this spec's fits, best first
        best = mine[0]
        r, fl = fwd.residuals(thetas[best], which=[k])
        alternatives = _other_minima(thetas[mine], costs[mine], model.jaw_rel_sigma(surr))
        out.append(_finish(spec, thetas[best], r[0][:n], fl[0], float(costs[best]), jacs[best][:n], obs, fwd, model,
                           settings, surr, alternatives))
    return out


def _scipy_fits(fwd: _Forward, X0: np.ndarray, which: np.ndarray, delta: float):
    """least_squares (loss='huber') from every start, for comparison with ``_solve_starts``: the
    same (θ, cost, J) rows, in the starts' order."""
    from scipy.optimize import least_squares  # lazy: 0.5 s of imports the default batched path never uses

    sols = []
    for x0, k in zip(X0, which):
        fun, jac_fn = _fun_and_jac(fwd, which=int(k))
        lo, hi = fwd.specs[k].lo, fwd.specs[k].hi
        sols.append(least_squares(fun, x0, jac=jac_fn, bounds=(lo, hi), loss="huber", f_scale=delta, x_scale=5.0))
    return np.array([sol.x for sol in sols]), np.array([sol.cost for sol in sols]), [sol.jac for sol in sols]


def _as_good(cost, best_cost: float, sigma_rel: float):
    """Whether a robust cost explains the data as well as the best one, within the 95 %
    profile level: 2·Δcost/σ² ≤ χ²₁(0.95), σ the stated per-jaw noise."""
    return 2.0 * (np.asarray(cost) - best_cost) / sigma_rel**2 <= CHI2_1_95


def _other_minima(thetas: np.ndarray, costs: np.ndarray, sigma_rel: float) -> list[np.ndarray]:
    """Local fits (from the other starts, best first in ``thetas``) that end far from the best
    one yet explain the data as well within the 95 % profile level: 2·Δ(robust cost)/σ² ≤
    χ²₁(0.95) = 3.84, σ the stated per-jaw noise. Six centred depths often admit two such
    cavities (a flat wide cube cavity and a narrow tall one); a local interval about one of
    them cannot cover the other, so the intervals are widened to span both (_finish)."""
    out = []
    for th, c in zip(thetas[1:], costs[1:]):
        near_best = _as_good(c, costs[0], sigma_rel)
        distinct = all(np.max(np.abs(th - t)) > DISTINCT_MM for t in [thetas[0], *out])
        if near_best and distinct:
            out.append(th)
    return out


def _solve_starts(fwd: _Forward, X0: np.ndarray, delta: float, which=None):
    """Every start's (θ, robust cost, J) from one batched Levenberg–Marquardt on the Huber
    cost (``SURROGATE_LM``), inside the specs' box, with forward-difference Jacobians read in
    one surrogate call per iteration; ``which``: each start's spec of the forward (they share
    the bounds).

    Batched rather than least_squares per start: the surrogate answers a batch of points
    for the price of one, and least_squares' per-call overhead dominated (10 specs × 2
    starts took ~0.3 s); the test suite checks it reaches least_squares' cost."""
    lo, hi = np.asarray(fwd.spec.lo), np.asarray(fwd.spec.hi)
    which = np.zeros(len(X0), int) if which is None else np.asarray(which)

    def evaluate(X, rows):
        spec_of = which[rows]
        return forward_difference(lambda pts, row: fwd.residuals(pts, which=spec_of[row])[0], X, FD_STEP_MM, hi)

    res = lm_batch(evaluate, X0, lo, hi, delta, LM_ITERATIONS + 1, SURROGATE_LM)
    return res.x, res.cost, res.jac


def _finish(spec, theta, r, fl, cost, jac, obs, fwd, model, settings, surr_error, alternatives=()) -> PhysicsFit:
    n, q = len(r), len(spec.params)
    rss = float(np.sum(r**2))
    w = huber_weights(r, settings.huber_scale)
    sigma = model.jaw_rel_sigma(surr_error)
    if settings.selection == "robust":  # Machado (1993): the fit's ρ at one stated scale
        criterion = robust_bic(float(huber_rho(r, settings.huber_scale).sum()), n, q, sigma)
    elif settings.selection == "huber":  # self-scaled like the gaussian BIC, on the fit's robust loss
        criterion = bic(2.0 * float(huber_rho(r, settings.huber_scale).sum()), n, q, settings.noise_floor)
    elif settings.selection == "gaussian":
        criterion = bic(rss, n, q, settings.noise_floor)
    else:
        raise ValueError(f"unknown selection {settings.selection!r}: 'huber', 'robust' or 'gaussian'")
    no_size = ({}, {}, 0.0, np.zeros((0, 0)))
    std, ci, s2, corr = dimension_intervals(spec, theta, r, w, jac, len(obs), model, sigma, alternatives) if q \
        else no_size
    locs = [o.location.name for o in obs]
    pred = r[: len(obs)] * fwd.meas + fwd.meas
    chi2, dof, mass_z = _fit_statistic(spec, theta, r, len(obs), q, fwd, sigma)
    return PhysicsFit(
        spec.family, spec.cavity(theta), np.asarray(theta, float), rss, cost, criterion, n, q,
        dict(zip(locs, map(float, r))), dict(zip(locs, map(float, pred))), dict(zip(locs, map(float, w))), std, ci,
        extrapolated=bool(np.any(fl)),
        degenerate=spec.degenerate(theta, settings.degenerate_mm),
        at_bound=[nm for nm, v, hi in zip(spec.params, theta, spec.hi) if v >= hi - 1e-3], spec=spec,
        sigma_rel=float(math.sqrt(max(s2, 0.0))) if q else sigma,
        alternatives=[str(spec.cavity(t)) for t in alternatives], noise_rel=float(sigma), chi2=chi2, dof=dof,
        mass_z=mass_z, report_corr=corr)


def dimension_intervals(spec, theta, r, w, jac, n_obs: int, model: MeasurementModel, sigma: float,
                        alternatives=()) -> tuple[dict, dict, float, np.ndarray]:
    """(std, 95 % interval, s², correlation) of the reported dimensions of a fit at θ: ``r`` its relative
    residuals (the jaws first, ``n_obs`` of them), ``w`` their Huber weights, ``jac`` their
    Jacobian, ``sigma`` the stated per-jaw noise. Stage 2 calls it at the surrogate fit; the
    correction (``labcore.stages.physics_correction``) at the FEM-corrected θ, with the FEM's
    residuals and the surrogate's sensitivities."""
    std, ci = {}, {}
    n, q = len(r), len(spec.params)
    s2 = max(float(np.sum(w * r**2)) / max(n - q, 1), sigma**2)
    # [measured] the delta-method term for the common error is kept even when the fit
    # profiles a common scale (whose Jacobian carries part of it): on 270 simulated
    # held-out dimensions (bench/physics_coverage.py) the 95 % intervals covered 80 % with
    # the profile alone and 90 % with both (92 % with the edges below); FEM study 28/29
    cov = _covariance(jac, w, s2, model.sample_rel_error, n_obs)
    names, A = spec.report()
    vals = A @ theta
    var_r, corr = _report_covariance(A, cov)
    lo_r, hi_r = spec.report_bounds()
    feasible_hi = spec.feasible_report_hi()
    for k, name in enumerate(names):
        sd = float(math.sqrt(max(var_r[k], 0.0)))
        std[name] = sd  # the interval stops at the feasible range: no cavity lies beyond it
        hi = vals[k] + Z95 * sd
        # an interval reaching the table's support edge runs on to the feasible bound:
        # beyond the top node there is no FEM to exclude larger sizes (the fit cannot
        # go there, the truth can; 7 of 8 misses on the FEM study were such sizes)
        hi = hi if hi < hi_r[k] - 1e-6 else feasible_hi[k]
        lo = max(vals[k] - Z95 * sd, lo_r[k])
        for alt in alternatives:  # another minimum as good: the interval spans it too
            v = float((A @ alt)[k])
            lo, hi = min(lo, v), (max(hi, v) if v < hi_r[k] - 1e-6 else feasible_hi[k])
        ci[name] = (float(lo), float(hi))
    return std, ci, s2, corr


def _fit_statistic(spec, theta, r, n_obs: int, q: int, fwd: _Forward, sigma: float) -> tuple[float, int, float | None]:
    """(χ², its degrees of freedom, the mass's z) of one fit against the stated noise.

    The rows are the jaws (relative residuals after the common scale's profile), the scale's
    prior (κu, so (κu/σ)² = (u/σ_s)²) and the mass ((V − V_mass)/σ_V, taken from θ, not from
    its Gaussian-under-Huber row); each standardised by its own σ, they are N(0, 1) when the
    model holds. The fitted parameters take q degrees of freedom, the profiled scale one
    against its prior's one: ν = jaws − q (+ 1 with a mass). Without a profiled scale the
    error common to the jaws is in their residuals: they are judged against its covariance
    σ²I + σ_s²11ᵀ (``_common_mode_chi2``). (The fit minimises the Huber loss, not χ², so the
    statistic is at least the least-squares minimum: the test errs towards firing, by little
    where no jaw is beyond the Huber scale.)"""
    jaws = np.asarray(r[:n_obs], float)
    if fwd.scale_prior is not None:
        chi2, dof = float(np.sum(jaws**2) + r[n_obs] ** 2) / sigma**2, n_obs - q
    else:
        chi2, dof = _common_mode_chi2(jaws, sigma, fwd.model.sample_rel_error)
        dof -= q
    mass_z = None
    if fwd.target is not None:
        mass_z = float((spec.volume(np.atleast_2d(theta))[0] - fwd.target[0]) / fwd.target[1])
        chi2, dof = chi2 + mass_z**2, dof + 1
    return chi2, max(dof, 1), mass_z


def _common_mode_chi2(jaws: np.ndarray, sigma: float, sample_sigma: float) -> tuple[float, int]:
    """rᵀΣ⁻¹r for jaw residuals of covariance Σ = σ²I + σ_s²11ᵀ (Sherman–Morrison), on n
    degrees of freedom. σ_s = 0 means the calibration states no per-sample error (no held-out
    samples), not that there is none: the common mode is then unknown and is projected out,
    on n − 1 (as the range test floors that error rather than trusting a zero)."""
    n, total = len(jaws), float(np.sum(jaws))
    if sample_sigma > 0:
        shrink = sample_sigma**2 / (sigma**2 + n * sample_sigma**2)
        return (float(np.sum(jaws**2)) - shrink * total**2) / sigma**2, n
    return (float(np.sum(jaws**2)) - total**2 / n) / sigma**2, n - 1


def _report_covariance(A: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(variances, correlation matrix) of the reported dimensions A·θ. A dimension resting on
    a θ the data do not see (``_covariance``: infinite variance) gets an infinite variance and
    is uncorrelated with the others."""
    blind = ~np.isfinite(np.diag(cov))
    finite = np.where(np.isfinite(cov), cov, 0.0)
    unseen = (np.abs(A[:, blind]) > 0).any(axis=1)
    var = np.einsum("ij,jk,ik->i", A, finite, A)
    sd = np.sqrt(np.clip(var, 0.0, None))
    ok = (sd > 0) & ~unseen
    corr = np.eye(len(var))
    corr[np.ix_(ok, ok)] = (A @ finite @ A.T)[np.ix_(ok, ok)] / np.outer(sd[ok], sd[ok])
    np.fill_diagonal(corr, 1.0)
    return np.where(unseen, np.inf, var), np.clip(corr, -1.0, 1.0)


def _covariance(jac: np.ndarray, w: np.ndarray, s2: float, sample_rel: float, n_readings: int) -> np.ndarray:
    """Covariance of θ: s²(JᵀWJ)⁻¹ from the errors independent per reading, plus the delta-
    method share of an error common to all readings of the sample (a relative scale ε of
    std ``sample_rel``): θ moves by k·ε with k = −(JᵀWJ)⁻¹JᵀW·g, g = 1 on the readings (0 on
    a mass row).

    A direction of θ whose standard deviation would exceed the feasible range (the data
    hardly see it: a size at its zero bound, where the depth does not change, or three pairs
    that cannot separate a box's three sizes) is unidentified: a pseudo-inverse would give
    it zero variance, so every parameter that moves along it gets an infinite one."""
    A = jac.T @ (w[:, None] * jac)
    lam, V = np.linalg.eigh(A)
    seen = lam > s2 / (2.0 * UPPER) ** 2
    A_inv = (V[:, seen] / lam[seen]) @ V[:, seen].T
    g = np.zeros(len(w))
    g[:n_readings] = 1.0
    k = A_inv @ (jac.T @ (w * g))
    cov = s2 * A_inv + sample_rel**2 * np.outer(k, k)
    blind = np.sum(V[:, ~seen] ** 2, axis=1) > 0.01
    cov[blind, :], cov[:, blind] = np.nan, np.nan
    cov[blind, blind] = np.inf
    return cov


def estimate_physics(obs, gripper: Gripper, table: SurrogateTable, model: MeasurementModel,
                     settings: PhysicsSettings | None = None, forces=None, mass_g: float | None = None) -> PhysicsResult:
    """Fit every family of ``settings.families`` the table supports and select by BIC."""
    return _drive(_estimate_physics_steps(obs, gripper, table, model, settings, forces, mass_g))


def estimate_physics_many(cases) -> list[PhysicsResult]:
    """``estimate_physics`` of each case (obs, gripper, table, model, settings, forces, mass_g),
    in order. The samples advance together and their Levenberg–Marquardt fits that can share
    a batch (``_lm_requests``) run as one, with the coarse grids' table answers shared
    between samples of one table: at six jaws a sample alone costs numpy's per-call
    overhead more than arithmetic. Each result is the one ``estimate_physics`` gives alone."""
    shared_by_table: dict[int, dict] = {}  # the coarse grids' answers depend on the table, not the readings
    steps = [_estimate_physics_steps(*case, shared=shared_by_table.setdefault(id(case[2]), {})) for case in cases]
    results: list = [None] * len(steps)
    pending = {}
    for k, st in enumerate(steps):
        try:
            pending[k] = next(st)
        except StopIteration as done:
            results[k] = done.value
    while pending:
        keys = list(pending)
        for k, answer in zip(keys, _answer([pending[k] for k in keys])):
            try:
                pending[k] = steps[k].send(answer)
            except StopIteration as done:
                results[k] = done.value
                del pending[k]
    return results


def _estimate_physics_steps(obs, gripper, table, model, settings=None, forces=None, mass_g=None, shared=None):
    """``estimate_physics`` as a generator of fitting requests (``_fit_specs_steps``);
    ``shared``: the coarse grids' table answers, kept across samples of this table."""
    settings = settings or PhysicsSettings()
    if table.gripper != gripper.name:
        raise ValueError(f"the surrogate table is for gripper {table.gripper}, the data for {gripper.name}")
    forces = [F_MAX] * len(obs) if forces is None else list(forces)
    missing = sorted({o.location.group.name for o in obs} - set(table.groups))
    if missing:
        raise ValueError(f"the surrogate table {table.source} has no group {', '.join(missing)}; build one with "
                         "`python -m labcore surrogate build` (README: physics-based estimation)")
    warnings: list[str] = []
    if not model.calibrated:
        warnings.append("the measurement model is not calibrated (E = 0.25 MPa, no offset): run "
                        "`python -m labcore calibrate model DATA` on reference samples")
    target = None
    if settings.use_mass and mass_g is not None:
        volume = cavity_volume_mm3(mass_g, settings.density_g_mm3)
        target = (volume, volume_sigma(volume, settings.volume_noise, settings.density_g_mm3))
    specs = family_specs(settings.families, table)
    if "none" not in settings.families:
        warnings.append("none is not among the families fitted: a family is named even where the solid cube "
                        "reads as well (its probability can then be below a degenerate family's)")
    for fam in settings.families:
        if not any(sp.family == fam for sp in specs):
            warnings.append(f"family {fam}: not in the surrogate table {table.source}; not fitted")
    shared = {} if shared is None else shared  # the coarse grids' table answers, for the fit and the refit without a jaw
    fits, orientations = yield from _fit_families_steps(specs, obs, table, model, forces, settings, target, shared)
    result = PhysicsResult(obs, fits, model, warnings, orientations, none_ruled_out=_mass_rules_out_none(target))
    if result.none_ruled_out and "none" in fits:  # its probability is 0 already (_fit_families_steps)
        warnings.append(_mass_note(mass_g, target))
    if model.calibrated:  # the nominal model states no per-sample error: no range to test against
        result.unexplained = reachable_range_test(result, specs, table, model, forces, settings, shared)
        result.fit_test = fit_test(result.best, obs, settings)
        if result.unexplained is None:
            result.unexplained = misfit_test(result, settings)
    if result.unexplained is not None:
        warnings.append(result.unexplained.note)
    elif result.best.family == "none" and any(sp.family == "sphere" for sp in specs):
        warnings.append(_none_note(result, obs, table, model, forces, settings, target))
    warnings.extend(_fit_warnings(result, settings))
    warnings.extend((yield from _without_worst_jaw(result, specs, table, model, forces, settings, target, shared)))
    return result


def _mass_note(mass_g: float, target: tuple[float, float]) -> str:
    volume, sigma = target
    return (f"the weighed mass ({mass_g:g} g) implies a void of {volume / 1000:.1f} ± {sigma / 1000:.1f} cm³ "
            f"({void_z(volume, sigma):.1f} σ above zero, at least {NONE_RULED_OUT_Z:g} σ): the solid cube is ruled out")


def fit_test(fit: PhysicsFit, obs, settings: PhysicsSettings) -> FitTest:
    """The absolute test of ``fit`` (its χ² against the stated per-jaw σ, ``_fit_statistic``)
    at ``settings.fit_level``."""
    sigma = fit.noise_rel or 1.0
    jaws = {o.location.name: (fit.residuals[o.location.name], fit.residuals[o.location.name] / sigma) for o in obs}
    return FitTest(fit.chi2, fit.dof, settings.fit_level, sigma, jaws)


def misfit_test(result: PhysicsResult, settings: PhysicsSettings) -> Unexplained | None:
    """'unexplained' when the named family's fit fails its absolute test (``fit_test``):
    the readings are further from the best cavity of every family than the calibrated noise,
    model error and table error make plausible at ``settings.fit_level``."""
    test, best = result.fit_test, result.best
    if test is None or not test.fails:
        return None
    bad = test.failing_jaws()
    jaw_text = ", ".join(f"{k} {100 * v:+.0f} %" for k, v in bad.items())
    mass = "" if best.mass_z is None else f"; the weighed volume {best.mass_z:+.1f} σ from it"
    note = (f"unexplained: the best fit, {cavity_label(best.cavity)} (p {best.probability:.2f}), does not explain "
            f"the readings at the calibrated noise (σ {100 * test.sigma_rel:.1f} % per jaw): χ² = {test.chi2:.1f} on "
            f"{test.dof} degrees of freedom, p = {test.p_value:.2g} < {test.level:g}; off by {jaw_text}{mass}. "
            "No family of the table fits: a cavity of another shape or place, or a faulty reading. "
            f"Not named: the closest family, {best.family}")
    return Unexplained("misfit", best.family, best.probability, test.level, test.z, bad, note)


def reachable_range_test(result: PhysicsResult, specs, table, model, forces, settings,
                         shared: dict | None = None) -> Unexplained | None:
    """The readings against what the calibrated model can produce, at ``settings.range_level``
    (``reachable_range_z``): an ``Unexplained`` when they lie beyond it, else None. ``shared``:
    where the bounds are kept for the next sample read at the same jaws."""
    obs, best = result.observations, result.best
    z_a = float(-ndtri(settings.range_level))
    for kind, (z, s_star, reach, sigma_s) in reachable_range_z(obs, specs, table, model, forces, settings,
                                                               shared).items():
        if (z >= -z_a) if kind == "stiffer" else (z <= z_a):
            continue
        meas = [o.depth_mm for o in obs]
        jaws = {o.location.name: float(m / b - 1.0) for o, m, b in zip(obs, meas, reach)}
        what = ("shallower than the solid cube reads" if kind == "stiffer"
                else "deeper than any cavity of the surrogate table reads")
        jaw_text = ", ".join(f"{k} {m:.3f} vs {b:.3f} mm" for k, m, b in zip(jaws, meas, reach))
        note = (f"unexplained: the readings are {what} on this calibrated bench (E = {model.e_mpa:.3f} MPa, δ₀ = "
                f"{model.offset_mm:.3f} mm), beyond its noise: their FEM part is {s_star:.2f}× the bound's where the "
                f"calibrated per-sample error allows 1 ± {z_a * sigma_s:.2f} (z = {z:+.1f}, level "
                f"{settings.range_level:g}); reading vs bound per jaw: {jaw_text}. "
                + ("No cavity makes a cube stiffer: check the readings and the calibration. "
                   if kind == "stiffer" else "A cavity larger than the table covers, or a wrong calibration. ")
                + f"Not named: the closest family, {cavity_label(best.cavity)} (p {best.probability:.2f})")
        return Unexplained(kind, best.family, best.probability, settings.range_level, float(z), jaws, note)
    return None


def reachable_range_z(obs, specs, table, model, forces, settings, shared: dict | None = None) -> dict[str, tuple]:
    """kind ('stiffer', 'softer') -> (z, s*, the bound's readings per jaw in mm, σ_s).

    Every reading is δ₀ + c·F + s·depth_FEM(θ), with s the sample's common stiffness scale
    the fits profile (std ``model.sample_rel_error`` about 1, on the FEM part, as
    ``_Forward._profile_scale`` has it). The solid cube reads the least on every jaw (a cavity
    only softens a cube), the table's deepest nodes the most: per jaw, the FEM part b_i of
    that bound. The scale that best carries the bound to the readings,
    s* = Σw·b·(d − δ₀ − cF)/Σw·b² (w = 1/(σ_jaw·d)², σ_jaw the stated per-jaw noise), is
    tested against 1 with z = (s* − 1)/√(σ_s² + 1/Σw·b²): far below the solid bound the cube
    reads stiffer than any cube can, far above the deepest softer than any cavity the table
    holds. The per-jaw maximum over every cavity is more than any one cavity reads, so the
    soft side errs towards not firing. A bound that reads no FEM depth is left out."""
    meas = np.array([o.depth_mm for o in obs])
    zero, solid, deepest = _reachable_bounds(obs, specs, table, model, forces, settings, shared)
    w = 1.0 / (model.jaw_rel_sigma() * meas) ** 2
    z_a = float(-ndtri(settings.range_level))
    out = {}
    for kind, bound in (("stiffer", solid), ("softer", deepest)):
        if not np.all(bound > 0):
            continue
        info = float(np.sum(w * bound**2))
        s_star = float(np.sum(w * bound * (meas - zero))) / info
        # the per-sample error floored so that the test never fires on readings within the
        # Huber scale of the bound (where the fit's own loss still calls them consistent; a
        # calibration without held-out samples states 0): that scale is relative to the
        # reading, so in s it is huber_scale·d/b (reading over the bound's FEM part, weighted)
        sigma_s = max(model.sample_rel_error,
                      settings.huber_scale / z_a * float(np.sum(w * bound * meas)) / info)
        out[kind] = ((s_star - 1.0) / math.sqrt(sigma_s**2 + 1.0 / info), s_star, zero + bound, sigma_s)
    return out


def _reachable_bounds(obs, specs, table, model, forces, settings, shared: dict | None):
    """(δ₀ + c·F, the solid cube's FEM part, the deepest node's FEM part) per jaw. They depend
    on where and how hard the jaws pressed, not on what they read, so ``shared`` keeps them for
    every sample of a table read at the same jaws (a grid search over every family: ~10 ms)."""
    key = ("reachable", tuple(o.location.name for o in obs), tuple(forces), model, settings.grid_points,
           tuple(sp.name for sp in specs))
    if shared is not None and key in shared:
        return shared[key]
    none = [sp for sp in specs if sp.family == "none"] or family_specs(("none",), table)
    fwd = _forward_for(none[0], obs, table, model, forces, settings)[0]
    zero = fwd.zero_reading[0]
    solid = fwd.readings(np.zeros((1, 0)))[0][0] - zero
    deepest = np.zeros(len(obs))
    for spec in specs:
        if not spec.params:
            continue
        f = _forward_for(spec, obs, table, model, forces, settings)[0]
        axes = [np.linspace(lo, hi, settings.grid_points) for lo, hi in zip(spec.lo, spec.hi)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
        deepest = np.maximum(deepest, np.max(f.readings(grid)[0] - f.zero_reading, axis=0))
    if shared is not None:
        shared[key] = (zero, solid, deepest)
    return zero, solid, deepest


def _none_note(result: PhysicsResult, obs, table, model, forces, settings, target) -> str:
    """What a 'none' answer means: the largest sphere these grasps do not exclude (kept in
    ``result.sphere_limit_mm``), or, when even the smallest sphere is ruled out at the stated
    noise, that 'none' was named by the self-scaled BIC although the readings want a cavity
    that no family fits well."""
    result.sphere_limit_mm = sphere_detection_limit(obs, table, model, forces, settings, target)
    if result.sphere_limit_mm is None:
        return ("none: named by the BIC, yet the readings rule out the solid cube at the stated noise: they want "
                "a cavity that no family fits well (see the jaws named)")
    return (f"none: a spherical cavity up to r = {result.sphere_limit_mm:.1f} mm fits these readings within the "
            "95 % level of the best sphere: these grasps do not exclude one that small")


def _fit_families(specs, obs, table, model, forces, settings, target, shared: dict | None = None):
    """Every spec fitted; per family the best orientation; BIC probabilities set. ``shared``:
    the table's answers on the coarse grids (``_Forward.readings``), kept between calls on
    the same grasps (a refit without one jaw of a pair reads the same table grasps)."""
    return _drive(_fit_families_steps(specs, obs, table, model, forces, settings, target, shared))


def _fit_families_steps(specs, obs, table, model, forces, settings, target, shared: dict | None = None):
    """``_fit_families`` as a generator of fitting requests (``_fit_specs_steps``)."""
    fits, orientations = {}, {}
    shared = {} if shared is None else shared
    groups: dict[tuple, list[FamilySpec]] = {}  # specs one batched fit serves (the pyramid's six)
    for spec in specs:
        groups.setdefault(spec.batch, []).append(spec)
    for group in groups.values():
        group_fits = yield from _fit_specs_steps(group, obs, table, model, forces, settings, target, shared)
        for spec, fit in zip(group, group_fits):
            if spec.family == "pyramid":
                orientations[spec.name[len("pyramid"):]] = fit
            if spec.family not in fits or _better(fit, fits[spec.family]):
                fits[spec.family] = fit
    if "pyramid" in fits and settings.orientation_marginal:
        fits["pyramid"] = _marginal_over_orientations(fits["pyramid"], orientations)
    _probabilities(fits, excluded=("none",) if _mass_rules_out_none(target) else ())
    return fits, orientations


def _mass_rules_out_none(target: tuple[float, float] | None) -> bool:
    """The weighed mass (volume, σ) puts a void ``NONE_RULED_OUT_Z`` σ above zero."""
    return target is not None and rules_out_none(*target)


def _marginal_over_orientations(best: PhysicsFit, orientations: dict[str, PhysicsFit]) -> PhysicsFit:
    """The pyramid family's BIC with its orientation a discrete parameter of uniform prior over
    the six: −2·log(mean over orientations of exp(−BIC/2)). Taking the best orientation's BIC
    alone gives the family six tries at the data for no penalty (a jaw no model explains is
    then fitted by some orientation); the marginal charges 2·log 6 when one orientation
    carries the evidence and nothing when all agree. The orientation fits keep their own BIC."""
    bics = np.array([f.bic for f in orientations.values() if not f.degenerate])
    if best.degenerate or not len(bics):
        return best
    marginal = -2.0 * (float(logsumexp(-0.5 * bics)) - math.log(len(bics)))
    return replace(best, bic=marginal)


def _without_worst_jaw(result: PhysicsResult, specs, table, model, forces, settings, target,
                       shared: dict | None = None):
    """Sensitivity of the choice to the jaw the chosen fit explains worst, when it lies beyond
    the Huber scale: the families are refitted without it, and a changed family or pyramid
    orientation is reported — the answer then rests on a jaw that no model explains. (A
    generator of the refit's requests, as ``_fit_families_steps``, that returns the notes.)"""
    best, obs = result.best, result.observations
    worst = max(best.residuals, key=lambda k: abs(best.residuals[k]), default=None)
    if worst is None or abs(best.residuals[worst]) <= settings.huber_scale or len(obs) <= 3:
        return []
    keep = [k for k, o in enumerate(obs) if o.location.name != worst]
    fits, _ = yield from _fit_families_steps(specs, [obs[k] for k in keep], table, model, [forces[k] for k in keep],
                                             settings, target, shared)
    alt = PhysicsResult([obs[k] for k in keep], fits, model, none_ruled_out=result.none_ruled_out).best
    same = alt.family == best.family and (best.family != "pyramid" or alt.cavity.orientation == best.cavity.orientation)
    if same:
        return []
    return [f"without {worst} the data name {cavity_label(alt.cavity)} (p {alt.probability:.2f}) instead of "
            f"{best.family}: the choice rests on a jaw that no model explains"]


def _fit_warnings(result: PhysicsResult, settings: PhysicsSettings) -> list[str]:
    """What the selected fit cannot vouch for: an orientation the data do not decide, jaws
    it treats as inconsistent (beyond the Huber scale), dimensions at the table's edge."""
    best, out = result.best, []
    if best.family == "pyramid" and result.pyramid_fits:
        probs = result.orientation_probabilities()
        top = max(probs, key=probs.get) if probs else None
        if top is not None and probs[top] < settings.orientation_confidence:
            out.append("pyramid: the data do not decide the orientation (apex "
                       + ", ".join(f"{k} {v:.2f}" for k, v in sorted(probs.items(), key=lambda kv: -kv[1]))
                       + f"); {best.cavity.orientation} is only the likeliest")
    bad = {loc: r for loc, r in best.residuals.items() if abs(r) > settings.huber_scale}
    if bad:
        out.append(f"{best.family}: no fit explains " + ", ".join(f"{k} ({100 * v:+.0f} %)" for k, v in bad.items())
                   + f": down-weighted (Huber, beyond {100 * settings.huber_scale:.0f} %), the estimate rests on the other jaws")
    if best.alternatives:
        out.append(f"{best.family}: the data fit {', '.join(map(cavity_label, best.alternatives))} as well as "
                   f"{cavity_label(best.cavity)} (within the "
                   "95 % level): the intervals span both")
    if best.at_bound:
        out.append(f"{best.family}: {', '.join(best.at_bound)} at the edge of the surrogate table's FEM support: "
                   "the cavity may be larger than the table covers")
    return out


def _better(a: PhysicsFit, b: PhysicsFit) -> bool:
    """Orientation choice: a non-degenerate fit beats a degenerate one, then the lower BIC, then
    the orientation's place in the stated order (labcore.core.ties)."""
    def key(f: PhysicsFit):
        return f.degenerate, *bic_key(f.bic, orientation_rank(getattr(f.cavity, "orientation", "")))

    return key(a) < key(b)


def _probabilities(fits: dict[str, PhysicsFit], excluded: tuple[str, ...] = ()) -> None:
    """BIC weights over every family, degenerate fits included. A degenerate fit (a size at
    its bound: the family's smallest cavities fit the data as well as any) is never named,
    but it is the family's evidence: giving it 0 claimed that no cavity of that family too
    small to see is there. Its cost is the solid cube's, so its weight relative to 'none'
    is the BIC's n^(−q/2): on the six centred jaws (n = 7 with the scale's prior) 'none'
    never exceeds p 0.61, however clean the readings; what they exclude is said by
    ``sphere_detection_limit`` instead. (The pyramid family's weight, when every orientation
    is degenerate, is the best orientation's BIC: those fits are alike, near the solid cube.)
    Held out, on 150 simulated benches (`bench/physics_coverage.py`, its probability check)
    the named families' probabilities summed to 95.7 with degenerate fits at 0 and 84.6 with
    them weighed, for 60 right (log score of the true family −2.83 → −1.68, Brier 0.88 →
    0.81); on the FEM study 32.8 → 30.5 for 29 right; the families named are unchanged."""
    p = bic_weights({k: f.bic for k, f in fits.items() if k not in excluded})  # ``excluded``: probability 0
    for k, f in fits.items():
        f.probability = p.get(k, 0.0)
