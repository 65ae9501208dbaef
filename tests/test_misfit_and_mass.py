"""Issue 20, items 1–2: an absolute test of the named family's fit ('unexplained' when no
family explains the readings) and the weighing used by default, as a Gaussian residual, that
rules out 'none' when it puts a void ≥ 5 σ above zero."""

from __future__ import annotations

import json

import numpy as np
import pytest

from labcore.commands.cli import main
from labcore.stages.estimation import EstimationSettings, estimate
from labcore.core.geometry import CubeCavity, NoCavity, Sphere
from labcore.core.locations import GRIPPERS
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics
from labcore.core.robust_fit import gaussian_under_huber, huber_rho
from labcore.stages.unexplained import FitTest
from labcore.core.weighing import NONE_RULED_OUT_Z, rules_out_none, void_z
from tests.surrogate_fakes import fake_table
from tests.test_physics import MODEL, _observations
from tests.test_estimation import synthetic_obs

SOLID_G = 50.0**3 * 1.05e-3  # the solid cube's mass at the reference density


# -- the Gaussian row -------------------------------------------------------------------------
@pytest.mark.parametrize("delta", [0.05, 0.15, 1.0])
def test_a_gaussian_row_under_huber_costs_half_its_square_everywhere(delta):
    g = np.linspace(-10 * delta, 10 * delta, 401)
    m, dm = gaussian_under_huber(g, delta)
    np.testing.assert_allclose(huber_rho(m, delta), 0.5 * g**2, rtol=1e-12, atol=1e-15)
    h = 1e-6 * delta
    num = (gaussian_under_huber(g + h, delta)[0] - gaussian_under_huber(g - h, delta)[0]) / (2 * h)
    np.testing.assert_allclose(dm, num, rtol=1e-5, atol=1e-8)


def test_a_mass_far_off_pulls_the_fit_as_a_gaussian_would():
    """A sphere's depths with a mass 3 σ_V off: a Huber row would cap its pull at δ, the
    Gaussian one pulls in proportion, so the fitted volume moves towards the weighing."""
    t = fake_table()
    obs = _observations(t, Sphere(18.0))
    true_mass = (50.0**3 - Sphere(18.0).volume()) * 1.05e-3
    plain = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, PhysicsSettings(use_mass=False))
    near = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, mass_g=true_mass)
    far = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, mass_g=true_mass - 10.0)  # ~10 cm³ more void
    r = {k: res.fits["sphere"].cavity.r for k, res in (("plain", plain), ("near", near), ("far", far))}
    assert r["near"] == pytest.approx(r["plain"], abs=0.05)
    assert r["far"] > r["plain"] + 0.2, r
    assert near.fits["sphere"].mass_z == pytest.approx(0.0, abs=0.5) and far.fits["sphere"].mass_z < -0.5


# -- the weighing by default, and 'none' ruled out --------------------------------------------
def test_void_z_and_the_rule():
    assert void_z(None, 1.0) is None and void_z(100.0, 0.0) is None
    assert void_z(1000.0, 200.0) == pytest.approx(5.0)
    assert rules_out_none(1000.0, 200.0) and not rules_out_none(999.0, 200.0)
    assert NONE_RULED_OUT_Z == 5.0


def test_physics_uses_the_mass_by_default_and_a_heavy_void_rules_out_none():
    t = fake_table()
    obs = _observations(t, NoCavity())  # solid-cube depths ...
    res = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, mass_g=SOLID_G - 20.0)  # ... but ~19 cm³ missing
    assert PhysicsSettings().use_mass and res.best.n == 7
    assert res.none_ruled_out and res.family != "none" and res.probabilities()["none"] == 0.0
    assert any("the solid cube is ruled out" in w for w in res.warnings)
    solid = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, mass_g=SOLID_G)
    assert not solid.none_ruled_out and solid.family == "none"
    off = estimate_physics(obs, GRIPPERS["G20"], t, MODEL, PhysicsSettings(use_mass=False), mass_g=SOLID_G - 20.0)
    assert not off.none_ruled_out and off.best.n == 6 and off.family == "none"


def test_the_influence_model_rules_out_none_by_the_same_rule():
    obs = synthetic_obs(NoCavity())
    res = estimate(obs, GRIPPERS["G20"], EstimationSettings(), mass_g=SOLID_G - 30.0)
    assert res.none_ruled_out and res.best.family != "none"
    assert estimate(obs, GRIPPERS["G20"], EstimationSettings(), mass_g=SOLID_G).best.family == "none"
    assert not estimate(obs, GRIPPERS["G20"], EstimationSettings(use_mass=False), mass_g=SOLID_G - 30.0).none_ruled_out


# -- the absolute test of fit -----------------------------------------------------------------
def test_fit_test_p_value_and_failing_jaws():
    ok = FitTest(chi2=5.0, dof=6, level=0.01, sigma_rel=0.025, jaws={"+X:center": (0.02, 0.8)})
    assert not ok.fails and 0.5 < ok.p_value < 0.6
    bad = FitTest(chi2=40.0, dof=6, level=0.01, sigma_rel=0.025,
                  jaws={"+X:center": (0.01, 0.4), "+Y:center": (0.15, 6.0), "-Y:center": (-0.03, -1.2)})
    assert bad.fails and bad.z > 3 and bad.failing_jaws() == {"+Y:center": 0.15}
    spread = FitTest(chi2=40.0, dof=6, level=0.01, sigma_rel=0.025, jaws={"+X:center": (0.05, 2.0), "-X:center": (-0.06, -2.4)})
    assert spread.failing_jaws() == {"-X:center": -0.06}  # no jaw alone beyond 2.58 σ: the worst is named


def test_a_family_cavity_passes_the_fit_test_and_a_broken_jaw_fails_it():
    t = fake_table()
    clean = estimate_physics(_observations(t, Sphere(18.0)), GRIPPERS["G20"], t, MODEL)
    assert clean.fit_test is not None and not clean.fit_test.fails and clean.unexplained is None
    obs = _observations(t, Sphere(18.0))
    obs[3] = type(obs[3])(obs[3].location, obs[3].depth_mm * 1.6, obs[3].baseline_mm)  # one jaw 60 % deeper
    broken = estimate_physics(obs, GRIPPERS["G20"], t, MODEL)
    assert broken.family == "unexplained" and broken.unexplained.kind == "misfit"
    assert obs[3].location.name in broken.unexplained.jaws
    assert broken.best.family != "unexplained"  # the closest family stays beside it


def test_the_fit_test_fires_at_about_its_level_on_data_the_model_explains():
    """Noisy readings of family cavities at the stated noise: the test's false-alarm rate is
    bounded by its level (the combined σ also holds the table's error, so it fires less)."""
    t = fake_table()
    rng = np.random.default_rng(3)
    truths = [Sphere(12.0), Sphere(19.0), CubeCavity(16.0, 16.0), NoCavity()]
    ps = [estimate_physics(_observations(t, truths[k % 4], noise=MODEL.rel_sigma, rng=rng), GRIPPERS["G20"], t, MODEL,
                           PhysicsSettings(use_mass=False)).fit_test.p_value for k in range(60)]
    assert np.mean(np.array(ps) < 0.1) <= 0.2
    assert np.mean(np.array(ps) < 0.5) > 0.05  # the p-values are not all 1: the test sees the noise


# -- the built-in example through the CLI ------------------------------------------------------
@pytest.fixture(scope="module")
def example_runs(tmp_path_factory):
    out = {}
    for name, flags in (("mass", []), ("no_mass", ["--no-mass"])):
        path = tmp_path_factory.mktemp(name) / "r.json"
        assert main(["estimate", "--model", "physics", "--out", str(path), *flags]) == 0
        out[name] = {r["sample"]: r for r in json.loads(path.read_text())["results"]}
    return out


@pytest.mark.parametrize("variant", ["mass", "no_mass"])
def test_m_pyramid_reads_unexplained_and_the_reference_cubes_do_not(example_runs, variant):
    recs = example_runs[variant]
    pyr = recs["M_pyramid"]
    assert pyr["family"] == "unexplained" and pyr["closest_family"] not in ("unexplained", None)
    assert pyr["unexplained"]["kind"] == "misfit" and "+Y:center" in pyr["unexplained"]["jaws"]
    assert pyr["fit_test"]["fails"] and pyr["fit_test"]["p"] < 0.01
    for name in ("M_full", "M_sphere", "M_cuboid", "M_cube"):
        assert recs[name]["unexplained"] is None and not recs[name]["fit_test"]["fails"], name
        assert recs[name]["family"] == recs[name]["closest_family"] == name[2:].replace("full", "none"), name


def test_the_example_uses_its_masses_by_default_and_says_so(example_runs, capsys):
    assert all(r["mass_used"] for r in example_runs["mass"].values())
    assert not any(r["mass_used"] for r in example_runs["no_mass"].values())
    assert all(r["none_ruled_out_by_mass"] for n, r in example_runs["mass"].items() if n != "M_full")
    assert main(["estimate", "--model", "physics"]) == 0
    assert "weighed masses used for 5 of 5 sample(s)" in capsys.readouterr().err


def test_without_a_profiled_scale_the_common_error_is_judged_by_its_covariance():
    from labcore.stages.physics_estimation import _common_mode_chi2
    r = np.array([0.06, 0.05, 0.07, 0.04, 0.06, 0.05])
    sigma, ss = 0.025, 0.10
    cov = sigma**2 * np.eye(6) + ss**2 * np.ones((6, 6))
    chi2, dof = _common_mode_chi2(r, sigma, ss)
    assert chi2 == pytest.approx(float(r @ np.linalg.solve(cov, r)), rel=1e-10) and dof == 6
    flat, dof0 = _common_mode_chi2(r, sigma, 0.0)  # no per-sample error stated: the mean is free
    assert flat == pytest.approx(float(np.sum((r - r.mean()) ** 2)) / sigma**2) and dof0 == 5
