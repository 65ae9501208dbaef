"""The paper's influence model (method.md §5–6) as a registered model (``labcore.models``):
stage 2 fits ρ̂ = 1 + ψ·exp(−d/λ_b) to the depth ratios of a sample and its baseline
(``labcore.stages.estimation``), stage 3 scales the cavity per axis until the FEM's forces match the
references (``labcore.stages.correction``); the records are its JSON entries.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import pandas as pd

from sim.fem import Material

from ..core.cavity_syntax import cavity_label
from ..stages.correction import (BatchSimulator, CorrectionResult, CorrectionStep, Simulator, correct, replay,
                                 replay_loads)
from ..core.data import depths_by_location, depths_by_sample, median_depths
from ..core.errors import InputError
from ..stages.estimation import (EstimationResult, EstimationSettings, Observation, analytic_baseline, estimate_many,
                                 make_observations)
from ..core.geometry import Cavity, NoCavity
from ..core.locations import GRIPPERS, Gripper, Location
from ..core.metrics import compare
from .base import (CorrectionEvent, CorrectionOptions, EstimateRequest, Model, ModelChoice, estimate_in_chunks,
                   result_record, weighing_note)

#: A grasp request of ``FemSimulator.prefetch``: (cavity, gripper, group, 'squeeze'|'force', value).
Request = tuple


@dataclass
class SampleEstimate:
    """Stage 2 on one (sample, gripper) of a measurement table."""

    sample: str
    gripper: str
    result: EstimationResult
    mass_g: float | None
    truth: Cavity | None
    model_reason: str = ""  # why the influence model was used (``labcore.models.choice``)
    model = "influence"


@dataclass(frozen=True)
class FitCheck:
    """How well the simulator reproduces the measured grasps before and after stage 3: the RMS
    over the grasps of ln(F_sim / F_ref) (0 = every replayed force matches), and which result
    was kept ('corrected' or 'estimate')."""

    before: float
    after: float | None  # None: the FEM could not replay the corrected cavity (``note`` says why)
    kept: str
    note: str = ""


@dataclass
class SampleCorrection:
    """Stage 3 on one estimate: the correction, or the error that stopped it."""

    estimate: SampleEstimate
    result: CorrectionResult | None
    error: str | None
    seconds: float
    fit: FitCheck | None = None

    @property
    def cavity(self) -> Cavity:
        """The kept cavity: the corrected one, unless the correction fitted the data worse
        (``fit.kept``) or failed; then the stage-2 estimate."""
        if self.result is None or (self.fit is not None and self.fit.kept == "estimate"):
            return self.estimate.result.best.cavity
        return self.result.cavity

    def outcome(self) -> tuple[str, str] | None:
        """(level 'INFO' | 'WARN', sentence) on the fit before and after and what was kept, for
        the CLI and the recording; None when there was no fit (nothing to correct, or a failure:
        ``error``)."""
        if self.fit is None:
            return None
        if self.fit.after is None:
            return "WARN", self.fit.note
        return "INFO", (f"fit of the data on the FEM (RMS of ln F_FEM/F_ref) {self.fit.before:.3f} before, "
                        f"{self.fit.after:.3f} after: kept the {self.fit.kept}")


def mass_note(estimates: list["SampleEstimate"], settings: EstimationSettings, data_given: bool,
              samples_given: bool) -> str | None:
    """The weighing's line (``base.weighing_note``): the mass changes the answer (M_cube is a
    sphere without it). Without DATA the built-in example brings its sample table."""
    return weighing_note(estimates, [e.result.mass_volume_mm3 is not None for e in estimates], not settings.use_mass,
                         samples_given or not data_given)


def baseline_for(medians: pd.DataFrame, sample: str, gripper_name: str, baseline_sample: str | None,
                 locations: list[Location]) -> dict[Location, float]:
    """Homogeneous depths per location: a measured calibration sample when given, else h_flat
    (face centres only)."""
    gripper = GRIPPERS[gripper_name]
    if baseline_sample is None:
        try:
            return analytic_baseline(locations, gripper)
        except ValueError as exc:
            raise InputError(f"{sample}/{gripper_name}: {exc}") from None
    base = depths_by_location(medians, baseline_sample, gripper_name)
    if not base:
        raise InputError(f"baseline sample {baseline_sample!r} has no readings with gripper {gripper_name}")
    missing = [loc.name for loc in locations if loc not in base]
    if missing:
        raise InputError(f"baseline sample {baseline_sample!r} lacks {', '.join(missing)} for {sample}/{gripper_name}")
    return base


def estimate_influence(measurements: pd.DataFrame, samples: dict | None, settings: EstimationSettings | None,
                       baseline_sample: str | None, progress=None) -> list[SampleEstimate]:
    """Stage 2 with the influence model (the paper's) on every (sample, gripper) but the baseline."""
    settings = settings or EstimationSettings()
    samples = samples or {}
    if baseline_sample is not None and baseline_sample not in set(measurements["sample"].unique()):
        raise InputError(f"--baseline-sample {baseline_sample!r} is not a sample of the data")
    medians = median_depths(measurements)
    by_key = depths_by_sample(medians)

    def fit_chunk(chunk):
        cases = []
        for sample, gripper_name in chunk:
            depths = by_key[(sample, gripper_name)]
            base = baseline_for(medians, sample, gripper_name, baseline_sample, list(depths))
            info = samples.get(sample)
            cases.append((make_observations(depths, base), GRIPPERS[gripper_name], settings,
                          info.mass_g if info else None))
        for (sample, gripper_name), case, res in zip(chunk, cases, estimate_many(cases)):
            info = samples.get(sample)
            yield SampleEstimate(sample, gripper_name, res, case[3], info.cavity if info else None)

    return estimate_in_chunks([k for k in by_key if k[0] != baseline_sample], fit_chunk, progress)


def replay_requests(cavity: Cavity, obs: list[Observation], gripper: Gripper) -> list[Request]:
    """The grasps ``labcore.stages.correction.replay`` will ask for (to solve them in parallel first);
    none when a grasp lacks a jaw (``replay`` then says so)."""
    try:
        loads = replay_loads(obs)
    except ValueError:
        return []
    return [req for group, squeeze, base in loads
            for req in ((cavity, gripper, group, "squeeze", squeeze), (NoCavity(), gripper, group, "squeeze", base))]


def correct_estimate(e: SampleEstimate, simulator: Simulator, iterations: int, options: CorrectionOptions,
                     batching: bool) -> SampleCorrection:
    """Stage 3 on one estimate: the scale correction of ``labcore.stages.correction``, then the fit of
    the data before and after (``_fit_check``). Raises what the simulator raises."""
    gripper = GRIPPERS[e.gripper]

    def after_step(step: CorrectionStep, more: bool) -> None:
        options.on_event(CorrectionEvent("step", e, step=step))
        if more and batching:  # the next step's replays, in parallel
            simulator.prefetch(replay_requests(step.cavity_after, e.result.observations, gripper))

    t0 = time.perf_counter()
    res = correct(e.result.best.cavity, e.result.observations, gripper, simulator, options.settings,
                  iterations=iterations, progress=after_step)
    fit = _fit_check(res, e.result.observations, gripper, simulator, batching, options.keep_better) if res.steps else None
    return SampleCorrection(e, res, None, time.perf_counter() - t0, fit)


def _log_rms(replays) -> float:
    x = [math.log(r.ratio) for r in replays]
    return math.sqrt(sum(v * v for v in x) / len(x)) if x else 0.0


def _fit_check(res: CorrectionResult, obs, gripper: Gripper, simulator: Simulator, batching: bool,
               keep_better: bool) -> FitCheck:
    """The fit before (the first step's replays: the estimate's) and after (one more replay,
    of the corrected cavity); the corrected cavity is kept unless it fits worse and
    ``keep_better`` (False: the paper's, which always keeps it)."""
    before = _log_rms(res.steps[0].replays)
    try:
        if batching:
            simulator.prefetch(replay_requests(res.cavity, obs, gripper))
        replays = replay(res.cavity, obs, gripper, simulator)
    except (RuntimeError, ValueError) as exc:  # sim.ConvergenceError is a RuntimeError
        # the step went where the FEM has no answer (walls that meet): its fit is unknown, so
        # it cannot be shown to fit better; the paper's rule keeps it all the same
        kept = "estimate" if keep_better else "corrected, unverified (--always-correct)"
        return FitCheck(before, None, "estimate" if keep_better else "corrected",
                        f"the FEM could not replay the corrected cavity {cavity_label(res.cavity)} ({exc}): "
                        f"its fit is unknown; kept the {kept}")
    after = _log_rms(replays.values())
    return FitCheck(before, after, "estimate" if keep_better and after > before else "corrected")


def orientation_tie_note(res: EstimationResult) -> str | None:
    """The influence model's pyramid whose orientations tie in BIC: each with its BIC, and
    which one is shown (None when there is no tie)."""
    if not (res.orientation_tie and res.best.family == "pyramid"):
        return None
    bics = ", ".join(f"{o} (BIC {res.pyramid_fits[o].bic:.2f})" for o in res.orientation_tie)
    return (f"the pyramid's orientation is not determined: {bics} lie within ΔBIC "
            f"{EstimationSettings.orientation_tie_bic:g} (the centred depths cannot tell them apart); the table "
            f"shows the lowest BIC, apex {res.best.cavity.orientation} (README: stage 2)")


def uncalibrated_influence_warning(material: Material) -> str:
    """The influence model's stage 3 replays the grasps on the nominal FEM (no measurement
    model): what its result rests on (issue 11), for every front end to show."""
    return (f"this correction rests on an uncalibrated model: the FEM at E = {material.E:g} MPa"
            f"{' with sealed air' if material.sealed_air else ''} and no measurement offset δ₀ (the influence "
            "model's stage 3); `--model physics` corrects on the calibrated measurement model")


def estimate_record(e: SampleEstimate, meshes: bool = True) -> dict:
    """One result of the JSON; ``meshes=False``: without the metrics made on meshes
    (``labcore.core.metrics.compare``), for a table that shows none."""
    best = e.result.best
    extra = {
        "bic_by_family": e.result.bic_by_family(),
        "fits": {f: fit.summary() for f, fit in e.result.fits.items()},
        "pyramid_orientations": {k: v.bic for k, v in e.result.pyramid_fits.items()},
        "orientation_tie": e.result.orientation_tie,
        "energy_history": best.energy_history,
        "ratios": {o.location.name: o.ratio for o in e.result.observations},
        "mass_g": e.mass_g,
        "mass_used": e.result.mass_volume_mm3 is not None,  # False: no mass, or --no-mass
        "mass_volume_mm3": e.result.mass_volume_mm3,
        "model": "influence", "model_reason": e.model_reason,
    }
    if e.truth is not None:
        extra["truth"] = str(e.truth)
        extra["metrics"] = compare(best.cavity, e.truth, meshes)
    return result_record(e.sample, e.gripper, best.cavity, best, extra)


def step_record(step: CorrectionStep) -> dict:
    return {
        "cavity_before": str(step.cavity_before), "cavity_after": str(step.cavity_after),
        "dimensions_after_mm": step.cavity_after.dimensions_mm(),
        "scales": step.scales, "eta": step.eta, "pinned_axes": step.pinned, "redistributed": step.redistributed,
        "force_ratios": {r.group: r.ratio for r in step.replays},
        "replays": [{"group": r.group, "squeeze_mm": r.squeeze_mm, "force_n": r.force_n,
                     "baseline_squeeze_mm": r.baseline_squeeze_mm, "reference_force_n": r.reference_force_n,
                     "ratio": r.ratio} for r in step.replays],
        "irls_weights": step.weights,
    }


def correction_record(c: SampleCorrection, meshes: bool = True) -> dict:
    """One result of the JSON; ``meshes``: as ``estimate_record``."""
    e, res = c.estimate, c.result
    best = e.result.best
    detail = {
        "estimate": str(best.cavity), "estimate_dimensions_mm": best.cavity.dimensions_mm(),
        "iterations": len(res.steps) if res else 0,
        "steps": [step_record(s) for s in res.steps] if res else [],
        "error": c.error, "seconds": c.seconds,
        # the fit of the data on the simulator (RMS of ln F_sim/F_ref over the grasps), and the result kept
        "fit_before": c.fit.before if c.fit else None, "fit_after": c.fit.after if c.fit else None,
        "kept": c.fit.kept if c.fit else "estimate",  # no fit: nothing to correct, or the correction failed
        "fit_note": c.fit.note if c.fit else "",
    }
    if res is not None and res.steps:
        last = res.steps[-1]
        detail.update(scales=last.scales, force_ratios={r.group: r.ratio for r in last.replays},
                      pinned_axes=last.pinned)
    extra = {"stage": 3, "correction": detail, "mass_g": e.mass_g,
             "mass_used": e.result.mass_volume_mm3 is not None, "model": "influence", "model_reason": e.model_reason}
    if e.truth is not None:
        extra["truth"] = str(e.truth)
        extra["metrics"] = compare(c.cavity, e.truth, meshes)
        extra["metrics_stage2"] = compare(best.cavity, e.truth, meshes)
    return result_record(e.sample, e.gripper, c.cavity, best, extra)


class InfluenceModel(Model):
    """The paper's model: ρ̂ = 1 + ψ·exp(−d/λ_b) on depth ratios to a baseline (stage 2), and
    per-axis scale steps on the FEM's forces (stage 3)."""

    name = "influence"
    summary = "the paper's ρ̂ = 1 + ψ·exp(−d/λ_b)"
    default_iterations = 1

    def offer(self, measurements, request: EstimateRequest, coverage=None) -> ModelChoice:
        return ModelChoice(self.name, "the influence model (the paper's), which runs on any readings")

    def estimate(self, measurements, samples, request: EstimateRequest, progress=None) -> list[SampleEstimate]:
        return estimate_influence(measurements, samples, request.settings, request.baseline_sample, progress)

    def prefetch(self, estimates, simulator, progress=None) -> bool:
        if not isinstance(simulator, BatchSimulator):
            return False
        first = [r for e in estimates if e.result.best.family != "none"
                 for r in replay_requests(e.result.best.cavity, e.result.observations, GRIPPERS[e.gripper])]
        simulator.prefetch(first, progress=progress)
        return True

    def correct_one(self, estimate, simulator, iterations: int, options: CorrectionOptions) -> SampleCorrection:
        return correct_estimate(estimate, simulator, iterations, options, isinstance(simulator, BatchSimulator))

    def failed(self, estimate, error: str, seconds: float) -> SampleCorrection:
        return SampleCorrection(estimate, None, error, seconds)

    def record(self, estimate) -> dict:
        return estimate_record(estimate)

    def correction_record(self, correction) -> dict:
        return correction_record(correction)

    def write_recording(self, path, estimates) -> None:
        from .. import recording  # lazy: rerun (~0.5 s), only when a recording is asked for

        recording.record_estimates(path, estimates)

    def write_correction_recording(self, path, corrections) -> None:
        from .. import recording  # lazy: rerun (~0.5 s), only when a recording is asked for

        recording.record_corrections(path, corrections)


MODEL = InfluenceModel()
