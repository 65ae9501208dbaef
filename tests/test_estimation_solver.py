"""The batched robust solver of stage 2 against scipy's least_squares (the paper's solver).

For every family, and for the pyramid every orientation, the batched Levenberg–Marquardt must
reach the robust (Huber) cost that least_squares reaches from the same starts, or a lower one:
on the measured example data (six face centres, with the mass residual) and on synthetic data
at all 54 locations.
"""

import numpy as np
import pytest

from labcore.core.data import depths_by_location, load_measurements, load_samples, median_depths
from labcore.stages.estimation import (EstimationSettings, Observation, _fit_families, _FitProblem, analytic_baseline,
                                       estimate, footprint_points, influence, make_observations, mass_volume)
from labcore.core.geometry import REFERENCE_CUBES, NoCavity
from labcore.core.locations import GRIPPERS, LOCATIONS
from labcore.core.robust_fit import huber_cost

G20 = GRIPPERS["G20"]
FAMILIES = ("sphere", "cube", "cuboid", "pyramid")
RTOL = 1e-6
# a perfect synthetic fit ends at a cost of rounding size (~1e-31): relative terms mean nothing there
ATOL = 1e-20


def _example(name):
    depths = depths_by_location(median_depths(load_measurements()), name, "G20")
    obs = make_observations(depths, analytic_baseline(depths, G20))
    return obs, mass_volume(load_samples()[name].mass_g)


def _synthetic_54(name, settings=EstimationSettings()):
    """The influence model of the reference cavity (ψ = 3) at all 54 locations, as in bench/estimate.py."""
    h = G20.h_flat()
    base = [Observation(loc, h, h) for loc in LOCATIONS]
    rho = influence(REFERENCE_CUBES[name].cavity, 3.0, footprint_points(base, G20, settings.footprint), settings.lambda_b)
    return [Observation(loc, h * r, h) for loc, r in zip(LOCATIONS, rho)], None


def _robust_costs(obs, target_volume, solver):
    """{(family, orientation): (robust cost, fit)} with the given solver."""
    settings = EstimationSettings(solver=solver)
    base = _FitProblem(NoCavity(), obs, G20, settings, target_volume)
    out = {}
    for family, fits in zip(FAMILIES, _fit_families(list(FAMILIES), base, obs, settings)):
        for fit in fits:
            x = np.r_[fit.cavity.params(), fit.psi]
            cost = float(huber_cost(base.for_template(fit.cavity).residuals(x), settings.delta_e))
            out[(family, getattr(fit.cavity, "orientation", ""))] = (cost, fit)
    return out


@pytest.mark.parametrize("data", [_example, _synthetic_54], ids=["example-6", "synthetic-54"])
@pytest.mark.parametrize("name", list(REFERENCE_CUBES))
def test_batched_solver_reaches_scipy_cost_or_lower(name, data):
    obs, target_volume = data(name)
    reference = _robust_costs(obs, target_volume, "scipy")
    batched = _robust_costs(obs, target_volume, "batched")
    assert set(batched) == set(reference) and len(reference) == 3 + 6
    for key, (cost_scipy, _) in reference.items():
        cost, fit = batched[key]
        assert cost <= cost_scipy * (1 + RTOL) + ATOL, (key, cost, cost_scipy)
        assert fit.success, (key, fit.message)
        assert len(fit.energy_history) >= 1 and set(fit.huber_weights) == {o.location.name for o in obs}


def test_solver_setting_selects_scipy_and_rejects_unknown_names():
    obs, target_volume = _example("M_sphere")
    a = estimate(obs, G20, EstimationSettings(solver="scipy", families=("none", "sphere")))
    b = estimate(obs, G20, EstimationSettings(solver="batched", families=("none", "sphere")))
    assert a.best.family == b.best.family
    assert a.fits["sphere"].bic == pytest.approx(b.fits["sphere"].bic, abs=1e-4)
    with pytest.raises(ValueError, match="unknown solver"):
        estimate(obs, G20, EstimationSettings(solver="newton"))
