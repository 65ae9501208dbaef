"""Many samples fitted as one batch give each sample the fit it gets alone (issue 21): the
influence model's ``estimate_many`` and the physics model's ``estimate_physics_many`` share
one solver loop between samples, whose rows must stay independent problems. Compared exactly
(==, not approx): a batch that changed the last digit of a fit would change pinned outputs."""

import numpy as np

from labcore.core.data import depths_by_location, depths_by_sample, load_measurements, load_samples, median_depths
from labcore.stages.estimation import (EstimationSettings, Observation, analytic_baseline, estimate, estimate_many,
                                       make_observations)
from labcore.core.locations import GRIPPERS, LOCATIONS
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics, estimate_physics_many
from labcore.models.physics_session import builtin_calibration
from labcore.stages.surrogate import builtin_table

G20 = GRIPPERS["G20"]


def _example_observations():
    """sample -> the example's six centred observations (depth over h_flat)."""
    medians = median_depths(load_measurements())
    out = {}
    for (sample, gripper), depths in depths_by_sample(medians).items():
        out[sample] = make_observations(depths, analytic_baseline(depths, GRIPPERS[gripper]))
    return out


def _scaled(obs, k):
    """The same jaws, every depth times k (another sample of the batch)."""
    return [Observation(o.location, o.depth_mm * k, o.baseline_mm) for o in obs]


def _influence_summary(res):
    fits = list(res.fits.values()) + list(res.pyramid_fits.values())
    return ([(f.family, str(f.cavity), f.psi, f.bic, f.rss, f.energy, tuple(f.energy_history), f.success,
              tuple(f.huber_weights.items()), tuple(f.predicted.items())) for f in fits],
            res.orientation_tie, res.best.family)


def test_depths_by_sample_matches_the_filter_per_sample():
    medians = median_depths(load_measurements())
    got = depths_by_sample(medians)
    assert list(got) == list(dict.fromkeys(zip(medians["sample"], medians["gripper"])))
    for (sample, gripper), depths in got.items():
        assert depths == depths_by_location(medians, sample, gripper)


def test_influence_samples_fitted_together_are_fitted_as_alone():
    obs = _example_observations()
    masses = {name: info.mass_g for name, info in load_samples().items()}
    cases = []
    for name, o in obs.items():
        cases.append((o, G20, None, masses[name]))  # with the mass residual
        cases.append((_scaled(o, 1.07), G20, None, None))  # without: another group of the batch
    cases.append((obs["M_cube"][:4], G20, None, None))  # other jaws: a group of its own
    cases.append((obs["M_sphere"], G20, EstimationSettings(footprint=1), None))  # other settings
    h = G20.h_flat()
    rng = np.random.default_rng(3)
    cases += [([Observation(loc, h * (1 + 0.3 * rng.random()), h) for loc in LOCATIONS], G20, None, None)
              for _ in range(2)]  # all 54 locations
    together = estimate_many(cases)
    for case, res in zip(cases, together):
        assert _influence_summary(res) == _influence_summary(estimate(*case))


def _physics_summary(res):
    fits = list(res.fits.values()) + list(res.pyramid_fits.values())
    return ([(f.summary(), f.theta.tolist(), f.robust_cost, tuple(f.predicted_mm.items())) for f in fits],
            res.warnings, res.sphere_limit_mm, res.best.family,
            res.unexplained.summary() if res.unexplained else None)


def test_physics_samples_fitted_together_are_fitted_as_alone():
    table, model = builtin_table("G20"), builtin_calibration().model_for("G20")
    masses = {name: info.mass_g for name, info in load_samples().items()}
    cases = []
    for name, o in _example_observations().items():
        physics_obs = [Observation(x.location, x.depth_mm, G20.h_flat()) for x in o]
        cases.append((physics_obs, G20, table, model, PhysicsSettings(), None, None))
        cases.append((_scaled(physics_obs, 0.96), G20, table, model, PhysicsSettings(use_mass=True), None,
                      masses[name]))
        # stiffer than the solid cube: unexplained, its reachable bounds shared with the others'
        cases.append((_scaled(physics_obs, 0.3), G20, table, model, PhysicsSettings(), None, None))
    together = estimate_physics_many(cases)
    assert sum(res.unexplained is not None for res in together) >= 3  # M_full, M_sphere, M_pyramid at 0.3x
    for case, res in zip(cases, together):
        assert _physics_summary(res) == _physics_summary(estimate_physics(*case))
