"""The physics model's uncertainty (issue 11, item 5): the model error the calibration
measures on held-out samples, and intervals that carry it (on the synthetic table)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from labcore.estimation import Observation
from labcore.geometry import Cuboid, Sphere
from labcore.locations import GRIPPERS, parse_location
from labcore.measurement_model import CalibrationJaw, MeasurementModel, validate
from labcore.physics_estimation import PhysicsSettings, estimate_physics, surrogate_rel_error, SURROGATE_REL_ERROR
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


def test_the_table_error_comes_from_the_table_when_it_records_one():
    t = fake_table()
    assert surrogate_rel_error(t) == SURROGATE_REL_ERROR
    t.data["error"] = {"rms_rel_reading": 0.04}
    assert surrogate_rel_error(t) == 0.04
