"""The workflow every front end runs: stage 2 on a measurement table, stage 1's selection,
stage 2 → 3 with a simulator in the loop, and the result records (one JSON schema, written
here only). The CLI, the marimo apps and the robot's probe routine all call this module;
none of it prints. Progress and per-step news go to callbacks.

    from labcore.data import load_measurements, load_samples
    from labcore.session import estimate_samples, correct_samples
    estimates = estimate_samples(load_measurements(None), load_samples(None))
    corrections = correct_samples(estimates, simulator)      # any labcore.correction.Simulator

Errors: ``InputError`` (labcore.errors) for bad input, naming the sample, gripper or
location; a failed correction of one sample does not stop the others: it is returned with
its error (``SampleCorrection.error``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from sim.baseline import MAX_SQUEEZE_MM, BaselineResult, baseline_hypotheses, build_baseline_table
from sim.batch import Progress
from sim.fem import Material

from .correction import (BatchSimulator, CorrectionResult, CorrectionSettings, CorrectionStep, Simulator, correct,
                         replay, replay_loads)
from .data import (check_force_at_f_max, depths_by_location, depths_by_sample, load_measurements, load_samples,
                   median_depths)
from .cavity_syntax import cavity_label
from .errors import InputError
from .outputs import check_output_path, write_json  # noqa: F401  (the commands' names for them)
from .estimation import (EstimationResult, EstimationSettings, Observation, analytic_baseline, estimate_many,
                         make_observations)
from .cavities import PAPER_FAMILIES
from .geometry import Cavity, NoCavity
from .locations import GRIPPERS, Gripper, Location, as_gripper
from .metrics import compare
from .physics_estimation import PHYSICS_FAMILIES, PhysicsSettings
from .physics_session import (BUILTIN, DEFAULT_MODEL, ESTIMATE_CHUNK, MODELS, ModelChoice, PhysicsEstimate, PhysicsSampleCorrection,
                              choose_model, correct_physics_samples, estimate_physics_samples, load_model_calibration)
from .selection import SelectionResult, select_minimal_set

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
    model_reason: str = ""  # why the influence model was used (``physics_session.choose_model``)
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


@dataclass(frozen=True)
class CorrectionEvent:
    """What ``correct_samples`` reports as it goes: ``kind`` is 'start' (a sample begins),
    'step' (one correction step done: ``step``) or 'failed' (``error``)."""

    kind: str
    estimate: SampleEstimate
    step: CorrectionStep | None = None
    error: str | None = None


# -- inputs ------------------------------------------------------------------------------------
def load_inputs(data: str | Path | None, samples_path: str | Path | None = None):
    """Measurements (validated) and sample info; the built-in example when ``data`` is None
    (its reference samples come with it)."""
    df = load_measurements(data)
    check_force_at_f_max(df)  # the method compares depths reached at F_MAX
    samples = load_samples(samples_path) if (samples_path or data is None) else {}
    return df, samples


def mass_note(estimates: list["SampleEstimate"], settings: EstimationSettings, data_given: bool,
              samples_given: bool) -> str | None:
    """One line saying for which samples the weighed mass was *not* used, and why (None when
    it was used for all): the mass changes the answer (M_cube is a sphere without it)."""
    unused = [e.sample for e in estimates if e.result.mass_volume_mm3 is None]
    if not unused:
        return None
    if not settings.use_mass:
        why = "--no-mass"
    elif data_given and not samples_given:
        why = "no sample table: give --samples (masses come with the built-in example only when DATA is omitted)"
    else:
        why = "no mass for them in the sample table"
    names = ", ".join(dict.fromkeys(unused))
    return f"note: masses not used for {len(set(unused))} of {len({e.sample for e in estimates})} sample(s) ({names}): {why}"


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


# -- stage 2 -----------------------------------------------------------------------------------
def estimate_samples(measurements: pd.DataFrame, samples: dict | None = None,
                     settings: EstimationSettings | None = None, baseline_sample: str | None = None,
                     progress: Progress | None = None, *, model: str = DEFAULT_MODEL, calibration=BUILTIN,
                     surrogate: str | None = None,
                     physics_settings: PhysicsSettings | None = None) -> list[SampleEstimate] | list[PhysicsEstimate]:
    """Stage 2 for every (sample, gripper) of ``measurements`` (a validated table), in table
    order. ``samples`` (sample → SampleInfo) adds masses and true cavities; ``baseline_sample``
    names a measured homogeneous sample to use as the baseline (it is not estimated).

    ``model``: 'auto' (default: ``choose_model`` picks one of the two below for the data, and
    every estimate's ``model_reason`` says which and why), 'influence' (the paper's
    ρ̂ = 1 + ψ·exp(−d/λ_b), with ``settings``) or 'physics' (the calibrated FEM surrogate,
    ``labcore.physics_session``: ``calibration`` is a ``Calibration``, a calibration file,
    ``BUILTIN`` (the shipped G20 calibration) or None (the nominal model); ``surrogate`` a
    table file (default: the built-in table of the gripper); ``physics_settings`` its
    settings). The physics model returns ``PhysicsEstimate``s."""
    choice = resolve_model(model, measurements, settings, baseline_sample, calibration, surrogate)
    if choice.model == "physics":
        if baseline_sample is not None:
            raise InputError("--baseline-sample is not used by the physics model (its measurement model replaces "
                             "the baseline ratio): drop it or use --model influence")
        if choice.calibration is not None:  # auto read it already
            calibration = choice.calibration
        elif isinstance(calibration, (str, Path)):
            calibration = load_model_calibration(None if calibration == BUILTIN else str(calibration))
        if physics_settings is None and settings is not None:
            physics_settings = PhysicsSettings(families=settings.families)
        out = estimate_physics_samples(measurements, samples or {}, calibration, surrogate, physics_settings, progress)
    else:
        out = _estimate_influence(measurements, samples, settings, baseline_sample, progress)
    for e in out:
        e.model_reason = choice.reason
    return out


def resolve_model(model: str, measurements: pd.DataFrame, settings: EstimationSettings | None = None,
                  baseline_sample: str | None = None, calibration=BUILTIN, surrogate: str | None = None,
                  influence_only: tuple[str, ...] = (), coverage=None) -> ModelChoice:
    """Which stage-2 model ``estimate_samples`` uses for these inputs, and why (``--model auto``
    keeps the influence model when an option only it honours is given: ``baseline_sample``, a
    non-default footprint or a family without a surrogate in ``settings``, or any option
    named in ``influence_only``). ``coverage``: ``physics_session.surrogate_coverage`` of the
    inputs when the caller has it already."""
    if model != "auto":
        return choose_model(model, measurements, None)
    if isinstance(calibration, (str, Path)):
        calibration = load_model_calibration(None if calibration == BUILTIN else str(calibration))
    return choose_model("auto", measurements, calibration, surrogate,
                        influence_only_options(settings, baseline_sample, influence_only), coverage)


def influence_only_options(settings: EstimationSettings | None = None, baseline_sample: str | None = None,
                           influence_only: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The options given that only the influence model honours (``--model auto`` then keeps it)."""
    out = list(influence_only)
    if baseline_sample is not None:
        out.append("--baseline-sample")
    if settings is not None:
        if settings.footprint != EstimationSettings.footprint:
            out.append("--footprint")
        extra = [f for f in settings.families if f not in PHYSICS_FAMILIES]
        if extra:
            out.append(f"--families {','.join(extra)} (no surrogate)")
    return tuple(out)


def _estimate_influence(measurements: pd.DataFrame, samples: dict | None, settings: EstimationSettings | None,
                        baseline_sample: str | None, progress: Progress | None) -> list[SampleEstimate]:
    """Stage 2 with the influence model (the paper's)."""
    settings = settings or EstimationSettings()
    samples = samples or {}
    if baseline_sample is not None and baseline_sample not in set(measurements["sample"].unique()):
        raise InputError(f"--baseline-sample {baseline_sample!r} is not a sample of the data")
    medians = median_depths(measurements)
    by_key = depths_by_sample(medians)
    keys = [k for k in by_key if k[0] != baseline_sample]
    out = []
    # in chunks of samples, each fitted in one batch of the solver (estimate_many: the same
    # fits, for a fraction of the per-sample overhead), so the progress still moves
    for start in range(0, len(keys), ESTIMATE_CHUNK):
        chunk, cases = keys[start:start + ESTIMATE_CHUNK], []
        for sample, gripper_name in chunk:
            depths = by_key[(sample, gripper_name)]
            base = baseline_for(medians, sample, gripper_name, baseline_sample, list(depths))
            info = samples.get(sample)
            cases.append((make_observations(depths, base), GRIPPERS[gripper_name], settings,
                          info.mass_g if info else None))
        for (sample, gripper_name), case, res in zip(chunk, cases, estimate_many(cases)):
            info = samples.get(sample)
            out.append(SampleEstimate(sample, gripper_name, res, case[3], info.cavity if info else None))
            if progress is not None:
                progress(len(out), len(keys), f"{sample}/{gripper_name}")
    return out


# -- stage 1 -----------------------------------------------------------------------------------
@dataclass
class SelectionRun:
    """Stage 1: the FEM baseline table and the selection made from it."""

    selection: SelectionResult
    baseline: BaselineResult
    measurement_model: object | None = None  # the calibrated model the table is on (None: nominal FEM)
    notes: list[str] = field(default_factory=list)  # on the model (a calibration's variant without air)

    def to_dict(self) -> dict:
        payload = self.selection.to_dict()
        payload["baseline"] = self.baseline.summary()
        payload["baseline"]["solves"] = self.baseline.solves
        payload["measurement_model"] = self.measurement_model.to_dict() if self.measurement_model else None
        payload["notes"] = self.notes
        return payload


def select_set(gripper: Gripper | str, mesh_settings=None, material=None, *, cache=True, scheduler=None,
               workers: int | None = None, max_squeeze_mm: float | None = MAX_SQUEEZE_MM,
               identifiability: bool = True, top: int = 10, families=PAPER_FAMILIES,
               progress: Progress | None = None, calibration=None, groups=None) -> SelectionRun:
    """Stage 1: build the FEM baseline table of ``families`` (batched, cached) and pick the
    minimal informative set. Raises ``RuntimeError`` when grasps of the table fail.

    ``calibration`` (a ``Calibration``, a calibration file or ``BUILTIN``): the table on the
    calibrated measurement model of the gripper (``labcore.calibrated_baseline``: readings with
    the fitted E and δ₀, from force–squeeze curves); None: the nominal FEM (E of ``material``,
    no offset). ``groups`` limits the candidate grasps (default all 27)."""
    g = as_gripper(gripper)
    notes: list[str] = []
    if calibration is not None:
        if material is not None and (material.sealed_air or material.E != Material().E):
            raise InputError("--E and --sealed-air do not apply with a calibration: its E, offset and air are used")
        if isinstance(calibration, (str, Path)):
            calibration = load_model_calibration(None if calibration == BUILTIN else str(calibration))
        try:
            model, air_note = calibration.model_without_air(g.name)
        except KeyError as exc:
            raise InputError(str(exc).strip("'\"")) from None
        notes = [air_note] if air_note else []
        from .calibrated_baseline import calibrated_baseline_table  # lazy: scipy.optimize, FEM curves

        base = calibrated_baseline_table(g, model, mesh_settings, families=families, groups=groups, cache=cache,
                                         scheduler=scheduler, workers=workers, progress=progress,
                                         max_squeeze_mm=max_squeeze_mm)
    else:
        base = build_baseline_table(g, mesh_settings, material, cache=cache, scheduler=scheduler, workers=workers,
                                    progress=progress, max_squeeze_mm=max_squeeze_mm,
                                    hypotheses=baseline_hypotheses(families), groups=groups)
    sel = select_minimal_set(base.table, g, identifiability=identifiability, h_flat_mm=base.h_flat_mm, top=top)
    return SelectionRun(sel, base, model if calibration is not None else None, notes)


# -- stage 3 -----------------------------------------------------------------------------------
def replay_requests(cavity: Cavity, obs: list[Observation], gripper: Gripper) -> list[Request]:
    """The grasps ``labcore.correction.replay`` will ask for (to solve them in parallel first);
    none when a grasp lacks a jaw (``replay`` then says so)."""
    try:
        loads = replay_loads(obs)
    except ValueError:
        return []
    return [req for group, squeeze, base in loads
            for req in ((cavity, gripper, group, "squeeze", squeeze), (NoCavity(), gripper, group, "squeeze", base))]


def correct_samples(estimates: list[SampleEstimate], simulator: Simulator, *, iterations: int = 1,
                    settings: CorrectionSettings | None = None,
                    on_step: Callable[[CorrectionEvent], None] | None = None,
                    progress: Progress | None = None, model: str = "auto",
                    surrogate: str | None = None,
                    keep_better: bool = True) -> list[SampleCorrection] | list[PhysicsSampleCorrection]:
    """Stage 3 on every estimate (cavity-free ones pass through unchanged), with the model the
    estimates were made with (``model='auto'``) or the one named.

    ``model='physics'`` (estimates from ``estimate_samples(model='physics')``, a simulator such
    as ``sim.response.FemResponseSimulator``): Gauss–Newton on θ with FEM residuals, up to
    ``iterations`` steps (4 when left at 1: it stops once the FEM matches within noise); the
    better fit of before/after is kept and says so.

    A simulator that can batch (``prefetch``, as ``sim.FemSimulator``) gets every sample's
    first-step grasps at once, then each next step's grasps as soon as the step before is
    done; ``progress(done, total, label)`` follows the first batch. ``on_step`` receives a
    ``CorrectionEvent`` per sample start, step and failure.

    The influence model's correction replays the corrected cavity once more and reports the
    fit of the data before and after (``SampleCorrection.fit``); with ``keep_better`` (default)
    a correction that fits worse is not kept: the stage-2 estimate is, and the record says so.
    ``keep_better=False`` is the paper's (the corrected cavity, always)."""
    if iterations < 1:
        raise InputError(f"--iterations must be ≥ 1, got {iterations}")
    if model not in MODELS:
        raise InputError(f"--model: unknown model {model!r} (known: {', '.join(MODELS)})")
    if model == "auto":
        model = "physics" if estimates and all(isinstance(e, PhysicsEstimate) for e in estimates) else "influence"
    if model == "influence" and any(isinstance(e, PhysicsEstimate) for e in estimates):
        raise InputError("correct_samples(model='influence') needs influence estimates "
                         "(estimate_samples(model='influence'))")
    if model == "physics":
        wrong = [e.sample for e in estimates if not isinstance(e, PhysicsEstimate)]
        if wrong:
            raise InputError(f"correct_samples(model='physics') needs physics estimates; {', '.join(wrong)} are not")
        notify = on_step or (lambda event: None)
        steps = iterations if iterations > 1 else 4
        return correct_physics_samples(estimates, simulator, table_path=surrogate, max_iterations=steps,
                                       on_step=lambda e: notify(CorrectionEvent("start", e)))
    batching = isinstance(simulator, BatchSimulator)
    if batching:
        first = [r for e in estimates if e.result.best.family != "none"
                 for r in replay_requests(e.result.best.cavity, e.result.observations, GRIPPERS[e.gripper])]
        simulator.prefetch(first, progress=progress)
    return [_correct_one(e, simulator, iterations, settings, on_step, batching, keep_better) for e in estimates]


def _correct_one(e: SampleEstimate, simulator: Simulator, iterations: int, settings, on_step,
                 batching: bool, keep_better: bool = True) -> SampleCorrection:
    gripper = GRIPPERS[e.gripper]
    notify = on_step or (lambda event: None)

    def after_step(step: CorrectionStep, more: bool) -> None:
        notify(CorrectionEvent("step", e, step=step))
        if more and batching:  # the next step's replays, in parallel
            simulator.prefetch(replay_requests(step.cavity_after, e.result.observations, gripper))

    t0 = time.perf_counter()
    notify(CorrectionEvent("start", e))
    fit = None
    try:
        res = correct(e.result.best.cavity, e.result.observations, gripper, simulator, settings,
                      iterations=iterations, progress=after_step)
        if res.steps:
            fit = _fit_check(res, e.result.observations, gripper, simulator, batching, keep_better)
        error = None
    except (RuntimeError, ValueError) as exc:  # sim.ConvergenceError is a RuntimeError
        res, error = None, f"{type(exc).__name__}: {exc}"
        notify(CorrectionEvent("failed", e, error=error))
    return SampleCorrection(e, res, error, time.perf_counter() - t0, fit)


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


# -- result records: the one JSON schema ----------------------------------------------------------
def result_record(sample: str, gripper: str, cavity: Cavity, fit, extra: dict | None = None) -> dict:
    """One entry of the results JSON (the form shared by ``estimate`` and ``correct``)."""
    rec = {
        "sample": sample,
        "gripper": gripper,
        "family": cavity.family,
        "cavity": str(cavity),
        "params": {n: float(v) for n, v in zip(cavity.PARAMS, cavity.params())},
        "dimensions_mm": cavity.dimensions_mm(),
        "bic": fit.bic if fit is not None else None,
        "huber_weights": fit.huber_weights if fit is not None else {},
    }
    if extra:
        rec.update(extra)
    return rec


def estimate_record(e: SampleEstimate) -> dict:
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
        extra["metrics"] = compare(best.cavity, e.truth)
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


def correction_record(c: SampleCorrection) -> dict:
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
        extra["metrics"] = compare(c.cavity, e.truth)
        extra["metrics_stage2"] = compare(best.cavity, e.truth)
    return result_record(e.sample, e.gripper, c.cavity, best, extra)


def model_fields(estimates) -> dict:
    """``model_used`` and ``model_reason`` of a results file (one model per run)."""
    first = estimates[0] if estimates else None
    return {"model_used": first.model if first else None, "model_reason": first.model_reason if first else ""}


def estimate_payload(estimates: list[SampleEstimate], settings: EstimationSettings) -> dict:
    """The results file of ``estimate`` (influence model)."""
    return {"command": "estimate", **model_fields(estimates), "settings": settings.to_dict(),
            "results": [estimate_record(e) for e in estimates]}


def correct_payload(corrections: list[SampleCorrection], settings: EstimationSettings, iterations: int,
                    fem: dict | None, seconds: float) -> dict:
    """The results file of ``correct``; ``fem``: the simulator's settings and statistics."""
    return {"command": "correct", **model_fields([c.estimate for c in corrections]), "settings": settings.to_dict(),
            "iterations": iterations, "fem": fem, "seconds": seconds,
            "results": [correction_record(c) for c in corrections]}
