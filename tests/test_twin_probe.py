"""The twin (SAPIEN scene, simulated gripper and cube) and the probe routine on it: depths from
the read-back gap and the tracked pose, noise, pose error, durability, resume, faults, refusals,
the FEM path once, and the commands."""

import datetime as dt
import json

import numpy as np
import pandas as pd
import pytest

from hardware.interfaces import CalibrationError
from hardware.probe import (
    PlanningError,
    ProbeAborted,
    ProbeRun,
    ProbeSettings,
    check_calibrations,
    plan_grasp,
)
from hardware.twin import FemCube, GripperTruth, TableCube, TwinNoise, build_sim_bench
from labcore.core.data import load_measurements
from labcore.core.locations import parse_group

ANSWERS = {"X:center": (0.8, 0.8), "Y:center": (1.0, 0.6), "Z:center": (2.0, 2.0)}


def _bench(scene, calibrations, cube=None, noise=None, seed=1, truth=None):
    truth = truth or GripperTruth.drawn(0)  # the bench-like twin: its fingers bend by δ₀ = 1 mm at F_MAX
    bench = build_sim_bench(cube if cube is not None else TableCube(ANSWERS), "G20", truth=truth,
                            noise=noise or TwinNoise.off(), seed=seed, gap_calibration=calibrations["gripper_gap"],
                            scene=scene)
    bench.calibrations = calibrations
    return bench


def _run(bench, path, reps=2, **kw):
    return ProbeRun(bench, bench.tracker.cube_pose, bench.reorient_cube, "S", path, ProbeSettings(repetitions=reps), **kw)


# -- the scene -----------------------------------------------------------------------------
def test_scene_ik_round_trips_and_collisions_see_the_jaws_in_the_cube(scene):
    T = scene.layout.cube_pose()
    goal = np.eye(4)
    goal[:3, :3] = np.column_stack([[0, 1, 0], [1, 0, 0], [0, 0, -1]])  # closing along y, approach down
    goal[:3, 3] = T[:3, 3]
    q = scene.inverse_kinematics(goal, np.zeros(6))
    assert q is not None
    assert np.allclose(scene.tool_pose(q), goal, atol=2e-4)
    assert scene.collisions(q, 0.080) == []  # open jaws around the cube
    hits = scene.collisions(q, 0.030)  # jaws inside the cube
    assert {"cube"} <= {b for pair in hits for b in pair[:2]}
    above = goal.copy()
    above[2, 3] = -0.05  # under the table top
    assert scene.inverse_kinematics(above, q) is None or scene.collisions(scene.inverse_kinematics(above, q), 0.08)


# -- the probe on the twin -----------------------------------------------------------------
@pytest.mark.parametrize("offset_mm", [0.0, 1.0])
def test_probe_reads_the_cube_depths_from_the_read_back_gap_and_tracked_pose(scene, calibrations, tmp_path, offset_mm):
    bench = _bench(scene, calibrations, truth=GripperTruth.drawn(0).with_offset(offset_mm))
    run = _run(bench, tmp_path / "run.csv", reps=2)
    recs = run.run(["X:center", "Y:center", "Z:center"])
    assert len(recs) == 6
    df = load_measurements(tmp_path / "run.csv")
    med = df.groupby("location")["depth_mm"].median()
    # noise off: the twin's answers back through gap calibration, encoder counts, FK and tracking;
    # the stop lands within the calibration's accuracy of F_MAX, which scales the depths; the
    # fingers' bending makes the read-back gap short by 2·δ₀, so each jaw reads δ₀ deeper
    for g, (dp, dm) in ANSWERS.items():
        assert med["+" + g] == pytest.approx(dp + offset_mm, rel=0.04, abs=0.03)
        assert med["-" + g] == pytest.approx(dm + offset_mm, rel=0.04, abs=0.03)
    raw = [json.loads(line) for line in (tmp_path / "run.csv.raw.jsonl").read_text().splitlines()]
    assert len(raw) == 6 and {"joint_rad", "current_ma", "gap_mm", "joint_reading", "T_base_cube"} <= set(raw[0])
    assert all(r["stopped_by"] == "current" for r in raw)
    # the Z grasps needed the cube turned (its Z faces were up/down)
    assert abs(bench.world.T_base_cube[2, 2]) < 0.1
    # (the seconds per grasp are a figure of bench/probe_twin.py, not a test's)
    assert len(run.grasp_seconds) == 6 and all(s > 0 for s in run.grasp_seconds)


def test_tracker_bias_moves_the_split_not_the_sum(scene, calibrations, tmp_path):
    bias = 0.3
    bench = _bench(scene, calibrations, noise=TwinNoise(0, 0, 0, 0, False, pose_error_mm=(bias, 0, 0)))
    _run(bench, tmp_path / "b.csv", reps=1).run(["X:center"])
    d = load_measurements(tmp_path / "b.csv").set_index("location")["depth_mm"]
    assert d["+X:center"] - d["-X:center"] == pytest.approx(2 * bias, abs=0.05)
    assert d["+X:center"] + d["-X:center"] == pytest.approx(1.6 + 2 * GripperTruth.drawn(0).offset_mm(), rel=0.04)


def test_repetitions_scatter_like_the_papers(scene, calibrations, tmp_path):
    bench = _bench(scene, calibrations, noise=TwinNoise(), seed=3)
    _run(bench, tmp_path / "n.csv", reps=8).run(["Y:center"])
    std = load_measurements(tmp_path / "n.csv").groupby("location")["depth_mm"].std()
    assert ((std > 0.02) & (std < 0.3)).all(), std


def test_a_fault_stops_the_arm_and_the_run_resumes_where_it_stopped(scene, calibrations, tmp_path):
    path = tmp_path / "r.csv"
    bench = _bench(scene, calibrations)
    bench.world.faults["move"] = 7  # the 7th move: during the third grasp
    with pytest.raises(ProbeAborted, match=r"X:center repetition 3: fault: joint3.*arm was stopped; 2 of 4.*again"):
        _run(bench, path, reps=4).run(["X:center"])
    assert bench.arm.stopped
    assert len(load_measurements(path)) == 4  # two complete grasps, nothing half-written
    # the crash of a grasp between its raw line and its second row: the row is rebuilt from the raw line
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n")
    progress = []
    _run(bench, path, reps=4, progress=lambda i, n, s: progress.append((i, n))).run(["X:center"])
    df = load_measurements(path)
    assert sorted(df["repetition"].unique()) == [1, 2, 3, 4] and len(df) == 8
    assert progress[0] == (2, 4) and progress[-1] == (4, 4)
    raw = [json.loads(x) for x in (tmp_path / "r.csv.raw.jsonl").read_text().splitlines()]
    rep2 = df[(df["repetition"] == 2) & (df["location"] == "-X:center")]["depth_mm"].item()
    assert rep2 == pytest.approx(raw[1]["depth_minus_mm"])


def test_probing_refuses_missing_or_stale_calibrations(scene, calibrations, tmp_path):
    bench = _bench(scene, calibrations)
    bench.calibrations = {"gripper_gap": calibrations["gripper_gap"]}
    with pytest.raises(CalibrationError, match="no gripper_force calibration"):
        check_calibrations(bench, ProbeSettings())
    moves = []
    bench.world.listeners.append(lambda w: moves.append(1))
    with pytest.raises(CalibrationError, match="no gripper_force calibration"):  # the run refuses too
        ProbeRun(bench, bench.tracker.cube_pose, bench.reorient_cube, "S", tmp_path / "c.csv").run(["X:center"])
    assert not moves
    old = calibrations["gripper_force"]
    stale = type(old)(**{**old.__dict__, "date": old.date - dt.timedelta(days=40)})
    bench.calibrations = {**calibrations, "gripper_force": stale}
    with pytest.raises(CalibrationError, match="40.0 days old"):
        check_calibrations(bench, ProbeSettings())
    check_calibrations(bench, ProbeSettings(max_calibration_age_days=60))


def test_planning_refuses_unsafe_grasps(scene):
    T = scene.layout.cube_pose()
    with pytest.raises(PlanningError, match="not horizontal"):
        plan_grasp(T, parse_group("Z:center"), "G20", table_z_m=0.0, open_gap_mm=85.0)
    with pytest.raises(PlanningError, match="above the table"):
        plan_grasp(T, parse_group("X:edge:-Z"), "G20", table_z_m=0.0, open_gap_mm=85.0)
    with pytest.raises(PlanningError, match="do not clear"):
        plan_grasp(T, parse_group("X:center"), "G20", table_z_m=0.0, open_gap_mm=55.0)
    plan = plan_grasp(T, parse_group("Y:off:+Z"), "G20", table_z_m=0.0, open_gap_mm=85.0)
    assert plan.T_base_grasp[2, 3] == pytest.approx(0.025 + 0.0075)
    assert plan.T_base_above[2, 3] > 0.05 + 0.01 + 0.015 - 1e-9  # jaws above the cube top


def test_the_fem_cube_answers_through_the_twin(scene, calibrations, tmp_path):
    from labcore.core.geometry import parse_cavity
    from sim.mesh import MeshSettings
    from sim.simulator import FemSimulator

    fem = FemSimulator(settings=MeshSettings().scaled(2.0), cache=tmp_path / "cache")
    cube = FemCube(parse_cavity("none"), "G20", fem, with_fields=True)
    answer = cube.answer(parse_group("X:center"))
    bench = _bench(scene, calibrations, cube=cube)
    _run(bench, tmp_path / "f.csv", reps=1).run(["X:center"])
    d = load_measurements(tmp_path / "f.csv").set_index("location")["depth_mm"]
    assert d["+X:center"] == pytest.approx(answer.depth_plus_mm + bench.world.truth.offset_mm(), rel=0.04)
    assert bench.world.hold is None and answer.fields is not None  # opened after the reading


def test_the_twin_camera_sees_the_cube_where_it_is(scene):
    from hardware.interfaces import Intrinsics
    from hardware.twin import SimCamera

    bench = build_sim_bench(None, "G20", scene=scene)
    k = Intrinsics(212, 120, 106.0, 106.0, 105.5, 59.5)
    frame = SimCamera(bench.world, k, noise=None).frame()
    T_cam_cube = np.linalg.inv(bench.camera.T_base_cam) @ bench.world.T_base_cube
    c = T_cam_cube[:3, 3]
    u, v = (k.matrix() @ c)[:2] / c[2]
    d = frame.depth_m[int(round(v)), int(round(u))]
    assert c[2] - 0.045 < d < c[2]  # a face of the cube, in front of its centre
    assert frame.depth_m.shape == (120, 212) and frame.color_bgr.dtype == np.uint8


@pytest.mark.parametrize("renderer", ["sapien", "ray-cast"])
def test_probe_with_the_cube_tracked_on_rendered_frames(scene, calibrations, tmp_path, renderer):
    """The bench's tracking path (hardware.cube_pose: tracker on RGB-D, the whole arm masked by
    FK and the hand-eye pose) on the twin's rendered frames, at half the D435's resolution to
    keep the test short: through SAPIEN when a Vulkan device exists, and through the ray-caster
    (which draws the same URDF links) everywhere."""
    from hardware.cube_pose import TrackedCube
    from hardware.render import d435_color_intrinsics
    from hardware.twin import SimCamera
    from sim.scene import render_device_status

    if renderer == "sapien" and not scene.render_ok:
        pytest.skip(render_device_status()[1])
    bench = _bench(scene, calibrations)
    camera = SimCamera(bench.world, d435_color_intrinsics(424, 240), use_sapien=renderer == "sapien")
    tracked = TrackedCube(camera, bench.arm, bench.gripper, bench.T_base_cam, 20.0)
    tracked.expect(bench.world.T_base_cube[:3, :3])
    ProbeRun(bench, tracked, bench.reorient_cube, "S", tmp_path / "i.csv", ProbeSettings(repetitions=1)).run(["Y:center"])
    d = load_measurements(tmp_path / "i.csv").set_index("location")["depth_mm"]
    d0 = bench.world.truth.offset_mm()  # the fingers' bending: each jaw reads δ₀ deeper
    assert d["+Y:center"] == pytest.approx(1.0 + d0, abs=0.3) and d["-Y:center"] == pytest.approx(0.6 + d0, abs=0.3)
    raw = json.loads((tmp_path / "i.csv.raw.jsonl").read_text().splitlines()[0])
    assert raw["tracking"]["pose"] == "fitted"  # mid-squeeze, not the last free pose held
    assert sorted(raw["tracking"]["faces_masked"]) == ["+y", "-y"]  # the jaws' faces were left out of the fit
    assert np.linalg.norm(np.subtract(raw["T_base_cube"], bench.world.T_base_cube)[:3, 3]) < 1.5e-3


def test_hand_eye_on_the_twin_recovers_the_camera(scene, tmp_path):
    """hardware.handeye driven through the twin's m750 (SAPIEN IK, collision-checked moves)
    on rendered frames, at 640 × 360 and the minimum 10 poses to keep it short."""
    from hardware import handeye
    from hardware.bench_commands import hand_eye, twin_for_hand_eye
    from hardware.render import d435_color_intrinsics
    from hardware.twin import SimCamera

    spec = handeye.BoardSpec()
    bench = twin_for_hand_eye("G20", spec, scene=scene)
    camera = SimCamera(bench.world, d435_color_intrinsics(640, 360))
    truth = camera.T_base_cam
    guess = truth.copy()
    guess[:3, 3] += [0.01, -0.01, 0.01]
    result = hand_eye(bench.arm, camera, camera.intrinsics, guess, bench.arm.reachable, tmp_path / "he.json", spec, n=10)
    assert handeye.rotation_deg(result.T_base_cam, truth) < 0.2
    assert np.linalg.norm(result.T_base_cam[:3, 3] - truth[:3, 3]) < 1e-3
    assert handeye.load_calibration(tmp_path / "he.json")[0].shape == (4, 4)


# -- the commands ------------------------------------------------------------------------------
def test_calibrate_then_probe_then_estimate_from_the_command_line(tmp_path, monkeypatch, capsys):
    from rerun.chunk import RrdReader

    from labcore.commands.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CAVITYLAB_CACHE", str(tmp_path / "cache"))
    assert main(["probe", "--sim", "none", "--out", "x.csv", "--repetitions", "1"]) == 1
    assert "no gripper_gap calibration" in capsys.readouterr().err
    assert main(["calibrate", "gripper"]) == 0
    assert (tmp_path / "calibrations" / "gripper_force_G20.json").exists()
    assert main(["probe", "--sim", "none", "--twin-seed", "3", "--out", "x.csv", "--repetitions", "1"]) == 1
    assert "not on this twin (seed 3)" in capsys.readouterr().err
    assert main(["probe", "--sim", "none", "--locations", "X:center,Y:center,Z:center", "--repetitions", "2",
                 "--out", "run.csv", "--sample", "M_full", "--record", "run.rrd", "--mesh-scale", "2", "--no-noise"]) == 0
    df = pd.read_csv("run.csv")
    assert len(df) == 12 and set(df["sample"]) == {"M_full"}
    schema = RrdReader("run.rrd").store().schema()
    assert {"rerun.archetypes.Mesh3D", "rerun.archetypes.Scalars", "rerun.archetypes.Transform3D",
            "rerun.archetypes.LineStrips3D"} <= set(schema.archetypes())
    # noise off: the bench-like twin reads M_full as the paper's bench (1.30 mm, the built-in baseline)
    assert main(["estimate", "run.csv", "--out", "est.json"]) == 0
    assert json.loads((tmp_path / "est.json").read_text())["results"][0]["family"] == "none"
    assert main(["probe", "--sim", "none", "--locations", "Q:center", "--out", "run.csv"]) == 2
    assert main(["probe", "--sim", "none", "--twin-young", "-1", "--out", "run.csv"]) == 2
    assert "--twin-young" in capsys.readouterr().err
    # the real bench: same calibration files, no arm on the port -> a clear message, exit 1
    (tmp_path / "bench.toml").write_text('[arm]\nport = "/dev/ttyNO-SUCH-ARM"\n')
    capsys.readouterr()
    assert main(["probe", "--bench", "bench.toml", "--out", "real.csv"]) == 1
    assert "was made on the twin, not on this gripper" in capsys.readouterr().err
    for f in (tmp_path / "calibrations").glob("*.json"):  # as if calibrated at the bench
        f.write_text(f.read_text().replace('"source": "twin"', '"source": "bench"'))
    assert main(["probe", "--bench", "bench.toml", "--out", "real.csv"]) == 1
    assert "no arm at /dev/ttyNO-SUCH-ARM" in capsys.readouterr().err
