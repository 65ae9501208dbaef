"""The physics model's uncertainty (issue 11, item 5): the model error the calibration
measures on held-out samples, and intervals that carry it (on the synthetic table)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from labcore.stages.estimation import Observation
from labcore.core.geometry import HALF_SIDE, W_MIN, Cuboid, Pyramid, Sphere
from labcore.core.locations import GRIPPERS, parse_location
from labcore.stages.measurement_model import CalibrationJaw, MeasurementModel, validate
from labcore.stages.physics_estimation import (SURROGATE_REL_ERROR, PhysicsSettings, estimate_physics, family_specs,
                                               surrogate_rel_error)
from tests.surrogate_fakes import fake_table

G20 = GRIPPERS["G20"]
MODEL = MeasurementModel(e_mpa=0.5, offset_mm=0.9, calibrated=True, rel_sigma=0.025)


class _Flat:
    """A response that reads the same depth on both jaws whatever E and F."""

    def __init__(self, d):
        self.d = d

    def depths_at(self, force_n, e_mpa):
        return self.d, self.d, False


def _jaw(sample, loc, measured, fem):
    return CalibrationJaw(sample, "G20", loc, 7.5, measured, _Flat(fem), 1)


def test_validate_splits_the_error_common_to_a_sample_from_the_per_jaw_spread():
    m = MeasurementModel(e_mpa=0.5, offset_mm=0.0, calibrated=True, rel_sigma=0.02)
    locs = ["+X:center", "-X:center", "+Y:center", "-Y:center", "+Z:center", "-Z:center"]
    # sample A reads uniformly 20 % below the model; sample B ±10 % about it, jaw by jaw
    jaws = [_jaw("A", loc, 1.0 / 1.2, 1.0) for loc in locs]
    jaws += [_jaw("B", loc, 1.0 / (1 + (0.1 if k % 2 else -0.1)), 1.0) for k, loc in enumerate(locs)]
    v = validate(jaws, m)
    assert v["sample_median_rel"]["A"] == pytest.approx(0.2)
    assert v["sample_median_rel"]["B"] == pytest.approx(0.0, abs=1e-12)
    assert v["sample_rel_error"] == pytest.approx(np.sqrt(0.2**2 / 2))
    # half the deviations 0 (A), half ±0.1 (B): MAD 0.05, less rel_sigma in quadrature
    assert v["jaw_spread_rel"] == pytest.approx(1.4826 * 0.05)
    assert v["model_rel_error"] == pytest.approx(np.sqrt((1.4826 * 0.05) ** 2 - 0.02**2))
    assert len(v["residuals"]) == 12
    assert MeasurementModel.from_dict(dataclasses.replace(m, sample_rel_error=0.1).to_dict()).sample_rel_error == 0.1


def _readings(table, truth, scale=1.0, noise=0.0, rng=None):
    obs = []
    for a in "XYZ":
        dp, dm, _ = table.depths(truth, f"{a}:center", 7.5, MODEL.e_mpa)
        for s, d in (("+", dp), ("-", dm)):
            v = float(MODEL.measured_depth(d, 7.5)) * scale
            if noise:
                v *= 1 + noise * rng.standard_normal()
            obs.append(Observation(parse_location(f"{s}{a}:center"), v, 1.3))
    return obs


def test_intervals_widen_with_the_model_error_and_cover_a_cube_that_reads_off():
    t = fake_table()
    truth = Sphere(17.0)
    obs = _readings(t, truth, scale=1.08)  # this cube reads 8 % deep on every jaw: the model error
    narrow = estimate_physics(obs, G20, t, MODEL, PhysicsSettings(surrogate_error=0.0)).fits["sphere"]
    wide_model = dataclasses.replace(MODEL, sample_rel_error=0.08)
    wide = estimate_physics(obs, G20, t, wide_model).fits["sphere"]
    assert wide.theta == pytest.approx(narrow.theta)  # the estimate is the same, only its uncertainty grows
    lo, hi = narrow.interval95["r"]
    assert not lo <= truth.r <= hi
    lo, hi = wide.interval95["r"]
    assert lo <= truth.r <= hi
    assert wide.std["r"] > 3 * narrow.std["r"]
    assert wide.sigma_rel == pytest.approx(MODEL.jaw_rel_sigma(SURROGATE_REL_ERROR))


def test_intervals_cover_the_truth_on_simulated_held_out_cuboids():
    t = fake_table()
    rng = np.random.default_rng(3)
    model = dataclasses.replace(MODEL, sample_rel_error=0.05)
    sigma = model.jaw_rel_sigma(SURROGATE_REL_ERROR)
    hit = tot = 0
    for _ in range(12):
        truth = Cuboid(*rng.uniform(8.0, 20.0, 3))
        obs = _readings(t, truth, scale=1 + 0.05 * rng.standard_normal(), noise=sigma, rng=rng)
        fit = estimate_physics(obs, G20, t, model, PhysicsSettings(families=("cuboid",))).fits["cuboid"]
        for k, v in zip(("ax", "ay", "az"), truth.params()):
            lo, hi = fit.interval95[k]
            hit += lo <= v <= hi
            tot += 1
    assert hit / tot >= 0.9  # 95 % nominal (36/36 here; without the model-error terms 30/36)


def test_an_interval_that_reaches_the_tables_edge_runs_on_to_the_feasible_bound():
    t = fake_table()
    top = t.families["sphere"]["levels"][0][-1]  # the FEM support ends at 23.5 mm, the feasible range at 23.75
    model = dataclasses.replace(MODEL, sample_rel_error=0.05)
    obs = _readings(t, Sphere(top), scale=1.04)  # reads deeper than the largest sphere the table knows
    fit = estimate_physics(obs, G20, t, model, PhysicsSettings(families=("sphere",))).fits["sphere"]
    assert fit.theta[0] == pytest.approx(top) and fit.at_bound == ["r"]
    lo, hi = fit.interval95["r"]
    # no FEM beyond the top node excludes a larger sphere: the interval stops at the 1.25 mm wall
    assert lo < top < HALF_SIDE - W_MIN == pytest.approx(hi)


def test_a_size_the_data_do_not_see_gets_no_interval_narrower_than_its_range():
    t = fake_table()
    res = estimate_physics(_readings(t, Sphere(0.0001)), G20, t, MODEL)  # the solid cube
    sphere = res.fits["sphere"]
    assert sphere.degenerate  # the depths do not change with r at its zero bound
    assert sphere.std["r"] == np.inf
    lo, hi = sphere.interval95["r"]
    assert lo == pytest.approx(family_specs(("sphere",), t)[0].lo[0]) and hi == pytest.approx(HALF_SIDE - W_MIN)
    assert sphere.summary()["std"]["r"] is None  # JSON has no infinity
    json.dumps(sphere.summary(), allow_nan=False)


def test_the_table_error_comes_from_the_table_when_it_records_one():
    t = fake_table()
    assert surrogate_rel_error(t) == SURROGATE_REL_ERROR
    t.data["error"] = {"rms_rel_reading": 0.04}
    assert surrogate_rel_error(t) == 0.04


# -- orientation and inconsistent jaws (issue 11, items 4, 6, 8) ---------------------------------
def test_fits_stay_inside_the_tables_fem_support():
    t = fake_table()
    for spec in family_specs(("sphere", "cube", "cuboid", "pyramid"), t):
        fam = t.families["cuboid" if spec.family == "cube" else spec.family]
        tops = [lv[-1] for lv in fam["levels"]]
        assert all(h <= max(tops) + 1e-12 for h in spec.hi)
    t.families["sphere"]["levels"][0] = t.families["sphere"]["levels"][0][:-1]  # top node now 21
    (sphere,) = family_specs(("sphere",), t)
    assert sphere.hi == (21.0,)


def test_a_jaw_that_fits_no_model_is_reported_and_does_not_flip_the_orientation():
    t = fake_table()
    truth = Pyramid(c=-12.0, b1=17.0, b2=17.0, h=30.0, axis=1, sign=1)
    obs = _readings(t, truth)
    # the apex jaw reads 40 % below the solid cube: no cavity of this table explains that
    obs = [Observation(o.location, 0.6 * 1.3 if o.location.name == "+Y:center" else o.depth_mm, o.baseline_mm)
           for o in obs]
    # Machado's robust BIC keeps the family; the default (self-scaled) criterion may call a
    # simpler family there, with the jaw named: the orientation within the family holds either way
    robust = estimate_physics(obs, G20, t, MODEL, PhysicsSettings(selection="robust"))
    assert robust.best.family == "pyramid" and robust.best.cavity.orientation == "+Y"
    res = estimate_physics(obs, G20, t, MODEL, PhysicsSettings(families=("pyramid",)))
    assert res.best.family == "pyramid" and res.best.cavity.orientation == "+Y"
    assert res.best.huber_weights["+Y:center"] < 0.5
    assert any("+Y:center" in w and "down-weighted" in w for w in res.warnings)
    probs = res.orientation_probabilities()
    assert sum(probs.values()) == pytest.approx(1.0) and max(probs, key=probs.get) == "+Y"


def test_an_orientation_the_data_cannot_decide_is_reported_as_such():
    t = fake_table()
    # a flat pyramid in the middle of the cube: the apex and base jaws read nearly alike, and
    # a 6 % model error common to the cube hides the rest
    truth = Pyramid(c=-3.0, b1=12.0, b2=12.0, h=6.0, axis=1, sign=1)
    model = dataclasses.replace(MODEL, rel_sigma=0.05)
    res = estimate_physics(_readings(t, truth), G20, t, model, PhysicsSettings(families=("pyramid",)))
    probs = res.orientation_probabilities()
    assert max(probs.values()) < 0.9
    assert any("do not decide the orientation" in w for w in res.warnings)


def test_a_degenerate_fit_is_caught_in_stage_2():
    t = fake_table()
    obs = _readings(t, Sphere(0.0001 + 0.0))  # the solid cube's readings
    res = estimate_physics(obs, G20, t, MODEL)
    assert res.best.family == "none"
    pyr = res.fits["pyramid"]
    assert pyr.degenerate and 0.0 < pyr.probability < res.best.probability


def test_the_correction_does_not_replay_a_degenerate_fit():
    from labcore.stages.physics_correction import correct_physics

    class NoFem:
        def depths(self, *a, **k):
            raise AssertionError("a degenerate fit must not reach the FEM")

    t = fake_table()
    res = estimate_physics(_readings(t, Sphere(0.0001)), G20, t, MODEL)
    pyr = res.fits["pyramid"]
    assert pyr.degenerate
    out = correct_physics(pyr, res.observations, G20, t, MODEL, NoFem())
    assert out.kept == "estimate" and out.cavity == pyr.cavity and any("degenerate" in w for w in out.warnings)


def test_a_family_that_rests_on_one_inconsistent_jaw_is_reported():
    t = fake_table()
    obs = _readings(t, Sphere(17.0))
    # one jaw reads 40 % below the solid cube: no cavity explains it, an asymmetric fit leans on it
    obs = [Observation(o.location, 0.6 * 1.3 if o.location.name == "+X:center" else o.depth_mm, o.baseline_mm)
           for o in obs]
    res = estimate_physics(obs, G20, t, MODEL)
    assert res.best.family != "sphere"  # the robust BIC's known lean (bench/physics_coverage.py)
    without = [w for w in res.warnings if w.startswith("without +X:center")]
    assert without and "name sphere" in without[0]
    clean = estimate_physics(_readings(t, Sphere(17.0)), G20, t, MODEL)
    assert clean.best.family == "sphere" and not any(w.startswith("without") for w in clean.warnings)


def test_a_second_minimum_as_good_as_the_best_is_kept_and_widens_the_intervals():
    from labcore.stages.physics_estimation import _other_minima

    # the FEM study's flat wide cube cavity (s 22.1, z 4.3) read as a narrow tall one: both fit
    thetas = np.array([[12.9, 21.0], [21.0, 4.7], [13.5, 20.5]])
    costs = np.array([0.00845, 0.00961, 0.00850])
    alts = _other_minima(thetas, costs, sigma_rel=0.03)  # 2·Δcost/σ² = 2.6 ≤ 3.84
    assert len(alts) == 1 and alts[0] == pytest.approx([21.0, 4.7])  # the third is the best one again
    assert _other_minima(thetas, costs, sigma_rel=0.01) == []  # 23 > 3.84: the data tell them apart


def test_none_reports_the_largest_sphere_its_grasps_cannot_see():
    from labcore.stages.physics_estimation import sphere_detection_limit

    t = fake_table()
    solid = _readings(t, Sphere(0.0001))
    res = estimate_physics(solid, G20, t, MODEL)
    limit = res.sphere_limit_mm
    assert res.best.family == "none" and limit is not None and 1.0 < limit < 20.0
    assert any(f"r = {limit:.1f} mm" in w for w in res.warnings)
    # a sphere just inside the limit still reads as none; one well beyond it is named
    assert estimate_physics(_readings(t, Sphere(0.8 * limit)), G20, t, MODEL).best.family == "none"
    beyond = estimate_physics(_readings(t, Sphere(min(1.5 * limit, 20.0))), G20, t, MODEL)
    assert beyond.best.family != "none" and beyond.sphere_limit_mm is None
    # noisier readings hide larger spheres
    noisy = dataclasses.replace(MODEL, rel_sigma=2 * MODEL.rel_sigma)
    assert sphere_detection_limit(solid, t, noisy, [7.5] * len(solid), PhysicsSettings()) > limit
