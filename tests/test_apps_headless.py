"""The apps run headless (``app.run()`` with UI elements overridden by fast settings), end to end
on the simulated bench: the shipped stage-1 table, the coarsest FEM mesh for probing and
correction, two repetitions. About a minute cold."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

from labcore import guided_session as wf
from labcore.geometry import parse_cavity

ROOT = Path(__file__).resolve().parents[1]
HIDDEN = "M_cuboid"


class Value:
    """Stands in for a UI element: a clicked run button, a chosen option."""

    def __init__(self, value):
        self.value = value


def session_defs(root: Path, hidden: str = HIDDEN, bench: str = "simulated") -> dict:
    clicked = {name: Value(True) for name in ("start", "run_calibration", "run_selection", "run_probing",
                                              "run_estimation", "run_correction")}
    settings = dict(bench=Value(bench), hidden_choice=Value(hidden), root=Value(str(root)), resume_id=Value(""),
                    mesh_scale=Value(4.0), sealed_air=Value(False), repetitions=Value(2), port=Value("/dev/nonexistent"),
                    camera_serial=Value(""), calibration_dir=Value(""), arm_enabled=Value(False))
    # the stage-1 table shipped with the package (the browser test builds one with FEM instead)
    return {**clicked, **settings, "table_source": Value("shipped"), "kinds": Value(["center", "off", "edge"]),
            "pause": Value(0), "use_mass": Value(True), "iterations": Value(1), "probe_wait": True}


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
    for name in ("session.json", "calibration/baseline.json", "stage1_table.csv", "selection.json",
                 "measurements.csv", "estimate.json", "correction.json", "results.json", "session-1.rrd"):
        assert session.path(name).exists(), name
    results = json.loads(session.path("results.json").read_text())
    truth = parse_cavity(HIDDEN)
    assert results["final"]["truth"] == str(truth)
    assert results["final"]["family"] == truth.family  # the coarse FEM bench still tells a cuboid
    # every reading went through the log: 2 repetitions × 2 jaws × the chosen grasps
    readings = session.log.readings()
    hidden = readings[readings["sample"] == wf.SAMPLE]
    assert len(hidden) == 2 * 2 * len(defs["override"].value)
    assert set(defs["override"].value) == set(defs["selection"].selected)


def test_session_recording_has_every_step(session_run):
    _, defs = session_run
    rrd = defs["session"].path("session-1.rrd")
    paths = set(RrdReader(str(rrd)).store().schema().entity_paths())
    assert {"/world/cube/outline", "/world/selection/jaws", "/world/probe/jaws", "/world/session/estimate",
            "/world/session/corrected_final", "/world/session/deformed/deformed", "/world/session/truth",
            "/plots/session/bic", "/plots/selection/margin"} <= paths
    assert any(p.startswith("/plots/probe/depth_mm/") for p in paths)


def test_probing_resumes_from_the_log(session_run):
    _, defs = session_run
    session, bench, groups = defs["session"], defs["sim_bench"], defs["override"].value
    # everything is in the log already: a resumed run squeezes nothing
    assert wf.probe_groups(session, bench, session.hidden, wf.SAMPLE, groups, 2) == 0
    assert wf.probing_complete(session, groups, 2)
    assert not wf.probing_complete(session, groups, 3)


def test_stop_ends_a_probe_run_before_the_next_squeeze(session_run):
    _, defs = session_run
    session = wf.open_session(defs["session"].folder)
    run = wf.ProbeRun(session, defs["sim_bench"], defs["override"].value, 50, paused=True)
    assert run.paused
    assert wf.stop_all() >= 1
    run.join(60)
    assert not run.alive and run.error is None
    assert not wf.probing_complete(session, defs["override"].value, 50)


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


def test_real_bench_says_what_is_missing(tmp_path):
    from apps.session import app

    problems = wf.real_bench_problems("/dev/nonexistent", "", "")
    assert any("/dev/nonexistent does not exist" in p for p in problems)
    assert any("hand_eye.json" in p for p in problems)
    _, defs = app.run(defs=session_defs(tmp_path, bench="real"))
    assert "session" not in defs  # stopped with the message, no session, the arm never moved
    assert not list(tmp_path.iterdir())


def test_marimo_check_is_clean():
    out = subprocess.run([sys.executable, "-m", "marimo", "check", "apps/"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
