"""Gripper calibrations: the monotone fit, the versioned files and their refusals, recovery of
the twin's hidden relations, and the interactive path through the real driver on its fake."""

import datetime as dt
import json
import math

import numpy as np
import pytest

from hardware.gripper_calibration import (Calibration, calibrate_force, calibrate_gap, fit_monotone, load_calibration,
                                          prompt_number)
from hardware.interfaces import CalibrationError, StopCondition
from sim.scene import BenchScene
from hardware.twin import GripperTruth, LoadCell, build_sim_bench, calibrate_twin_gripper, sim_load_cell


@pytest.fixture(scope="module")
def scene():
    return BenchScene("G20")


@pytest.mark.parametrize("sign", [1, -1])
def test_monotone_fit_is_monotone_and_recovers_a_smooth_curve_off_the_points(sign):
    rng = np.random.default_rng(3)
    x = np.linspace(0, 10, 15)
    truth = lambda v: sign * (3 * np.sin(v / 7) + 0.2 * v)  # noqa: E731
    y = truth(x) + rng.normal(0, 0.05, x.size)
    fit = fit_monotone(x, y)
    assert fit.increasing == (sign > 0)
    dense = np.linspace(0, 10, 2001)
    d = np.diff(fit(dense))
    assert np.all(sign * d >= -1e-12)
    held_out = (x[:-1] + x[1:]) / 2  # not fitted to
    err = fit(held_out) - truth(held_out)
    assert np.max(np.abs(err)) < 0.1 and np.sqrt(np.mean(err**2)) < 0.05  # averages the 0.05 noise
    assert math.isnan(float(fit(10.5))) and math.isnan(fit.inverse(100.0))
    assert fit.inverse(float(fit(4.2))) == pytest.approx(4.2, abs=1e-6)


def test_monotone_fit_refuses_too_few_or_bad_points():
    with pytest.raises(ValueError, match="at least 5 distinct"):
        fit_monotone([1, 2, 3, 4], [1, 2, 3, 4])
    with pytest.raises(ValueError, match="finite"):
        fit_monotone([1, 2, 3, 4, 5, 6], [1, 2, np.nan, 4, 5, 6])


def _twin_calibrations(scene, seed=0):
    bench = build_sim_bench(None, "G20", truth=GripperTruth.drawn(seed), seed=5, scene=scene)
    cals = calibrate_twin_gripper(bench)
    return bench, cals["gripper_gap"], cals["gripper_force"]


def test_twin_calibrations_recover_the_hidden_relations(scene):
    bench, gap, force = _twin_calibrations(scene, seed=4)
    truth = bench.world.truth
    r = np.linspace(-110, -2, 37)  # readings the calibration never visited
    assert np.max(np.abs(gap.fit(r) - truth.gap_mm(r))) < 0.1
    assert gap.rms_residual < 0.05
    # validation on fresh closes: the stop condition holds F_MAX on the load cell
    stop = force.stop_condition(min_gap_mm=10.0)
    forces = []
    for _ in range(15):
        bench.gripper.close_until(stop, speed_fraction=0.1, timeout_s=60)
        forces.append(bench.world.hold.force_n)
        bench.gripper.open(timeout_s=10)
    assert np.mean(forces) == pytest.approx(7.5, abs=0.2)
    assert 0.02 < np.std(forces) < 0.4


def test_calibration_files_round_trip_and_refuse_what_they_must(tmp_path, scene):
    _, gap, force = _twin_calibrations(scene)
    p = gap.write(tmp_path / "gap.json")
    f = force.write(tmp_path / "force.json")
    d = json.loads(p.read_text())
    assert {"schema", "version", "date", "points", "fit", "residuals_mm", "gripper"} <= set(d)
    back = load_calibration(p, "gripper_gap", gripper="G20")
    assert back.gap_mm(-50.0) == pytest.approx(gap.gap_mm(-50.0))
    assert load_calibration(f, "gripper_force").stop_condition(20.0).current_ma == force.extra["stop_current_ma"]
    fd = json.loads(f.read_text())
    del fd["stop_rule"]  # a file made before the windowed stop rule: its stop current is not F_MAX's
    old_rule = tmp_path / "force_old_rule.json"
    old_rule.write_text(json.dumps(fd))
    with pytest.raises(CalibrationError, match="stop rule first sample over .*calibrate gripper --force"):
        load_calibration(old_rule, "gripper_force").stop_condition(20.0)
    with pytest.raises(CalibrationError, match="no gripper_gap calibration at .*calibrate gripper"):
        load_calibration(tmp_path / "missing.json", "gripper_gap")
    with pytest.raises(CalibrationError, match="is a 'gripper_force' calibration"):
        load_calibration(f, "gripper_gap")
    with pytest.raises(CalibrationError, match="calibrates gripper G20, not G25"):
        load_calibration(p, "gripper_gap", gripper="G25")
    later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=31)
    with pytest.raises(CalibrationError, match="days old"):
        load_calibration(p, "gripper_gap", now=later)
    assert load_calibration(p, "gripper_gap", now=later, max_age_days=60)
    d["version"] = 99
    (tmp_path / "v.json").write_text(json.dumps(d))
    with pytest.raises(CalibrationError, match="format version 99"):
        load_calibration(tmp_path / "v.json", "gripper_gap")


def test_force_calibration_refuses_a_range_without_f_max(scene):
    bench = build_sim_bench(None, "G20", seed=2, scene=scene)
    w = bench.world
    bench.gripper.gap_calibration = None
    w.fixture = LoadCell()
    with pytest.raises(CalibrationError, match="outside the calibrated forces"):
        calibrate_force(bench.gripper, np.linspace(80, 200, 6), sim_load_cell(w), gripper_name="G20",
                        source="twin", f_max_n=7.5)


def test_prompt_asks_again_until_a_number_and_aborts_on_empty():
    answers = iter(["abc", "-3", "12.5"])
    asked = []

    def prompt(q):
        asked.append(q)
        return next(answers)

    assert prompt_number(prompt, "gap", "mm") == 12.5
    assert "'abc' is not a non-negative number" in asked[1]
    with pytest.raises(CalibrationError, match="aborted"):
        prompt_number(lambda q: "", "gap", "mm")


@pytest.mark.filterwarnings("ignore:'locale.getdefaultlocale':DeprecationWarning")
def test_interactive_gap_calibration_through_the_real_driver_on_its_fake():
    """The bench path: hardware.myarm.MyGripper over pymycobot over the byte-level fake, the
    caliper values typed in at a prompt (scripted here)."""
    pytest.importorskip("pymycobot")
    from hardware.fake_myarm import FakeMyArm
    from hardware.myarm import connect, dry_run_config

    fake = FakeMyArm(top_speed_deg_s=1500.0, gripper_top_speed_per_s=1500.0)
    _, gripper = connect(dry_run_config(poll_s=0.002, gripper_settle_s=0.01), fake=fake)
    typed = []

    def prompt(question):  # the operator reads the caliper: here 16 + 0.6 mm per degree closed
        value = 16.0 + 0.6 * (0.0 - fake.gripper)
        typed.append(question)
        return f"{value:.2f}"

    cal = calibrate_gap(gripper, np.linspace(-110, -5, 8),
                        lambda r: prompt_number(prompt, f"gap at {r.joint_reading:.1f}", "mm"),
                        gripper_name="G20", source="bench")
    assert len(typed) == 8 and cal.source == "bench"
    assert cal.gap_mm(-50.0) == pytest.approx(46.0, abs=0.5)
    assert isinstance(cal, Calibration) and not cal.fit.increasing


def test_stop_condition_comes_only_from_a_force_calibration(scene):
    _, gap, force = _twin_calibrations(scene)
    with pytest.raises(CalibrationError):
        gap.stop_condition(10.0)
    assert isinstance(force.stop_condition(10.0), StopCondition)


@pytest.mark.filterwarnings("ignore:'locale.getdefaultlocale':DeprecationWarning")
def test_interactive_force_calibration_through_the_real_driver_on_its_fake():
    """The load-cell values typed in while hardware.myarm.MyGripper holds on the fake's object."""
    pytest.importorskip("pymycobot")
    from hardware.fake_myarm import FakeMyArm, GripObject
    from hardware.myarm import connect, dry_run_config

    fake = FakeMyArm(top_speed_deg_s=1500.0, gripper_top_speed_per_s=1500.0)
    _, gripper = connect(dry_run_config(poll_s=0.002, gripper_settle_s=0.01, gripper_ramp_per_s=600.0), fake=fake)
    fake.grip_object = GripObject(contact_reading=-40.0, compliance=0.3, current_ma_per_unit=40.0)

    def load_cell(reading):  # the operator reads the load cell: 1 N per 45 mA above 50 mA
        return prompt_number(lambda q: f"{max(reading.current_ma - 50.0, 0.0) / 45.0:.2f}", "load cell", "N")

    cal = calibrate_force(gripper, np.linspace(150, 500, 8), load_cell, gripper_name="G20", source="bench",
                          f_max_n=7.5, speed_fraction=0.3, timeout_s=2.0)
    assert cal.fit.increasing and len(cal.points) == 8
    assert 150 < cal.extra["stop_current_ma"] < 500
