import math

import numpy as np
import pytest

from labcore.core.data import depths_by_location, load_measurements, load_samples, median_depths
from labcore.stages.estimation import (EstimationSettings, analytic_baseline, estimate, influence, make_observations,
                                       mass_volume)
from labcore.core.geometry import REFERENCE_CUBES, Cuboid, Sphere
from labcore.core.locations import CENTER_GROUPS, GRIPPERS, parse_location

G20 = GRIPPERS["G20"]


def synthetic_obs(cavity, psi=3.0, settings=EstimationSettings()):
    """Depths the influence model itself would produce for ``cavity`` at the six face centres."""
    locs = [loc for g in CENTER_GROUPS for loc in g.locations()]
    base = analytic_baseline(locs, G20)
    from labcore.stages.estimation import footprint_points, Observation

    pts = footprint_points([Observation(l, 1.0, 1.0) for l in locs], G20, settings.footprint)
    rho = influence(cavity, psi, pts, settings.lambda_b)
    return make_observations({l: base[l] * r for l, r in zip(locs, rho)}, base)


def test_influence_model_hand_value():
    pts = np.array([[[25.0, 0, 0]]])
    # d_out = 5 mm, λ_b = 3 mm: ρ̂ = 1 + 2·e^(−5/3)
    assert influence(Sphere(20.0), 2.0, pts, 3.0)[0] == pytest.approx(1 + 2 * math.exp(-5 / 3))


def test_mass_volume():
    assert mass_volume(65.0) == pytest.approx(125000 - 65 / 1.05e-3)


def test_recovers_family_from_its_own_model():
    truth = Cuboid(20.0, 12.0, 20.0)
    res = estimate(synthetic_obs(truth), G20, EstimationSettings(use_mass=False))
    assert res.best.family == "cuboid"
    assert res.best.rss < 1e-6
    ax, ay, az = res.best.cavity.half_lengths
    assert ax == pytest.approx(az, rel=1e-3) and ay < ax  # the short axis is Y


def test_result_reports_weights_history_and_bic():
    res = estimate(synthetic_obs(Sphere(18.0)), G20)
    fit = res.best
    assert set(fit.huber_weights) == {o.location.name for o in res.observations}
    assert all(0 < w <= 1 for w in fit.huber_weights.values())
    assert len(fit.energy_history) >= 1 and fit.energy_history[-1] <= fit.energy_history[0] + 1e-12
    assert set(res.bic_by_family()) == {"none", "sphere", "cube", "cuboid", "pyramid"}
    assert len(res.pyramid_fits) == 6


def test_outlier_gets_a_huber_weight_below_one():
    obs = synthetic_obs(Sphere(18.0))
    bad = [o if o.location.name != "+Z:center" else type(o)(o.location, o.depth_mm * 3, o.baseline_mm) for o in obs]
    fit = estimate(bad, G20, EstimationSettings(use_mass=False, families=("sphere",))).best
    assert fit.huber_weights["+Z:center"] < 0.5
    assert min(w for k, w in fit.huber_weights.items() if k != "+Z:center") > 0.9


def test_no_baseline_outside_face_centres_is_an_error():
    with pytest.raises(ValueError, match="not a face centre"):
        analytic_baseline([parse_location("+X:edge:+Y")], G20)


def test_sphere_and_cube_tie_on_centre_ratios_without_mass():
    """At the six face centres sphere(r) and cube(s=z=r) predict the same ratios: the
    documented degeneracy that the mass residual resolves."""
    obs = synthetic_obs(Sphere(20.0), settings=EstimationSettings(footprint=1))
    res = estimate(obs, G20, EstimationSettings(footprint=1, use_mass=False, families=("sphere", "cube")))
    assert res.fits["sphere"].rss == pytest.approx(res.fits["cube"].rss, abs=1e-8)


def test_reference_data_selects_the_right_family_for_all_five_cubes():
    df = load_measurements()
    med, samples = median_depths(df), load_samples()
    for name, ref in REFERENCE_CUBES.items():
        depths = depths_by_location(med, name, "G20")
        res = estimate(make_observations(depths, analytic_baseline(depths, G20)), G20, mass_g=samples[name].mass_g)
        assert res.best.family == ref.cavity.family, name
        if name == "M_pyramid":  # ±Y tie: reported with both orientations, not broken by a rule
            assert set(res.orientation_tie) == {"+Y", "-Y"} and res.best.cavity.orientation == res.orientation_tie[0]
            bics = [res.pyramid_fits[o].bic for o in res.orientation_tie]
            assert bics == sorted(bics) and bics[1] - bics[0] <= EstimationSettings.orientation_tie_bic


def test_the_softer_jaw_rule_is_an_option_off_by_default():
    """The rule read off M_pyramid's ratios (base toward the softer jaw) is no longer the
    default; asked for, it still puts the apex toward +Y on M_pyramid."""
    df = load_measurements()
    depths = depths_by_location(median_depths(df), "M_pyramid", "G20")
    obs = make_observations(depths, analytic_baseline(depths, G20))
    assert not EstimationSettings().orientation_rule
    ruled = estimate(obs, G20, EstimationSettings(orientation_rule=True, orientation_tie_bic=0.5), mass_g=111)
    assert ruled.best.cavity.orientation == "+Y" and set(ruled.orientation_tie) == {"+Y", "-Y"}


def test_the_mass_uncertainty_comes_from_the_density_and_the_scale():
    """σ_V = √((δρ·m/ρ)² + (q/√12/ρ)²), by hand for M_cube (65 g) and M_full (130 g); a fixed
    volume_noise still overrides it."""
    from labcore.stages.estimation.problem import volume_sigma
    from labcore.core.weighing import cavity_volume_mm3, volume_sigma_mm3

    rho = 1.05e-3
    assert volume_sigma_mm3(65) == pytest.approx(math.hypot(0.02 * 65 / rho, 1 / math.sqrt(12) / rho))
    assert volume_sigma_mm3(65) / 50**3 == pytest.approx(0.0101, abs=1e-4)
    assert volume_sigma_mm3(130) / 50**3 == pytest.approx(0.0199, abs=1e-4)
    target = cavity_volume_mm3(65)
    assert volume_sigma(target, EstimationSettings()) == pytest.approx(volume_sigma_mm3(65))
    assert volume_sigma(target, EstimationSettings(volume_noise=0.01)) == pytest.approx(0.01 * 50**3)
