"""The ellipsoid family end to end (issue 7 §2), each part against an independent route:
geometry (exact distance vs. a direct minimisation over the surface), mesh and CSG, the
syntax, stage 2 (fit and BIC on its own model, with the mass), stage 3 (per-axis rule), the
CLI's --families, stage 1's hypotheses, and the FEM (a round ellipsoid vs. the sphere)."""

import json
import math

import numpy as np
import pytest
from scipy.optimize import minimize

from labcore.core.cavities import FAMILIES, PAPER_FAMILIES
from labcore.commands.cli import main
from labcore.stages.correction import InfluenceSimulator, correction_step
from labcore.stages.estimation import (EstimationSettings, Observation, estimate, footprint_points, influence,
                                       make_observations)
from labcore.core.geometry import SIDE, Ellipsoid, Sphere, parse_cavity, solid_mesh
from labcore.core.locations import CENTER_GROUPS, GRIPPERS, LOCATIONS
from sim.baseline import baseline_hypotheses, plan_baseline
from sim.simulator import FemSimulator

G20 = GRIPPERS["G20"]
E = Ellipsoid(20.0, 15.0, 18.0)  # ellipsoid:x=40,y=30,z=36
DENSITY = EstimationSettings().density_g_mm3


def _distance_by_minimisation(e: Ellipsoid, p: np.ndarray) -> float:
    """min over the surface x(θ, φ) = c + a ⊙ (sinθ cosφ, sinθ sinφ, cosθ) of |x − p|, from a
    grid of starts: an independent route to |sdf|."""
    a, c = e.half_lengths, np.asarray(e.center)

    def dist(v):
        t, f = v
        x = c + a * np.array([math.sin(t) * math.cos(f), math.sin(t) * math.sin(f), math.cos(t)])
        return float(np.linalg.norm(x - p))

    starts = [(t, f) for t in np.linspace(0.3, 2.8, 4) for f in np.linspace(0, 2 * math.pi, 6, endpoint=False)]
    return min(minimize(dist, s, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-12}).fun for s in starts)


def test_syntax_is_full_axes():
    assert parse_cavity("ellipsoid:x=40,y=30,z=36") == E
    assert str(E) == "ellipsoid:x=40,y=30,z=36" and E.dimensions_mm() == {"x": 40.0, "y": 30.0, "z": 36.0}
    assert FAMILIES["ellipsoid"] is Ellipsoid and "ellipsoid" not in PAPER_FAMILIES


def test_signed_distance_hand_values():
    pts = np.array([[30.0, 0, 0], [0, 25.0, 0], [0, 0, -20.0], [0, 0, 0], [10.0, 0, 0]])
    np.testing.assert_allclose(E.sdf(pts), [10.0, 10.0, 2.0, -15.0, -10.0], atol=1e-12)
    # a round ellipsoid is the sphere
    rng = np.random.default_rng(3)
    p = rng.uniform(-25, 25, (500, 3))
    np.testing.assert_allclose(Ellipsoid(12.0, 12.0, 12.0, (1.0, -2.0, 0.5)).sdf(p),
                               Sphere(12.0, (1.0, -2.0, 0.5)).sdf(p), atol=1e-10)


@pytest.mark.parametrize("e", [E, Ellipsoid(6.0, 22.0, 11.0, (2.0, -1.0, 0.5))], ids=str)
def test_signed_distance_matches_a_direct_minimisation(e):
    rng = np.random.default_rng(11)
    p = rng.uniform(-25, 25, (16, 3))
    p[:5, 1] = e.center[1]  # on a principal plane (the degenerate case inside)
    d = e.sdf(p)
    direct = np.array([_distance_by_minimisation(e, q) for q in p])
    np.testing.assert_allclose(np.abs(d), direct, rtol=0, atol=1e-6)
    inside = (((p - e.center) / e.half_lengths) ** 2).sum(axis=1) < 1
    assert np.all((d < 0) == inside)


def test_mesh_and_csg():
    m = E.surface_mesh(subdivisions=5)
    assert m.is_watertight
    assert 0 < 1 - m.volume / E.volume() < 1e-3  # inscribed facets
    assert E.volume() == pytest.approx(4 / 3 * math.pi * 20 * 15 * 18)
    solid = solid_mesh(E)
    assert solid.is_watertight and solid.volume == pytest.approx(SIDE**3 - E.surface_mesh().volume, rel=1e-6)
    # every mesh vertex lies on the surface
    assert np.max(np.abs(E.sdf(m.vertices))) < 1e-9


def _observations(truth, psi=3.0, settings=EstimationSettings(), locs=None):
    """Depths the influence model produces for ``truth`` at ``locs`` (the six face centres),
    over a homogeneous baseline of h_flat everywhere (only the ratios matter here)."""
    locs = locs or [loc for g in CENTER_GROUPS for loc in g.locations()]
    base = {loc: G20.h_flat() for loc in locs}
    pts = footprint_points([Observation(loc, 1.0, 1.0) for loc in locs], G20, settings.footprint)
    rho = influence(truth, psi, pts, settings.lambda_b)
    return make_observations({loc: base[loc] * r for loc, r in zip(locs, rho)}, base)


def test_centred_grasps_cannot_tell_an_ellipsoid_from_a_cuboid():
    """Three symmetric centred grasps give three ratios; with ψ free, any box-like family of
    three sizes fits them and the volume exactly, so both reach the noise floor and tie."""
    truth = Ellipsoid(17.0, 12.0, 15.0)
    mass = DENSITY * (SIDE**3 - truth.volume())
    res = estimate(_observations(truth), G20, EstimationSettings(families=("cuboid", "ellipsoid")), mass_g=mass)
    assert res.fits["cuboid"].bic == pytest.approx(res.fits["ellipsoid"].bic, abs=1e-6)


def test_stage2_recovers_an_ellipsoid_from_its_own_model():
    """With off-centre and edge grasps too (all 54 locations), the ellipsoid is told apart
    (walls of 4, 9 and 6 mm: the ratios rise well above the noise floor of the BIC)."""
    truth = Ellipsoid(21.0, 16.0, 19.0)
    mass = DENSITY * (SIDE**3 - truth.volume())
    settings = EstimationSettings(families=(*PAPER_FAMILIES, "ellipsoid"))
    res = estimate(_observations(truth, locs=list(LOCATIONS)), G20, settings, mass_g=mass)
    assert res.best.family == "ellipsoid"
    np.testing.assert_allclose(res.best.cavity.half_lengths, truth.half_lengths, rtol=2e-3)
    bic = res.bic_by_family()
    assert bic["ellipsoid"] < min(v for k, v in bic.items() if k != "ellipsoid") - 5  # clearly chosen
    # the paper's five by default: the ellipsoid is not considered
    assert "ellipsoid" not in estimate(_observations(truth), G20, mass_g=mass).fits


def test_stage3_scales_each_semi_axis_toward_the_truth():
    sim = InfluenceSimulator()
    truth, start = Ellipsoid(16.0, 10.0, 14.0), Ellipsoid(19.0, 13.0, 15.0)
    step = correction_step(start, _observations(truth), G20, sim)
    after = step.cavity_after
    assert isinstance(after, Ellipsoid) and after.center == start.center
    for k, axis in enumerate("XYZ"):
        assert step.scales[axis] < 1  # too large a cavity is too soft on every axis
        assert after.half_lengths[k] == pytest.approx(start.half_lengths[k] * step.scales[axis])
        assert abs(after.half_lengths[k] - truth.half_lengths[k]) < abs(start.half_lengths[k] - truth.half_lengths[k])


def test_cli_families_setting(tmp_path, capsys):
    out = tmp_path / "e.json"
    assert main(["estimate", "--families", "none,sphere,cuboid,ellipsoid", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert all(set(r["bic_by_family"]) == {"none", "sphere", "cuboid", "ellipsoid"} for r in results)
    assert json.loads(out.read_text())["settings"]["families"] == ["none", "sphere", "cuboid", "ellipsoid"]
    assert main(["estimate", "--families", "none,blob"]) == 2
    assert "--families: unknown family 'blob'" in " ".join(capsys.readouterr().err.split())


def test_stage1_hypotheses_include_the_six_axis_assignments():
    hyps = baseline_hypotheses((*PAPER_FAMILIES, "ellipsoid"))
    ell = [h for h in hyps if h.family == "ellipsoid"]
    assert len(ell) == 6 and len({tuple(h.cavity.half_lengths) for h in ell}) == 6
    assert len(baseline_hypotheses()) == 12  # the paper's table
    # the symmetry plan solves one assignment and maps the other five onto it
    plan = plan_baseline(ell)
    assert plan.n_unique == len(plan_baseline(ell[:1]).solves)
    with pytest.raises(ValueError, match="no stage-1 hypotheses for 'blob'"):
        baseline_hypotheses(("none", "blob"))


def test_fem_round_ellipsoid_equals_the_sphere(grasp_cache, coarse_mesh):
    """Meshed by another route (a dilated OCC sphere), a round ellipsoid gives the sphere's
    jaw force within the discretisation error; a longer one is softer along its long axis."""
    sim = FemSimulator(coarse_mesh, cache=grasp_cache)
    f_sphere = sim.force_at_squeeze(Sphere(15.0), G20, "X:center", 2.6)
    f_round = sim.force_at_squeeze(Ellipsoid(15.0, 15.0, 15.0), G20, "X:center", 2.6)
    assert f_round == pytest.approx(f_sphere, rel=0.01)
    f_long_x = sim.force_at_squeeze(Ellipsoid(20.0, 15.0, 15.0), G20, "X:center", 2.6)
    assert f_long_x < f_round  # thinner walls under the X jaws
