import math

import numpy as np
import pytest

from labcore.stages.correction import CorrectionSettings, InfluenceSimulator, correct, correction_step, irls_mean
from labcore.stages.estimation import Observation, analytic_baseline
from labcore.core.geometry import HALF_SIDE, W_MIN, CubeCavity, Cuboid, NoCavity, Pyramid, Sphere
from labcore.core.locations import CENTER_GROUPS, GRIPPERS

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


def test_projection_pins_at_the_wall():
    limit = HALF_SIDE - W_MIN
    # start pinned at the wall on Z; the truth is larger than allowed on Z, smaller on X/Y
    start = Cuboid(15.0, 15.0, limit)
    truth = Cuboid(12.0, 12.0, limit)
    step = correction_step(start, measured(truth), G20, SIM, CorrectionSettings())
    assert step.cavity_after.az == pytest.approx(limit) and "Z" in step.pinned
    assert step.cavity_after.is_feasible()
    assert step.cavity_after.ax < start.ax and step.cavity_after.ay < start.ay


class RatioSimulator:
    """A simulator whose force ratio per squeeze axis is set by hand: F = exp(η_axis)·squeeze
    for the cavity, F = squeeze for the homogeneous cube."""

    def __init__(self, eta_by_axis):
        self.eta = eta_by_axis

    def force_at_squeeze(self, cavity, gripper, group, squeeze_mm):
        return squeeze_mm * (1.0 if isinstance(cavity, NoCavity) else math.exp(self.eta[group.axis]))


def test_a_pinned_axis_whose_signal_collapsed_hands_the_pooled_discrepancy_to_the_free_axes():
    """method.md §6.4: Z is at the wall with η_Z = 0, X and Y say −0.5. The robust pooled mean
    of all six log ratios (IRLS) lies below the mean of the axis means, and the difference,
    3·η_pooled − Σ η_axis, is shared equally by X and Y; Z keeps its η."""
    limit = HALF_SIDE - W_MIN
    start = Cuboid(15.0, 15.0, limit)
    # depths at the baseline, so that the ratios are exactly the simulator's exp(η)
    obs = [Observation(loc, G20.h_flat(), G20.h_flat()) for g in CENTER_GROUPS for loc in g.locations()]
    settings = CorrectionSettings()
    step = correction_step(start, obs, G20, RatioSimulator({0: -0.5, 1: -0.5, 2: 0.0}), settings)
    pooled, _, _ = irls_mean(np.array([-0.5, -0.5, -0.5, -0.5, 0.0, 0.0]), settings.delta_c)
    missing = 3 * pooled - (-0.5 - 0.5 + 0.0)
    assert missing < -0.05  # a real discrepancy to hand over
    assert step.redistributed and step.pinned == ["Z"]
    assert step.eta["Z"] == pytest.approx(0.0, abs=1e-12)
    for axis, attr in (("X", "ax"), ("Y", "ay")):
        assert step.eta[axis] == pytest.approx(-0.5 + missing / 2, rel=1e-9)
        assert getattr(step.cavity_after, attr) == pytest.approx(15.0 * math.exp(-0.5 + missing / 2), rel=1e-9)
    # without the rule (no axis counts as collapsed) the free axes keep their own η
    plain = correction_step(start, obs, G20, RatioSimulator({0: -0.5, 1: -0.5, 2: 0.0}),
                            CorrectionSettings(collapse_eta=0.0))
    assert not plain.redistributed and plain.eta["X"] == pytest.approx(-0.5, rel=1e-9)


def test_cube_family_scales_s_by_x_and_y():
    step = correction_step(CubeCavity(20.0, 15.0), measured(CubeCavity(18.0, 15.0)), G20, SIM)
    assert step.cavity_after.s < 20.0


def test_missing_jaw_is_an_error():
    obs = measured(Sphere(15.0))[:-1]
    with pytest.raises(ValueError, match="needs both jaws"):
        correction_step(Sphere(15.0), obs, G20, SIM)
