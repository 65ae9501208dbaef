"""What the bench commands do (``hardware.commands`` registers them with ``labcore.commands.cli``):

    probe (--sim CAVITY | --bench CONFIG) --gripper G20 --locations X:center,Y:center,Z:center
          --repetitions 10 --out run.csv [--record run.rrd]
    calibrate gripper [--sim | --bench CONFIG] [--gap | --force] [--out-dir calibrations]
    calibrate hand-eye | camera …

``--sim`` (the default for ``calibrate``) runs on the simulated twin (``hardware.twin``): the
twin's gripper is drawn from ``--twin-seed`` (its hidden relations), the calibration file
remembers the seed, and ``probe --sim`` refuses a calibration made on another twin gripper.
The table ``probe`` writes is read by ``estimate`` and ``correct`` as it is.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import importlib
import json
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np
from rich.table import Table

from labcore.core import atomic
from labcore.commands import next as next_command
from labcore.commands.console import EXIT_FAILURE, EXIT_OK, err_console, progress_reporter
from labcore.core.geometry import parse_cavity
from labcore.core.locations import GRIPPERS, LocationError, parse_group, parse_location
from labcore.core.outputs import check_output_path
from labcore.models import physics_session
from labcore.stages import next_grasp
from labcore.stages.next_grasp import Decision
from sim.fem import ConvergenceError
from sim.m750 import FINGER_JOINT, finger_q_for_gap_m
from sim.mesh import MeshingError, MeshSettings
from sim.simulator import FemSimulator

from . import handeye, probe_log
from .adaptive import AdaptiveProbe, Decider
from .bench_config import ConfigError, load_bench_config
from .commands import DEFAULT_LOCATIONS
from .cube_pose import TrackedCube
from .gripper_calibration import (DEFAULT_MAX_AGE_DAYS, FORCE_CURRENTS_MA, GAP_POSITIONS, calibrate_force, calibrate_gap,
                                  load_calibration, prompt_number)
from .interfaces import CalibrationError, DeviceMissing, HardwareError
from .probe import ProbeAborted, ProbeRun, ProbeSettings
from .probe_record import ProbeRecorder
from .real_bench import load_calibrations, open_real_arm_and_camera, open_real_bench, open_real_gripper
from .twin import (TWIN_E_MPA, TWIN_OFFSET_MM, FemCube, GripperTruth, LoadCell, TwinNoise, build_sim_bench,
                   sim_caliper, sim_load_cell)



out_console = next_command.out_console  # the tables on stdout, as `next` prints them


class UsageError(ValueError):
    """Bad command-line input (exit code 2)."""


# -- shared -----------------------------------------------------------------------------------
def _groups(text: str) -> list:
    out = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        try:
            g = parse_location(part).group if part[0] in "+-" else parse_group(part)
        except LocationError as exc:
            raise UsageError(f"--locations: {exc}") from None
        if g not in out:
            out.append(g)
    if not out:
        raise UsageError("--locations is empty (e.g. X:center,Y:center,Z:center)")
    return out


def _gripper(name: str) -> str:
    g = name.strip().upper()
    if g not in GRIPPERS:
        raise UsageError(f"--gripper must be one of {', '.join(GRIPPERS)}, got {name!r}")
    return g


def _noise(args) -> TwinNoise:
    if args.no_noise:
        noise = TwinNoise.off()
    else:
        noise = TwinNoise()
    if args.pose_error:
        try:
            xyz = tuple(float(v) for v in args.pose_error.split(","))
        except ValueError:
            xyz = ()
        if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
            raise UsageError(f"--pose-error is the tracker's bias 'DX,DY,DZ' in mm (cube frame), got {args.pose_error!r}")
        noise = TwinNoise(**{**noise.__dict__, "pose_error_mm": xyz})
    return noise


def _twin_model(args) -> tuple[float, float]:
    """(E in MPa, δ₀ in mm) of the twin's hidden measurement model: --twin-young, --twin-offset."""
    e = TWIN_E_MPA if args.twin_young is None else args.twin_young
    d0 = TWIN_OFFSET_MM if args.twin_offset is None else args.twin_offset
    if not (math.isfinite(e) and 0.02 <= e <= 5.0):
        raise UsageError(f"--twin-young is the twin cube's modulus in MPa, between 0.02 and 5, got {e}")
    if not (math.isfinite(d0) and 0.0 <= d0 <= 5.0):
        raise UsageError(f"--twin-offset is δ₀ in mm per jaw, between 0 and 5, got {d0}")
    return e, d0


def _calibration_files(out_dir: str, gripper: str) -> dict:
    d = Path(out_dir)
    return {"gripper_gap": d / f"gripper_gap_{gripper}.json", "gripper_force": d / f"gripper_force_{gripper}.json"}


def _bar_progress(total_hint: int, description: str):
    """(callback, close): the CLI's progress reporter (a rich bar on a terminal, plain lines
    otherwise), opened here and closed by the caller."""
    reporter = progress_reporter(description)
    return reporter.__enter__(), lambda: reporter.__exit__(None, None, None)


# -- probe --------------------------------------------------------------------------------------
def _sim_inputs(args, gripper: str):
    """(cavity, calibrations, E, δ₀) of ``probe --sim``, checked; nothing built or solved yet."""
    try:
        cavity = parse_cavity(args.sim)
    except ValueError as exc:
        raise UsageError(f"--sim: {exc}") from None
    if not cavity.is_feasible(w_min=0.5):
        raise UsageError(f"--sim {args.sim}: the cavity does not fit in the 50 mm cube (walls under 0.5 mm)")
    if not (math.isfinite(args.mesh_scale) and 0.25 <= args.mesh_scale <= 8):
        raise UsageError(f"--mesh-scale must be between 0.25 and 8, got {args.mesh_scale}")
    e_mpa, offset_mm = _twin_model(args)
    files = _calibration_files(args.calibrations, gripper)
    cals = {k: load_calibration(p, k, gripper=gripper, max_age_days=args.max_calibration_age) for k, p in files.items()}
    for kind, cal in cals.items():
        if cal.source != "twin" or int(cal.extra.get("twin_seed", -1)) != args.twin_seed:
            raise CalibrationError(f"{files[kind]} was made on {cal.source} gripper (twin seed "
                                   f"{cal.extra.get('twin_seed')}), not on this twin (seed {args.twin_seed}): "
                                   f"run `python -m labcore calibrate gripper --twin-seed {args.twin_seed}`")
    return cavity, cals, e_mpa, offset_mm


def _sim_bench_for_probe(args, gripper: str, cavity, cals, e_mpa: float, offset_mm: float):
    fem = FemSimulator(settings=MeshSettings().scaled(args.mesh_scale), cache=args.cache_dir or True)
    cube = FemCube(cavity, gripper, fem, with_fields=bool(args.record), e_mpa=e_mpa)
    truth = GripperTruth.drawn(args.twin_seed).with_offset(offset_mm, GRIPPERS[gripper].f_max_n)
    bench = build_sim_bench(cube, gripper, truth=truth, noise=_noise(args), seed=args.seed,
                            gap_calibration=cals["gripper_gap"])
    bench.calibrations = cals
    return bench, cube


def _sim_tracking(bench, how: str):
    """(track, reorient) on the twin: the tracker stand-in (true pose + tracker noise), or the
    real tracking code on rendered frames (``images``: a few seconds per grasp here)."""
    if how == "twin":
        return bench.tracker.cube_pose, bench.reorient_cube
    tracked = TrackedCube(bench.camera, bench.arm, bench.gripper, bench.T_base_cam, bench.gripper.jaw_side_mm)
    tracked.expect(bench.world.T_base_cube[:3, :3])  # the operator knows how the cube was put down

    def reorient(axis: int) -> None:
        bench.reorient_cube(axis)
        tracked.expect(bench.world.T_base_cube[:3, :3])
    return tracked, reorient


def _prefetch_fem(cube, groups) -> None:
    """Solve (or read from the cache) the hidden cube's FEM grasps before the arm moves."""
    cb, close = _bar_progress(len(groups), "FEM cube")
    try:
        for i, g in enumerate(groups):
            t0 = time.perf_counter()
            try:
                a = cube.answer(g)
            except (ConvergenceError, MeshingError) as exc:
                raise HardwareError(f"twin: the FEM cube has no answer for {g.name}: {exc}") from exc
            cb(i + 1, len(groups), f"{g.name}: {a.depth_plus_mm:.2f}/{a.depth_minus_mm:.2f} mm "
                                   f"({time.perf_counter() - t0:.1f} s)")
            if a.extrapolated:
                err_console.print(f"warning: {g.name}: F_MAX lies beyond the FEM's stable range; the twin's depths "
                                  "there are extrapolated (sim.grasp)", markup=False, highlight=False)
    finally:
        close()


def _probe_identity(args, gripper: str, groups, sample: str, cals: dict, cavity=None, twin: tuple | None = None,
                    adaptive: Decider | None = None):
    """What makes a probe run the same run (``hardware.probe_log``): a resumed log must match it."""
    common = dict(sample=sample, gripper=gripper, calibrations=probe_log.calibration_identity(cals),
                  locations=[g.name for g in groups], repetitions=args.repetitions,
                  adaptive=None if adaptive is None else adaptive.identity())
    if args.bench:
        return probe_log.identity(source="bench", bench_config={"sha256": probe_log.file_hash(Path(args.bench))},
                                  **common)
    e_mpa, offset_mm = twin
    return probe_log.identity(source="sim", cavity=str(cavity), twin={
        "twin_seed": args.twin_seed, "seed": args.seed, "young_mpa": e_mpa, "offset_mm": offset_mm,
        "mesh_scale": args.mesh_scale, "noise": dataclasses.asdict(_noise(args)), "tracking": args.tracking}, **common)


def check_adaptive_args(args) -> None:
    """--adaptive's options, before anything is read: it picks the groups itself, and its own
    options mean nothing without it (refused, not ignored)."""
    if not args.adaptive:
        given = [opt for opt, v in (("--max-grasps", args.max_grasps), ("--draws", args.draws),
                                    ("--model-calibration", args.model_calibration)) if v is not None]
        if given:
            raise UsageError(f"{', '.join(given)} only with --adaptive")
        return
    if args.locations is not None:
        raise UsageError("--adaptive picks the location groups itself (the groups the gripper's surrogate table "
                         "covers): leave out --locations, or leave out --adaptive to probe a fixed set")
    if args.max_grasps is not None and args.max_grasps < 1:
        raise UsageError(f"--max-grasps must be ≥ 1 (grasps, each with its --repetitions), got {args.max_grasps}")
    if args.draws is not None and not 0 < args.draws <= next_grasp.MAX_DRAWS:
        raise UsageError(f"--draws must be between 1 and {next_grasp.MAX_DRAWS}, got {args.draws}")


def _decider(args, gripper: str) -> Decider | None:
    """The adaptive probe's decision (None without --adaptive): the gripper's built-in surrogate
    table and the measurement model of ``--model-calibration`` (default: the shipped one)."""
    if not args.adaptive:
        return None
    try:
        calibration = physics_session.load_model_calibration(args.model_calibration)
    except (OSError, ValueError) as exc:
        raise UsageError(f"--model-calibration {args.model_calibration}: {exc}") from None
    decider = Decider(calibration, gripper, max_grasps=args.max_grasps or next_grasp.DEFAULT_MAX_GRASPS,
                      draws=args.draws or next_grasp.DEFAULT_DRAWS)
    try:
        decider.table
    except FileNotFoundError as exc:
        raise UsageError(f"--adaptive: {exc}") from None
    return decider


def _probe_groups(args, decider: Decider | None) -> list:
    """The groups the run may squeeze: --locations, or the adaptive design's candidates."""
    if decider is None:
        return _groups(args.locations or DEFAULT_LOCATIONS)
    return [parse_group(g) for g in decider.candidates]


def cmd_probe(args) -> int:
    gripper = _gripper(args.gripper)
    check_adaptive_args(args)
    if args.repetitions < 1:
        raise UsageError(f"--repetitions must be ≥ 1, got {args.repetitions}")
    settings = ProbeSettings(repetitions=args.repetitions, max_calibration_age_days=args.max_calibration_age)
    check_output_path(args.record, "--record")
    # every output is checked before the bench is opened or the FEM runs (probe_log: never
    # write into a file that is not a log of this same run)
    if args.bench:
        cfg = load_bench_config(args.bench)
        gripper = cfg.gripper
        decider = _decider(args, gripper)
        groups = _probe_groups(args, decider)
        sample = (args.sample or "sample").strip()
        this = _probe_identity(args, gripper, groups, sample, load_calibrations(cfg), adaptive=decider)
        state = probe_log.check_out(args.out, this)
        bench, track, reorient, _ = open_real_bench(cfg, args)  # its sample name is args.sample too
        cube = None
    else:
        decider = _decider(args, gripper)
        groups = _probe_groups(args, decider)
        cavity, cals, e_mpa, offset_mm = _sim_inputs(args, gripper)
        sample = (args.sample or args.sim).strip()  # as the log will hold it (validate_readings strips)
        this = _probe_identity(args, gripper, groups, sample, cals, cavity, (e_mpa, offset_mm), adaptive=decider)
        state = probe_log.check_out(args.out, this)
        bench, cube = _sim_bench_for_probe(args, gripper, cavity, cals, e_mpa, offset_mm)
        track, reorient = _sim_tracking(bench, args.tracking)
        _prefetch_fem(cube, groups)  # every candidate of an adaptive run: the FEM before the arm moves
    recorder = _probe_recorder(args, bench, cube, gripper, sample)
    total = (decider.max_grasps if decider else len(groups)) * args.repetitions
    cb, close = _bar_progress(total, "probe")
    try:
        probe_log.start(args.out, this, state)  # the run's identity, before the table's first byte
        run = ProbeRun(bench, track, reorient, sample, Path(args.out), settings, progress=cb, recorder=recorder)
        if decider is None:
            run.run(groups)
        else:
            decisions = AdaptiveProbe(run, decider, gripper, on_decision=_decision_shown(recorder)).run()
    except ProbeAborted as exc:
        err_console.print(f"error: {exc}", markup=False, highlight=False)
        return EXIT_FAILURE
    finally:
        close()
        if recorder is not None:
            recorder.close()
    if decider is not None:
        print_adaptive_summary(decisions)
    _print_probe_summary(run, groups)
    _held_note(run)
    return EXIT_OK


def _probe_recorder(args, bench, cube, gripper: str, sample: str):
    """The run's Rerun recording (``--record``), or None."""
    if not args.record:
        return None
    scene = bench.world.scene if cube is not None else None
    lay = scene.layout if scene is not None else None
    table = None if lay is None else ([*lay.table_center_xy_m, lay.table_z_m - lay.table_size_m[2] / 2],
                                      [v / 2 for v in lay.table_size_m])
    link_poses = scene.link_poses if scene is not None else _real_link_poses(bench)
    recorder = ProbeRecorder(args.record, link_poses, GRIPPERS[gripper].jaw_mm, table=table, sample=sample)
    if cube is not None:
        bench.world.listeners.append(recorder.world_listener)
    return recorder


def _held_note(run: ProbeRun) -> None:
    """Which squeezed cube poses were the last good pose held (the image tracker's), if any."""
    records = [r for r in run.raw.records() if r.get("sample") == run.sample]
    held = [f"{r['group']} #{r['repetition']}" for r in records if r.get("tracking", {}).get("pose") == "held"]
    if held:
        err_console.print(f"note: {len(held)} of {len(records)} squeezed cube poses were the last good pose held by the "
                          f"jaws (too little of the cube visible to fit): {', '.join(held)}; see 'tracking' in "
                          f"{run.raw.path}", markup=False, highlight=False)


# -- the adaptive probe's output ----------------------------------------------------------------
def _decision_shown(recorder):
    """The callback that shows each decision as it is made: its ranking and choice on stdout
    (each stage-2 note once on stderr), and in the recording's log when there is one."""
    noted: set[str] = set()

    def show(d: Decision, from_log: bool) -> None:
        title = f"grasp {d.step}{' (decided before the restart, from the log)' if from_log else ''}: {_stage2_text(d)}"
        if d.ranking:
            out_console.print(next_command.ranking_table(title, [r.to_dict() for r in d.ranking]))
        else:
            out_console.print(title, markup=False, highlight=False)
        out_console.print(f"{'→' if d.chosen else '■'} {d.why}", markup=False, highlight=False)
        for note in d.notes:
            if note not in noted:
                noted.add(note)
                err_console.print(f"note: {note}", markup=False, highlight=False)
        if recorder is not None:
            recorder.decision(d.to_dict())
    return show


def _stage2_text(d: Decision) -> str:
    return d.answer if d.family is None else f"{d.answer}; {d.status}"


def print_adaptive_summary(decisions: list[Decision]) -> None:
    """One row per decision: the group squeezed, stage 2 before it, why; then why it stopped and
    the time per decision."""
    t = Table(title="adaptive probe: the decisions")
    for c in ("grasp", "squeezed", "stage 2 before it", "top gain, bits"):
        t.add_column(c)
    for d in decisions:
        top = f"{d.ranking[0].gain:.2f} ({d.ranking[0].group})" if d.ranking else "–"
        t.add_row(str(d.step), d.chosen or "(stop)", _stage2_text(d), top)
    out_console.print(t)
    out_console.print(decisions[-1].why, markup=False, highlight=False)
    timed = [d.seconds for d in decisions if d.ranking]
    if timed:
        err_console.print(f"{len(timed)} ranked decisions, {statistics.mean(timed):.2f} s each on average (max "
                          f"{max(timed):.2f} s): stage 2 and the ranking", markup=False, highlight=False)


def _real_link_poses(bench):
    """Link poses of the real arm from its URDF kinematics (hardware.kinematics), fingers at the gap."""
    kin = bench.arm.kinematics
    return lambda q, gap_m: kin.link_poses(q, {FINGER_JOINT: finger_q_for_gap_m(gap_m)})


def _print_probe_summary(run: ProbeRun, groups) -> None:
    """Per jaw, over this run's sample and gripper only (never pooled with other rows)."""
    df = run.log.readings()
    df = df[(df["sample"] == run.sample) & (df["gripper"] == run.bench.gripper_name)]
    for g in groups:
        for sign in "+-":
            d = df[df["location"] == sign + g.name]["depth_mm"].astype(float)
            if len(d):
                err_console.print(f"{run.sample}/{run.bench.gripper_name} {sign}{g.name}: median {d.median():.3f} mm, "
                                  f"std {d.std(ddof=1) if len(d) > 1 else 0:.3f} mm over {len(d)}",
                                  markup=False, highlight=False)
    if run.grasp_seconds:
        err_console.print(f"{len(run.grasp_seconds)} grasps, {statistics.mean(run.grasp_seconds):.3f} s per grasp "
                          f"(wall time, FEM cached); table: {run.log_path}", markup=False, highlight=False)


# -- calibrate ------------------------------------------------------------------------------
def _twin_for_calibration(args, gripper: str):
    bench = build_sim_bench(None, gripper, truth=GripperTruth.drawn(args.twin_seed), noise=TwinNoise(), seed=args.seed)
    return bench


def _check_out_dir(out_dir: str) -> None:
    """``--out-dir`` before any work: a folder (made if missing, but only inside one that exists) we can write in."""
    d = Path(out_dir)
    if d.exists() and not d.is_dir():
        raise UsageError(f"--out-dir {d}: is a file, not a folder")
    where = d if d.exists() else d.parent
    if not where.is_dir():
        raise UsageError(f"--out-dir {d}: the folder {where} does not exist (make it first, or check the path)")
    if not os.access(where, os.W_OK | os.X_OK):
        raise UsageError(f"--out-dir {d}: cannot write in {where}")


def cmd_calibrate(args) -> int:
    _check_out_dir(args.out_dir)
    if args.what == "gripper":
        return _calibrate_gripper(args)
    if args.what == "camera":
        return _calibrate_camera(args)
    return _calibrate_hand_eye(args)


def board_mount(spec: handeye.BoardSpec) -> np.ndarray:
    """T_tool_board: the board held by the jaws, centred 30 mm beyond the tool centre, its
    printed side facing out along the tool's z (away from the hand)."""
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # the board's −z (its printed side) along the tool's +z
    w, h = spec.size_m
    T[:3, 3] = [-w / 2, h / 2, 0.03]
    return T


def twin_for_hand_eye(gripper: str, spec: handeye.BoardSpec, *, twin_seed: int = 0, seed: int = 1, scene=None):
    """The twin ready for the hand-eye calibration: the table cleared, the board in the jaws."""
    bench = build_sim_bench(None, gripper, truth=GripperTruth.drawn(twin_seed), seed=seed, scene=scene)
    bench.world.remove_cube()
    bench.world.gap_mm = 30.0  # the jaws hold the board's edge
    mount = board_mount(spec)
    bench.world.carried.append(lambda T: [spec.scene_object(T @ mount)])
    return bench


def hand_eye(arm, camera, intrinsics, guess, reachable, out: Path, spec: handeye.BoardSpec, *, n: int = 15,
             settle_s: float = 0.0, progress=None):
    """Choose the poses, visit them, solve, write the file (``hardware.handeye``)."""
    # the board 0.28-0.5 m from the camera: where the m750 can hold it facing a camera that
    # looks at the cube from 0.5 m (farther poses are mostly out of the arm's reach)
    poses = handeye.choose_poses(guess, board_mount(spec), intrinsics, reachable, spec=spec, n=n,
                                 distance_m=(0.28, 0.50))
    on_view = None if progress is None else (lambda k, frame, view: progress(k + 1, n, "board" if view else "no board"))
    samples = handeye.collect_samples(arm, camera, poses, intrinsics, spec, settle_s=settle_s, on_view=on_view)
    result = handeye.calibrate(samples, intrinsics, spec)
    handeye.write_calibration(out, result, samples, intrinsics, spec)
    return result


def _calibrate_hand_eye(args) -> int:
    """Eye-to-hand with the ChArUco board in the gripper: poses chosen for conditioning and
    reachability, visited, solved, written with residuals."""
    spec = handeye.BoardSpec()
    out = Path(args.out_dir) / "hand_eye.json"
    if args.bench:

        arm, camera, reachable = open_real_arm_and_camera(load_bench_config(args.bench))
        intrinsics = camera.frame().intrinsics
        view = handeye.detect_board(camera.frame().color_bgr, intrinsics, spec)
        if view is None:
            raise CalibrationError("the board is not in view: put the arm where the camera sees the board, then "
                                   "run again (its first view gives the rough camera pose)")
        guess, truth = handeye.rough_camera_pose(arm.tool_pose(), view, board_mount(spec)), None
    else:
        bench = twin_for_hand_eye(_gripper(args.gripper), spec, twin_seed=args.twin_seed, seed=args.seed)
        arm, camera, reachable = bench.arm, bench.camera, bench.arm.reachable
        intrinsics, truth = camera.intrinsics, camera.T_base_cam
        guess = truth.copy()  # a rough guess, ~20 mm off (as from one view)
        guess[:3, 3] += np.random.default_rng(args.seed).normal(0, 0.02 / np.sqrt(3), 3)
    cb, close = _bar_progress(15, "hand-eye poses")
    try:
        result = hand_eye(arm, camera, intrinsics, guess, reachable, out, spec, settle_s=0.5 if args.bench else 0.0,
                          progress=cb)
    finally:
        close()
    print(f"hand-eye: {result.summary()} -> {out}")
    if truth is not None:
        err_deg = handeye.rotation_deg(result.T_base_cam, truth)
        err_mm = float(np.linalg.norm(result.T_base_cam[:3, 3] - truth[:3, 3]) * 1000)
        print(f"against the twin's true camera pose: {err_deg:.3f}° and {err_mm:.2f} mm")
    return EXIT_OK


def _calibrate_camera(args) -> int:
    """The camera's intrinsics and depth scale, as the device reports them (the D435i is
    factory-calibrated), written with the date: the twin's camera, or the real one."""
    if args.bench:
        cfg = load_bench_config(args.bench)
        realsense = importlib.import_module("hardware.realsense")
        cam = realsense.RealSenseCamera(serial=cfg.camera_serial or None)
        try:
            frame = cam.frame()
            depth_scale = float(getattr(cam, "depth_scale_m", math.nan))
        finally:
            cam.close()
        source, T_base_cam = "bench", None
    else:
        bench = build_sim_bench(None, _gripper(args.gripper), seed=args.seed)
        frame, source = bench.camera.frame(), "twin"
        depth_scale, T_base_cam = 0.001, bench.camera.T_base_cam.tolist()
    k = frame.intrinsics
    valid = float((frame.depth_m > 0).mean())
    out = {"schema": "cavitylab.camera", "version": 1, "kind": "camera", "date": _now_iso(), "source": source,
           "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "ppx": k.ppx, "ppy": k.ppy,
                          "coeffs": list(k.coeffs)},
           "depth_scale_m": depth_scale, "valid_depth_fraction": valid, "T_base_cam_nominal": T_base_cam}
    path = Path(args.out_dir) / "camera.json"
    atomic.write_text(path, json.dumps(out, indent=1))  # temp file and rename
    print(f"camera: {k.width}x{k.height}, fx {k.fx:.1f} px, {100 * valid:.0f} % valid depth -> {path}")
    return EXIT_OK


def _now_iso() -> str:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat()


def _calibrate_gripper(args) -> int:
    gripper = _gripper(args.gripper)
    files = _calibration_files(args.out_dir, gripper)
    do_gap, do_force = (not args.force_only), (not args.gap_only)
    if args.bench:

        grip = open_real_gripper(load_bench_config(args.bench))
        measure_gap = lambda r: prompt_number(input, f"caliper gap between the jaws at reading {r.joint_reading:.2f}", "mm")  # noqa: E731
        measure_force = lambda r: prompt_number(input, f"load-cell force at {r.current_ma:.0f} mA", "N")  # noqa: E731
        source, extra, world = "bench", {}, None
    else:
        bench = _twin_for_calibration(args, gripper)
        world, grip = bench.world, bench.gripper
        measure_gap, measure_force = sim_caliper(world), sim_load_cell(world)
        source, extra = "twin", {"twin_seed": args.twin_seed}
    if do_gap:
        readings = np.linspace(grip.open_reading, grip.closed_reading, GAP_POSITIONS)
        cb, close = _bar_progress(len(readings), "gap calibration")
        try:
            gap = calibrate_gap(grip, readings, measure_gap, gripper_name=gripper, source=source, progress=cb)
        finally:
            close()
        gap.extra.update(extra)
        gap.write(files["gripper_gap"])
        print(f"gap calibration: {len(gap.points)} points, rms residual {gap.rms_residual:.3f} mm -> {files['gripper_gap']}")
    if do_force:
        gap_cal = load_calibration(files["gripper_gap"], "gripper_gap", gripper=gripper,
                                   max_age_days=DEFAULT_MAX_AGE_DAYS)
        if hasattr(grip, "gap"):  # hardware.myarm.MyGripper
            grip.gap = gap_cal
        else:
            grip.gap_calibration = gap_cal
        if world is not None:
            world.fixture = LoadCell()
        else:
            input("put the load cell between the jaws, then press Enter ")
        cb, close = _bar_progress(len(FORCE_CURRENTS_MA), "force calibration")
        try:
            force = calibrate_force(grip, FORCE_CURRENTS_MA, measure_force, gripper_name=gripper, source=source,
                                    f_max_n=GRIPPERS[gripper].f_max_n, progress=cb)
        finally:
            close()
        force.extra.update(extra)
        force.write(files["gripper_force"])
        print(f"force calibration: {len(force.points)} points, rms residual {force.rms_residual:.3f} N, stop at "
              f"{force.extra['stop_current_ma']:.1f} mA for {GRIPPERS[gripper].f_max_n:g} N -> {files['gripper_force']}")
    return EXIT_OK
