"""The next grasp (issue 20 item 4): location groups ranked by the expected information gain
of one more grasp (``labcore.stages.next_grasp``, ``python -m labcore next``)."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from labcore.stages import next_grasp
from labcore.commands.cli import main
from labcore.core.geometry import Sphere
from labcore.core.locations import GRIPPERS
from labcore.stages.physics_estimation import PhysicsSettings, estimate_physics
from labcore.stages.surrogate import SurrogateTable, builtin_table
from labcore.core.surrogate_file import HASH_KEY, stamp
from tests.surrogate_fakes import LADDER, SOLID_MM_PER_N, fake_table
from tests.test_physics import MODEL, _observations

OFF = "X:off:+Y"
BOX_FAMILIES = ("none", "sphere", "cube", "cuboid")


def _table_with_an_off_centre_group() -> SurrogateTable:
    """The fake table (spheres and boxes) with one more group, X:off:+Y: a box's flat wall
    reads there as at X:center, a sphere's wall curves away from the shifted jaw, so it reads
    half the softening. At the centred groups a sphere r = 20 and a cube 40 read alike."""
    data = copy.deepcopy(fake_table(families=("sphere", "cuboid")).data)
    data.pop(HASH_KEY, None)
    solid = SOLID_MM_PER_N * np.asarray(LADDER)  # the solid cube's depth at each rung
    for fam, entry in data["families"].items():
        centre = entry["groups"]["X:center"]
        off = {"extrapolated": centre["extrapolated"]}
        for key in ("plus", "minus"):
            d = np.asarray(centre[key], float)
            off[key] = (0.5 * (d + solid) if fam == "sphere" else d).tolist()
        entry["groups"][OFF] = off
    data["groups"].append(OFF)
    return SurrogateTable(stamp(data), "fake+off")


@pytest.fixture(scope="module")
def sphere_or_cube():
    """Stage 2 on noise-free centred readings of a sphere r = 20, which the centred grasps
    cannot tell from a cube 40 (both families probable), and the table with X:off:+Y."""
    table = _table_with_an_off_centre_group()
    settings = PhysicsSettings(families=BOX_FAMILIES)
    res = estimate_physics(_observations(table, Sphere(20.0)), GRIPPERS["G20"], table, MODEL, settings)
    return res, table, settings


def test_a_group_that_separates_the_families_ranks_first(sphere_or_cube):
    res, table, settings = sphere_or_cube
    probs = res.probabilities()
    assert probs["sphere"] < 0.9 and probs["cube"] > 0.1  # the centred grasps leave the family open
    ng = next_grasp.rank_next_grasp(res, table, GRIPPERS["G20"], settings, draws=300, seed=0)
    by_group = {r.group: r for r in ng.ranking}
    assert set(by_group) == {"X:center", "Y:center", "Z:center", OFF}
    assert ng.ranking[0].group == OFF and not any(r.tied for r in ng.ranking)
    centred = max(by_group[g].gain_family for g in ("X:center", "Y:center", "Z:center"))
    assert by_group[OFF].gain_family > 0.5  # bits: most of the family's entropy
    assert by_group[OFF].gain_family > 5 * centred + 4 * by_group[OFF].gain_se
    assert not ng.settled and "not settled" in ng.stop
    again = next_grasp.rank_next_grasp(res, table, GRIPPERS["G20"], settings, draws=300, seed=0)
    assert [r.to_dict() for r in again.ranking] == [r.to_dict() for r in ng.ranking]  # deterministic per seed


def test_the_mutual_information_is_zero_for_one_hypothesis_and_one_bit_for_two():
    rng = np.random.default_rng(1)
    n = 400
    z = rng.standard_normal((n, 2))
    one = np.tile([2.0, 2.1], (n, 1))
    sd = np.full((n, 2), 0.05)
    info = next_grasp.mutual_information(one, sd, np.array(["sphere"] * n), z)
    assert info.family == pytest.approx(0.0, abs=1e-12) and info.total == pytest.approx(0.0, abs=1e-12)
    # two hypotheses 40 σ apart, half the particles each: the grasp tells them apart, 1 bit
    two = one.copy()
    two[n // 2:] += 2.0
    labels = np.array(["sphere"] * (n // 2) + ["cube"] * (n // 2))
    info = next_grasp.mutual_information(two, sd, labels, z)
    assert info.family / math.log(2) == pytest.approx(1.0, abs=1e-6)
    assert info.total == pytest.approx(info.family, abs=1e-6)


def test_a_posterior_of_one_hypothesis_gains_nothing(sphere_or_cube):
    """The whole ranking, on a result whose posterior is one sphere of zero std."""
    res, table, settings = sphere_or_cube
    one = copy.deepcopy(res)
    for fam, fit in one.fits.items():
        fit.probability = 1.0 if fam == "sphere" else 0.0
    one.fits["sphere"].std = {"r": 0.0}
    ng = next_grasp.rank_next_grasp(one, table, GRIPPERS["G20"], settings, draws=200, seed=3)
    assert all(r.gain == pytest.approx(0.0, abs=1e-9) for r in ng.ranking)


def test_next_json_on_the_built_in_example(capsys):
    assert main(["next", "--json", "--draws", "200"]) == 0
    records = json.loads(capsys.readouterr().out)
    assert [r["sample"] for r in records] == ["M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid"]
    shipped = set(builtin_table("G20").groups)
    for r in records:
        assert isinstance(r["settled"], bool)
        assert {g["group"] for g in r["next"]} == shipped
        for g in r["next"]:
            assert all(math.isfinite(g[k]) and g[k] >= 0 for k in ("gain", "gain_family", "gain_size"))
            assert g["gain"] == pytest.approx(g["gain_family"] + g["gain_size"])
        gains = [g["gain"] for g in r["next"]]
        assert gains == sorted(gains, reverse=True)
    pyramid = records[-1]
    assert pyramid["family"] == "unexplained" and not pyramid["settled"]
    assert any("unexplained" in n for n in pyramid["notes"])


def test_bad_input_exits_2(tmp_path, capsys, centred_tables_only):
    assert main(["next", "no/such/file.csv"]) == 2
    assert "no/such/file.csv" in capsys.readouterr().err
    assert main(["next", "--draws", "0"]) == 2
    assert "--draws must be between 1" in " ".join(capsys.readouterr().err.split())
    edge = tmp_path / "edge.csv"  # a grasp a centred-only G20 table does not cover
    edge.write_text("sample,gripper,location,repetition,depth_mm,force_n\n"
                    "S,G20,+X:edge:+Y,1,2,\nS,G20,-X:edge:+Y,1,2,\n")
    assert main(["next", str(edge)]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "error: next:" in err and "surrogate table" in err and "X:edge:+Y" in err


def test_the_particles_keep_the_fits_correlation():
    """A cube's a and z read through one pair are correlated; drawn independently they would
    fill a square the data rule out (the flaw behind repeated grasps): the particles keep the
    fit's correlation, and each dimension its truncated marginal."""
    t = builtin_table("G20")
    res = estimate_physics(_observations(t, Sphere(18.0)), GRIPPERS["G20"], t, MODEL)
    fit = res.fits["cube"]
    names, A = fit.spec.report()
    assert fit.report_corr.shape == (len(names), len(names))
    assert np.allclose(fit.report_corr, fit.report_corr.T) and np.allclose(np.diag(fit.report_corr), 1.0)
    rng = np.random.default_rng(0)
    strong = copy.copy(fit)
    strong.std = {nm: 0.5 for nm in names}
    strong.report_corr = np.array([[1.0, 0.9], [0.9, 1.0]])
    dims = next_grasp._draw_theta(strong, fit.spec, 4000, rng) @ A.T
    assert np.corrcoef(dims.T)[0, 1] > 0.8
    independent = copy.copy(strong)
    independent.report_corr = None
    dims = next_grasp._draw_theta(independent, fit.spec, 4000, rng) @ A.T
    assert abs(np.corrcoef(dims.T)[0, 1]) < 0.1
    assert np.allclose(dims.mean(axis=0), A @ fit.theta, atol=0.1)
