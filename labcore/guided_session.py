"""The session workflow the apps call: one place that wires the five steps to the library.

The session layer: it never imports a driver (``hardware``); the bench side of the apps
(calibration procedures and the probe routine on the twin or the real bench) is
``apps/_bench.py``, which writes into the same session folder and log. Here:

- the session folder ``recordings/<session-id>/`` (``session.json``, the measurement log, the
  calibration files, results JSON) and its live Rerun recording;
- calibration: the baseline from the homogeneous sample's readings in the log
  (``calibration/baseline.json``);
- selection: ``labcore.selection.select_minimal_set`` on the stage-1 FEM table shipped with the
  package (``labcore/data/stage1_G20.csv``, built by ``python -m labcore select --table``) or
  rebuilt with ``sim.baseline.build_baseline_table``;
- probing: whether the log holds every reading of the chosen grasps;
- estimation: ``labcore.estimation.estimate`` on the medians of the log (the influence model,
  the default) or, opt-in, the physics model (``labcore.physics_session``: the FEM surrogate
  read through a measurement model that matches the bench, ``measurement_model_for``);
- correction: ``labcore.correction.correct`` with ``sim.simulator.FemSimulator``.
"""

from __future__ import annotations

import datetime as dt
import json
import random
import uuid
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import rerun as rr

from . import blueprints, recording
from .correction import CorrectionResult, correct
from .data import MeasurementLog, SampleInfo, depths_by_location, median_depths
from .estimation import DENSITY_G_PER_MM3, FAMILY_ORDER, EstimationResult, EstimationSettings, estimate, \
    make_observations
from .geometry import REFERENCE_CUBES, SIDE, Cavity, parse_cavity
from .locations import GROUPS, GRIPPERS, Gripper, parse_group
from .measurement_model import Calibration, MeasurementModel, load_calibration
from .metrics import compare
from .physics_estimation import PhysicsFit, PhysicsResult, PhysicsSettings
from .physics_session import BUILTIN_CALIBRATION, MODELS, builtin_calibration, estimate_physics_samples, \
    fit_report, record
from .selection import SelectionResult, select_minimal_set
from sim.baseline import build_baseline_table
from sim.fem import Material
from sim.mesh import MeshSettings
from sim.simulator import FemSimulator

SAMPLE = "hidden"  # the sample name of the cube under test in the measurement log
BASELINE_SAMPLE = "homogeneous"
# The calibration squeezes one grasp of each kind on the homogeneous cube: by its symmetry the
# depth depends only on the kind of location (centre, off-centre, edge).
BASELINE_GROUPS = ("X:center", "X:off:+Y", "X:edge:+Y")


class WorkflowError(RuntimeError):
    """A step cannot run: the message says what it needs."""


# -- the session folder ---------------------------------------------------------------------
@dataclass
class Session:
    """One guided session: everything it produces lives in ``folder``."""

    folder: Path
    gripper: Gripper
    hidden: Cavity | None = None  # the simulated bench's cavity (None on the real bench)
    info: dict = field(default_factory=dict)

    @property
    def id(self) -> str:
        return self.folder.name

    @property
    def log(self) -> MeasurementLog:
        return MeasurementLog(self.folder / "measurements.csv")

    def path(self, name: str) -> Path:
        return self.folder / name

    def save_json(self, name: str, payload: dict) -> Path:
        """Write ``name`` atomically (a crash never leaves half a file)."""
        p = self.path(name)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps(payload, indent=2, allow_nan=True, default=str))
        tmp.replace(p)
        return p

    def load_json(self, name: str) -> dict | None:
        p = self.path(name)
        return json.loads(p.read_text()) if p.exists() else None


def pick_hidden(choice: str = "random", seed: int | None = None) -> Cavity:
    """The cavity hidden in the simulated cube: given by name or cavity syntax (practice), or a
    reference cube's drawn at random (the solid M_full included)."""
    if choice != "random":
        return parse_cavity(choice)
    return REFERENCE_CUBES[random.Random(seed).choice(sorted(REFERENCE_CUBES))].cavity


def new_session(root: str | Path, gripper: str = "G20", hidden: Cavity | None = None,
                session_id: str | None = None) -> Session:
    """Create ``root/<session-id>/`` with its ``session.json`` (the hidden cavity is stored
    there for the review, never shown by the session app before the estimate)."""
    sid = session_id or dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    folder = Path(root) / sid
    if (folder / "session.json").exists():
        return open_session(folder)
    folder.mkdir(parents=True, exist_ok=True)
    s = Session(folder, GRIPPERS[gripper], hidden,
                {"id": sid, "gripper": gripper, "bench": "simulated" if hidden is not None else "real",
                 "hidden": None if hidden is None else str(hidden),
                 "started_utc": dt.datetime.now(dt.timezone.utc).isoformat()})
    s.save_json("session.json", s.info)
    return s


def open_session(folder: str | Path) -> Session:
    """Resume a session from its folder (after a crash or a closed tab)."""
    folder = Path(folder)
    info = json.loads((folder / "session.json").read_text())
    hidden = parse_cavity(info["hidden"]) if info.get("hidden") else None
    return Session(folder, GRIPPERS[info["gripper"]], hidden, info)


def list_sessions(root: str | Path) -> list[Path]:
    """Session folders under ``root``, newest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted((p.parent for p in root.glob("*/session.json")), key=lambda p: p.name, reverse=True)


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
                 groups=None) -> EstimationResult:
    """Stage 2 on the log's medians; ``estimate.json`` and, when the truth is known, the metrics."""
    obs = observations(session, groups)
    res = estimate(obs, session.gripper, settings or EstimationSettings(), mass_g)
    best = res.best
    payload = {"family": best.family, "cavity": str(best.cavity), "dimensions_mm": best.cavity.dimensions_mm(),
               "bic_by_family": res.bic_by_family(), "fits": {f: fit.summary() for f, fit in res.fits.items()},
               "huber_weights": best.huber_weights, "ratios": {o.location.name: o.ratio for o in obs},
               "mass_g": mass_g, "orientation_tie": res.orientation_tie}
    if session.hidden is not None:
        payload["truth"] = str(session.hidden)
        payload["metrics"] = compare(best.cavity, session.hidden)
    session.save_json("estimate.json", payload)
    if rec is not None:
        recording.log_measurements(rec, "session", obs, session.gripper)
        recording.log_estimation(rec, "session", res)
    return res


# the physics model (opt-in, as in the CLI) ------------------------------------------------------
ESTIMATION_MODELS = MODELS  # ('influence', 'physics'): the influence model is the default
#: a measurement-model calibration (``python -m labcore calibrate model``) put in the session's
#: calibration folder; on the real bench it takes precedence over the shipped one
MODEL_CALIBRATION = "calibration/measurement_model.json"


@dataclass
class ModelChoice:
    """The measurement model the physics estimate reads the FEM through, and why that one."""

    calibration: Calibration
    source: str
    why: str


def measurement_model_for(session: Session, sealed_air: bool = False,
                          twin_truth: MeasurementModel | None = None) -> ModelChoice:
    """The measurement model that matches the session's bench. On the simulated twin it is the
    twin's hidden truth ``twin_truth`` (its cube's E, its fingers' δ₀; the front end that built
    the twin gives it), labelled as such: the session's calibration step squeezes M_full alone,
    one depth, which cannot separate E from δ₀, so nothing on the twin calibrates it. The real
    bench gets the session's ``calibration/measurement_model.json`` when there is one,
    otherwise the calibration shipped with the package."""
    g = session.gripper.name
    if session.hidden is not None:
        if twin_truth is None:
            raise WorkflowError("the physics model on the twin needs the twin's measurement model (its hidden E "
                                "and δ₀; hardware.session_bench.twin_measurement_model)")
        model = replace(twin_truth, calibrated=False)  # not fitted
        why = (f"the twin's hidden truth, not a calibration: its cube's E = {model.e_mpa:g} MPa and its fingers' "
               f"δ₀ = {model.offset_mm:g} mm; the session's calibration squeezes M_full alone, one depth, which "
               "cannot separate E from δ₀ (`calibrate model` on M_full and M_sphere runs can: bench/probe_twin.py)")
        if sealed_air:
            why += "; the surrogate has no sealed-air variant, so the air the twin seals in is not modelled"
        return ModelChoice(Calibration({g: model}, source="the twin's hidden truth"), "the twin's truth (not calibrated)",
                           why)
    own = session.path(MODEL_CALIBRATION)
    if own.exists():
        try:
            cal = load_calibration(own)
        except ValueError as exc:
            raise WorkflowError(f"{MODEL_CALIBRATION}: {exc}") from None
        return ModelChoice(cal, MODEL_CALIBRATION, "the session's own calibration of this bench")
    return ModelChoice(builtin_calibration(), f"labcore/data/{BUILTIN_CALIBRATION} (shipped)",
                       f"no {MODEL_CALIBRATION} in the session: the calibration shipped with cavitylab (the paper's "
                       "bench, fitted on M_full and M_sphere); calibrate this bench with `python -m labcore "
                       "calibrate model` for better numbers")


@dataclass
class PhysicsSessionEstimate:
    """Stage 2 by the physics model, in the shape stage 3 takes: ``best`` (the chosen fit) and
    ``observations`` against the session's baseline (the FEM replay needs the baseline squeeze)."""

    result: PhysicsResult
    observations: list
    choice: ModelChoice
    notes: list[str]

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
                         sealed_air: bool = False, twin_truth: MeasurementModel | None = None) -> PhysicsSessionEstimate:
    """Stage 2 by the physics model on the log's medians (the weighed mass, when given, is one
    more residual, as ``--with-mass``); ``estimate.json`` holds its record (family probabilities,
    95 % intervals, the measurement model and where it came from)."""
    choice = measurement_model_for(session, sealed_air, twin_truth)
    obs = observations(session, groups)
    info = {SAMPLE: SampleInfo(SAMPLE, mass_g, session.hidden)}
    try:
        (e,) = estimate_physics_samples(_hidden_readings(session, groups), info, choice.calibration,
                                        settings=PhysicsSettings(use_mass=mass_g is not None))
    except ValueError as exc:  # e.g. a grasp the surrogate table has no group for
        raise WorkflowError(f"the physics model cannot estimate these grasps: {exc}") from None
    # on the twin the model is deliberately not fitted: the 'not calibrated' warning is replaced by the reason
    notes = [n for n in e.notes if not (session.hidden is not None and "not calibrated" in n)]
    payload = {**record(e), "notes": notes, "measurement_model_source": choice.source,
               "measurement_model_why": choice.why, "ratios": {o.location.name: o.ratio for o in obs}, "mass_g": mass_g}
    session.save_json("estimate.json", payload)
    out = PhysicsSessionEstimate(e.result, obs, choice, notes)
    if rec is not None:
        recording.log_measurements(rec, "session", obs, session.gripper)
        _log_physics(rec, out)
    return out


def _log_physics(rec, est: PhysicsSessionEstimate) -> None:
    """BIC per family (the session blueprint's bars, in its family order), the estimate, and the
    probabilities with the intervals as text."""
    fits = est.result.fits
    families = [f for f in FAMILY_ORDER if f in fits]
    rec.log("plots/session/bic", rr.BarChart([fits[f].bic for f in families]), static=True)
    rec.log("plots/session/bic/families", rr.TextDocument(", ".join(families)), static=True)
    recording.log_cavity(rec, "world/session/estimate", est.best.cavity, static=True)
    rows = "\n".join(f"| {r['family']} | {r['probability']:.3f} | {r['BIC']:.2f} | `{r['cavity']}` |"
                     for r in physics_family_table(est).to_dict("records"))
    rec.log("plots/session/summary", rr.TextDocument(
        f"**physics: {est.best.family}** `{est.best.cavity}` ({est.choice.source})\n\n"
        f"| family | probability | BIC | fit |\n|---|---|---|---|\n{rows}", media_type=rr.MediaType.MARKDOWN),
        static=True)
    recording.log_text(rec, f"session (physics): {est.best.family} {est.best.cavity} (BIC {est.best.bic:.2f})")


_DIMENSION_NAMES = {"r": "radius r", "s": "half side a/2", "z": "half height z/2", "ax": "half x", "ay": "half y",
                    "az": "half z", "b": "half base", "c": "offset", "h": "height h"}


def physics_family_table(est: PhysicsSessionEstimate) -> pd.DataFrame:
    """One row per family: probability (BIC weight), BIC, ΔBIC, the fit; best first."""
    best = est.best
    rows = [{"family": f, "probability": fit.probability, "BIC": fit.bic, "ΔBIC": fit.bic - best.bic,
             "cavity": str(fit.cavity), "degenerate": "yes" if fit.degenerate else "",
             "chosen": "✓" if f == best.family else ""} for f, fit in est.result.fits.items()]
    return pd.DataFrame(rows).sort_values("BIC").reset_index(drop=True)


def physics_intervals(est: PhysicsSessionEstimate) -> pd.DataFrame:
    """The chosen fit's dimensions (mm) with their 95 % intervals (half-lengths as fitted; the
    pyramid's base, offset and height)."""
    fit = est.best
    names, values = fit_report(fit)
    rows = []
    for k, v in zip(names, values):
        lo, hi = fit.interval95.get(k, (np.nan, np.nan))
        rows.append({"dimension": _DIMENSION_NAMES.get(k, k), "estimate (mm)": float(v), "95 % low (mm)": float(lo),
                     "95 % high (mm)": float(hi), "std (mm)": float(fit.std.get(k, np.nan))})
    return pd.DataFrame(rows, columns=["dimension", "estimate (mm)", "95 % low (mm)", "95 % high (mm)", "std (mm)"])


def bic_table(res: EstimationResult) -> pd.DataFrame:
    best = res.best.family
    rows = [{"family": f, "BIC": fit.bic, "ΔBIC": fit.bic - res.best.bic, "cavity": str(fit.cavity),
             "chosen": "✓" if f == best else ""} for f, fit in res.fits.items()]
    return pd.DataFrame(rows).sort_values("BIC").reset_index(drop=True)


# -- step 5: correction ---------------------------------------------------------------------------------
def run_correct(session: Session, res: EstimationResult, simulator: FemSimulator, iterations: int = 1, rec=None,
                on_step=None) -> CorrectionResult:
    """Stage 3 (FEM replay and per-axis scales); ``correction.json`` holds every step."""
    obs = res.observations
    steps_done = []

    def progress(step, more):
        steps_done.append(step)
        if on_step is not None:
            on_step(len(steps_done), iterations, step)

    out = correct(res.best.cavity, obs, session.gripper, simulator, iterations=iterations, progress=progress)
    payload = {"estimate": str(res.best.cavity), "corrected": str(out.cavity), "family": out.cavity.family,
               "dimensions_mm": out.cavity.dimensions_mm(),
               "steps": [{"cavity_before": str(s.cavity_before), "cavity_after": str(s.cavity_after), "scales": s.scales,
                          "force_ratios": {r.group: r.ratio for r in s.replays}} for s in out.steps],
               "fem": simulator.stats()}
    if session.hidden is not None:
        payload["truth"] = str(session.hidden)
        payload["metrics"] = compare(out.cavity, session.hidden)
    session.save_json("correction.json", payload)
    if rec is not None:
        recording.log_correction(rec, "session", out)
        if out.steps:  # the last step, static: seen whichever timeline the viewer shows
            last = out.steps[-1]
            rec.log("plots/session/force_ratio_final", rr.BarChart([r.ratio for r in last.replays]), static=True)
        recording.log_cavity(rec, "world/session/corrected_final", out.cavity, recording.CORRECTED_COLOR, static=True)
    return out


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
           "final": {"family": cor.get("family", est.get("family")), "cavity": cor.get("corrected", est.get("cavity")),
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
