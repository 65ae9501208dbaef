"""The session app's bench: its calibration and probing steps run the hardware code
(``hardware.probe``, ``hardware.gripper_calibration``, ``hardware.handeye``) on the simulated
twin (``hardware.twin``) or on the real bench (``hardware.real_bench``).

The apps' side of the bench (it stands on ``labcore``'s workflow and on ``hardware``); the
session's steps (``apps.guided``) never see a driver. What it adds to the hardware code:

- ``MotionGate``: every command that moves the arm or the gripper asks the gate first. On the
  real bench the gate opens only when the operator has enabled arm motion in the app; on any
  bench the stop control closes it (and stops the arm at once: ``Bench.stop``).
- ``BenchProbe``: the probe routine in a background thread (the app stays responsive), with
  pause between grasps and stop; every reading goes through the durable measurement log (and
  the raw-signal side file) first, so a closed tab or a crash resumes from the log. On a fixed
  set of grasps, or adaptive (``hardware.adaptive``): after each grasp stage 2 (physics) on the
  readings so far picks the next group, each decision kept for the app to show (the ranking
  with its gains, the group chosen, the stop reason) and in ``measurements.csv.adaptive.jsonl``.
- the calibrations on the twin, written into ``recordings/<session-id>/calibration/``.
"""

from __future__ import annotations

import importlib.util
import shutil
import threading
import zlib
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from hardware import handeye, twin
from hardware.bench_commands import hand_eye, twin_for_hand_eye
from hardware.adaptive import AdaptiveProbe, Decider, grasps_done
from hardware.bench_config import ConfigError, load_bench_config
from hardware.gripper_calibration import load_calibration
from hardware.interfaces import CalibrationError, DeviceMissing, HardwareError
from hardware.probe import ProbeAborted, ProbeRun, ProbeSettings
from hardware.probe_record import ProbeRecorder
from hardware.real_bench import open_real_bench
from hardware.realsense import load_sdk as realsense_sdk
from hardware.twin import FemCube, GripperTruth, TwinNoise, build_sim_bench
from apps import guided as wf
from labcore import recording
from labcore.core.geometry import Cavity, NoCavity  # NoCavity: the homogeneous cube the app calibrates on
from labcore.core.locations import LOCATIONS_BY_NAME, parse_group
from labcore.stages.measurement_model import MeasurementModel
from labcore.stages.next_grasp import DEFAULT_MAX_GRASPS, Decision

TWIN_SEED = 0  # the twin gripper's hidden relations (GripperTruth.drawn); its calibration remembers it
GATED = ("move_joints", "move_tool", "open", "close_until", "move_to_reading")


class MotionRefused(HardwareError):
    """A command that would move the arm or the gripper was refused by the gate."""


class MotionGate:
    """Wraps an arm or a gripper: the commands in ``GATED`` run only while ``refusal()``
    returns None (else MotionRefused with its reason); everything else (reads, ``stop``)
    passes straight through."""

    def __init__(self, inner, refusal: Callable[[], str | None]):
        self._inner, self._refusal = inner, refusal

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if name not in GATED:
            return attr

        def gated(*args, **kwargs):
            why = self._refusal()
            if why is not None:
                raise MotionRefused(f"{name} refused: {why}")
            return attr(*args, **kwargs)
        return gated


# -- calibration files ------------------------------------------------------------------------
def calibration_files(session: wf.Session) -> dict[str, Path]:
    d = session.path("calibration")
    g = session.gripper.name
    return {"gripper_gap": d / f"gripper_gap_{g}.json", "gripper_force": d / f"gripper_force_{g}.json",
            "hand_eye": d / "hand_eye.json"}


def load_gripper_calibrations(session: wf.Session, *, twin: bool) -> dict:
    """Both gripper calibrations of the session (CalibrationError says what is missing). On
    the twin, a calibration made on another twin gripper is refused."""
    files = calibration_files(session)
    cals = {}
    for kind in ("gripper_gap", "gripper_force"):
        cal = load_calibration(files[kind], kind, gripper=session.gripper.name)
        if twin and (cal.source != "twin" or int(cal.extra.get("twin_seed", -1)) != TWIN_SEED):
            raise CalibrationError(f"{files[kind].name} was made on the {cal.source} gripper, not on this twin: "
                                   "run the gripper calibration on the twin")
        if not twin and cal.source != "bench":
            raise CalibrationError(f"{files[kind].name} was made on the {cal.source}, not on this gripper")
        cals[kind] = cal
    return cals


def calibrate_twin_gripper(session: wf.Session, progress=None) -> dict:
    """Gap (caliper points) and force (load cell) calibration of the twin's gripper, written
    into the session's ``calibration/``. ``progress(i, n, text)``."""
    bench = build_sim_bench(None, session.gripper.name, truth=GripperTruth.drawn(TWIN_SEED), noise=TwinNoise(),
                            seed=TWIN_SEED)
    cals = twin.calibrate_twin_gripper(bench, f_max_n=session.gripper.f_max_n, progress=progress)
    files = calibration_files(session)
    for kind, cal in cals.items():
        cal.extra["twin_seed"] = TWIN_SEED
        cal.write(files[kind])
    return cals


def import_calibration(session: wf.Session, source: str | Path, kind: str) -> Path:
    """Copy a calibration file (checked first: kind, gripper, age) into the session."""
    source = Path(source)
    if kind == "hand_eye":
        handeye.load_calibration(source)
    else:
        load_calibration(source, kind, gripper=session.gripper.name)
    out = calibration_files(session)[kind]
    out.parent.mkdir(parents=True, exist_ok=True)
    if source.resolve() != out.resolve():
        shutil.copyfile(source, out)
    return out


def calibration_table(cal) -> list[dict]:
    """The points of a gripper calibration with the fit and the residual at each."""
    x_key = "joint_reading" if cal.kind == "gripper_gap" else "threshold_ma"
    y_key = "gap_mm" if cal.kind == "gripper_gap" else "force_n"
    return [{x_key: p[x_key], y_key: p[y_key], "fit": float(cal.fit(p[x_key])), "residual": r}
            for p, r in zip(cal.points, cal.residuals)]


def twin_hand_eye(session: wf.Session, n_poses: int = 10, progress=None):
    """Eye-to-hand calibration on the twin (the ChArUco board in the jaws, rendered views):
    (result, RGB image with the board detection drawn, error against
    the twin's true camera pose). Writes ``calibration/hand_eye.json``."""
    spec = handeye.BoardSpec()
    bench = twin_for_hand_eye(session.gripper.name, spec, twin_seed=TWIN_SEED, seed=1)
    cam = bench.camera
    truth = cam.T_base_cam
    guess = truth.copy()  # a rough guess, ~20 mm off (as from one view of the board)
    guess[:3, 3] += np.random.default_rng(zlib.crc32(session.id.encode())).normal(0, 0.02 / np.sqrt(3), 3)
    out = calibration_files(session)["hand_eye"]
    result = hand_eye(bench.arm, cam, cam.intrinsics, guess, bench.arm.reachable, out, spec, n=n_poses,
                      progress=progress)
    frame = cam.frame()  # the last pose: the board in view
    view = handeye.detect_board(frame.color_bgr, frame.intrinsics, spec)
    image = cv2.cvtColor(handeye.draw_detection(frame.color_bgr, view, frame.intrinsics, spec), cv2.COLOR_BGR2RGB)
    error = {"rotation_deg": handeye.rotation_deg(result.T_base_cam, truth),
             "translation_mm": float(np.linalg.norm(result.T_base_cam[:3, 3] - truth[:3, 3]) * 1000)}
    return result, image, error


def hand_eye_residuals(path: Path) -> tuple[list[dict], dict]:
    """(per-pose residual rows, the summary residuals) of a hand-eye calibration file."""
    _, doc = handeye.load_calibration(path)
    r = doc["residuals"]
    rows = [{"pose": i + 1, "reprojection (px)": round(px, 3), "rotation (°)": round(rd, 3),
             "translation (mm)": round(tm, 3)}
            for i, (px, rd, tm) in enumerate(zip(r["per_pose_reprojection_px"], r["per_pose_rotation_deg"],
                                                 r["per_pose_translation_mm"]))]
    return rows, {"reprojection_rms_px": r["reprojection_rms_px"], "conditioning": r["conditioning"],
                  "poses": len(rows), "date": doc["date"]}


# -- the benches ------------------------------------------------------------------------------
def twin_measurement_model() -> MeasurementModel:
    """The twin's hidden measurement model, as ``twin_bench`` builds it: its cube's modulus and
    its fingers' bending δ₀ at F_MAX (``hardware.twin``'s bench-like defaults)."""
    return MeasurementModel(e_mpa=twin.TWIN_E_MPA, offset_mm=twin.TWIN_OFFSET_MM)


def twin_bench(session: wf.Session, simulator, cavity: Cavity, seed: int = 0):
    """(bench, track, reorient, table) of the twin around ``cavity`` (the FEM cube, cached),
    with the session's gripper calibrations (CalibrationError when there are none)."""
    cals = load_gripper_calibrations(session, twin=True)
    truth = twin_measurement_model()
    cube = FemCube(cavity, session.gripper.name, simulator, with_fields=True, e_mpa=truth.e_mpa)
    gripper = GripperTruth.drawn(TWIN_SEED).with_offset(truth.offset_mm, session.gripper.f_max_n)
    bench = build_sim_bench(cube, session.gripper.name, truth=gripper, noise=TwinNoise(), seed=seed,
                            gap_calibration=cals["gripper_gap"])
    bench.calibrations = cals
    lay = bench.world.scene.layout
    table = ([*lay.table_center_xy_m, lay.table_z_m - lay.table_size_m[2] / 2], [v / 2 for v in lay.table_size_m])
    return bench, bench.tracker.cube_pose, bench.reorient_cube, table


def real_bench(config_path: str):
    """(bench, track, reorient, None) of the real bench. The operator turns the cube: the
    run stops with the instruction, and resumes from the log when started again."""
    cfg = load_bench_config(config_path)
    bench, track, _, _ = open_real_bench(cfg, type("Args", (), {"sample": wf.SAMPLE})())

    def reorient(axis: int) -> None:
        raise HardwareError(f"turn the cube a quarter turn so that its ±{'XYZ'[axis]} faces point sideways, "
                            "on the same spot; then start probing again (it resumes from the log)")
    return bench, track, reorient, None


def real_bench_problems(config_path: str) -> list[str]:
    """What stops a session on the real bench, one sentence each (empty: ready). Nothing here
    moves the arm: it reads the configuration, looks for the devices, the driver packages and
    the calibration files."""
    if not config_path.strip():
        return ["no bench configuration file given (a TOML file: see hardware/bench_config.py)"]
    try:
        cfg = load_bench_config(config_path)
    except ConfigError as exc:
        return [str(exc)]
    problems = []
    if importlib.util.find_spec("pymycobot") is None:
        problems.append("the arm driver package pymycobot is not installed (pip install pymycobot)")
    if not Path(cfg.port).exists():
        problems.append(f"serial port {cfg.port} does not exist: is the myArm m750 plugged in and powered?")
    problems += _camera_problems(cfg.camera_serial)
    for kind, path in {**cfg.calibration_paths(), "hand_eye": cfg.hand_eye_calibration}.items():
        if path is None or not Path(path).is_file():
            problems.append(f"the {kind.replace('_', ' ')} calibration file {path or '(none in the configuration)'} "
                            "is missing: calibrate on the bench first (python -m labcore calibrate …)")
            continue
        try:
            (handeye.load_calibration(path, max_age_days=cfg.max_calibration_age_days) if kind == "hand_eye" else
             load_calibration(path, kind, gripper=cfg.gripper, max_age_days=cfg.max_calibration_age_days))
        except (CalibrationError, ValueError, KeyError) as exc:
            problems.append(f"{path}: {exc}")
    return problems


def _camera_problems(serial: str) -> list[str]:
    try:
        rs = realsense_sdk()  # lazy: the SDK loads USB backends on import
    except DeviceMissing as exc:  # the package, or the libusb its wheel links, is missing
        return [str(exc)]

    found = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
    if not found:
        return ["no RealSense camera found on USB"]
    if serial and serial not in found:
        return [f"camera {serial} not found (connected: {', '.join(found)})"]
    return []


# -- probing ------------------------------------------------------------------------------------
class _Prefixed:
    """The live session stream seen under ``bench/`` (the bench is in metres, base frame)."""

    def __init__(self, stream, prefix: str = "bench/"):
        self.stream, self.prefix = stream, prefix

    def log(self, path, *args, **kwargs):
        self.stream.log(self.prefix + path, *args, **kwargs)

    def send_blueprint(self, *args, **kwargs):  # the session stream keeps the session's blueprint
        pass

    def __getattr__(self, name):
        return getattr(self.stream, name)


class _Tee:
    def __init__(self, *streams):
        self.streams = streams

    def __getattr__(self, name):
        def call(*args, **kwargs):
            for s in self.streams:
                getattr(s, name)(*args, **kwargs)
        return call


class _SessionProbeRecorder(ProbeRecorder):
    """``hardware.probe_record`` writing its ``.rrd`` and, beside it, the live session stream."""

    def __init__(self, path, live, *args, **kwargs):
        self._live = live
        super().__init__(path, *args, **kwargs)

    @property
    def rec(self):
        return self._rec

    @rec.setter
    def rec(self, stream):  # ProbeRecorder opens its file stream; the live one is teed in
        self._file = stream
        self._rec = stream if self._live is None else _Tee(stream, _Prefixed(self._live))

    def close(self) -> None:
        recording.close_recording(self._file)


class _SessionProbeRun(ProbeRun):
    """The probe routine, each reading also shown in the session's recording (after the log)."""

    live: object = None
    session: wf.Session | None = None

    def _write(self, record: dict) -> None:
        super()._write(record)
        if self.live is not None and self.sample == wf.SAMPLE:
            for sign, key in (("+", "depth_plus_mm"), ("-", "depth_minus_mm")):
                recording.log_probe_reading(self.live, self.session.gripper, LOCATIONS_BY_NAME[sign + record["group"]],
                                            record["repetition"], max(record[key], 0.0), record.get("force_n_est"))


class _Stopped(Exception):
    pass


class BenchProbe:
    """The probe routine of ``groups`` × ``repetitions`` on ``bench`` for ``sample``, into the
    session's ``measurements.csv`` (+ ``measurements.csv.raw.jsonl``). ``start()`` runs it in a
    thread; ``run()`` here. ``pause()`` takes effect between grasps; ``stop()`` at once (the arm
    is stopped, the grasp in flight is not logged). ``allow_motion()`` is asked before every
    command (the real bench's enable switch)."""

    def __init__(self, session: wf.Session, bench_parts, groups, repetitions: int, *, sample: str = wf.SAMPLE,
                 live=None, rrd_name: str | None = None, allow_motion: Callable[[], bool] = lambda: True,
                 paused: bool = False, adaptive: Decider | None = None):
        self.bench, track, reorient, table = bench_parts
        groups = adaptive.candidates if adaptive is not None else groups  # adaptive: the design picks among them
        self.session, self.groups, self.sample = session, [parse_group(g) for g in groups], sample
        self.allow_motion = allow_motion
        self.adaptive = adaptive
        #: the adaptive run's decisions so far, each with whether it was taken from the log (a resumed run)
        self.decisions: list[tuple[Decision, bool]] = []
        grasps = adaptive.max_grasps if adaptive is not None else len(self.groups)
        self.progress = (0, grasps * repetitions, "starting")
        self.error: str | None = None
        self.stopped = False
        self._stop, self._running = threading.Event(), threading.Event()
        if not paused:
            self._running.set()
        self.bench.arm = MotionGate(self.bench.arm, self._refusal)
        self.bench.gripper = MotionGate(self.bench.gripper, self._refusal)
        world = getattr(self.bench, "world", None)
        self.recorder = None
        if rrd_name is not None and world is not None:
            self.recorder = _SessionProbeRecorder(session.path(rrd_name), live, world.scene.link_poses,
                                                  session.gripper.jaw_mm, table=table, sample=sample)
            world.listeners.append(self.recorder.world_listener)
        self.run_ = _SessionProbeRun(self.bench, track, reorient, sample, session.path("measurements.csv"),
                                     ProbeSettings(repetitions=repetitions), progress=self._on_progress,
                                     recorder=self.recorder)
        self.run_.live, self.run_.session = live, session
        self._thread: threading.Thread | None = None
        _ACTIVE.append(self)

    def _refusal(self) -> str | None:
        if self._stop.is_set():
            return "the operator pressed stop"
        if not self.allow_motion():
            return "arm motion is not enabled (tick 'enable arm motion' in the app)"
        return None

    def _on_progress(self, i: int, n: int, text: str) -> None:
        self.progress = (i, n, text)
        while not self._running.wait(0.2):  # paused: between grasps, the jaws open
            if self._stop.is_set():
                break
        if self._stop.is_set():
            raise _Stopped

    def run(self) -> None:
        """Run here (the caller's thread); errors are kept in ``error``, never raised."""
        try:
            if self.adaptive is None:
                self.run_.run(self.groups)
            else:
                AdaptiveProbe(self.run_, self.adaptive, self.session.gripper.name, on_decision=self._on_decision).run()
        except _Stopped:
            self.stopped = True
        except ProbeAborted as exc:
            self.stopped = self._stop.is_set()
            done = f"{self.progress[0]} of {self.progress[1]} grasps are logged; start again to resume"
            if self.stopped:
                self.error = f"stopped by the operator: the arm was stopped; {done}"
            elif isinstance(exc.__cause__, MotionRefused):
                self.error = f"{exc.__cause__}. Nothing moved; {done}"
            else:
                self.error = str(exc)
        except (HardwareError, OSError, ValueError) as exc:  # e.g. a calibration refused before anything moved
            self.error = str(exc)
        finally:
            if self.recorder is not None:
                self.recorder.close()

    def _on_decision(self, d: Decision, from_log: bool) -> None:
        self.decisions.append((d, from_log))
        if self.recorder is not None:
            self.recorder.decision(d.to_dict())
        if self.run_.live is not None:
            recording.log_text(self.run_.live, f"probing (adaptive): before grasp {d.step}: {d.why}")

    @property
    def complete(self) -> bool:
        """Every reading the run set out to take is logged: the fixed set's, or an adaptive
        run's up to a decision that stops it."""
        if self.alive:
            return False
        if self.adaptive is None:
            return wf.probing_complete(self.session, [g.name for g in self.groups], self.run_.settings.repetitions)
        return bool(self.decisions) and self.decisions[-1][0].stops

    def probed_groups(self) -> list[str]:
        """The groups with readings of this run's sample (the adaptive design's choice)."""
        df = self.session.log.readings()
        df = df[(df["sample"] == self.sample) & (df["gripper"] == self.session.gripper.name)]
        done = grasps_done(df, self.run_.settings.repetitions)[0]
        return [g.name for g in self.groups if g.name in done]

    def start(self) -> "BenchProbe":
        self._thread = threading.Thread(target=self.run, name="probe", daemon=True)
        self._thread.start()
        return self

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    def stop(self) -> None:
        self._stop.set()
        self._running.set()
        self.bench.stop()  # the arm at once (MotionGate passes stop through)

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)


def adaptive_decider(session: wf.Session, max_grasps: int = DEFAULT_MAX_GRASPS, sealed_air: bool = False) -> Decider:
    """The adaptive probing's design: stage 2 (physics) through the measurement model the
    estimation step's physics model reads the FEM through (``guided.measurement_model_for``: on
    the twin its hidden truth, labelled so; on the real bench the session's calibration, else
    the shipped one), the gripper's built-in surrogate table; at most ``max_grasps`` grasps."""
    truth = twin_measurement_model() if session.hidden is not None else None
    choice = wf.measurement_model_for(session, sealed_air, truth)
    return Decider(choice.calibration, session.gripper.name, max_grasps=max_grasps)


def decision_rows(decisions) -> list[dict]:
    """One row per decision of an adaptive run, for the app: the grasp, the group squeezed (or
    the stop), stage 2 on the readings before it, the ranked groups with their gains, and why."""
    rows = []
    for d, from_log in decisions:
        ranked = ", ".join(f"{r.group} {r.gain:.2f}{'=' if r.tied else ''}" for r in d.ranking) or "–"
        rows.append({"grasp": d.step, "squeezed": d.chosen or "(stop)", "stage 2 before it": d.answer,
                     "ranked (gain, bits)": ranked, "why": d.why + (" (decided before a restart)" if from_log else "")})
    return rows


_ACTIVE: list[BenchProbe] = []  # every probe run of this process, for the stop control
_MOTION = {"enabled": False}  # the real bench's "enable arm motion" switch, read at every command


def set_motion_enabled(enabled: bool) -> None:
    """The operator's switch: disabling it also stops every run (and its arm) at once."""
    _MOTION["enabled"] = bool(enabled)
    if not enabled:
        for r in _ACTIVE:
            if r.allow_motion is motion_enabled:
                r.stop()


def motion_enabled() -> bool:
    return _MOTION["enabled"]


def stop_all() -> int:
    """The app's stop control: every probe run stopped and its arm stopped. Returns how many
    runs were still going."""
    alive = [r for r in _ACTIVE if r.alive]
    for r in _ACTIVE:
        r.stop()
    return len(alive)


def next_rrd(session: wf.Session, stem: str) -> str:
    """``stem-N.rrd``: a resumed step never overwrites a recording."""
    return f"{stem}-{1 + len(list(session.folder.glob(f'{stem}-*.rrd')))}.rrd"


def calibrate_baseline(session: wf.Session, bench_parts, repetitions: int, live=None, allow_motion=lambda: True,
                       progress=None) -> dict:
    """The homogeneous cube squeezed by the probe routine (one grasp per location kind), its
    median depths per kind written to ``calibration/baseline.json``. HardwareError with the
    routine's message when it failed."""
    run = BenchProbe(session, bench_parts, wf.BASELINE_GROUPS, repetitions, sample=wf.BASELINE_SAMPLE, live=live,
                     rrd_name=next_rrd(session, "baseline"), allow_motion=allow_motion)
    if progress is not None:
        inner = run._on_progress
        run.run_.progress = lambda i, n, text: (progress(i, n, text), inner(i, n, text))
    run.run()
    if run.error:
        raise HardwareError(run.error)
    return wf.baseline_from_log(session, repetitions, bench=f"{type(run.bench).__name__} (hardware.probe)")

