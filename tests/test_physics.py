"""Measurement model, surrogate table and physics-based stage 2 (issue 11), without FEM.

The surrogate table here is the synthetic one of tests/surrogate_fakes.py; the response
curves are hand-made. What is tested is the machinery: E scaling, interpolation, the robust
calibration fit and its intervals, the family fits and the file formats."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

import labcore.models.model_calibration as mc
from labcore.workflow import calibrated_baseline
from labcore import models
from labcore.workflow import session
from labcore.commands.cli import main
from labcore.commands.calibrate_model import validation_text
from labcore.core.errors import InputError
from labcore.stages.estimation import Observation
from labcore.core.geometry import CubeCavity, Cuboid, NoCavity, Pyramid, Sphere
from labcore.core.locations import GRIPPERS, parse_location
from labcore.stages.measurement_model import (Calibration, CalibrationJaw, MeasurementModel, fit_all, fit_variant,
                                              load_calibration, select_variant)
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics, family_specs, fit_specs
from labcore.models import physics_session
from labcore.commands import physics as physics_cmd
from labcore.models.physics_session import model_for
from labcore.stages.surrogate import SurrogateError, SurrogateTable
from sim.response import AirResponse, ResponseCurve
from tests.surrogate_fakes import GROUPS, SOLID_MM_PER_N, fake_depths, fake_table


def _curve(slope_mm_per_n, e=0.25, air=False, curvature=0.02):
    f = np.array([1.0, 2.0, 3.0, 4.5, 6.0, 7.5, 9.5])
    d = slope_mm_per_n * f * (1 + curvature * f)
    return ResponseCurve("c", "G20", "X:center", e, air, f, d, d * 0.9, 1.9 * d, np.zeros(len(f), bool))


# -- response curves ---------------------------------------------------------------------------
def test_curve_scales_with_e_and_interpolates_through_rungs():
    c = _curve(0.2)
    for k, f in enumerate(c.force_n):
        dp, dm, fl = c.depths_at(f)
        assert dp == pytest.approx(c.depth_plus_mm[k]) and dm == pytest.approx(c.depth_minus_mm[k]) and not fl
    # F ∝ E at fixed squeeze: at 2·E0 a force reads like half the force at E0
    assert c.depths_at(6.0, e_mpa=0.5)[0] == pytest.approx(c.depths_at(3.0)[0])
    dp, _, fl = c.depths_at(20.0)  # beyond the last rung: secant, flagged
    assert fl and dp > c.depth_plus_mm[-1]


def test_air_curve_refuses_another_e_and_air_response_interpolates_in_log_e():
    a, b = _curve(0.3, e=0.3, air=True), _curve(0.15, e=0.7, air=True)
    with pytest.raises(ValueError, match="own E"):
        a.depths_at(7.5, e_mpa=0.5)
    r = AirResponse([b, a])
    lo, hi = r.depths_at(7.5, 0.3)[0], r.depths_at(7.5, 0.7)[0]
    mid = r.depths_at(7.5, 0.5)[0]
    assert lo == pytest.approx(a.depths_at(7.5)[0]) and hi == pytest.approx(b.depths_at(7.5)[0])
    assert hi < mid < lo and not r.depths_at(7.5, 0.5)[2] and r.depths_at(7.5, 0.9)[2]


# -- measurement model calibration -------------------------------------------------------------
def _jaws(e_true=0.55, offset=0.9, outlier=None):
    out = []
    for k, slope in enumerate((0.2, 0.35, 0.5, 0.8, 1.2)):
        c = _curve(slope)
        for sign in (1, -1):
            d = (c.depths_at(7.5, e_true)[0 if sign > 0 else 1]) + offset
            if outlier == (k, sign):
                d *= 2.5
            out.append(CalibrationJaw(f"S{k}", "G20", f"{'+' if sign > 0 else '-'}X:center", 7.5, float(d), c, sign))
    return out


def test_calibration_recovers_e_and_offset_with_intervals():
    fit = fit_variant(_jaws(), "+offset")
    assert fit.model.e_mpa == pytest.approx(0.55, rel=1e-4)
    assert fit.model.offset_mm == pytest.approx(0.9, abs=1e-4)
    lo, hi = fit.interval95["e_mpa"]
    assert lo < 0.55 < hi and hi - lo > 0  # the noise floor keeps an exact fit from claiming certainty
    assert fit.rms_rel < 1e-4 and fit.model.calibrated


def test_calibration_selects_offset_by_bic_and_downweights_an_outlier():
    fits = fit_all(_jaws(outlier=(2, 1)))
    assert set(fits) == {"plain", "+offset"}  # no air responses: the air variants are skipped
    best = select_variant(fits)
    assert best.variant == "+offset"
    w = {(r["sample"], r["location"]): r["huber_weight"] for r in best.residuals}
    assert w[("S2", "+X:center")] < 0.5 and min(v for k, v in w.items() if k != ("S2", "+X:center")) > 0.9
    assert best.model.e_mpa == pytest.approx(0.55, rel=0.05)


def test_calibration_file_round_trip_and_errors(tmp_path):
    cal = Calibration({"G20": MeasurementModel(0.6, 0.98, calibrated=True, rel_sigma=0.05)}, samples=["M_full"],
                      engine="abc")
    p = tmp_path / "cal.json"
    cal.save(p)
    back = load_calibration(p)
    assert back.models["G20"] == cal.models["G20"] and back.samples == ["M_full"]
    with pytest.raises(KeyError, match="calibrate model"):
        back.model_for("G25")
    d = json.loads(p.read_text())
    d["version"] = 99
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="version"):
        load_calibration(p)
    p.write_text("{")
    with pytest.raises(ValueError, match="JSON"):
        load_calibration(p)
    # files that are not calibrations are bad input (exit 2), not a crash or exit 1
    for text in ('{"results": []}', "[1, 2]"):
        p.write_text(text)
        with pytest.raises(InputError, match="not a cavitylab calibration file"):
            load_calibration(p)
        assert main(["estimate", "--calibration", str(p)]) == 2
    for key, bad in (("air_free", None), ("air_free", [1]), ("models", [])):  # entries that are not objects
        p.write_text(json.dumps({**cal.to_dict(), key: bad}))
        with pytest.raises(InputError, match=f"{key} is .*: must be a (non-empty )?(JSON )?object"):
            load_calibration(p)


def test_calibrate_model_gripper_option_is_checked_against_the_data(tmp_path):
    out = str(tmp_path / "c.json")
    assert main(["calibrate", "model", "--gripper", "G25", "--out", out]) == 2  # the example is G20's
    assert main(["calibrate", "model", "--gripper", "G30", "--out", out]) == 2  # no such gripper


def _air_jaws(e_true=0.55, offset=0.9, samples=("S0", "S1", "S2", "S3", "S4")):
    """Jaws read through their sealed-air responses (a fake one: air stiffens the larger
    cavities more, which no single E can mimic), so the data select a variant with air."""
    out = []
    for k, name in enumerate(samples):
        slope = (0.2, 0.35, 0.5, 0.8, 1.2)[k]
        plain, air = _curve(slope), _curve(slope * (1 - 0.5 * slope))
        for sign in (1, -1):
            d = air.depths_at(7.5, e_true)[0 if sign > 0 else 1] + offset
            out.append(CalibrationJaw(name, "G20", f"{'+' if sign > 0 else '-'}X:center", 7.5, float(d), plain, sign,
                                      air))
    return out


def test_a_calibration_that_seals_air_keeps_its_best_variant_without_air(monkeypatch, tmp_path):
    jaws = _air_jaws()
    fits = fit_all(jaws)
    assert select_variant(fits).variant == "+both"  # the data pay for the air
    assert select_variant(fits, without_air=True).variant == "+offset"

    # calibrate_table on these jaws (no FEM): the air variant selected, the best one without
    # air kept beside it and validated on the held-out sample as the selected one is
    def fake_jaws(medians, cavities, gripper, settings=None, air=True, *rest):
        return [j if air else dataclasses.replace(j, air_response=None) for j in jaws if j.sample in cavities]

    monkeypatch.setattr(mc, "calibration_jaws", fake_jaws)
    df = pd.DataFrame({"sample": [j.sample for j in jaws], "gripper": "G20", "location": [j.location for j in jaws],
                       "depth_mm": [j.depth_mm for j in jaws], "force_n": 7.5})
    cal = mc.calibrate_table(df, {s: NoCavity() for s in ("S0", "S1", "S2", "S4")}, held_out={"S3": NoCavity()})
    assert cal.selected["G20"] == "+both" and cal.models["G20"].sealed_air
    variant, alt = cal.air_free["G20"]
    assert variant == "+offset" and not alt.sealed_air and alt.offset_mm > 0
    assert "air_free_validation" in cal.fits["G20"] and alt.sample_rel_error > cal.models["G20"].sample_rel_error

    # what reads an air-free table gets that variant, said; the file keeps it
    model, notes = model_for(cal, "G20")
    assert model == alt and "+both" in notes[0] and "without air" in notes[0] and "+offset" in notes[0]
    # the results file names the model stage 2 read, not the sealed-air one it did not
    choice = models.ModelChoice("physics", "asked", cal)
    assert physics_cmd.payload("estimate", [], choice)["calibration"]["models"]["G20"] == alt.to_dict()
    cal.save(tmp_path / "cal.json")
    back = load_calibration(tmp_path / "cal.json")
    assert back.model_without_air("G20")[0] == alt and back.model_for("G20") == cal.models["G20"]
    # an older file with a sealed-air model and no variant without air: a clear refusal
    back.air_free.clear()
    with pytest.raises(ValueError, match="--no-air"):
        model_for(back, "G20")
    plain = Calibration({"G20": alt})
    assert plain.model_without_air("G20") == (alt, None)


def test_stage_one_on_a_sealed_air_calibration_reads_its_variant_without_air(monkeypatch):
    sealed, plain = MeasurementModel(0.6, 1.0, sealed_air=True, calibrated=True), MeasurementModel(0.55, 0.9,
                                                                                                   calibrated=True)
    cal = Calibration({"G20": sealed}, selected={"G20": "+both"}, air_free={"G20": ("+offset", plain)})
    seen = []

    class Stop(Exception):
        pass

    def fake_table(g, model, *a, **k):  # the FEM-built stage-1 table: only which model it was asked for
        seen.append(model)
        raise Stop

    monkeypatch.setattr(calibrated_baseline, "calibrated_baseline_table", fake_table)  # session imports it on use
    with pytest.raises(Stop):
        session.select_set("G20", calibration=cal)
    assert seen == [plain]


def test_calibrate_on_a_table_knows_the_reference_cubes_by_name(monkeypatch, tmp_path):
    # another bench's table of the five reference cubes, no sample table: their cavities are
    # the reference ones (as --model auto's own calibration takes them), not "unknown"
    seen = []

    def fake_jaws(medians, cavities, gripper, *rest):
        seen.append(dict(cavities))
        return [dataclasses.replace(j, sample=name) for name, j in zip(cavities, _jaws()[::2])]

    monkeypatch.setattr(mc, "calibration_jaws", fake_jaws)
    rows = [(name, "G25", f"{s}X:center", 1, 1.2, 7.5) for name in ("M_full", "M_sphere", "M_cube", "odd")
            for s in "+-"]
    path = tmp_path / "g25.csv"
    pd.DataFrame(rows, columns=["sample", "gripper", "location", "repetition", "depth_mm", "force_n"]).to_csv(
        path, index=False)
    cal = mc.calibrate(path, None, ["M_full", "M_sphere"], air=False)
    assert seen[0] == {"M_full": NoCavity(), "M_sphere": Sphere(20.0)}
    assert seen[1] == {"M_cube": CubeCavity(20.0, 20.0)}  # held out: the known cube validates, "odd" cannot
    assert cal.samples == ["M_full", "M_sphere"] and "validation" in cal.fits["G25"]
    text = validation_text(cal.fits["G25"]["validation"], "+offset")
    assert text.startswith("held out (+offset): M_cube: RMS ") and "model error" in text
    with pytest.raises(ValueError, match="odd has no known cavity"):
        mc.calibrate(path, None, ["M_full", "odd"], air=False)
    with pytest.raises(ValueError, match="M_cuboid not in the measurements"):
        mc.calibrate(path, None, ["M_full", "M_cuboid"], air=False)


# -- the surrogate table -----------------------------------------------------------------------
def test_table_reproduces_its_nodes_and_scales_with_e():
    t = fake_table()
    for cav, fam, vals in [(Sphere(18.0), "sphere", [18.0]), (Cuboid(17.0, 10.0, 21.0), "cuboid", [17, 10, 21]),
                           (Pyramid(c=-10.0, b1=20.0, b2=20.0, h=15.0, axis=1, sign=1), "pyramid", [20, -10, 5])]:
        for g in GROUPS:
            fp, fm = fake_depths(fam, vals, g)
            dp, dm, fl = t.depths(cav, g, 3.0, 0.25)  # a rung at E0
            assert dp == pytest.approx(SOLID_MM_PER_N * 3.0 * fp, rel=2e-3)
            assert dm == pytest.approx(SOLID_MM_PER_N * 3.0 * fm, rel=2e-3)
            assert not fl
    s = t.depths(NoCavity(), "X:center", 7.5, 0.625)  # 7.5 N at 0.625 MPa = 3 N at E0
    assert s[0] == pytest.approx(SOLID_MM_PER_N * 3.0, rel=1e-6)


def test_table_maps_pyramid_orientations_and_flags_the_wall_band():
    t = fake_table()
    up = Pyramid(c=-20.0, b1=20.0, b2=20.0, h=40.0, axis=1, sign=1)
    down = Pyramid(c=20.0, b1=20.0, b2=20.0, h=40.0, axis=1, sign=-1)  # the mirror image in y
    rot = Pyramid(c=-20.0, b1=20.0, b2=20.0, h=40.0, axis=0, sign=1)  # the same, apex toward +X
    a, b, c = t.depths(up, "Y:center", 3.0, 0.25), t.depths(down, "Y:center", 3.0, 0.25), t.depths(rot, "X:center", 3.0, 0.25)
    assert a[0] == pytest.approx(b[1]) and a[1] == pytest.approx(b[0]) and a[:2] == pytest.approx(c[:2])
    assert a[0] < a[1]  # the apex side reads less than the base side
    assert t.depths(Sphere(23.7), "X:center", 3.0, 0.25)[2]  # beyond the top level: extrapolated
    with pytest.raises(SurrogateError, match="square-based"):
        t.depths(Pyramid(c=-20.0, b1=20.0, b2=10.0, h=30.0), "X:center", 3.0, 0.25)
    with pytest.raises(SurrogateError, match="no group"):
        t.evaluator("sphere", "X:edge:+Y", 0.25, 7.5)


def test_engine_mismatch_warns_with_the_rebuild_command():
    t = fake_table()
    assert t.engine_mismatch("fake") is None
    msg = t.engine_mismatch("0123")
    assert "surrogate build" in msg and "G20" in msg


# -- physics stage 2 ---------------------------------------------------------------------------
MODEL = MeasurementModel(e_mpa=0.5, offset_mm=0.9, calibrated=True, rel_sigma=0.05)


def _observations(table, truth, model=MODEL, noise=None, rng=None):
    obs = []
    for a in "XYZ":
        dp, dm, _ = table.depths(truth, f"{a}:center", 7.5, model.e_mpa)
        for s, d in (("+", dp), ("-", dm)):
            v = float(model.measured_depth(d, 7.5))
            if noise:
                v *= 1 + noise * rng.standard_normal()
            obs.append(Observation(parse_location(f"{s}{a}:center"), v, 1.3))
    return obs


@pytest.mark.parametrize("truth", [NoCavity(), Sphere(19.0), Cuboid(20.0, 15.0, 20.0),
                                   Pyramid(c=-20.0, b1=20.0, b2=20.0, h=40.0, axis=1, sign=1)])
def test_physics_estimate_finds_the_family_of_noise_free_data(truth):
    t = fake_table()
    res = estimate_physics(_observations(t, truth), GRIPPERS["G20"], t, MODEL)
    best = res.best
    assert best.family == truth.family
    assert sum(res.probabilities().values()) == pytest.approx(1.0)
    if truth.family in ("sphere", "cuboid"):
        assert best.theta == pytest.approx(truth.params(), abs=0.05)
        for name, (lo, hi) in best.interval95.items():
            assert lo <= dict(zip(truth.PARAMS, truth.params()))[name] <= hi
    if truth.family == "pyramid":
        assert best.cavity.orientation == "+Y"


def test_physics_estimate_flags_degenerate_fits_and_uncalibrated_models():
    t = fake_table()
    nominal = MeasurementModel()
    res = estimate_physics(_observations(t, NoCavity(), nominal), GRIPPERS["G20"], t, nominal)
    assert res.best.family == "none"
    assert any("not calibrated" in w for w in res.warnings)
    degenerate = [f for f in res.fits.values() if f.degenerate]
    assert degenerate and not res.best.degenerate  # a degenerate fit is never named ...
    # ... but it keeps its BIC weight: the family's smallest sizes fit the solid cube too
    assert all(0.0 < f.probability < res.best.probability for f in degenerate)
    assert sum(res.probabilities().values()) == pytest.approx(1.0)


def test_physics_estimate_refuses_a_table_of_another_gripper_or_group():
    t = fake_table("G25")
    obs = _observations(fake_table(), Sphere(15.0))
    with pytest.raises(ValueError, match="gripper G25"):
        estimate_physics(obs, GRIPPERS["G20"], t, MODEL)
    off = [Observation(parse_location("+X:off:+Y"), 2.0, 1.3), Observation(parse_location("-X:off:+Y"), 2.0, 1.3)]
    with pytest.raises(ValueError, match="no group"):
        estimate_physics(off, GRIPPERS["G20"], fake_table(), MODEL)


def test_physics_settings_limit_the_families():
    t = fake_table(families=("sphere", "cuboid"))
    res = estimate_physics(_observations(t, Sphere(18.0)), GRIPPERS["G20"], t, MODEL,
                           PhysicsSettings(families=("none", "sphere", "pyramid")))
    assert set(res.fits) == {"none", "sphere"}
    assert any("pyramid" in w for w in res.warnings)


def test_surrogate_table_file_errors(tmp_path):
    p = tmp_path / "t.json"
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(SurrogateError, match="not a cavitylab surrogate"):
        SurrogateTable.load(p)
    with pytest.raises(FileNotFoundError):
        SurrogateTable.load(tmp_path / "missing.json")


# -- the commands -------------------------------------------------------------------------------
def test_estimate_model_physics_cli_writes_probabilities_and_intervals(tmp_path, capsys):
    table = tmp_path / "table.json"
    table.write_text(json.dumps(fake_table().data))
    out = tmp_path / "r.json"
    assert main(["estimate", "--model", "physics", "--surrogate", str(table), "--out", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert [r["sample"] for r in res] == ["M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid"]
    for r in res:
        assert sum(r["family_probabilities"].values()) == pytest.approx(1.0)
        assert r["measurement_model"]["calibrated"] and r["model"] == "physics"
        assert set(r["interval95"]) == set(r["std"])
        # full lengths as printed, named as dimensions_mm: each interval holds its dimension
        assert set(r["interval95_mm"]) == set(r["dimensions_mm"]) - {"apex"}
        for k, (lo, hi) in r["interval95_mm"].items():
            v = r["dimensions_mm"][k][0] if k == "base" else r["dimensions_mm"][k]
            assert lo - 1e-6 <= v <= hi + 1e-6, (r["sample"], k, lo, v, hi)
        limit = r["sphere_detection_limit_mm"]  # the sphere 'none' does not exclude, only with 'none'
        if r["family"] != "none":  # only a named none has a limit ('unexplained' beside none has not)
            assert limit is None
        elif r["sample"] == "M_full":  # the solid cube: some sphere is always too small to see
            assert isinstance(limit, float) and 0.5 < limit < 23.75
    err = " ".join(capsys.readouterr().err.split())
    assert "FEM engine fake" in err and "surrogate build" in err  # the fake table's engine is not installed


def test_calibrate_refuses_samples_without_a_known_cavity(tmp_path):
    assert main(["calibrate", "model", "--on", "M_full,NOPE", "--out", str(tmp_path / "c.json")]) == 2


# -- stage 3 on the calibrated model -----------------------------------------------------------
class _TableSimulator:
    """'FEM' = the fake table with every depth scaled by ``gain`` (a surrogate error)."""

    def __init__(self, table, gain=1.0):
        self.table, self.gain, self.calls = table, gain, 0

    def depths(self, cavity, gripper, groups, force_n, e_mpa):
        self.calls += 1
        out = {}
        for g in groups:
            dp, dm, fl = self.table.depths(cavity, g, force_n, e_mpa)
            out[g] = (self.gain * dp, self.gain * dm, fl)
        return out


def _centred_readings(sim, truth) -> list:
    """The six centred jaws' readings of ``truth`` through ``sim`` at 7.5 N (no noise)."""
    obs = []
    for a in "XYZ":
        d = sim.depths(truth, "G20", [f"{a}:center"], 7.5, MODEL.e_mpa)[f"{a}:center"]
        for s, v in (("+", d[0]), ("-", d[1])):
            obs.append(Observation(parse_location(f"{s}{a}:center"), float(MODEL.measured_depth(v, 7.5)), 1.3))
    return obs


def test_physics_correction_removes_a_surrogate_error_and_reports_before_after():
    from labcore.stages.physics_correction import correct_physics

    t = fake_table()
    truth = Cuboid(20.0, 15.0, 20.0)
    sim = _TableSimulator(t, gain=0.85)  # the "FEM" reads 15 % less than the table
    obs = _centred_readings(sim, truth)
    fit = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits["cuboid"]
    res = correct_physics(fit, obs, GRIPPERS["G20"], t, MODEL, sim, max_iterations=6)
    assert res.kept == "corrected" and res.cost_after < res.cost_before
    assert res.rms_after <= MODEL.rel_sigma and res.reason.startswith("it lowers the FEM misfit from")
    # the corrected cavity already reads within the noise: replayed again, no step is taken, and it says so
    fit2 = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits["cuboid"]
    fit2 = dataclasses.replace(fit2, theta=np.array(res.cavity.params()), cavity=res.cavity)
    again = correct_physics(fit2, obs, GRIPPERS["G20"], t, MODEL, sim)
    assert again.kept == "estimate" and not again.steps and "already within the stated jaw noise" in again.reason
    err_before = np.abs(fit.theta - truth.params()).max()
    err_after = np.abs(np.array(res.cavity.params()) - truth.params()).max()
    assert err_after < err_before
    assert res.summary()["fit_before"]["robust_cost"] == res.cost_before


def test_a_corrected_cavity_carries_its_own_intervals():
    """Issue 20 §6: the corrected cavity's 95 % intervals are made at the corrected θ (not
    stage 2's, which sit about the biased surrogate fit), cover the truth here, and reach the
    JSON record as ``interval95_mm`` in full lengths, stage 2's kept under ``stage2``."""
    from labcore.models.physics_session import PhysicsEstimate, PhysicsSampleCorrection, correction_record
    from labcore.stages.physics_correction import correct_physics

    t = fake_table()
    truth = Cuboid(20.0, 15.0, 20.0)
    sim = _TableSimulator(t, gain=0.85)  # the "FEM" reads 15 % less than the table
    obs = _centred_readings(sim, truth)
    result = estimate_physics(obs, GRIPPERS["G20"], t, MODEL)
    fit = result.fits["cuboid"]
    res = correct_physics(fit, obs, GRIPPERS["G20"], t, MODEL, sim, max_iterations=6)
    assert res.kept == "corrected" and set(res.interval95) == set(fit.interval95) and len(res.interval95) == 3
    assert res.theta == tuple(res.cavity.params())
    for name, value, true in zip(fit.interval95, res.theta, truth.params()):
        lo, hi = res.interval95[name]
        assert lo < value < hi and lo <= true <= hi, (name, lo, value, true, hi)
        assert res.interval95[name] != fit.interval95[name]
    est = PhysicsEstimate("S", "G20", dataclasses.replace(result, fits={"cuboid": fit}), truth, 0.0, [])
    rec = correction_record(PhysicsSampleCorrection(est, res))
    assert rec["cavity"] == str(res.cavity) and len(rec["interval95_mm"]) == 3
    for (lo, hi), (full_lo, full_hi) in zip(res.interval95.values(), rec["interval95_mm"].values()):
        assert (full_lo, full_hi) == (2 * lo, 2 * hi)  # a cuboid's half-lengths as full sides
    assert rec["stage2"]["interval95_mm"] != rec["interval95_mm"]
    assert rec["correction"]["interval95"] == {k: list(v) for k, v in res.interval95.items()}


def test_physics_correction_never_makes_the_fit_worse():
    from labcore.stages.physics_correction import correct_physics

    t = fake_table()

    class Hostile(_TableSimulator):  # any step away from the estimate reads far off
        def depths(self, cavity, gripper, groups, force_n, e_mpa):
            out = super().depths(cavity, gripper, groups, force_n, e_mpa)
            if self.calls > 1:
                out = {g: (3 * a, 3 * b, f) for g, (a, b, f) in out.items()}
            return out

    obs = _observations(t, Sphere(17.0))  # X jaws 40 % deeper: no sphere explains that
    obs = [Observation(o.location, o.depth_mm * (1.4 if o.location.axis == 0 else 1.0), o.baseline_mm) for o in obs]
    fit = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits["sphere"]
    res = correct_physics(fit, obs, GRIPPERS["G20"], t, MeasurementModel(0.5, 0.9, calibrated=False), Hostile(t))
    assert res.kept == "estimate" and res.cavity == fit.cavity and res.cost_after == res.cost_before
    assert any("not calibrated" in w for w in res.warnings) and any("kept" in w for w in res.warnings)
    assert res.reason == "no Gauss–Newton step lowered the FEM misfit"


def test_leaving_none_out_of_the_families_is_said():
    t = fake_table()
    obs = _observations(t, NoCavity())
    assert not any("none is not among" in w for w in estimate_physics(obs, GRIPPERS["G20"], t, MODEL).warnings)
    res = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, PhysicsSettings(families=("sphere", "cuboid")))
    assert res.best.family != "none" and any("none is not among the families" in w for w in res.warnings)


def test_batched_solver_reaches_least_squares_cost():
    t = fake_table()
    obs = _observations(t, Cuboid(20.0, 15.0, 20.0))
    obs = [Observation(o.location, o.depth_mm * (1.05 if o.location.axis == 0 else 1.0), o.baseline_mm) for o in obs]
    a = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, PhysicsSettings(solver="batched"))
    b = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, PhysicsSettings(solver="scipy"))
    for fam in a.fits:
        assert a.fits[fam].robust_cost <= b.fits[fam].robust_cost * (1 + 1e-3) + 1e-9


def test_orientations_fitted_in_one_batch_are_the_fits_of_each_alone():
    # the six pyramid orientations share one batched fit (one surrogate read per iteration):
    # each must come out as if fitted on its own, its starts and LM steps uncoupled
    t = fake_table()
    obs = _observations(t, Pyramid(c=-8.0, b1=14.0, b2=14.0, h=20.0, axis=2, sign=-1), noise=0.03,
                        rng=np.random.default_rng(3))
    settings = PhysicsSettings()
    specs = family_specs(("pyramid",), t)
    forces = [7.5] * len(obs)
    together = fit_specs(specs, obs, t, MODEL, forces, settings)
    for spec, fit in zip(specs, together):
        alone, = fit_specs([spec], obs, t, MODEL, forces, settings)
        assert fit.cavity.orientation == alone.cavity.orientation == spec.cavity(fit.theta).orientation
        np.testing.assert_allclose(fit.theta, alone.theta, atol=1e-9)
        assert fit.robust_cost == pytest.approx(alone.robust_cost, rel=1e-9, abs=1e-12)
        assert fit.residuals == pytest.approx(alone.residuals, abs=1e-9)
    assert len({round(f.robust_cost, 6) for f in together}) > 2  # the orientations' fits differ


def test_mass_residual_is_used_by_default_and_separates_a_sphere_from_a_cube():
    t = fake_table()
    obs = _observations(t, CubeCavity(20.0, 20.0))
    plain = estimate_physics(obs, GRIPPERS["G20"], t, MODEL)
    assert plain.best.family == "sphere"  # the fake's centred depths cannot tell them apart
    mass = (50.0**3 - 40.0**3) * 1.05e-3
    ignored = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, PhysicsSettings(use_mass=False), mass_g=mass)
    assert ignored.best.family == "sphere"  # --no-mass
    res = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, mass_g=mass)  # on by default (issue 20 item 2)
    assert res.best.family == "cube" and res.best.n == 7
    assert res.best.cavity.volume() == pytest.approx(40.0**3, rel=0.02)


# -- the session layer and the one calibrate command ---------------------------------------------
def test_session_takes_the_model_choice_for_estimate_and_correct(tmp_path):
    """Scripts and the apps get the physics model through labcore.workflow.session, as the CLI does."""
    from labcore.models.physics_session import PhysicsEstimate, PhysicsSampleCorrection

    table = tmp_path / "table.json"
    table.write_text(json.dumps(fake_table().data))
    df, samples = session.load_inputs(None)
    influence = session.estimate_samples(df, samples, model="influence")
    assert all(isinstance(e, session.SampleEstimate) for e in influence)
    seen = []
    physics = session.estimate_samples(df, samples, model="physics", surrogate=str(table),
                                       progress=lambda d, n, label: seen.append((d, n)))
    assert all(isinstance(e, PhysicsEstimate) for e in physics) and seen[-1] == (5, 5)
    assert [e.sample for e in physics] == [e.sample for e in influence]
    assert physics[0].result.model.calibrated  # the built-in calibration by default
    nominal = session.estimate_samples(df, samples, model="physics", surrogate=str(table), calibration=None)
    assert not nominal[0].result.model.calibrated
    with pytest.raises(InputError, match="unknown model"):
        session.estimate_samples(df, samples, model="fem")
    with pytest.raises(InputError, match="baseline-sample"):
        session.estimate_samples(df, samples, model="physics", baseline_sample="M_full")
    one = [e for e in physics if e.sample == "M_sphere"]
    starts = []
    corr = session.correct_samples(one, _TableSimulator(fake_table()), model="physics", surrogate=str(table),
                                   on_step=lambda ev: starts.append(ev.kind))
    assert isinstance(corr[0], PhysicsSampleCorrection) and starts == ["start"]
    assert corr[0].result.rms_after <= corr[0].result.rms_before
    with pytest.raises(InputError, match="physics estimates"):
        session.correct_samples(influence[:1], _TableSimulator(fake_table()), model="physics")


def test_calibrate_is_one_command_and_its_bench_kinds_refuse_model_options(capsys):
    from labcore.commands.cli import build_parser, main

    parser = build_parser()
    assert parser.parse_args(["calibrate", "model", "data.csv", "--on", "M_full"]).what == "model"
    assert parser.parse_args(["calibrate", "gripper"]).gripper is None  # G20 is set when the bench kind runs
    assert main(["calibrate", "gripper", "--on", "M_full"]) == 2
    assert "calibrate model" in capsys.readouterr().err
    assert main(["calibrate", "camera", "data.csv"]) == 2
    assert main(["calibrate", "model", "--bench", "bench.toml"]) == 2


def test_surrogate_check_picks_cavity_nodes_and_refuses_a_restamp_without_fresh_solves(tmp_path):
    from sim.surrogate_build import check_points, node_cavity

    data = fake_table().data
    points = check_points(data, 3)
    assert [p[0] for p in points] == list(data["families"])
    for fam, idx, group in points:
        lv = data["families"][fam]["levels"]
        assert node_cavity(fam, [lv[k][i] for k, i in enumerate(idx)]).family != "none" and group in data["groups"]
    table = tmp_path / "t.json"
    table.write_text(json.dumps(data))
    assert main(["surrogate", "check", "--table", str(table), "--restamp"]) == 2
    assert main(["surrogate", "check", "--table", str(table)]) == 1  # the fake engine is not installed


def test_physics_refuses_a_family_it_has_no_surrogate_for(capsys):
    assert main(["estimate", "--model", "physics", "--families", "none,sphere,ellipsoid"]) == 2
    assert "no surrogate for ellipsoid" in " ".join(capsys.readouterr().err.split())


@pytest.mark.parametrize("option", ["--calibration", "--surrogate"])
def test_a_broken_calibration_or_surrogate_file_is_bad_input(tmp_path, capsys, option):
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    assert main(["estimate", "--model", "physics", option, str(broken)]) == 2
    assert str(broken) in capsys.readouterr().err.replace("\n", "")


class _FailingSimulator(_TableSimulator):
    """The 'FEM' cannot solve any cavity but the first one it is asked for (as a mesh whose
    walls meet, or a grasp with fewer than two solved rungs)."""

    def depths(self, cavity, gripper, groups, force_n, e_mpa):
        if self.calls >= 1:
            self.calls += 1
            raise ValueError(f"{cavity} {gripper}: fewer than two solved rungs")
        return super().depths(cavity, gripper, groups, force_n, e_mpa)


def test_physics_correction_refuses_a_step_the_fem_cannot_replay():
    from labcore.stages.physics_correction import correct_physics

    t = fake_table()
    obs = _observations(t, Cuboid(20.0, 15.0, 20.0))
    fit = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits["cuboid"]
    sim = _FailingSimulator(t, gain=0.85)  # the estimate reads 15 % off, so Gauss–Newton steps
    res = correct_physics(fit, obs, GRIPPERS["G20"], t, MODEL, sim, max_iterations=3)
    assert sim.calls == 4 and not res.steps  # the replay, then three refused steps
    assert res.kept == "estimate" and res.cavity == fit.cavity and res.cost_after == res.cost_before
    refused = [w for w in res.warnings if "was refused" in w]
    assert len(refused) == 3 == res.refused and all("fewer than two solved rungs" in w for w in refused)
    assert res.summary()["refused_steps"] == 3


def test_physics_correction_keeps_an_estimate_the_fem_cannot_replay():
    from labcore.stages.physics_correction import correct_physics

    t = fake_table()
    obs = _observations(t, Sphere(17.0))
    fit = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits["sphere"]
    sim = _FailingSimulator(t)
    sim.calls = 1  # fails from the first call on
    res = correct_physics(fit, obs, GRIPPERS["G20"], t, MODEL, sim)
    assert res.kept == "estimate" and res.cavity == fit.cavity and not res.steps
    assert res.cost_before == res.cost_after == fit.robust_cost and not res.replayed
    assert "no FEM replay" in res.misfit_text()
    assert any("could not replay the stage-2 estimate" in w for w in res.warnings)


def test_physics_correction_refuses_a_degenerate_step_without_the_fem():

    t = fake_table()
    truth = Cuboid(20.0, 15.0, 20.0)
    obs = _observations(t, truth)
    fit = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits["cuboid"]
    from labcore.stages.physics_correction import _trial_residuals

    # a trial at the lower bound (walls that would meet) is refused before the FEM is asked
    theta = np.array(fit.spec.lo, float)
    sim = _TableSimulator(t)
    r, cav, why = _trial_residuals(fit, theta, obs, GRIPPERS["G20"], MODEL, sim, 7.5, PhysicsSettings())
    assert r is None and cav is None and "degenerate" in why and sim.calls == 0
    r, cav, why = _trial_residuals(fit, np.asarray(truth.params(), float), obs, GRIPPERS["G20"], MODEL,
                                   _TableSimulator(t), 7.5, PhysicsSettings())
    assert why == "" and np.max(np.abs(r)) < 0.02 and cav == truth


def test_physics_correction_goes_on_after_a_refused_step():
    from labcore.stages.physics_correction import correct_physics

    class FailsOnce(_TableSimulator):  # the first trial step has no FEM result, the rest do
        def depths(self, cavity, gripper, groups, force_n, e_mpa):
            if self.calls == 1:
                self.calls += 1
                raise ValueError(f"{cavity}: fewer than two solved rungs")
            return super().depths(cavity, gripper, groups, force_n, e_mpa)

    t = fake_table()
    truth = Cuboid(20.0, 15.0, 20.0)
    sim = FailsOnce(t, gain=0.85)
    obs = _observations(t, truth)
    fit = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits["cuboid"]
    res = correct_physics(fit, obs, GRIPPERS["G20"], t, MODEL, sim, max_iterations=6)
    assert sum("was refused" in w for w in res.warnings) == 1 == res.refused
    assert res.kept == "corrected" and res.cost_after < res.cost_before and res.replayed
    assert any(s.accepted for s in res.steps) and res.steps[0].damping > 1e-2  # damped after the refusal


@pytest.mark.parametrize("truth", [Sphere(15.0), CubeCavity(15.0, 12.0), Cuboid(17.0, 10.0, 21.0),
                                   Pyramid(c=-10.0, b1=18.0, b2=18.0, h=20.0, axis=1, sign=1)])
def test_full_lengths_name_and_scale_every_family_as_its_cavity(truth):
    """What the CLI tables, the JSON's interval95_mm and the session app's interval table read:
    each fitted dimension as ``Cavity.dimensions_mm`` names it, its interval and std scaled alike."""
    from apps.guided import physics_intervals

    t = fake_table()
    obs = _observations(t, truth, noise=0.02, rng=np.random.default_rng(3))
    fit = estimate_physics(obs, GRIPPERS["G20"], t, MODEL).fits[truth.family]
    full = physics_session.full_dimensions(fit)
    dims = fit.cavity.dimensions_mm()
    assert set(full) == set(dims) - {"apex"}
    for name, (v, lo, hi, _sd) in full.items():
        assert v == pytest.approx(dims[name][0] if name == "base" else dims[name])
        assert lo <= v <= hi
    half_to_full = {"r": 1, "s": 2, "z": 2, "ax": 2, "ay": 2, "az": 2, "b": 2, "c": 1, "h": 1}
    names = physics_session.fit_report(fit)[0]
    stds = [sd for *_, sd in full.values()]
    assert stds == pytest.approx([half_to_full[k] * fit.std[k] for k in names])
    table = physics_intervals(type("Estimate", (), {"best": fit})())
    assert list(table["estimate (mm)"]) == pytest.approx([v for v, *_ in full.values()])
    assert list(table["std (mm)"]) == pytest.approx(stds)
    assert not table["dimension"].isin(list(half_to_full)).any()  # every row named in words
