"""The apps run headless (``app.run()`` with UI elements overridden by fast settings), end to end
on the simulated twin: the gripper and hand-eye calibrations run on the twin, the probe routine
(``hardware.probe``) squeezes the FEM cube, the shipped stage-1 table, the model the CLI's
``--model auto`` picks (physics, through the twin's hidden measurement model) and its
Gauss–Newton correction, the influence model's stage 3 redone on the same readings, the
coarsest FEM mesh for probing and correction, two repetitions. About two minutes cold."""

from __future__ import annotations

import html
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from apps import session_bench as hb
from apps import guided as wf
from labcore.commands.app import APPS, APPS_DIR
from labcore.core.geometry import parse_cavity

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


def _plain(markup: str) -> str:
    """The text of HTML, with that of the elements marimo renders from an attribute (callouts:
    ``data-html``, JSON-encoded) in place."""
    inner = [_plain(json.loads(html.unescape(m.group(1)))) for m in re.finditer(r"data-html='([^']*)'", markup)]
    return " ".join([html.unescape(re.sub(r"<[^>]+>", " ", markup)), *inner])


def shown(outputs) -> str:
    """What the app's cells show, as plain text (tags dropped, entities and spaces undone)."""
    return " ".join(" ".join(_plain(o.text) for o in outputs if hasattr(o, "text")).split())


def as_shown(markdown: str) -> str:
    """``markdown`` as ``shown`` reads it once rendered (code spans lose their backticks)."""
    return " ".join(markdown.replace("`", " ").split())


@pytest.fixture(scope="module")
def session_run(tmp_path_factory):
    from apps.session import app

    root = tmp_path_factory.mktemp("recordings")
    outputs, defs = app.run(defs=session_defs(root))
    return root, defs, shown(outputs)


@pytest.fixture
def own_session(session_run, tmp_path):
    """The module's session, copied for a test that writes into it (a resumed run, a calibration
    file, a probe run): the tests that read the module's session find it as the five steps left
    it, whatever ran before them. Returns (the copy's recordings folder, the copied session)."""
    folder = session_run[1]["session"].folder
    root = tmp_path / "recordings"
    shutil.copytree(folder, root / folder.name)
    return root, wf.open_session(root / folder.name)


@pytest.fixture
def motion_switch(monkeypatch):
    """The real bench's arm-motion switch (a process-wide setting), as it was before the test once it ends."""
    monkeypatch.setitem(hb._MOTION, "enabled", hb.motion_enabled())
    return hb.set_motion_enabled


def test_shipped_stage1_table_selects_the_centre_grasps():
    table = wf.shipped_table("G20")
    assert table is not None and len(table) == 648  # 12 hypotheses × 54 locations
    assert wf.shipped_table("G25") is None
    sel = wf.select_minimal_set(table, "G20")
    assert sel.reached_threshold and set(sel.selected) == {"X:center", "Y:center", "Z:center"}


def test_session_app_runs_all_five_steps(session_run):
    root, defs, _ = session_run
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
    _, defs, _ = session_run
    rrd = defs["session"].path("session-1.rrd")
    paths = set(RrdReader(str(rrd)).store().schema().entity_paths())
    assert {"/world/cube/outline", "/world/selection/jaws", "/world/probe/jaws", "/world/session/estimate",
            "/world/session/corrected_final", "/world/session/deformed/deformed", "/world/session/truth",
            "/plots/session/bic", "/plots/selection/margin", "/plots/session/probability",
            "/plots/session/fem_misfit", "/plots/session/correction", "/plots/session/summary"} <= paths
    assert any(p.startswith("/plots/probe/depth_mm/") for p in paths)
    # the probe routine's bench, live in the session stream: the arm moving, the jaws, the cube
    assert {"/bench/world/arm/chain", "/bench/world/arm/gripper_left/pad", "/bench/world/tracked_cube",
            "/bench/world/cube/deformed"} <= paths
    probe = set(RrdReader(str(defs["session"].path("probe-1.rrd"))).store().schema().entity_paths())
    assert {"/world/arm/chain", "/world/tracked_cube", "/world/cube/deformed"} <= probe
    assert any(p.startswith("/plots/depth_mm/") for p in probe) and any(p.startswith("/plots/force_n/") for p in probe)


def _probe(defs, session, repetitions, **kwargs):
    parts = hb.twin_bench(session, defs["simulator"], session.hidden)
    return session, hb.BenchProbe(session, parts, defs["override"].value, repetitions, **kwargs)


def test_probing_resumes_from_the_log(session_run, own_session):
    _, defs, _ = session_run
    groups = defs["override"].value
    session, run = _probe(defs, own_session[1], 2)
    q0 = run.bench.world.q.copy()
    run.run()  # everything is in the log already: the resumed run squeezes nothing
    assert run.error is None and run.progress[:2] == (2 * len(groups), 2 * len(groups))
    assert (run.bench.world.q == q0).all()
    assert wf.probing_complete(session, groups, 2)
    assert not wf.probing_complete(session, groups, 3)


def test_stop_stops_the_arm_and_ends_the_run(session_run, own_session):
    _, defs, _ = session_run
    session, run = _probe(defs, own_session[1], 50, paused=True)
    q0 = run.bench.world.q.copy()
    run.start()
    run.join(1.0)
    assert run.alive and run.paused and (run.bench.world.q == q0).all()  # paused before the first grasp
    assert hb.stop_all() >= 1
    run.join(60)
    assert not run.alive and run.stopped
    assert run.bench.arm.stopped  # Bench.stop reached the twin's arm
    assert not wf.probing_complete(session, defs["override"].value, 50)


def test_disabled_arm_motion_refuses_every_command(session_run, own_session, motion_switch):
    _, defs, _ = session_run
    motion_switch(False)
    session, run = _probe(defs, own_session[1], 3, allow_motion=hb.motion_enabled)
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

    root, defs, _ = session_run
    _, rdefs = app.run(defs={"root": Value(str(root))})
    assert list(rdefs["summaries"]["session"]) == [defs["session"].id]
    assert bool(rdefs["summaries"]["family correct"].iloc[0]) is True
    assert rdefs["rrd"].value.name == "session-1.rrd"
    rows = wf.result_rows(rdefs["chosen"])
    assert {r["stage"] for r in rows} == {"estimate", "corrected"}
    assert wf.ratio_rows(rdefs["chosen"]) and wf.bic_rows(rdefs["chosen"]) and wf.error_rows(rdefs["chosen"])


def test_auto_picks_physics_on_the_twin_and_says_why(session_run):
    """The app's default is the CLI's --model auto: on the twin the physics model, through the
    twin's hidden measurement model (its E and δ₀, labelled as truth, not a calibration); the
    model, the reason and the measurement model are shown, saved and recorded; family
    probabilities that sum to 1, 95 % intervals around the estimate."""
    _, defs, text = session_run
    session, choice, est = defs["session"], defs["estimation_choice"], defs["estimation"]
    assert choice.model == "physics" and isinstance(est, wf.PhysicsSessionEstimate)
    assert choice.reason.startswith("auto: a surrogate table") and "the twin's truth" in choice.reason
    assert as_shown(f"Model: physics — {choice.reason}.") in text  # shown to the operator
    assert as_shown(f"Measurement model: {choice.measurement.source}: {choice.measurement.why}.") in text
    assert "truth, not a calibration" in choice.measurement.why
    model = est.choice.calibration.model_for("G20")
    truth = hb.twin_measurement_model()
    assert (model.e_mpa, model.offset_mm) == (truth.e_mpa, truth.offset_mm) == (0.6, 1.0)
    assert defs["mass_g"] > 0  # as the CLI: the weighed mass is used by default (issue 20 item 2)
    probabilities = wf.physics_family_table(est)["probability"]
    assert probabilities.sum() == pytest.approx(1.0) and (probabilities >= 0).all()
    assert "Physics model: family probabilities and 95 % intervals" in text
    assert all(" ".join(f"note: {n}".split()) in text for n in est.notes)  # jaws down-weighted, orientation undecided, table edge
    intervals = wf.physics_intervals(est)
    assert len(intervals) >= 1
    assert (intervals["95 % low (mm)"] <= intervals["estimate (mm)"]).all()
    assert (intervals["estimate (mm)"] <= intervals["95 % high (mm)"]).all()
    assert (intervals["95 % high (mm)"] > intervals["95 % low (mm)"]).all()
    saved_iv = json.loads(session.path("estimate.json").read_text())["interval95_mm"]  # full lengths, as the CLI
    np.testing.assert_allclose(intervals[["95 % low (mm)", "95 % high (mm)"]].to_numpy(), list(saved_iv.values()))
    apex = wf.physics_orientation_table(est)  # shown when the chosen family is the pyramid
    assert len(apex) == 6 and apex["probability"].sum() == pytest.approx(1.0)
    assert list(apex["probability"]) == sorted(apex["probability"], reverse=True)
    saved = json.loads(session.path("estimate.json").read_text())
    assert saved["model"] == "physics" and saved["model_reason"] == choice.reason
    assert saved["measurement_model"]["offset_mm"] == truth.offset_mm and saved["mass_used"]
    assert saved["family"] == est.best.family and sum(saved["family_probabilities"].values()) == pytest.approx(1.0)


def test_physics_correction_keeps_the_better_fit_and_says_so(session_run):
    """Stage 3 on the physics estimate is the CLI's: Gauss–Newton on the FEM (at the twin's E, plus
    its δ₀), the fit of the data before and after shown, the better kept, and a warning that the
    measurement model is not calibrated."""
    _, defs, text = session_run
    session, corr, est = defs["session"], defs["correction"], defs["estimation"]
    assert corr.model == "physics" and corr.estimate == est.best.cavity
    # this twin (seeded), its coarse FEM (mesh scale 4) and the shipped table: the surrogate's
    # estimate already reads within the twin model's stated jaw noise on the FEM, so no
    # Gauss–Newton step is tried and the estimate is kept, the fit before and after the same
    # (test_physics drives the library's other outcomes: a step that lowers the misfit, none that does)
    summary = corr.record["correction"]
    assert summary["steps"] == [] and summary["converged"] and summary["refused_steps"] == 0
    assert re.fullmatch(r"its FEM misfit \(\d+\.\d %\) is already within the stated jaw noise \(10\.0 %\): "
                        r"no step taken", summary["reason"]), summary["reason"]
    assert corr.kept == "estimate" and corr.cavity == corr.estimate and corr.corrected is None
    assert corr.fit_after == corr.fit_before and len(corr.steps) == 1  # the table's one row: stage 2
    assert any("not calibrated" in w and "twin's truth" in w and "E = 0.6 MPa" in w for w in corr.warnings)
    assert not any("E = 0.25 MPa" in w for w in corr.warnings)  # the library's nominal-model text, not true here
    assert as_shown(f"Stage 3 (physics): {corr.verdict()}") in text and f"kept the {corr.kept}" in text
    assert all(" ".join(f"warning: {w}".split()) in text for w in corr.warnings)
    saved = json.loads(session.path("correction.json").read_text())
    assert saved["model"] == "physics" and saved["kept"] == corr.kept and saved["cavity"] == str(corr.cavity)
    assert saved["fit_before"] == pytest.approx(corr.fit_before) and saved["fit_after"] == pytest.approx(corr.fit_after)
    assert saved["record"]["correction"]["kept"] == corr.kept and saved["warnings"] == corr.warnings
    results = json.loads(session.path("results.json").read_text())
    assert results["final"]["cavity"] == str(corr.cavity) and results["final"]["kept"] == corr.kept
    assert saved["metrics"] == saved["metrics_stage2"]  # the kept estimate: as far from the hidden cavity as stage 2


def test_influence_estimation_and_correction_on_the_twin(own_session):
    """The session resumed from its folder (a copy: this rewrites its estimate and correction),
    estimation and correction redone with the influence model: the reason says it was asked for,
    the paper's stage 3 replays with FEM, and its fit of the data before and after is compared as
    well, the better kept and said, the uncalibrated FEM warned about."""
    from apps.session import app

    root, session = own_session
    redo = {name: Value(False) for name in ("run_gripper", "run_hand_eye", "run_calibration", "run_selection")}
    outputs, idefs = app.run(defs={**session_defs(root), **redo, "resume_id": Value(session.id),
                                   "estimation_model": Value("influence")})
    text = shown(outputs)
    choice, corr = idefs["estimation_choice"], idefs["correction"]
    assert choice.model == "influence" and choice.reason == "--model influence was asked for"
    assert not isinstance(idefs["estimation"], wf.PhysicsSessionEstimate)
    assert idefs["mass_g"] is not None  # as the CLI: the influence model takes the weighed mass
    assert as_shown(f"Model: influence — {choice.reason}.") in text
    assert corr.model == "influence" and corr.fit_before is not None and corr.fit_after is not None
    # on this twin the paper's stage 3 (at the library's nominal E = 0.25 MPa, not the twin's 0.6)
    # lowers the force misfit, so its result is kept
    assert corr.fit_after < corr.fit_before and corr.kept == "corrected" and corr.cavity == corr.corrected
    assert corr.cavity != corr.estimate
    assert any("uncalibrated model" in w and "E = 0.25 MPa" in w for w in corr.warnings)
    assert as_shown(f"Stage 3 (influence): {corr.verdict()}") in text and f"kept the {corr.kept}" in text
    saved = json.loads(session.path("correction.json").read_text())
    assert saved["model"] == "influence" and saved["kept"] == corr.kept and saved["cavity"] == str(corr.cavity)
    assert saved["record"]["correction"]["fit_before"] == pytest.approx(corr.fit_before)
    assert json.loads(session.path("estimate.json").read_text())["model"] == "influence"


def test_auto_on_the_real_bench_needs_its_calibration(session_run, own_session):
    """On the real bench --model auto keeps the influence model until the session has its own
    calibration (the shipped one is another bench's), as the CLI on a table without one; the
    physics model asked for falls back to the shipped calibration, as --model physics does."""
    _, defs, _ = session_run
    session = own_session[1]  # a copy: a calibration file is written into it
    real = wf.Session(session.folder, session.gripper, None, {})
    groups = defs["override"].value
    auto = wf.choose_estimation_model(real, "auto", groups)
    assert auto.model == "influence" and "no calibration" in auto.reason and wf.MODEL_CALIBRATION in auto.reason
    assert wf.choose_estimation_model(real, "auto", groups, sealed_air=True).reason.startswith(
        "auto: --sealed-air")
    asked = wf.choose_estimation_model(real, "physics", groups)
    assert asked.model == "physics" and asked.measurement.source.endswith("(shipped)")
    # a physics correction on the shipped calibration says it is another bench's (no FEM here: the warnings alone)
    shipped = wf.estimate_step(real, "physics", "default", groups=groups)[0]
    (warning,) = wf.physics_correction_warnings(shipped, [])
    assert "(shipped), the paper's bench calibrated, not this one" in warning and wf.MODEL_CALIBRATION in warning
    own = wf.builtin_calibration()
    own.models["G20"] = wf.MeasurementModel(e_mpa=0.5, offset_mm=0.5, calibrated=True)
    own.save(session.path(wf.MODEL_CALIBRATION))
    auto = wf.choose_estimation_model(real, "auto", groups)
    assert auto.model == "physics" and auto.measurement.source == wf.MODEL_CALIBRATION
    assert auto.measurement.calibration.model_for("G20").offset_mm == 0.5 and wf.MODEL_CALIBRATION in auto.reason
    session.path(wf.MODEL_CALIBRATION).write_text("{not json")
    with pytest.raises(wf.WorkflowError, match="measurement_model.json"):
        wf.measurement_model_for(real)
    session.path(wf.MODEL_CALIBRATION).unlink()
    with pytest.raises(wf.WorkflowError, match="unknown estimation model"):
        wf.choose_estimation_model(real, "psychic", groups)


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
    """The notebooks the launcher serves (``apps/`` also holds their glue, plain modules)."""
    notebooks = [str(APPS_DIR / name) for name in APPS.values()]
    out = subprocess.run([sys.executable, "-m", "marimo", "check", *notebooks], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
