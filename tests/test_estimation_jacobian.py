"""The stage-2 fast models and analytic Jacobian against the Cavity classes and finite differences."""

import numpy as np
import pytest

from labcore.stages.estimation import EstimationSettings, Observation, _FitProblem, _templates
from labcore.core.geometry import point_triangle_distance
from labcore.core.locations import GRIPPERS, LOCATIONS

G20 = GRIPPERS["G20"]
RNG = np.random.default_rng(7)


def _observations(n_locations, seed=0):
    """Random ratios around 1 at the first n locations (a footprint grid on every jaw)."""
    rng = np.random.default_rng(seed)
    h = G20.h_flat()
    return [Observation(loc, h * (1 + rng.uniform(-0.2, 0.5)), h) for loc in LOCATIONS[:n_locations]]


def _random_theta(template, rng):
    """A θ inside the fit's bounds, often infeasible so the penalty terms are active too."""
    if template.family == "pyramid":
        return np.array([rng.uniform(-20, 5) * template.sign, rng.uniform(3, 24), rng.uniform(3, 24), rng.uniform(5, 45)])
    return rng.uniform(3, 24.9, len(template.PARAMS))


def _variants():
    return [t for fam in ("sphere", "cube", "cuboid", "pyramid", "ellipsoid") for t in _templates(fam)]


@pytest.mark.parametrize("template", _variants(), ids=lambda t: f"{t.family}{getattr(t, 'orientation', '')}")
def test_model_distances_and_constraints_match_the_cavity_class(template):
    problem = _FitProblem(template, _observations(54), G20, EstimationSettings(), target_volume=60000.0)
    pts = problem.points.reshape(-1, 3)
    for _ in range(20):
        theta = _random_theta(template, RNG)
        cavity = template.with_params(theta)
        d, _ = problem.model.distances(theta)
        np.testing.assert_allclose(d, cavity.distance_outside(pts), rtol=0, atol=1e-12)
        np.testing.assert_allclose(problem.bc_A @ theta + problem.bc_b, cavity.constraints(), rtol=0, atol=1e-12)
        assert problem.model.volume(theta)[0] == pytest.approx(cavity.volume(), rel=1e-14)


@pytest.mark.parametrize("n_locations", [6, 54])
@pytest.mark.parametrize("template", _variants(), ids=lambda t: f"{t.family}{getattr(t, 'orientation', '')}")
def test_analytic_jacobian_matches_central_differences(template, n_locations):
    problem = _FitProblem(template, _observations(n_locations, seed=n_locations), G20, EstimationSettings(),
                       target_volume=60000.0)
    checked = 0
    for _ in range(30):
        x = np.r_[_random_theta(template, RNG), RNG.uniform(0.5, 5.0)]
        jac = problem.jacobian(x)
        step = 1e-6
        fd = np.stack([(problem.residuals(x + step * e) - problem.residuals(x - step * e)) / (2 * step)
                       for e in np.eye(len(x))], axis=1)
        # d_out has kinks (where a point crosses the surface or the nearest triangle or
        # Voronoi region changes, and the penalty at ζ = 0); away from them the two agree.
        if not np.allclose(problem.jacobian(x + step), jac, atol=1e-3):
            continue
        np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6)
        checked += 1
    assert checked >= 10


def test_residuals_match_the_definition_via_the_cavity_class():
    """r = [√ω (ρ − ρ̂), √ω_ij ((ρ_i − ρ_j) − (ρ̂_i − ρ̂_j)), √β max(ζ, 0), volume] with ρ̂ from Cavity.sdf."""
    template = _templates("pyramid")[2]
    problem = _FitProblem(template, _observations(54), G20, EstimationSettings(), target_volume=60000.0)
    s = problem.settings
    x = np.r_[_random_theta(template, RNG), 2.0]
    cavity = problem.cavity(x)
    pred = problem.predict(x)
    i, j = problem.pairs.T
    expected = np.concatenate([
        np.sqrt(s.omega_point) * (problem.rho - pred),
        np.sqrt(problem.omega_pair) * ((problem.rho[i] - problem.rho[j]) - (pred[i] - pred[j])),
        np.sqrt(s.beta) * np.maximum(cavity.constraints(s.w_min), 0.0),
        problem.volume_residual(cavity),
    ])
    np.testing.assert_allclose(problem.residuals(x), expected, rtol=0, atol=1e-12)


def test_triangle_weights_reproduce_the_closest_point():
    pts = RNG.normal(scale=2.0, size=(200, 3))
    tris = RNG.normal(size=(5, 3, 3))
    dist, w = point_triangle_distance(pts, tris, return_weights=True)
    assert np.all(w >= -1e-12) and np.allclose(w.sum(axis=-1), 1.0)
    closest = np.einsum("nmk,mki->nmi", w, tris)
    np.testing.assert_allclose(np.linalg.norm(closest - pts[:, None], axis=-1), dist, atol=1e-12)
    np.testing.assert_array_equal(point_triangle_distance(pts, tris), dist)
