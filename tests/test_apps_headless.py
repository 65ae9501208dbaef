"""The apps run headless (``app.run()`` with UI elements overridden by fast settings), end to end
on the simulated twin: the gripper and hand-eye calibrations run on the twin, the probe routine
(``hardware.probe``) squeezes the FEM cube, the shipped stage-1 table, the coarsest FEM mesh for
probing and correction, two repetitions. About a minute cold."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from hardware import session_bench as hb
from labcore import guided_session as wf
from labcore.geometry import parse_cavity

ROOT = Path(__file__).resolve().parents[1]
HIDDEN = "M_cuboid"


class Value:
    """Stands in for a UI element: a clicked run button, a chosen option."""

    def __init__(self, value):
        self.value = value


def session_defs(root: Path, hidden: str = HIDDEN, bench: str = "simulated") -> dict:
    clicked = {name: Value(True) for name in ("start", "run_gripper", "run_hand_eye", "run_calibration", "run_selection",
                                              "run_probing", "run_estimation", "run_correction")}
    settings = dict(bench=Value(bench), hidden_choice=Value(hidden), root=Value(str(root)), resume_id=Value(""),
                    mesh_scale=Value(4.0), sealed_air=Value(False), repetitions=Value(2),
                    bench_config=Value(str(root / "no-such-bench.toml")), arm_enabled=Value(False))
    # the stage-1 table shipped with the package (the browser test builds one with FEM instead)
    return {**clicked, **settings, "gripper_source": Value("twin"), "gap_file": Value(""), "force_file": Value(""),
            "hand_eye_file": Value(""), "table_source": Value("shipped"), "kinds": Value(["center", "off", "edge"]),
            "pause": Value(0), "use_mass": Value("default"), "estimation_model": Value("auto"), "iterations": Value(1),
            "probe_wait": True}


@pytest.fixture(scope="module")
def session_run(tmp_path_factory):
    from apps.session import app

    root = tmp_path_factory.mktemp("recordings")
    _, defs = app.run(defs=session_defs(root))
    return root, defs


def test_shipped_stage1_table_selects_the_centre_grasps():
    table = wf.shipped_table("G20")
    assert table is not None and len(table) == 648  # 12 hypotheses × 54 locations
    assert wf.shipped_table("G25") is None
    sel = wf.select_minimal_set(table, "G20")
    assert sel.reached_threshold and set(sel.selected) == {"X:center", "Y:center", "Z:center"}


def test_session_app_runs_all_five_steps(session_run):
    root, defs = session_run
    session = defs["session"]
    assert session.folder.parent == root
    for name in ("session.json", "calibration/gripper_gap_G20.json", "calibration/gripper_force_G20.json",
                 "calibration/hand_eye.json", "calibration/baseline.json", "stage1_table.csv", "selection.json",
                 "measurements.csv", "measurements.csv.raw.jsonl", "baseline-1.rrd", "probe-1.rrd", "estimate.json",
                 "correction.json", "results.json", "session-1.rrd"):
        assert session.path(name).exists(), name
    results = json.loads(session.path("results.json").read_text())
    truth = parse_cavity(HIDDEN)
    assert results["final"]["truth"] == str(truth)
    assert results["final"]["family"] == truth.family  # the coarse FEM twin still tells a cuboid
    # every reading went through the log: 2 repetitions × 2 jaws × the chosen grasps, with its raw signals
    readings = session.log.readings()
    hidden = readings[readings["sample"] == wf.SAMPLE]
    assert len(hidden) == 2 * 2 * len(defs["override"].value)
    assert set(defs["override"].value) == set(defs["selection"].selected)
    raw = [json.loads(line) for line in session.path("measurements.csv.raw.jsonl").read_text().splitlines()]
    assert {(r["group"], r["repetition"]) for r in raw if r["sample"] == wf.SAMPLE} == {
        (g, k) for g in defs["override"].value for k in (1, 2)}
    assert all(r["stopped_by"] == "current" and len(r["joint_rad"]) == 6 for r in raw)
    baseline = readings[readings["sample"] == wf.BASELINE_SAMPLE]
    assert len(baseline) == 2 * 2 * len(wf.BASELINE_GROUPS)
    # the twin's calibration: the gripper's points and fit, the hand-eye residuals
    assert defs["gripper_cals"]["gripper_force"].extra["stop_current_ma"] > 0
    assert len(defs["hand_eye_rows"]) == 10


def test_session_recording_has_every_step(session_run):
    _, defs = session_run
    rrd = defs["session"].path("session-1.rrd")
    paths = set(RrdReader(str(rrd)).store().schema().entity_paths())
    assert {"/world/cube/outline", "/world/selection/jaws", "/world/probe/jaws", "/world/session/estimate",
            "/world/session/corrected_final", "/world/session/deformed/deformed", "/world/session/truth",
            "/plots/session/bic", "/plots/selection/margin"} <= paths
    assert any(p.startswith("/plots/probe/depth_mm/") for p in paths)
    # the probe routine's bench, live in the session stream: the arm moving, the jaws, the cube
    assert {"/bench/world/arm/chain", "/bench/world/arm/gripper_left/pad", "/bench/world/tracked_cube",
            "/bench/world/cube/deformed"} <= paths
    probe = set(RrdReader(str(defs["session"].path("probe-1.rrd"))).store().schema().entity_paths())
    assert {"/world/arm/chain", "/world/tracked_cube", "/world/cube/deformed"} <= probe
    assert any(p.startswith("/plots/depth_mm/") for p in probe) and any(p.startswith("/plots/force_n/") for p in probe)


def _probe(defs, repetitions, **kwargs):
    session = wf.open_session(defs["session"].folder)
    parts = hb.twin_bench(session, defs["simulator"], session.hidden)
    return session, hb.BenchProbe(session, parts, defs["override"].value, repetitions, **kwargs)


def test_probing_resumes_from_the_log(session_run):
    _, defs = session_run
    groups = defs["override"].value
    session, run = _probe(defs, 2)
    q0 = run.bench.world.q.copy()
    run.run()  # everything is in the log already: the resumed run squeezes nothing
    assert run.error is None and run.progress[:2] == (2 * len(groups), 2 * len(groups))
    assert (run.bench.world.q == q0).all()
    assert wf.probing_complete(session, groups, 2)
    assert not wf.probing_complete(session, groups, 3)


def test_stop_stops_the_arm_and_ends_the_run(session_run):
    _, defs = session_run
    session, run = _probe(defs, 50, paused=True)
    q0 = run.bench.world.q.copy()
    run.start()
    run.join(1.0)
    assert run.alive and run.paused and (run.bench.world.q == q0).all()  # paused before the first grasp
    assert hb.stop_all() >= 1
    run.join(60)
    assert not run.alive and run.stopped
    assert run.bench.arm.stopped  # Bench.stop reached the twin's arm
    assert not wf.probing_complete(session, defs["override"].value, 50)


def test_disabled_arm_motion_refuses_every_command(session_run):
    _, defs = session_run
    hb.set_motion_enabled(False)
    session, run = _probe(defs, 3, allow_motion=hb.motion_enabled)
    q0, gap0 = run.bench.world.q.copy(), run.bench.world.gap_mm
    before = len(session.log.readings())
    run.run()
    assert "arm motion is not enabled" in run.error and "Nothing moved" in run.error
    assert (run.bench.world.q == q0).all() and run.bench.world.gap_mm == gap0
    assert len(session.log.readings()) == before
    for call in (lambda: run.bench.arm.move_joints(q0, speed_fraction=0.1, timeout_s=1),
                 lambda: run.bench.arm.move_tool(run.bench.arm.tool_pose(), speed_fraction=0.1, timeout_s=1),
                 lambda: run.bench.gripper.open(timeout_s=1),
                 lambda: run.bench.gripper.move_to_reading(-50.0, speed_fraction=0.1, timeout_s=1)):
        with pytest.raises(hb.MotionRefused):
            call()
    run.bench.stop()  # stop always passes


def test_review_app_shows_the_session(session_run):
    from apps.review import app

    root, defs = session_run
    _, rdefs = app.run(defs={"root": Value(str(root))})
    assert list(rdefs["summaries"]["session"]) == [defs["session"].id]
    assert bool(rdefs["summaries"]["family correct"].iloc[0]) is True
    assert rdefs["rrd"].value.name == "session-1.rrd"
    rows = wf.result_rows(rdefs["chosen"])
    assert {r["stage"] for r in rows} == {"estimate", "corrected"}
    assert wf.ratio_rows(rdefs["chosen"]) and wf.bic_rows(rdefs["chosen"]) and wf.error_rows(rdefs["chosen"])


def test_physics_estimation_on_the_twin(session_run):
    """The session resumed from its folder, the estimation redone with the physics model: the
    twin's hidden measurement model (its E and δ₀, labelled as truth), probabilities that sum to 1, intervals
    around the estimate. Runs after the review test: it rewrites estimate.json."""
    from apps.session import app

    root, defs = session_run
    session = defs["session"]
    redo = {name: Value(False) for name in ("run_gripper", "run_hand_eye", "run_calibration", "run_selection",
                                            "run_correction")}
    _, pdefs = app.run(defs={**session_defs(root), **redo, "resume_id": Value(session.id),
                             "estimation_model": Value("physics")})
    est = pdefs["estimation"]
    assert isinstance(est, wf.PhysicsSessionEstimate)
    model = est.choice.calibration.model_for("G20")
    truth = hb.twin_measurement_model()
    assert (model.e_mpa, model.offset_mm) == (truth.e_mpa, truth.offset_mm) == (0.6, 1.0)
    assert "truth, not a calibration" in est.choice.why
    probabilities = wf.physics_family_table(est)["probability"]
    assert probabilities.sum() == pytest.approx(1.0) and (probabilities >= 0).all()
    intervals = wf.physics_intervals(est)
    assert len(intervals) >= 1
    assert (intervals["95 % low (mm)"] <= intervals["estimate (mm)"]).all()
    assert (intervals["estimate (mm)"] <= intervals["95 % high (mm)"]).all()
    assert (intervals["95 % high (mm)"] > intervals["95 % low (mm)"]).all()
    saved = json.loads(session.path("estimate.json").read_text())
    assert saved["model"] == "physics" and saved["measurement_model"]["offset_mm"] == truth.offset_mm
    assert saved["family"] == est.best.family and sum(saved["family_probabilities"].values()) == pytest.approx(1.0)
    # the real bench: the shipped calibration unless the session has its own
    real = wf.Session(session.folder, session.gripper, None, {})
    assert wf.measurement_model_for(real).source.endswith("(shipped)")
    own = wf.builtin_calibration()
    own.models["G20"] = wf.MeasurementModel(e_mpa=0.5, offset_mm=0.5, calibrated=True)
    own.save(session.path(wf.MODEL_CALIBRATION))
    choice = wf.measurement_model_for(real)
    assert choice.source == wf.MODEL_CALIBRATION and choice.calibration.model_for("G20").offset_mm == 0.5
    session.path(wf.MODEL_CALIBRATION).write_text("{not json")
    with pytest.raises(wf.WorkflowError, match="measurement_model.json"):
        wf.measurement_model_for(real)


def test_real_bench_says_what_is_missing(tmp_path):
    from apps.session import app

    assert "does not exist" in hb.real_bench_problems(str(tmp_path / "none.toml"))[0]
    cfg = tmp_path / "bench.toml"
    cfg.write_text('[arm]\nport = "/dev/nonexistent"\n[calibration]\nhand_eye = "cal/hand_eye.json"\n')
    problems = hb.real_bench_problems(str(cfg))
    assert any("/dev/nonexistent does not exist" in p for p in problems)
    assert any("hand eye calibration file" in p for p in problems)
    assert any("gripper gap calibration file" in p for p in problems)
    _, defs = app.run(defs={**session_defs(tmp_path, bench="real"), "bench_config": Value(str(cfg))})
    assert "session" not in defs  # stopped with the message, no session, the arm never moved
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.toml"]


def test_marimo_check_is_clean():
    out = subprocess.run([sys.executable, "-m", "marimo", "check", "apps/"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
