import math

import numpy as np
import pytest

from labcore.correction import CorrectionSettings, InfluenceSimulator, correct, correction_step, irls_mean
from labcore.estimation import Observation, analytic_baseline
from labcore.geometry import HALF_SIDE, W_MIN, CubeCavity, Cuboid, NoCavity, Pyramid, Sphere
from labcore.locations import CENTER_GROUPS, GRIPPERS

G20 = GRIPPERS["G20"]
SIM = InfluenceSimulator()


def test_irls_known_outlier():
    x = np.array([0.1, 0.12, 0.08, 0.11, 0.09, 3.0])
    eta, w, _ = irls_mean(x, 0.30)
    assert w[-1] < 0.15 and np.all(w[:-1] == 1.0)
    # fixed point: η = Σωx/Σω with the outlier down-weighted to δ/|x−η|
    assert eta == pytest.approx(np.sum(w * x) / np.sum(w), abs=1e-9)
    assert abs(eta - 0.1) < 0.1 < abs(np.mean(x) - 0.1)


def test_irls_without_outliers_is_the_mean():
    x = np.array([0.1, -0.05, 0.02])
    assert irls_mean(x, 0.30)[0] == pytest.approx(x.mean())


def measured(truth, gripper=G20):
    """Depths at F_MAX that the stand-in simulator gives for the true cavity."""
    locs = [loc for g in CENTER_GROUPS for loc in g.locations()]
    base = analytic_baseline(locs, gripper)
    obs = []
    for g in CENTER_GROUPS:
        f_unit = SIM.force_at_squeeze(truth, gripper, g, 1.0)  # N per mm of squeeze
        f_ref = SIM.force_at_squeeze(NoCavity(), gripper, g, 1.0)
        depth = base[g.locations()[0]] * f_ref / f_unit  # same force as the homogeneous at baseline
        obs += [Observation(loc, depth, base[loc]) for loc in g.locations()]
    return obs


def test_the_measured_helper_is_the_baseline_for_a_homogeneous_cube_and_deeper_with_a_cavity():
    full = measured(NoCavity())
    assert all(o.depth_mm == pytest.approx(o.baseline_mm, rel=1e-12) for o in full)
    hollow = measured(Sphere(15.0))
    assert all(h.depth_mm > f.depth_mm * 1.01 for h, f in zip(hollow, full))


def test_correction_moves_an_oversized_estimate_toward_the_truth():
    truth = Cuboid(18.0, 12.0, 18.0)
    start = Cuboid(21.0, 16.0, 20.0)
    res = correct(start, measured(truth), G20, SIM, iterations=8, tol=1e-4)
    step = res.steps[0]
    assert all(r.ratio < 1 for r in step.replays)  # too large a cavity is too soft
    assert all(v < 1 for v in step.scales.values())
    err0 = np.abs(start.half_lengths - truth.half_lengths)
    err = np.abs(res.cavity.half_lengths - truth.half_lengths)
    assert np.all(err < 0.5 * err0)


def test_sphere_uses_the_mean_scale_and_pyramid_keeps_its_offset():
    obs = measured(Sphere(15.0))
    step = correction_step(Sphere(19.0), obs, G20, SIM)
    mean = math.exp(np.mean([math.log(v) for v in step.scales.values()]))
    assert step.cavity_after.r == pytest.approx(19.0 * mean)
    p = Pyramid(-20.0, 20.0, 20.0, 40.0, 1, 1)
    step = correction_step(p, measured(Pyramid(-20.0, 15.0, 15.0, 30.0, 1, 1)), G20, SIM)
    assert step.cavity_after.c == p.c and step.cavity_after.h <= 40.0


def test_projection_pins_at_the_wall_and_redistributes():
    limit = HALF_SIDE - W_MIN
    # start pinned at the wall on Z; the truth is larger than allowed on Z, smaller on X/Y
    start = Cuboid(15.0, 15.0, limit)
    truth = Cuboid(12.0, 12.0, limit)
    step = correction_step(start, measured(truth), G20, SIM, CorrectionSettings())
    assert step.cavity_after.az == pytest.approx(limit)
    assert step.cavity_after.is_feasible()


def test_cube_family_scales_s_by_x_and_y():
    step = correction_step(CubeCavity(20.0, 15.0), measured(CubeCavity(18.0, 15.0)), G20, SIM)
    assert step.cavity_after.s < 20.0


def test_missing_jaw_is_an_error():
    obs = measured(Sphere(15.0))[:-1]
    with pytest.raises(ValueError, match="needs both jaws"):
        correction_step(Sphere(15.0), obs, G20, SIM)
