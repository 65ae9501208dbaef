"""The guided session's steps, as the apps call them: one place that wires the five steps to the library.

The apps' glue (issue 19 §3: it lives with the apps). The session folder and its files are the
library's ``labcore.workflow.session_store`` (re-exported here), which a script uses without
the apps; the bench side of the apps (calibration procedures and the probe routine on the twin
or the real bench) is ``apps/session_bench.py``, which writes into the same session folder and
log. Here:

- the session's live Rerun recording (``SessionRecording``);
- calibration: the baseline from the homogeneous sample's readings in the log
  (``calibration/baseline.json``);
- selection: ``labcore.stages.selection.select_minimal_set`` on the stage-1 FEM table shipped with the
  package (``labcore/data/stage1_G20.csv``, built by ``python -m labcore select --table``) or
  rebuilt with ``sim.baseline.build_baseline_table``;
- probing: whether the log holds every reading of the chosen grasps;
- estimation: the model the CLI's ``estimate`` would use (``--model auto``, decided by
  ``labcore.models.choice.choose_model`` with the calibration the session has: ``estimate_step``),
  or the one asked for: the physics model (``labcore.models.physics_session``: the FEM surrogate read
  through a measurement model that matches the bench, ``measurement_model_for``) or the
  influence model (``labcore.stages.estimation.estimate``, the paper's) on the medians of the log;
- correction: ``labcore.workflow.session.correct_samples``, as the CLI's ``correct``: Gauss–Newton on
  the calibrated FEM for a physics estimate (``sim.response.FemResponseSimulator``), the
  paper's stage 3 (``sim.simulator.FemSimulator``) for an influence one; both report the fit
  of the data before and after, keep the better and say so (``SessionCorrection``).

Every file of the session is written atomically and fsynced (``labcore.workflow.session.write_json``).
"""

from __future__ import annotations

import random
import uuid
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr

from labcore.recording import blueprints
from labcore import recording
from labcore.core.data import SampleInfo, depths_by_location, median_depths
from labcore.core.errors import InputError
from labcore.stages.estimation import (DENSITY_G_PER_MM3, FAMILY_ORDER, EstimationResult, EstimationSettings,
                                       estimate, make_observations)
from labcore.core.geometry import REFERENCE_CUBES, SIDE, Cavity, parse_cavity
from labcore.core.locations import GROUPS, parse_group
from labcore.stages.measurement_model import Calibration, MeasurementModel, load_calibration
from labcore.core.metrics import compare
from labcore.stages.physics_estimation import PhysicsFit, PhysicsResult, PhysicsSettings
from labcore import models
from labcore.models import CHOICES, DEFAULT_MODEL, EstimateRequest
from labcore.models.choice import choose_model
from labcore.models.physics_session import (BUILTIN_CALIBRATION, PhysicsEstimate, builtin_calibration,
                                            dims_with_intervals, estimate_physics_samples, full_dimensions, record)
from labcore.models.physics_session import correction_record as physics_correction_record
from labcore.stages.selection import SelectionResult, select_minimal_set
from labcore.workflow.session import (SampleEstimate, correct_samples, orientation_tie_note,
                                      uncalibrated_influence_warning)
from labcore.workflow.session import correction_record as influence_correction_record
from labcore.workflow.session_store import (  # noqa: F401  (the apps' names for the store's)
    BASELINE_SAMPLE, SAMPLE, Session, WorkflowError, list_sessions, new_session, open_session)
from sim.baseline import build_baseline_table
from sim.fem import Material
from sim.mesh import MeshSettings
from sim.response import FemResponseSimulator
from sim.simulator import FemSimulator

# The calibration squeezes one grasp of each kind on the homogeneous cube: by its symmetry the
# depth depends only on the kind of location (centre, off-centre, edge).
BASELINE_GROUPS = ("X:center", "X:off:+Y", "X:edge:+Y")


def pick_hidden(choice: str = "random", seed: int | None = None) -> Cavity:
    """The cavity hidden in the simulated cube: given by name or cavity syntax (practice), or a
    reference cube's drawn at random (the solid M_full included)."""
    if choice != "random":
        return parse_cavity(choice)
    return REFERENCE_CUBES[random.Random(seed).choice(sorted(REFERENCE_CUBES))].cavity


# -- the live recording -----------------------------------------------------------------------
class SessionRecording:
    """The session's Rerun stream: written to ``session-N.rrd`` and, when a viewer is
    attached, shown live. The notebook viewer takes over the sinks of the stream it is given,
    so it gets a second stream with the same recording id; ``log`` and friends go to both."""

    def __init__(self, session: Session):
        n = 1 + len(list(session.folder.glob("session-*.rrd")))
        self.path = session.path(f"session-{n}.rrd")  # a resumed session never overwrites a file
        self.file = recording.open_recording(self.path, recording_id=f"{session.id}-{n}")
        self.streams = [self.file]
        self.send_blueprint(blueprints.session_blueprint(FAMILY_ORDER))
        recording.log_cube(self)

    def viewer_stream(self):
        import rerun as rr

        live = rr.RecordingStream(recording.APP_ID, recording_id=self.file.get_recording_id())
        self.streams.append(live)
        live.send_blueprint(blueprints.session_blueprint(FAMILY_ORDER))
        recording.log_cube(live)
        return live

    def __getattr__(self, name):  # log, set_time, reset_time, send_blueprint: to every stream
        def call(*args, **kwargs):
            for s in self.streams:
                getattr(s, name)(*args, **kwargs)
        return call

    def close(self) -> None:
        recording.close_recording(self.file)


# -- the FEM engine ----------------------------------------------------------------------------
def fem_simulator(mesh_scale: float = 1.0, sealed_air: bool = False) -> FemSimulator:
    """The FEM engine with element sizes × ``mesh_scale`` (1: the default mesh; 2–4: coarse,
    for fast trials) and, optionally, the air sealed in the cavity; cached on disk."""
    return FemSimulator(MeshSettings().scaled(mesh_scale), Material(sealed_air=sealed_air))


def probing_complete(session: Session, groups, repetitions: int) -> bool:
    done = session.log.done()
    return all((SAMPLE, session.gripper.name, loc.name, r) in done
               for g in groups for loc in parse_group(g).locations() for r in range(1, repetitions + 1))


# -- step 1: calibration ------------------------------------------------------------------------
def baseline_from_log(session: Session, repetitions: int, bench: str) -> dict:
    """The baseline from the homogeneous sample's readings in the session's log (squeezed by
    the bench's probe routine, one grasp per location kind): the median depth per location
    kind, kept in ``calibration/baseline.json``."""
    med = median_depths(session.log.readings())
    depths = depths_by_location(med, BASELINE_SAMPLE, session.gripper.name)
    if not depths:
        raise WorkflowError("no readings of the homogeneous sample in the log: squeeze it first")
    by_kind = {}
    for loc, d in depths.items():
        by_kind.setdefault(loc.group.kind, []).append(d)
    payload = {"gripper": session.gripper.name, "f_max_n": session.gripper.f_max_n, "repetitions": repetitions,
               "depth_mm_by_kind": {k: float(np.median(v)) for k, v in by_kind.items()},
               "h_flat_mm": session.gripper.h_flat(), "bench": bench}
    session.save_json("calibration/baseline.json", payload)
    return payload


def baseline_depths(session: Session, locations) -> dict:
    cal = session.load_json("calibration/baseline.json")
    if cal is None:
        raise WorkflowError("no baseline yet: run the calibration step first")
    kinds = cal["depth_mm_by_kind"]
    return {loc: kinds[loc.group.kind] for loc in locations}


def hidden_mass_g(session: Session, rng_seed: int = 0) -> float | None:
    """The weighed mass of the simulated cube: ρ (L³ − V) read on a 0.1 g scale (with its
    resolution as noise); None on the real bench (the operator enters it)."""
    if session.hidden is None:
        return None
    m = DENSITY_G_PER_MM3 * (SIDE ** 3 - session.hidden.volume())
    return round(m + 0.05 * np.random.default_rng(rng_seed).standard_normal(), 1)


# -- step 2: selection -----------------------------------------------------------------------------
def shipped_table(gripper: str = "G20") -> pd.DataFrame | None:
    """The stage-1 FEM table shipped with the package (None when there is none for ``gripper``)."""
    f = resources.files("labcore") / "data" / f"stage1_{gripper}.csv"
    return pd.read_csv(f) if f.is_file() else None


def build_table(session: Session, mesh_scale: float, kinds=("center", "off", "edge"), workers: int = 1,
                progress=None) -> pd.DataFrame:
    """The stage-1 FEM table built now (cached grasps are reused) over the grasps of ``kinds``,
    kept as ``stage1_table.csv`` in the session. ``progress(done, total, label)``."""
    groups = [g for g in GROUPS if g.kind in kinds]
    if not groups:
        raise WorkflowError("no candidate grasps: choose at least one location kind")
    try:
        base = build_baseline_table(session.gripper, MeshSettings().scaled(mesh_scale), workers=workers,
                                    progress=progress, groups=groups)
    except RuntimeError as exc:  # a grasp failed: say which, never a half table
        raise WorkflowError(f"the stage-1 table could not be built: {exc}") from None
    base.table.to_csv(session.path("stage1_table.csv"), index=False)
    return base.table


def select(session: Session, table: pd.DataFrame, rec=None, top: int = 10) -> SelectionResult:
    """Stage 1 on ``table``; the result goes to ``selection.json``."""
    sel = select_minimal_set(table, session.gripper, top=top)
    session.save_json("selection.json", sel.to_dict())
    if rec is not None:
        recording.log_selection(rec, sel, session.gripper)
    return sel


def margins_by_size(sel: SelectionResult) -> pd.DataFrame:
    rows = [{"set size (grasps)": k, "best margin": m, "set": ", ".join(sel.primary.best_set_by_size.get(k) or [])}
            for k, m in sorted(sel.best_margin_by_size.items()) if m is not None]
    return pd.DataFrame(rows)


# -- step 4: estimation -------------------------------------------------------------------------------
def observations(session: Session, groups=None):
    """The medians of the hidden sample's readings as observations (against the baseline)."""
    med = median_depths(session.log.readings())
    depths = depths_by_location(med, SAMPLE, session.gripper.name)
    if groups is not None:
        wanted = {loc for g in groups for loc in parse_group(g).locations()}
        depths = {loc: d for loc, d in depths.items() if loc in wanted}
    if not depths:
        raise WorkflowError("no readings of the sample yet: run the probing step first")
    return make_observations(depths, baseline_depths(session, list(depths)))


def run_estimate(session: Session, mass_g: float | None, rec=None, settings: EstimationSettings | None = None,
                 groups=None, model_reason: str = "--model influence was asked for") -> EstimationResult:
    """Stage 2 by the influence model on the log's medians; ``estimate.json`` (with the model
    and why it was used) and, when the truth is known, the metrics."""
    obs = observations(session, groups)
    res = estimate(obs, session.gripper, settings or EstimationSettings(), mass_g)
    best = res.best
    payload = {"model": "influence", "model_reason": model_reason,
               "family": best.family, "cavity": str(best.cavity), "dimensions_mm": best.cavity.dimensions_mm(),
               "bic_by_family": res.bic_by_family(), "fits": {f: fit.summary() for f, fit in res.fits.items()},
               "huber_weights": best.huber_weights, "ratios": {o.location.name: o.ratio for o in obs},
               "mass_g": mass_g, "orientation_tie": res.orientation_tie, "notes": influence_notes(res)}
    if session.hidden is not None:
        payload["truth"] = str(session.hidden)
        payload["metrics"] = compare(best.cavity, session.hidden)
    session.save_json("estimate.json", payload)
    if rec is not None:
        recording.log_measurements(rec, "session", obs, session.gripper)
        recording.log_estimation(rec, "session", res)
    return res


def influence_notes(res: EstimationResult) -> list[str]:
    """What the influence model's estimate cannot vouch for: a pyramid orientation the depths
    do not decide (the CLI's warning)."""
    note = orientation_tie_note(res)
    return [note] if note else []


# which model (as the CLI's --model auto) -----------------------------------------------------------
ESTIMATION_MODELS = CHOICES  # ('auto', 'influence', 'physics')
DEFAULT_ESTIMATION_MODEL = DEFAULT_MODEL  # 'auto', as the CLI
#: the weighed mass, by default as the CLI uses it: every model takes it when the sample has
#: one (``Model.mass_by_default``; ``--no-mass`` to drop it), or as the operator chooses
MASS_USES = ("default", "with", "without")
#: a measurement-model calibration (``python -m labcore calibrate model``) put in the session's
#: calibration folder; on the real bench it takes precedence over the shipped one
MODEL_CALIBRATION = "calibration/measurement_model.json"


@dataclass
class CalibrationChoice:
    """The measurement model the physics estimate reads the FEM through, and why that one."""

    calibration: Calibration
    source: str
    why: str


def measurement_model_for(session: Session, sealed_air: bool = False,
                          twin_truth: MeasurementModel | None = None) -> CalibrationChoice:
    """The measurement model of the session (``session_calibration``), else the calibration
    shipped with the package (what ``--model physics`` falls back to)."""
    own = session_calibration(session, sealed_air, twin_truth)
    if own is not None:
        return own
    return CalibrationChoice(builtin_calibration(), f"labcore/data/{BUILTIN_CALIBRATION} (shipped)",
                       f"no {MODEL_CALIBRATION} in the session: the calibration shipped with cavitylab (the paper's "
                       "bench, fitted on M_full and M_sphere); calibrate this bench with `python -m labcore "
                       "calibrate model` for better numbers")


def session_calibration(session: Session, sealed_air: bool = False,
                        twin_truth: MeasurementModel | None = None) -> CalibrationChoice | None:
    """The measurement model that matches the session's bench. On the simulated twin it is the
    twin's hidden truth ``twin_truth`` (its cube's E, its fingers' δ₀; the front end that built
    the twin gives it), labelled as such: the session's calibration step squeezes M_full alone,
    one depth, which cannot separate E from δ₀, so nothing on the twin calibrates it. The real
    bench gets the session's ``calibration/measurement_model.json`` when there is one, and
    None otherwise (the calibration shipped with the package is another bench's: ``--model
    auto`` then keeps the influence model, as the CLI on a table without a calibration)."""
    g = session.gripper.name
    if session.hidden is not None:
        if twin_truth is None:
            raise WorkflowError("the physics model on the twin needs the twin's measurement model (its hidden E "
                                "and δ₀; apps.session_bench.twin_measurement_model)")
        model = replace(twin_truth, calibrated=False)  # not fitted
        why = (f"the twin's hidden truth, not a calibration: its cube's E = {model.e_mpa:g} MPa and its fingers' "
               f"δ₀ = {model.offset_mm:g} mm; the session's calibration squeezes M_full alone, one depth, which "
               "cannot separate E from δ₀ (`calibrate model` on M_full and M_sphere runs can: bench/probe_twin.py)")
        if sealed_air:
            why += "; the surrogate has no sealed-air variant, so the air the twin seals in is not modelled"
        return CalibrationChoice(Calibration({g: model}, source="the twin's hidden truth"), "the twin's truth (not calibrated)",
                           why)
    own = session.path(MODEL_CALIBRATION)
    if own.exists():
        try:
            cal = load_calibration(own)
        except ValueError as exc:
            raise WorkflowError(f"{MODEL_CALIBRATION}: {exc}") from None
        return CalibrationChoice(cal, MODEL_CALIBRATION, "the session's own calibration of this bench")
    return None


@dataclass
class PhysicsSessionEstimate:
    """Stage 2 by the physics model, in the shape stage 3 takes: ``best`` (the chosen fit) and
    ``observations`` against the session's baseline (the FEM replay needs the baseline squeeze)."""

    result: PhysicsResult
    observations: list
    choice: CalibrationChoice
    notes: list[str]
    estimate: PhysicsEstimate | None = None  # the workflow's record of it (stage 3 takes it)

    @property
    def best(self) -> PhysicsFit:
        return self.result.best

    @property
    def fits(self) -> dict[str, PhysicsFit]:  # bic_table reads both models' results
        return self.result.fits


def _hidden_readings(session: Session, groups=None) -> pd.DataFrame:
    df = session.log.readings()
    df = df[(df["sample"] == SAMPLE) & (df["gripper"] == session.gripper.name)]
    if groups is not None:
        wanted = {loc.name for g in groups for loc in parse_group(g).locations()}
        df = df[df["location"].isin(wanted)]
    if df.empty:
        raise WorkflowError("no readings of the sample yet: run the probing step first")
    return df


def run_estimate_physics(session: Session, mass_g: float | None, rec=None, groups=None,
                         sealed_air: bool = False, twin_truth: MeasurementModel | None = None,
                         model_reason: str = "--model physics was asked for",
                         choice: CalibrationChoice | None = None) -> PhysicsSessionEstimate:
    """Stage 2 by the physics model on the log's medians (the weighed mass, when given, is one
    more residual, Gaussian, as the CLI's default), through the measurement model ``choice`` (default:
    ``measurement_model_for``); ``estimate.json`` holds its record (family probabilities,
    95 % intervals, the measurement model and where it came from, why this model was used)."""
    choice = choice or measurement_model_for(session, sealed_air, twin_truth)
    obs = observations(session, groups)
    info = {SAMPLE: SampleInfo(SAMPLE, mass_g, session.hidden)}
    try:
        (e,) = estimate_physics_samples(_hidden_readings(session, groups), info, choice.calibration,
                                        settings=PhysicsSettings(use_mass=mass_g is not None))
    except InputError as exc:  # the calibration cannot serve (a sealed-air model with no variant without air)
        raise WorkflowError(f"the physics model cannot run on this calibration: {exc}") from None
    except ValueError as exc:  # e.g. a grasp the surrogate table has no group for
        raise WorkflowError(f"the physics model cannot estimate these grasps: {exc}") from None
    e.model_reason = model_reason
    # on the twin the model is deliberately not fitted: the 'not calibrated' warning is replaced by the reason
    notes = [n for n in e.notes if not (session.hidden is not None and "not calibrated" in n)]
    payload = {**record(e), "notes": notes, "measurement_model_source": choice.source,
               "measurement_model_why": choice.why, "ratios": {o.location.name: o.ratio for o in obs}, "mass_g": mass_g}
    session.save_json("estimate.json", payload)
    out = PhysicsSessionEstimate(e.result, obs, choice, notes, e)
    if rec is not None:
        recording.log_measurements(rec, "session", obs, session.gripper)
        _log_physics(rec, out)
    return out


@dataclass(frozen=True)
class EstimationChoice:
    """The stage-2 model of the session's estimation ('influence' or 'physics') and why: the
    CLI's decision and reason (``labcore.models.choice.choose_model``), with the measurement model
    the physics model reads the FEM through (None for the influence model)."""

    model: str
    reason: str
    measurement: CalibrationChoice | None = None

    def statement(self) -> str:
        """One line for the operator: which model, why, and through which measurement model."""
        text = f"Model: {self.model} ({self.reason})."
        if self.measurement is not None:
            text += f" Measurement model: {self.measurement.source}: {self.measurement.why}."
        return text


#: what only the influence model's FEM honours: ``--model auto`` then keeps it (the CLI's
#: ``correct --sealed-air`` does the same)
SEALED_AIR_OPTION = "--sealed-air (air sealed in the cavity, which the surrogate does not model)"


def choose_estimation_model(session: Session, requested: str = DEFAULT_ESTIMATION_MODEL, groups=None,
                            sealed_air: bool = False, twin_truth: MeasurementModel | None = None) -> EstimationChoice:
    """``--model`` resolved for the session's readings as the CLI resolves it: 'auto' is the
    physics model when a surrogate table covers the probed grasps and the session has a
    calibration of its bench (``session_calibration``: on the twin its hidden truth, labelled
    as such; on the real bench ``calibration/measurement_model.json``), the influence model
    otherwise, and ``reason`` says which and why. 'physics' asked for falls back to the
    shipped calibration (``measurement_model_for``), as ``--model physics`` does."""
    if requested not in ESTIMATION_MODELS:
        raise WorkflowError(f"unknown estimation model {requested!r} (known: {', '.join(ESTIMATION_MODELS)})")
    readings = _hidden_readings(session, groups)
    if requested != models.AUTO:
        reason = choose_model(requested, readings).reason
        if not models.get(requested).needs_calibration:
            return EstimationChoice(requested, reason)
        return EstimationChoice(requested, reason, measurement_model_for(session, sealed_air, twin_truth))
    own = session_calibration(session, sealed_air, twin_truth)
    choice = choose_model(models.AUTO, readings, EstimateRequest(
        calibration=own.calibration if own is not None else None,
        influence_only=(SEALED_AIR_OPTION,) if sealed_air else ()))
    if not models.get(choice.model).needs_calibration:
        if own is None and not sealed_air and "calibration" in choice.reason:
            return EstimationChoice(choice.model, f"{choice.reason}; in the app: put it at {MODEL_CALIBRATION} "
                                                  "of the session, or choose the physics model (the shipped "
                                                  "calibration)")
        return EstimationChoice(choice.model, choice.reason)
    return EstimationChoice(choice.model, f"{choice.reason}; that calibration is {own.source}", own)


def mass_for(session: Session, model: str, use: str = "default") -> float | None:
    """The weighed mass the estimate uses (None: not used, or not known): ``MASS_USES``."""
    if use not in MASS_USES:
        raise WorkflowError(f"unknown use of the mass {use!r} (known: {', '.join(MASS_USES)})")
    wanted = use == "with" or (use == "default" and models.get(model).mass_by_default)
    return hidden_mass_g(session) if wanted else None


def estimate_step(session: Session, requested: str = DEFAULT_ESTIMATION_MODEL, mass_use: str = "default", rec=None,
                  groups=None, sealed_air: bool = False, twin_truth: MeasurementModel | None = None):
    """Stage 2 as the CLI's ``estimate`` runs it: the model resolved (``choose_estimation_model``),
    the mass used as that model uses it by default (``mass_for``), the estimate written to
    ``estimate.json`` with the model and the reason, and the choice said in the recording.
    Returns (estimate, choice, mass_g): an ``EstimationResult`` (influence) or a
    ``PhysicsSessionEstimate``."""
    choice = choose_estimation_model(session, requested, groups, sealed_air, twin_truth)
    mass_g = mass_for(session, choice.model, mass_use)
    if rec is not None:
        recording.log_text(rec, f"stage 2: {choice.statement()}")
    if choice.model not in STAGE2:
        raise WorkflowError(f"the guided session has no stage 2 for the model {choice.model!r} (it has "
                            f"{', '.join(STAGE2)}): run it with `python -m labcore estimate --model {choice.model}`")
    est = STAGE2[choice.model](session, choice, mass_g, rec, groups, sealed_air, twin_truth)
    return est, choice, mass_g


def _stage2_influence(session: Session, choice: EstimationChoice, mass_g, rec, groups, sealed_air, twin_truth):
    est = run_estimate(session, mass_g, rec, groups=groups, model_reason=choice.reason)
    if rec is not None:
        for note in influence_notes(est):
            recording.log_text(rec, f"session: {note}", level="WARN")
    return est


def _stage2_physics(session: Session, choice: EstimationChoice, mass_g, rec, groups, sealed_air, twin_truth):
    return run_estimate_physics(session, mass_g, rec, groups, sealed_air, twin_truth, choice.reason,
                                choice.measurement)


#: the guided session's stage 2 of each registered model, by name (``estimate_step``)
STAGE2 = {"influence": _stage2_influence, "physics": _stage2_physics}


def _log_physics(rec, est: PhysicsSessionEstimate) -> None:
    """BIC per family (the session blueprint's bars, in its family order), the estimate, and the
    probabilities with the intervals as text."""
    fits = est.result.fits
    families = [f for f in FAMILY_ORDER if f in fits]
    rec.log("plots/session/bic", rr.BarChart([fits[f].bic for f in families]), static=True)
    rec.log("plots/session/bic/families", rr.TextDocument(", ".join(families)), static=True)
    probs = est.result.probabilities()
    rec.log("plots/session/probability", rr.BarChart([probs.get(f, 0.0) for f in families]), static=True)
    recording.log_cavity(rec, "world/session/estimate", est.best.cavity, static=True)
    rec.log("plots/session/summary", rr.TextDocument(
        f"**physics: {est.result.family}** `{est.best.cavity}` ({est.choice.source})\n\n"
        f"why this model: {est.estimate.model_reason if est.estimate else ''}\n\n"
        f"{recording.physics_family_markdown(est.result)}\n\n"
        f"95 % intervals: {dims_with_intervals(est.best)}", media_type=rr.MediaType.MARKDOWN),
        static=True)
    recording.log_text(rec, f"session (physics): {est.result.family} {est.best.cavity} (BIC {est.best.bic:.2f})")
    for note in est.notes:
        recording.log_text(rec, f"session: {note}", level="WARN")


_DIMENSION_NAMES = {"r": "radius r", "a": "side a", "x": "side x", "y": "side y", "z": "side z", "base": "base side",
                    "offset": "base offset", "h": "height h"}


def physics_family_table(est: PhysicsSessionEstimate) -> pd.DataFrame:
    """One row per family: probability (BIC weight), BIC, ΔBIC, the fit; best first."""
    best = est.best
    rows = [{"family": f, "probability": fit.probability, "BIC": fit.bic, "ΔBIC": fit.bic - best.bic,
             "cavity": str(fit.cavity), "degenerate": "yes" if fit.degenerate else "",
             "chosen": "✓" if f == best.family else ""} for f, fit in est.result.fits.items()]
    return pd.DataFrame(rows).sort_values("BIC").reset_index(drop=True)


def physics_intervals(est: PhysicsSessionEstimate) -> pd.DataFrame:
    """The chosen fit's dimensions with their 95 % intervals, in full lengths (mm) as the CLI's
    tables and the JSON's ``interval95_mm`` give them (the pyramid's base, offset and height)."""
    rows = [{"dimension": _DIMENSION_NAMES.get(name, name), "estimate (mm)": v, "95 % low (mm)": lo,
             "95 % high (mm)": hi, "std (mm)": sd}
            for name, (v, lo, hi, sd) in full_dimensions(est.best).items()]
    return pd.DataFrame(rows, columns=["dimension", "estimate (mm)", "95 % low (mm)", "95 % high (mm)", "std (mm)"])


def physics_orientation_table(est: PhysicsSessionEstimate) -> pd.DataFrame:
    """The pyramid's six apex orientations: probability (BIC weights among them), BIC and fit;
    likeliest first (empty when no pyramid was fitted)."""
    probs = est.result.orientation_probabilities()
    rows = [{"apex": k, "probability": probs.get(k, 0.0), "BIC": fit.bic, "cavity": str(fit.cavity),
             "degenerate": "yes" if fit.degenerate else ""} for k, fit in est.result.pyramid_fits.items()]
    columns = ["apex", "probability", "BIC", "cavity", "degenerate"]
    return pd.DataFrame(rows, columns=columns).sort_values("probability", ascending=False).reset_index(drop=True)


def bic_table(res: EstimationResult) -> pd.DataFrame:
    best = res.best.family
    rows = [{"family": f, "BIC": fit.bic, "ΔBIC": fit.bic - res.best.bic, "cavity": str(fit.cavity),
             "chosen": "✓" if f == best else ""} for f, fit in res.fits.items()]
    return pd.DataFrame(rows).sort_values("BIC").reset_index(drop=True)


# -- step 5: correction ---------------------------------------------------------------------------------
@dataclass
class SessionCorrection:
    """Stage 3 on the session's estimate, by the model it was made with, as the CLI's ``correct``
    runs it: what the correction arrived at, the fit of the data before and after (``fit_measure``
    says what the numbers are), the result kept (the better fit) and the warnings (an
    uncalibrated model, a failed replay)."""

    model: str  # 'influence' | 'physics'
    estimate: Cavity  # stage 2
    corrected: Cavity | None  # the correction's own result (None: nothing to correct, or it failed)
    cavity: Cavity  # the kept result
    kept: str  # 'corrected' | 'estimate'
    fit_before: float | None
    fit_after: float | None
    fit_measure: str
    warnings: list[str]
    steps: pd.DataFrame  # one row per step, for the operator
    record: dict  # the CLI's results record of it (labcore.workflow.session / physics_session)
    error: str | None = None
    fit_detail: str = ""  # more on the fit (the physics model: the RMS relative misfit before → after)
    steps_label: str = "correction steps"  # what the rows of ``steps`` are, for the operator

    def verdict(self) -> str:
        """One sentence: the fit before and after, and what was kept."""
        if self.error:
            return f"the correction failed ({self.error}): kept the estimate {self.estimate}"
        if self.fit_after is None and self.fit_before is not None:
            return f"the corrected cavity has no FEM replay (see the warnings): kept the {self.kept} ({self.cavity})"
        if self.fit_after is None:
            return f"nothing to correct ({self.estimate}): kept the estimate"
        return (f"fit of the data on the FEM ({self.fit_measure}) {self.fit_before:.4g} before, {self.fit_after:.4g} "
                f"after{self.fit_detail}: kept the {self.kept} ({self.cavity})")


def fem_response_simulator(simulator: FemSimulator, progress=None) -> FemResponseSimulator:
    """The physics correction's FEM (response curves read at the calibrated E) on the mesh of
    the session's ``simulator``; cached on disk."""
    return FemResponseSimulator(simulator.settings, cache=True, workers=simulator.workers, progress=progress)


def estimation_model(estimation) -> str:
    """The name of the model that made ``estimation`` (``estimate_step``'s)."""
    return estimation.estimate.model if isinstance(estimation, PhysicsSessionEstimate) else SampleEstimate.model


def default_iterations(estimation) -> int:
    """The stage-3 steps the model of ``estimation`` takes when not asked (``Model.default_iterations``)."""
    return models.get(estimation_model(estimation)).default_iterations


def run_correct(session: Session, estimation, simulator: FemSimulator, iterations: int | None = None, rec=None,
                progress=None, mass_g: float | None = None) -> SessionCorrection:
    """Stage 3 on ``estimation`` (``estimate_step``'s) with ``labcore.workflow.session.correct_samples``:
    Gauss–Newton on the calibrated FEM for a physics estimate, the paper's FEM replay and
    per-axis scales for an influence one, up to ``iterations`` steps (None: the model's
    ``default_iterations``, as the CLI's). Either way the better fit of before/after is kept and said, and an
    uncalibrated model is warned about. ``correction.json`` holds it; ``progress(text)`` follows it."""
    say = progress or (lambda text: None)
    if isinstance(estimation, PhysicsSessionEstimate):
        out = _correct_physics(session, estimation, simulator, iterations, say)
    else:
        out = _correct_influence(session, estimation, simulator, iterations, say, mass_g)
    payload = {"model": out.model, "estimate": str(out.estimate), "corrected": str(out.corrected or out.estimate),
               "cavity": str(out.cavity), "family": out.cavity.family, "dimensions_mm": out.cavity.dimensions_mm(),
               "kept": out.kept, "fit_before": out.fit_before, "fit_after": out.fit_after,
               "fit_measure": out.fit_measure, "fit_detail": out.fit_detail, "verdict": out.verdict(), "warnings": out.warnings, "error": out.error,
               "steps": out.steps.to_dict("records"), "record": out.record}
    if session.hidden is not None:
        payload["truth"] = str(session.hidden)
        payload["metrics"] = compare(out.cavity, session.hidden)
        payload["metrics_stage2"] = compare(out.estimate, session.hidden)
    session.save_json("correction.json", payload)
    if rec is not None:
        _log_correction(rec, out)
    return out


def _correct_physics(session: Session, est: PhysicsSessionEstimate, simulator: FemSimulator, iterations: int | None,
                     say) -> SessionCorrection:
    sim = fem_response_simulator(simulator, progress=lambda i, n, label: say(f"FEM response curves {i}/{n}: {label}"))
    say(f"Gauss–Newton on the FEM from {est.best.cavity}")
    (c,) = correct_samples([est.estimate], sim, iterations=iterations, model="physics")
    corr = c.result
    warnings = physics_correction_warnings(est, corr.warnings)
    rows = [{"step": 0, "cavity": str(corr.estimate), MISFIT_COLUMN: 100 * corr.rms_before,
             "robust cost": corr.cost_before, "accepted": "stage 2"}]
    rows += [{"step": k + 1, "cavity": st.cavity, MISFIT_COLUMN: 100 * st.rms_rel, "robust cost": st.cost,
              "accepted": "yes" if st.accepted else "no"} for k, st in enumerate(corr.steps)]
    rec = physics_correction_record(c)
    rec["correction"]["warnings"] = warnings
    rec["fem"] = {"mesh_settings": simulator.settings.to_dict(), "curves_solved": sim.curves_solved}
    # what the steps arrived at: the kept result, or the best step tried when none lowered the misfit
    reached = corr.cavity if corr.kept == "corrected" else (
        parse_cavity(min(corr.steps, key=lambda st: st.cost).cavity) if corr.steps else None)
    return SessionCorrection("physics", est.best.cavity, reached, corr.cavity, corr.kept, corr.cost_before,
                             corr.cost_after, "robust Huber cost of the relative depth residuals", warnings,
                             pd.DataFrame(rows), rec,
                             fit_detail=f" (RMS {100 * corr.rms_before:.1f} % → {100 * corr.rms_after:.1f} %)",
                             steps_label="Gauss–Newton steps (FEM misfit)")


def physics_correction_warnings(est: PhysicsSessionEstimate, library_warnings: list[str]) -> list[str]:
    """What a physics correction rests on, said plainly: a measurement model not fitted to this
    bench (the twin's hidden truth: the library's warning assumes the nominal model, so it is
    replaced by one naming the model used), or another bench's (the shipped calibration), then
    the correction's own warnings."""
    m = est.estimate.result.model
    out = [w for w in library_warnings if m.calibrated or "not calibrated" not in w]
    if not m.calibrated:
        out.insert(0, f"the measurement model is not calibrated: this correction reads the FEM through "
                      f"{est.choice.source} (E = {m.e_mpa:g} MPa, δ₀ = {m.offset_mm:g} mm), not a fit to "
                      "this bench's readings (`python -m labcore calibrate model DATA` on reference samples)")
    elif est.choice.source.endswith("(shipped)"):
        out.insert(0, f"this correction rests on {est.choice.source}, the paper's bench calibrated, not this one: "
                      f"calibrate this bench (`python -m labcore calibrate model DATA`) into {MODEL_CALIBRATION}")
    return out


def _correct_influence(session: Session, res: EstimationResult, simulator: FemSimulator, iterations: int | None, say,
                       mass_g: float | None) -> SessionCorrection:
    saved = session.load_json("estimate.json") or {}
    e = SampleEstimate(SAMPLE, session.gripper.name, res, mass_g, session.hidden, saved.get("model_reason", ""))

    def on_step(event) -> None:
        if event.kind == "step":
            say("step: scales " + ", ".join(f"{k}={v:.3f}" for k, v in event.step.scales.items())
                + f" → {event.step.cavity_after}")

    say(f"FEM replay of {res.best.cavity}")
    (c,) = correct_samples([e], simulator, iterations=iterations, on_step=on_step, keep_better=True)
    warnings = [uncalibrated_influence_warning(simulator.material)]
    if c.error:
        warnings.append(f"the correction failed: {c.error}; the estimate is kept")
    if c.fit is not None and c.fit.note:
        warnings.append(c.fit.note)
    steps = c.result.steps if c.result is not None else []
    rows = [{"step": k + 1, **{f"scale {a}": v for a, v in st.scales.items()}, "cavity after": str(st.cavity_after),
             "force ratios": ", ".join(f"{r.group}: {r.ratio:.3f}" for r in st.replays)} for k, st in enumerate(steps)]
    rec = influence_correction_record(c)
    rec["fem"] = {"mesh_settings": simulator.settings.to_dict(), "material": simulator.material.to_dict(),
                  **simulator.stats()}
    fit = c.fit
    return SessionCorrection("influence", res.best.cavity, c.result.cavity if c.result and steps else None, c.cavity,
                             fit.kept if fit else "estimate", fit.before if fit else None, fit.after if fit else None,
                             "RMS over the grasps of ln F_FEM/F_ref", warnings, pd.DataFrame(rows), rec, c.error,
                             steps_label="scales per axis")


#: the steps table's column of the FEM misfit per step, where a correction has one
MISFIT_COLUMN = "FEM misfit (RMS %)"


def _log_correction(rec, out: SessionCorrection) -> None:
    """The correction's steps (force ratios, or the FEM misfit per Gauss–Newton step), the kept
    cavity, and the before/after verdict with the warnings as text."""
    if MISFIT_COLUMN in out.steps.columns:  # a misfit per step (Gauss–Newton): a series over the steps
        rec.log("plots/session/fem_misfit", rr.SeriesPoints(marker_sizes=6.0), static=True)
        for _, row in out.steps.iterrows():
            rec.set_time("correction_step", sequence=int(row["step"]))
            rec.log("plots/session/fem_misfit", rr.Scalars(row[MISFIT_COLUMN] / 100))
        rec.reset_time()
    elif out.record["correction"].get("force_ratios"):  # the last step's, static: seen on any timeline
        rec.log("plots/session/force_ratio_final",
                rr.BarChart(list(out.record["correction"]["force_ratios"].values())), static=True)
    if out.corrected is not None:
        recording.log_cavity(rec, "world/session/corrected", out.corrected, recording.CORRECTED_COLOR, static=True)
    recording.log_cavity(rec, "world/session/corrected_final", out.cavity, recording.CORRECTED_COLOR, static=True)
    recording.log_text(rec, f"session: stage 3 ({out.model}): {out.verdict()}")
    for w in out.warnings:
        recording.log_text(rec, f"session: {w}", level="WARN")
    rec.log("plots/session/correction", rr.TextDocument(correction_markdown(out), media_type=rr.MediaType.MARKDOWN),
            static=True)


def correction_markdown(out: SessionCorrection) -> str:
    """The correction's outcome as the operator reads it (the app and the recording)."""
    lines = [f"**Stage 3 ({out.model}):** {out.verdict()}."]
    if out.kept == "estimate" and out.corrected is not None and out.fit_after is not None:
        lines.append(f"The correction's own result `{out.corrected}` fitted the data worse and is not kept.")
    lines += [f"⚠ {w}" for w in out.warnings]
    return "\n\n".join(lines)


def deformed_grasp(session: Session, cavity: Cavity, group: str, simulator: FemSimulator, rec=None):
    """The corrected cube squeezed to F_MAX at ``group``, with its fields (von Mises stress)."""
    g = parse_group(group)
    grasp = simulator.grasp(cavity, session.gripper, g, "force", session.gripper.f_max_n, with_fields=True)
    if rec is not None:
        recording.log_grasp(rec, grasp, cavity, session.gripper, g, root="world/session/deformed")
    return grasp


def finish(session: Session, rec=None) -> dict:
    """``results.json``: the session's outcome, and the hidden cavity revealed in the recording."""
    est = session.load_json("estimate.json") or {}
    cor = session.load_json("correction.json") or {}
    out = {"session": session.info, "estimate": est, "correction": cor,
           "final": {"family": cor.get("family", est.get("family")),
                     "cavity": cor.get("cavity", cor.get("corrected", est.get("cavity"))), "kept": cor.get("kept"),
                     "truth": session.info.get("hidden")}}
    session.save_json("results.json", out)
    if rec is not None and session.hidden is not None:
        recording.log_cavity(rec, "world/session/truth", session.hidden, [120, 120, 120, 70], static=True)
        recording.log_text(rec, f"hidden cavity revealed: {session.hidden}")
    return out


# -- the review ------------------------------------------------------------------------------------
def session_summary(folder: Path) -> dict:
    """One row of the review's session list."""
    s = open_session(folder)
    res = s.load_json("results.json") or {}
    est = s.load_json("estimate.json") or {}
    final = res.get("final", {})
    n = len(s.log.readings()) if s.log.path.exists() else 0
    steps = [name for name, f in (("calibration", "calibration/baseline.json"), ("selection", "selection.json"),
                                  ("estimation", "estimate.json"), ("correction", "correction.json")) if s.path(f).exists()]
    return {"session": s.id, "bench": s.info.get("bench"), "readings": n, "steps done": ", ".join(steps),
            "estimate": est.get("cavity", ""), "final": final.get("cavity", ""), "truth": s.info.get("hidden") or "",
            "family correct": (final.get("family") == parse_cavity(s.info["hidden"]).family)
            if final.get("family") and s.info.get("hidden") else None, "folder": str(s.folder)}


def result_rows(sessions: list[Session]) -> list[dict]:
    rows = []
    for s in sessions:
        est, cor = s.load_json("estimate.json") or {}, s.load_json("correction.json") or {}
        for stage, r in (("estimate", est), ("corrected", cor)):
            if r:
                m = r.get("metrics", {})
                rows.append({"session": s.id, "stage": stage, "family": r.get("family"),
                             "cavity": r.get("cavity", r.get("corrected")), "truth": r.get("truth", ""),
                             "family correct": m.get("family_correct"), "IoU": _round(m.get("iou"), 3),
                             "volume error (%)": _round(m.get("volume_error_pct"), 1),
                             "RMSE (mm)": _round(m.get("rmse_mm"), 2)})
    return rows


def _round(x, digits: int):
    return None if x is None else round(float(x), digits)


def ratio_rows(sessions: list[Session]) -> list[dict]:
    return [{"session": s.id, "location": loc, "ratio": v}
            for s in sessions for loc, v in ((s.load_json("estimate.json") or {}).get("ratios") or {}).items()]


def bic_rows(sessions: list[Session]) -> list[dict]:
    return [{"session": s.id, "family": f, "BIC": v}
            for s in sessions for f, v in ((s.load_json("estimate.json") or {}).get("bic_by_family") or {}).items()]


def error_rows(sessions: list[Session]) -> list[dict]:
    """Error against the truth, when the session knows it (the simulated bench)."""
    return [{k: r[k] for k in ("session", "stage", "volume error (%)", "IoU", "family correct")}
            for r in result_rows(sessions) if r["truth"] and r["volume error (%)"] is not None]


def replay_recording(path: Path):
    """A fresh stream for showing a saved ``.rrd`` in the notebook viewer (the caller attaches
    the viewer, then logs the file with ``log_file_from_path``)."""
    stream = rr.RecordingStream(recording.APP_ID, recording_id=str(uuid.uuid4()))
    return stream
