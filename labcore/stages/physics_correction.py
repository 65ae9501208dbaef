"""Stage 3 on the calibrated model: Gauss–Newton on θ with FEM residuals (issue 11).

Stage 2 (``labcore.stages.physics_estimation``) fits θ through the surrogate table; what is left
between the surrogate and the FEM is the table's interpolation error. Stage 3 removes it:
the readings of the estimate are simulated by the FEM itself (``ResponseSimulator``: the
response curve of every measured grasp, read at the calibrated E and the applied force,
plus δ₀), and θ takes damped Gauss–Newton steps on the FEM residuals with the surrogate's
sensitivities (cheap, and close to the FEM's, since the table interpolates FEM responses),
until the simulated readings match within the calibrated noise or the step stops helping.

The corrected cavity carries its own 95 % intervals, made as stage 2 makes its own
(``physics_estimation.dimension_intervals``) at the corrected θ: the FEM's residuals, the
surrogate's sensitivities, the stated jaw noise and the per-sample model error. They are
local: stage 2's intervals also span another minimum as good as the best, which a correction
started from the best does not visit.

A correction never silently makes an estimate worse: it reports the robust cost of the FEM
residuals before and after, keeps whichever is lower, and says which; on an uncalibrated
model it warns that the result rests on E = 0.25 MPa and no offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..core.cavity_syntax import cavity_label
from ..core.locations import F_MAX, Gripper
from .measurement_model import MeasurementModel
from .physics_estimation import PhysicsFit, PhysicsSettings, dimension_intervals, surrogate_jacobian
from ..core.robust_fit import huber_rho, huber_weights
from .surrogate import SurrogateTable


class ResponseSimulator(Protocol):
    """FEM readings of a cavity's grasps (``sim.response.FemResponseSimulator``)."""

    def depths(self, cavity, gripper: str, groups: list[str], force_n: float, e_mpa: float) -> dict:
        """group -> (depth₊, depth₋, extrapolated) in mm, FEM side (no offset); raises
        ValueError for a grasp the FEM could not solve."""
        ...


@dataclass
class CorrectionStepRecord:
    theta: list[float]
    cavity: str
    cost: float  # robust (Huber) cost of the FEM residuals
    rms_rel: float
    accepted: bool
    damping: float


@dataclass
class PhysicsCorrection:
    family: str
    estimate: object  # the stage-2 cavity
    cavity: object  # the kept result
    kept: str  # 'corrected' | 'estimate'
    cost_before: float
    cost_after: float
    rms_before: float
    rms_after: float
    steps: list[CorrectionStepRecord] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    converged: bool = False
    #: False when the estimate had no FEM replay (degenerate, or a grasp the FEM could not
    #: solve): the costs and RMS before and after are then the surrogate fit's
    replayed: bool = True
    reason: str = ""  # why the kept result is kept, in a clause
    refused: int = 0  # Gauss–Newton steps refused before the FEM (degenerate) or by it (see warnings)
    #: the kept cavity's parameters and their std and 95 % intervals (half-lengths, as
    #: ``PhysicsFit``'s): stage 2's when the estimate is kept, the corrected fit's otherwise
    theta: tuple = ()
    std: dict = field(default_factory=dict)
    interval95: dict = field(default_factory=dict)

    def misfit_text(self) -> str:
        """The fit of the data before → after, saying when it is not the FEM's."""
        if not self.replayed:
            return f"no FEM replay (surrogate {100 * self.rms_before:.1f} %)"
        return f"{100 * self.rms_before:.1f} % → {100 * self.rms_after:.1f} %"

    def summary(self) -> dict:
        return {"family": self.family, "estimate": str(self.estimate), "cavity": str(self.cavity), "kept": self.kept,
                "fit_before": {"robust_cost": self.cost_before, "rms_rel": self.rms_before},
                "fit_after": {"robust_cost": self.cost_after, "rms_rel": self.rms_after},
                "converged": self.converged, "replayed": self.replayed, "reason": self.reason,
                "refused_steps": self.refused, "warnings": self.warnings,
                "std": dict(self.std), "interval95": {k: list(v) for k, v in self.interval95.items()},
                "steps": [s.__dict__ for s in self.steps]}


def _fem_residuals(fit: PhysicsFit, theta, obs, gripper, model, simulator, force_n):
    """Relative residuals of the FEM readings of θ (per observation) and their cavity."""
    cav = fit.spec.cavity(theta)
    groups = sorted({o.location.group.name for o in obs})
    sim = simulator.depths(cav, gripper.name, groups, force_n, model.e_mpa)
    r = []
    for o in obs:
        dp, dm, _ = sim[o.location.group.name]
        d = dp if o.location.sign > 0 else dm
        reading = float(model.measured_depth(d, force_n))
        r.append((reading - o.depth_mm) / o.depth_mm)
    return np.array(r), cav


def correct_physics(fit: PhysicsFit, obs, gripper: Gripper, table: SurrogateTable, model: MeasurementModel,
                    simulator: ResponseSimulator, settings: PhysicsSettings | None = None, force_n: float = F_MAX,
                    max_iterations: int = 4) -> PhysicsCorrection:
    """Damped Gauss–Newton on θ: FEM residuals, surrogate Jacobian, Huber weights."""
    settings = settings or PhysicsSettings()
    warnings = [] if model.calibrated else [
        "the measurement model is not calibrated: this correction rests on E = 0.25 MPa and no offset "
        "(run `python -m labcore calibrate model DATA`)"]
    delta = settings.huber_scale
    if fit.degenerate:  # caught in stage 2: a vanishing dimension has no FEM replay (walls meet)
        return estimate_kept(fit, warnings, f"the stage-2 {fit.family} fit is degenerate "
                                             f"({cavity_label(fit.cavity, 2)}): "
                                             "not replayed in FEM; the estimate is kept")
    theta = np.asarray(fit.theta, float)
    try:
        r0, cav0 = _fem_residuals(fit, theta, obs, gripper, model, simulator, force_n)
    except ValueError as e:  # the simulator's word for a grasp it could not solve
        return estimate_kept(fit, warnings, f"the FEM could not replay the stage-2 estimate "
                                             f"{cavity_label(fit.cavity)} ({e}): "
                                             "the estimate is kept")
    cost0 = float(huber_rho(r0, delta).sum())
    out = PhysicsCorrection(fit.family, fit.cavity, cav0, "estimate", cost0, cost0, _rms(r0), _rms(r0),
                            warnings=warnings, **_stage2_intervals(fit))
    if fit.q == 0:
        out.converged, out.reason = True, "no cavity: nothing to correct"
        return out
    jac_fn = surrogate_jacobian(fit.spec, obs, table, model, [force_n] * len(obs))
    lo, hi = np.asarray(fit.spec.lo), np.asarray(fit.spec.hi)
    best_theta, best_r, best_cost, lam = theta, r0, cost0, 1e-2
    for _ in range(max_iterations):
        if _rms(best_r) <= model.jaw_rel_sigma():  # within the noise the model states per jaw
            out.converged = True
            break
        J = jac_fn(best_theta)
        w = huber_weights(best_r, delta)
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * best_r)
        step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
        trial = np.clip(best_theta + step, lo, hi)
        r1, cav1, why_refused = _trial_residuals(fit, trial, obs, gripper, model, simulator, force_n, settings)
        if why_refused:  # a step the FEM cannot replay is refused and damped, not fatal
            step_to = cavity_label(fit.spec.cavity(trial), 2)
            out.warnings.append(f"a Gauss–Newton step to {step_to} was refused: {why_refused}")
            out.refused += 1
            lam *= 10
            continue
        cost1 = float(huber_rho(r1, delta).sum())
        accepted = cost1 < best_cost
        out.steps.append(CorrectionStepRecord([float(v) for v in trial], str(cav1), cost1, _rms(r1), accepted, lam))
        if accepted:
            best_theta, best_r, best_cost, lam = trial, r1, cost1, lam / 3
            if np.max(np.abs(step)) < 0.05:  # mm: below what the depths resolve
                out.converged = True
                break
        else:
            lam *= 10
    out.cost_after, out.rms_after = best_cost, _rms(best_r)
    if best_cost < cost0:
        out.cavity, out.kept = fit.spec.cavity(best_theta), "corrected"
        out.theta = tuple(float(v) for v in best_theta)
        out.std, out.interval95, *_ = dimension_intervals(fit.spec, best_theta, best_r, huber_weights(best_r, delta),
                                                         jac_fn(best_theta), len(obs), model, model.jaw_rel_sigma())
        out.reason = f"it lowers the FEM misfit from {100 * out.rms_before:.1f} % to {100 * out.rms_after:.1f} %"
    elif out.steps:
        out.warnings.append("no Gauss–Newton step lowered the FEM misfit: the stage-2 estimate is kept")
        out.reason = "no Gauss–Newton step lowered the FEM misfit"
    elif out.converged:
        out.reason = (f"its FEM misfit ({100 * out.rms_before:.1f} %) is already within the stated jaw noise "
                      f"({100 * model.jaw_rel_sigma():.1f} %): no step taken")
    else:
        out.reason = "every Gauss–Newton step was refused (see the warnings)"
    return out


def estimate_kept(fit: PhysicsFit, warnings: list[str], why: str) -> PhysicsCorrection:
    """No correction: the stage-2 estimate, its surrogate fit as before and after (not an FEM one)."""
    r = np.array(list(fit.residuals.values()), float)
    return PhysicsCorrection(fit.family, fit.cavity, fit.cavity, "estimate", fit.robust_cost, fit.robust_cost,
                             _rms(r), _rms(r), warnings=[*warnings, why], replayed=False,
                             reason="the estimate has no FEM replay (see the warnings)", **_stage2_intervals(fit))


def _stage2_intervals(fit: PhysicsFit) -> dict:
    """The stage-2 fit's parameters, std and intervals: what a kept estimate carries."""
    return {"theta": tuple(float(v) for v in fit.theta), "std": dict(fit.std), "interval95": dict(fit.interval95)}


def _trial_residuals(fit: PhysicsFit, theta, obs, gripper, model, simulator, force_n, settings: PhysicsSettings):
    """(FEM residuals, cavity, "") of a trial θ, or (None, None, why it has none): a size at
    the degenerate bound (its walls would meet, as stage 2 flags) or a grasp the FEM could
    not solve (the simulator raises ValueError, e.g. fewer than two solved rungs)."""
    if fit.spec.degenerate(theta, settings.degenerate_mm):
        return None, None, f"a size ≤ {settings.degenerate_mm:g} mm is degenerate (no FEM replay)"
    try:
        return *_fem_residuals(fit, theta, obs, gripper, model, simulator, force_n), ""
    except ValueError as e:
        return None, None, f"the FEM could not replay it ({e})"


def _rms(r) -> float:
    r = np.asarray(r, float)
    return float(math.sqrt(np.mean(r**2))) if r.size else 0.0
