"""The surrogate's interpolation choices, its leave-one-level-out error, the validation block
of the shipped table and the grid extension (issue 11, item 3), without FEM."""

from __future__ import annotations

import copy
import itertools
import json

import numpy as np
import pytest

import sim.surrogate_build as sb
from labcore.commands.surrogate import parse_levels
from labcore.core.errors import InputError
from labcore.core.geometry import Cuboid, Sphere
from labcore.stages.surrogate import (BUILTIN_FILES, SurrogateError, SurrogateTable, leave_one_level_out, shipped_table,
                                      summarize_validation)
from sim.cache import engine_digest
from tests.surrogate_fakes import (
    GROUPS,
    LADDER,
    SOLID_MM_PER_N,
    fake_depths,
    fake_fem,
    fake_table,
)

CUBIC = {"kind": "cubic", "values": "linear"}


def smooth_sphere_table(levels, interpolation=None, bump_node=None) -> SurrogateTable:
    """A sphere grid filled from a smooth depth law (solid depth × (1 + 3 (r/25)³/(1 − r/25)^0.5))."""
    data = copy.deepcopy(fake_table(families=("sphere",)).data)
    fam = data["families"]["sphere"]
    r = np.asarray(levels, float)
    factor = 1.0 + 3.0 * (r / 25.0) ** 3 / np.sqrt(1.0 - r / 25.0)
    if bump_node is not None:
        factor[bump_node] *= 1.10
    vals = SOLID_MM_PER_N * factor[:, None] * np.asarray(LADDER)[None, :]
    fam["levels"] = [list(r)]
    fam["groups"] = {g: {"plus": vals.tolist(), "minus": vals.tolist(),
                         "extrapolated": np.zeros(vals.shape, bool).tolist()} for g in GROUPS}
    if interpolation:
        fam["interpolation"] = interpolation
    return SurrogateTable(data, "smooth")


def test_cubic_interpolation_reproduces_the_nodes():
    data = copy.deepcopy(fake_table().data)
    data["families"]["sphere"]["interpolation"] = CUBIC
    data["families"]["cuboid"]["interpolation"] = CUBIC
    t = SurrogateTable(data, "fake")
    for cav, fam, vals in [(Sphere(14.0), "sphere", [14.0]), (Cuboid(17.0, 10.0, 21.0), "cuboid", [17, 10, 21])]:
        for g in GROUPS:
            fp, fm = fake_depths(fam, vals, g)
            dp, dm, fl = t.depths(cav, g, 3.0, 0.25)
            assert dp == pytest.approx(SOLID_MM_PER_N * 3.0 * fp, rel=3e-3)
            assert dm == pytest.approx(SOLID_MM_PER_N * 3.0 * fm, rel=3e-3)
            assert not fl


ALONG_ACROSS = {"kind": "pchip", "values": "log", "along": "grid", "across": "size"}
OTHER_INTERPOLANTS = {
    "sphere": [CUBIC, {"kind": "rbf", "values": "log"}, {"kind": "pchip", "values": "excess_cbrt"}],
    "cuboid": [ALONG_ACROSS, {"kind": "pchip", "values": "linear", "axes": ["size"] * 3},
               {"kind": "rbf", "values": "log", "kernel": "cubic", "degree": 1, "scale": [1.0, 2.0, 1.0]}],
    "pyramid": [{"kind": "pchip", "values": "log", "axes": ["grid", "wall_below", "wall_above"]},
                {"kind": "rbf", "values": "log", "axes": ["size", "wall_below", "grid"]}],
}


@pytest.mark.parametrize("family,how", [(f, h) for f, hs in OTHER_INTERPOLANTS.items() for h in hs])
def test_every_interpolant_reproduces_the_nodes(family, how):
    """Whatever the coordinates, values and kind, the table reads its own nodes (up to the
    fine grid's multilinear read between its points)."""
    data = copy.deepcopy(fake_table().data)
    data["families"][family]["interpolation"] = how
    t = SurrogateTable(data, "fake")
    fam = data["families"][family]
    node = {"sphere": (2,), "cuboid": (2, 1, 2), "pyramid": (1, 1, 2)}[family]
    theta = np.array([[fam["levels"][k][i] for k, i in enumerate(node)]])
    for g in GROUPS:
        dp, dm, _ = t.evaluator(family, g, 0.25, 3.0)(theta)
        stored = [np.array(fam["groups"][g][key])[node][1] for key in ("plus", "minus")]  # the 3 N rung
        assert [dp[0], dm[0]] == pytest.approx(stored, rel=1e-2)


def test_the_along_across_coordinates_keep_a_cube_cavity_alike_on_every_axis():
    data = copy.deepcopy(fake_table().data)
    data["families"]["cuboid"]["interpolation"] = ALONG_ACROSS
    t = SurrogateTable(data, "fake")
    reads = [t.depths(Cuboid(13.0, 13.0, 13.0), g, 4.0, 0.3) for g in GROUPS]
    assert [r[0] for r in reads] == pytest.approx([reads[0][0]] * 3, rel=1e-12)
    # along the grasp the wall's u, across it the half-length: the X jaw of a box with a thin
    # X wall reads the Y/Z spans in mm, so swapping Y and Z changes nothing on X
    a, b = (t.depths(Cuboid(20.0, y, z), "X:center", 4.0, 0.3)[0] for y, z in ((6.0, 15.0), (15.0, 6.0)))
    assert a == pytest.approx(b, rel=1e-12)


def test_along_across_needs_a_grid_of_three_half_lengths():
    data = copy.deepcopy(fake_table().data)
    data["families"]["sphere"]["interpolation"] = ALONG_ACROSS
    with pytest.raises(SurrogateError, match="three half-lengths"):
        SurrogateTable(data, "fake").depths(Sphere(10.0), "X:center", 3.0, 0.25)


def test_an_unknown_interpolation_is_refused():
    data = copy.deepcopy(fake_table().data)
    for how in ({"kind": "quintic"}, {"kind": "pchip", "values": "sqrt"}, {"kind": "pchip", "axes": ["wall"]},
                {"kind": "pchip", "axes": ["grid", "grid"]}):
        data["families"]["sphere"]["interpolation"] = how
        with pytest.raises(SurrogateError, match="unknown interpolation"):
            SurrogateTable(data, "fake").depths(Sphere(10.0), "X:center", 3.0, 0.25)


def test_leave_one_level_out_of_a_smooth_law_is_small_and_sees_a_bad_node():
    levels = [0.0, 6.0, 10.0, 14.0, 17.0, 19.0, 21.0]
    cubic = 100 * np.abs(leave_one_level_out(smooth_sphere_table(levels, CUBIC), "sphere"))
    assert cubic.size == 5 * len(GROUPS) * 2 * len(LADDER)  # 5 interior levels, every group, jaw, rung
    assert np.sqrt(np.mean(cubic ** 2)) < 1.0 and cubic.max() < 2.5
    bad = 100 * np.abs(leave_one_level_out(smooth_sphere_table(levels, CUBIC, bump_node=3), "sphere"))
    assert bad.max() > 5.0  # a node 10 % off its neighbours' law is seen


@pytest.mark.parametrize("gripper,kind", list(itertools.product(["G20", "G25"], BUILTIN_FILES)))
def test_shipped_table_carries_a_validation_block_of_its_own_grid(gripper, kind):
    t = shipped_table(gripper, kind)
    if t is None:
        pytest.skip(f"no {kind} table ships for {gripper}")
    v = t.data["validation"]
    # measured by the table's engine, or by one that a passed engine check ties to it (a
    # re-stamp after an engine change that reproduced the table: same numbers)
    assert v["engine"] in sb.equivalent_engines(t.data)
    assert set(v["grid"]) == set(t.families)
    for fam, d in t.families.items():  # measured on this grid, with this interpolation
        assert v["grid"][fam]["levels"] == d["levels"]
        assert v["grid"][fam]["interpolation"] == d.get("interpolation", {"kind": "pchip", "values": "log"})
    # the cube is read from the box grid; a table whose cube rows were all flagged (extrapolated)
    # states the box's error for it (model_error falls back to the grid's family)
    assert {"sphere", "cuboid", "pyramid"} | ({"cube"} if kind == "center" else set()) <= set(v["families"])
    assert sum(f["points"] for f in v["families"].values()) == v["points"] >= (12 if kind == "center" else 10)
    if kind == "center":  # the set drawn off this grid after every choice (the others: one set, none of it seen)
        assert v["fresh"]["points"] >= 6 and v["fresh"]["max_pct"] <= v["max_pct"]
    else:
        assert v["groups_per_cavity"] >= 4
    for fam, f in v["families"].items():
        assert 0 < f["rms_pct"] <= f["max_pct"] <= v["max_pct"]
        assert t.model_error(fam) == pytest.approx(f["rms_pct"] / 100)
        jaws = v["jaws"][fam]
        assert sum(j["jaw_rungs"] for j in jaws.values()) == f["jaw_rungs"]
        assert max(j["max_pct"] for j in jaws.values()) == pytest.approx(f["max_pct"])
    assert t.model_error("ellipsoid") is None


def test_random_validation_cavities_are_seeded_and_off_the_grid():
    a = sb.random_offgrid_cavities(sb.LEVELS_MM, 4, seed=3)
    assert a == sb.random_offgrid_cavities(sb.LEVELS_MM, 4, seed=3) and len(a) == 12
    for name, cav in a.items():
        fam, vals = name.split(" ")
        coords = [float(x) for x in vals.split("/")]
        for x, lv in zip(coords, sb.LEVELS_MM[fam]):
            assert min(abs(x - np.asarray(lv))) >= sb.OFF_GRID_MM - 1e-9
        assert cav.family == fam


def test_equivalent_engines_follow_only_the_checks_that_passed():
    now = engine_digest()
    table = {"engine": now, "engine_checks": [
        {"from_engine": "b", "to_engine": now, "max_rel_error": 0.0, "tolerance": 0.005},
        {"from_engine": "a", "to_engine": "b", "max_rel_error": 0.001, "tolerance": 0.005},
        {"from_engine": "z", "to_engine": now, "max_rel_error": 0.02, "tolerance": 0.005}]}
    assert sb.equivalent_engines(table) == [now, "b", "a"]
    assert sb.equivalent_engines({**table, "engine": "other"}) == [now]


def test_extend_table_keeps_stored_nodes_and_solves_only_the_new_ones(monkeypatch):
    data = copy.deepcopy(fake_table(families=("sphere",)).data)
    data.update(engine=engine_digest(), mesh={}, validation={"stale": True})
    data["families"]["sphere"]["params"] = ["r"]
    solved = fake_fem(monkeypatch)
    out = sb.extend_table(data, "sphere", {"r": [11.0, 16.0]})
    assert solved == [Sphere(11.0), Sphere(16.0)]  # one centred grasp per new sphere (symmetry)
    fam = out["families"]["sphere"]
    assert fam["levels"] == [[0.0, 8.0, 11.0, 14.0, 16.0, 18.0, 21.0, 23.5]]
    old = data["families"]["sphere"]["groups"]["Y:center"]["plus"]
    new = fam["groups"]["Y:center"]["plus"]
    assert new[0] == old[0] and new[3] == old[2] and new[7] == old[5]  # stored nodes kept as they were
    assert new[2][1] == pytest.approx(SOLID_MM_PER_N * LADDER[1] * fake_depths("sphere", [11.0], "Y:center")[0])
    assert "validation" not in out and out["build"]["extensions"][-1]["unique_grasps"] == 2
    with pytest.raises(ValueError, match="no parameter"):
        sb.extend_table(data, "sphere", {"b": [3.0]})
    with pytest.raises(ValueError, match="re-stamp"):
        sb.extend_table({**data, "engine": "old"}, "sphere", {"r": [11.0]})


def test_parse_levels_names_a_bad_part():
    assert parse_levels("ax=5;ay=5,7") == {"ax": [5.0], "ay": [5.0, 7.0]}
    for bad in ("ax", "ax=", "ax=five"):
        with pytest.raises(InputError, match="PARAM=MM"):
            parse_levels(bad)


def test_validation_summary_is_consistent():
    rows = [{"cavity": "a", "rel": 0.01, "jaw_label": "all"}, {"cavity": "a", "rel": -0.03, "jaw_label": "all"},
            {"cavity": "b", "rel": 0.02, "jaw_label": "X±"}]
    v = summarize_validation(rows, {"a": "sphere", "b": "cuboid"})
    assert v["jaws"]["cuboid"]["X±"]["max_pct"] == pytest.approx(2.0)
    assert v["points"] == 2 and v["max_pct"] == pytest.approx(3.0)
    assert v["rms_pct"] == pytest.approx(100 * np.sqrt((0.01 ** 2 + 0.03 ** 2 + 0.02 ** 2) / 3))
    assert v["families"]["sphere"]["jaw_rungs"] == 2 and json.dumps(v)
    with pytest.raises(ValueError):
        summarize_validation([], {})


def test_a_grasp_cached_under_an_equivalent_engine_is_read_not_solved(tmp_path):
    import dataclasses

    from sim.cache import GraspCache, GraspRecord
    from sim.response import curve_task

    cache = GraspCache(tmp_path)
    task = curve_task(Sphere(12.0), "G20", "X:center", ladder=(2.0, 3.0))
    for j in task.jobs():  # stored as an older engine would have stored them
        old = sb._DigestJob(**{f.name: getattr(j, f.name) for f in dataclasses.fields(j)}, engine="old-digest")
        cache.put(old, GraspRecord(force_n=j.value, depth_plus_mm=0.1 * j.value, depth_minus_mm=0.1 * j.value,
                                   squeeze_mm=0.2 * j.value, axis=0, gripper=j.gripper, group=j.group,
                                   cavity=str(j.cavity), model="octant", elements=10, nodes=20, newton_iterations=3))
    assert sb.read_equivalent(task, [engine_digest()], cache) is None  # not under the installed digest
    out = sb.read_equivalent(task, [engine_digest(), "old-digest"], cache)
    assert out is not None and out.cached and [r.depth_plus_mm for r in out.records] == pytest.approx([0.2, 0.3])
