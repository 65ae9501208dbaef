"""Stage 1 on the calibrated measurement model (issue 11 item 1): the baseline table read as
the bench reads (E fitted, δ₀), from force–squeeze curves, on a coarse mesh (seconds)."""

import math

import pytest

from labcore.workflow.calibrated_baseline import calibrated_baseline_table, force_at_readings, ladder_for
from labcore.core.locations import parse_group
from labcore.stages.measurement_model import MeasurementModel
from labcore.stages.selection import select_minimal_set
from sim.baseline import build_baseline_table, baseline_hypotheses
from sim.response import E0_MPA, ResponseCurve

import numpy as np

GROUPS = ["X:center", "Y:center"]
FAMILIES = ("none", "sphere")
CAL = MeasurementModel(e_mpa=0.6, offset_mm=1.0, calibrated=True)


def _curve(k_mm_per_n=0.2):
    """A linear stand-in curve at E0: each jaw k mm per newton."""
    f = np.array([1.0, 2.0, 3.0, 4.5])
    return ResponseCurve("none", "G20", "X:center", E0_MPA, False, f, k_mm_per_n * f, k_mm_per_n * f, 2 * k_mm_per_n * f,
                         np.zeros(4, bool))


def test_readings_scale_with_e_and_add_the_offset():
    """On a linear curve: at (E, F) a jaw reads k·F·E0/E + δ₀; F_B inverts that exactly."""
    curve = _curve()
    target = 2 * (0.2 * 7.5 * E0_MPA / 0.6 + 1.0)  # the homogeneous reading at F_MAX, both jaws
    f, beyond = force_at_readings(curve, target, CAL, 7.5)
    assert f == pytest.approx(7.5, rel=1e-8) and not beyond
    f, _ = force_at_readings(_curve(0.4), target, CAL, 7.5)  # twice as soft: half the force
    assert f == pytest.approx(3.75, rel=1e-8)
    assert ladder_for(CAL, 7.5) == (1.0, 2.0, 3.0, 4.5, 6.0)  # 7.5·0.25/0.6 = 3.1 N at E0, ×1.5 = 4.7, one more


def test_calibrated_table_on_a_coarse_mesh(coarse_mesh, grasp_cache):
    """The homogeneous cube reads h_ref at F_MAX and needs F_MAX to read it (by construction);
    a cavity reads deeper and needs less; on the nominal model (E0, no δ₀, a rung at F_MAX) the
    depths are the nominal table's h_B (the same FEM grasp, force-controlled to 7.5 N)."""
    cal = calibrated_baseline_table("G20", CAL, coarse_mesh, families=FAMILIES, groups=GROUPS, cache=grasp_cache,
                                    workers=1)
    t = cal.table.set_index(["hypothesis", "location"])
    none, sphere = t.loc[("none", "+X:center")], t.loc[("sphere", "+X:center")]
    assert none.force_n == pytest.approx(7.5, rel=1e-6) and none.depth_mm == pytest.approx(cal.h_flat_mm, rel=1e-9)
    assert cal.h_flat_mm > CAL.offset_mm and sphere.depth_mm > none.depth_mm and sphere.force_n < 7.5
    assert len(cal.table) == 2 * len(FAMILIES) * len(GROUPS) and cal.n_unique == 2
    sel = select_minimal_set(cal.table, "G20", h_flat_mm=cal.h_flat_mm, identifiability=False)
    assert sel.primary.selected  # a usable table for the selection

    nominal_model = MeasurementModel()  # E0, no offset: the FEM's own depths
    nom = calibrated_baseline_table("G20", nominal_model, coarse_mesh, families=FAMILIES, groups=GROUPS,
                                    cache=grasp_cache, workers=1, ladder=(2.0, 4.5, 7.5))
    ref = build_baseline_table("G20", coarse_mesh, cache=grasp_cache, workers=1, groups=[parse_group(g) for g in GROUPS],
                               hypotheses=baseline_hypotheses(FAMILIES)).table.set_index(["hypothesis", "location"])
    n = nom.table.set_index(["hypothesis", "location"])
    for key in ref.index:
        assert n.loc[key].depth_mm == pytest.approx(ref.loc[key].depth_mm, rel=0.01), key


def test_select_set_takes_a_calibration_and_refuses_a_gripper_it_lacks():
    from labcore.workflow import session
    from labcore.models.physics_session import builtin_calibration

    with pytest.raises(session.InputError, match="no model for gripper G25"):
        session.select_set("G25", calibration=builtin_calibration())
    with pytest.raises(ValueError, match="sealed-air"):
        calibrated_baseline_table("G20", MeasurementModel(sealed_air=True), groups=GROUPS)
    assert not math.isnan(builtin_calibration().model_for("G20").e_mpa)


def test_select_command_on_the_shipped_calibration(tmp_path, capsys):
    """``select --calibration builtin`` end to end on two centred grasps, coarse mesh: the JSON
    names the measurement model, h_flat is the calibrated h_ref, and --record writes."""
    import json

    from labcore.commands.cli import main

    out, rrd = tmp_path / "sel.json", tmp_path / "sel.rrd"
    code = main(["select", "--gripper", "G20", "--calibration", "builtin", "--groups", "X:center,Y:center",
                 "--families", "none,sphere", "--no-identifiability", "--mesh-scale", "2", "--workers", "1",
                 "--cache-dir", str(tmp_path / "cache"), "--out", str(out), "--record", str(rrd)])
    assert code == 0, capsys.readouterr().err
    d = json.loads(out.read_text())
    assert d["measurement_model"]["calibrated"] and d["measurement_model"]["e_mpa"] == pytest.approx(0.6157, abs=1e-3)
    assert d["baseline"]["h_flat_mm"] > d["measurement_model"]["offset_mm"] and d["selected"]
    assert "calibrated measurement model (builtin)" in " ".join(capsys.readouterr().err.split())
    assert rrd.stat().st_size > 0
    assert main(["select", "--calibration", "builtin", "--E", "0.5"]) == 2
