"""The session app's adaptive probing (issue 20 item 4), headless as ``tests/test_apps_headless``
runs the app: the probing step in its adaptive mode squeezes the group the design picks after
each grasp (``hardware.adaptive`` through ``apps.session_bench.BenchProbe``), shows per grasp
why (the ranked groups with their gains) and the stop reason, and the estimation step runs on
the groups it probed. The twin on the coarsest FEM mesh, two repetitions, a budget of two."""

from __future__ import annotations

import json

import pytest

from apps import session_bench as hb
from tests.test_apps_headless import Value, session_defs, shown

BUDGET = 2


@pytest.fixture(scope="module")
def adaptive_run(tmp_path_factory):
    from apps.session import app

    root = tmp_path_factory.mktemp("recordings")
    defs = {**session_defs(root, hidden="M_sphere"), "probe_mode": Value("adaptive"), "max_grasps": Value(BUDGET),
            "run_correction": Value(False)}
    outputs, d = app.run(defs=defs)
    return d, shown(outputs), " ".join(o.text for o in outputs if hasattr(o, "text"))


def test_adaptive_probing_shows_each_decision_and_the_stop(adaptive_run):
    defs, text, markup = adaptive_run
    run, session = defs["probe_run"], defs["session"]
    assert run.error is None and run.complete and not run.alive
    decisions = [d for d, _ in run.decisions]
    assert len(decisions) == BUDGET + 1 and decisions[-1].stops
    assert decisions[-1].why.startswith("stop: ") and f"Stopped: {decisions[-1].why}" in text  # the stop reason, shown
    # the decisions' table (its rows are in the table element's data, as marimo renders it)
    assert "adaptive probing: the decisions" in markup and "ranked (gain, bits)" in markup
    rows = hb.decision_rows(run.decisions)
    assert [r["squeezed"] for r in rows] == [*[d.chosen for d in decisions[:-1]], "(stop)"]
    assert rows[0]["ranked (gain, bits)"] == "–"  # the first grasp: no reading, the stated rule
    assert all(r["ranked (gain, bits)"].count("bits") == 0 and ":center" in r["ranked (gain, bits)"] for r in rows[1:])
    assert all(r["why"] for r in rows)
    # every reading through the log: the grasps the design chose, two repetitions each, both jaws
    readings = session.log.readings()
    hidden = readings[readings["sample"] == "hidden"]
    assert len(hidden) == 2 * 2 * BUDGET
    logged = [json.loads(x)["decision"] for x in session.path("measurements.csv.adaptive.jsonl").read_text().splitlines()]
    assert [d["chosen"] for d in logged] == [d.chosen for d in decisions]
    # estimation ran on the groups probed
    assert session.path("estimate.json").exists() and set(run.probed_groups()) == set(decisions[i].chosen
                                                                                          for i in range(BUDGET))
