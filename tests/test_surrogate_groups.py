"""The surrogate beyond the centred grasps (issue 20 item 3): the pyramid read at any group
through the cube's symmetries, and the shipped tables of several location kinds read as one."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np
import pytest

from labcore.core.geometry import Pyramid
from labcore.core.locations import GROUPS
from labcore.stages.surrogate import BUILTIN_FILES, SurrogateError, SurrogateTable, builtin_table, pyramid_group
from sim.baseline import cube_symmetries
from tests.surrogate_fakes import fake_table

OFF = ("X:off:+Y", "Z:edge:-X")


def _canonical(p: Pyramid) -> Pyramid:
    """The pyramid as the table holds it: apex toward +Y, its base plane reflected with it."""
    return Pyramid(c=p.sign * p.c, b1=p.b1, b2=p.b2, h=p.h, axis=1, sign=1)


@pytest.mark.parametrize("axis,sign", list(itertools.product(range(3), (1, -1))))
def test_the_pyramid_group_is_a_symmetry_of_the_cube(axis, sign):
    """For every orientation and every one of the 27 groups, some rotation or mirror of the
    cube carries the pyramid onto the table's and the grasp onto the group (and jaw order)
    that ``pyramid_group`` names: the table's depths are that grasp's."""
    p = Pyramid(c=-4.0, b1=14.0, b2=14.0, h=12.0, axis=axis, sign=sign)
    target = _canonical(p).shape_key(9)
    for g in GROUPS:
        name, jaw_sign = pyramid_group(axis, sign, g.name)
        images = {(t.group(g)[0].name, t.group(g)[1]) for t in cube_symmetries()
                  if t.cavity(p).shape_key(9) == target}
        assert (name, jaw_sign < 0) in images, (g.name, name, jaw_sign, images)


def test_centred_grasps_map_as_before():
    """Along the axis: the table's Y:center (jaws swapped for an apex toward −); across: X:center."""
    assert pyramid_group(2, -1, "Z:center") == ("Y:center", -1)
    assert pyramid_group(2, 1, "X:center") == ("X:center", 1)
    assert pyramid_group(0, 1, "Y:center") == ("X:center", 1)


def test_a_union_reads_each_group_from_its_part_with_its_error():
    centre = fake_table(validation={"families": {"sphere": {"rms_pct": 0.5}, "cuboid": {"rms_pct": 0.8}}})
    off = fake_table(groups=OFF, families=("sphere", "cuboid"),
                     validation={"families": {"sphere": {"rms_pct": 1.5}}})
    both = SurrogateTable.union([centre, off])
    assert both.groups == ["X:center", "Y:center", "Z:center", *OFF]
    assert both.supports("sphere", "X:off:+Y") and both.supports("none", "Z:edge:-X")
    assert not both.supports("pyramid", "X:off:+Y") and both.supports("pyramid", "X:center")
    ev_union, ev_part = both.evaluator("sphere", "X:off:+Y", 0.3, 7.5), off.evaluator("sphere", "X:off:+Y", 0.3, 7.5)
    theta = np.array([[12.0], [19.0]])
    np.testing.assert_array_equal(ev_union(theta)[0], ev_part(theta)[0])
    assert both.model_error("sphere", ["X:center"]) == pytest.approx(0.005)
    assert both.model_error("sphere", ["X:center", "X:off:+Y"]) == pytest.approx(0.015)
    assert both.model_error("sphere") == pytest.approx(0.015)
    assert both.model_error("cuboid", ["X:off:+Y"]) is None  # the off part measured no box error
    assert both.model_error("cuboid", ["Y:center"]) == pytest.approx(0.008)
    assert both.provenance()["source"] == "fake + fake" and len(both.parts) == 2


def test_a_union_takes_other_inner_levels_but_not_another_range():
    centre = fake_table()
    off = fake_table(groups=OFF, levels={"sphere": ((0.0, 8.0, 11.0, 14.0, 18.0, 21.0, 23.5),)})
    both = SurrogateTable.union([centre, off])  # each group is read on its own table's levels
    assert both.evaluator("sphere", "X:off:+Y", 0.3, 7.5) is off.evaluator("sphere", "X:off:+Y", 0.3, 7.5)
    assert both.multi_evaluator("sphere", [("X:center", 7.5), ("X:off:+Y", 7.5)], 0.3).k == 2
    with pytest.raises(SurrogateError, match="range"):
        SurrogateTable.union([centre, fake_table(groups=OFF, levels={"sphere": ((0.0, 8.0, 14.0, 18.0, 22.0),)})])


def test_a_union_of_different_ladders_is_refused():
    with pytest.raises(SurrogateError, match="force ladder"):
        SurrogateTable.union([fake_table(), fake_table(groups=OFF, ladder=(2.0, 3.0, 4.5, 7.0))])


def test_the_builtin_table_reads_only_the_kinds_asked_for():
    centred = builtin_table("G20", ["X:center", "Y:center"])
    assert set(centred.groups) == {"X:center", "Y:center", "Z:center"}
    assert len(centred.parts) == 1
    assert centred.parts[0]["source"].endswith(BUILTIN_FILES["center"].format(gripper="G20"))


def test_an_interrupted_build_keeps_the_groups_it_finished(monkeypatch):
    """Ctrl-C during the FEM: the table holds the groups whose grasps are all solved (here the
    grasp cache holds X:center's), names the rest, and leaves the grasps to the cache."""
    import sim.surrogate_build as sb
    from sim.batch import BatchResult, TaskOutcome
    from tests.surrogate_fakes import SOLID_MM_PER_N

    def interrupted(*_a, **_kw):
        raise KeyboardInterrupt

    def cached(tasks, _cache):
        outs = []
        for t in tasks:
            recs = [SimpleNamespace(force_n=v, depth_plus_mm=SOLID_MM_PER_N * v, depth_minus_mm=SOLID_MM_PER_N * v,
                                    squeeze_mm=0.0, extrapolated=False) for _k, v in t.loads]
            done = t.group == "X:center"
            outs.append(TaskOutcome(t, recs if done else [None] * len(recs), None if done else "not cached",
                                    cached=done))
        return BatchResult(outs, 0.0, 0, 0, "cache only")

    monkeypatch.setattr(sb, "run_batch", interrupted)
    monkeypatch.setattr(sb, "_from_cache", cached)
    table = sb.build_table("G20", ["X:center", "X:off:+Y"], families=("sphere",))
    assert table["groups"] == ["X:center"] and list(table["families"]["sphere"]["groups"]) == ["X:center"]
    assert table["build"]["interrupted"] and table["build"]["groups_left"] == ["X:off:+Y"]
    assert table["build"]["failed"] == []
    monkeypatch.setattr(sb, "_from_cache", lambda tasks, c: cached([t for t in tasks if t.group != "X:center"], c))
    with pytest.raises(KeyboardInterrupt):  # nothing finished: nothing to keep
        sb.build_table("G20", ["X:off:+Y"], families=("sphere",))
