"""A synthetic surrogate table for the tests: the layout ``sim.surrogate_build`` writes,
filled from an analytic stand-in (depth ∝ force, softened by thin walls under the jaw), so
the physics stage can be tested without FEM. Not physics: monotone and smooth, that's all."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np

import sim.surrogate_build as sb
from labcore.core.geometry import NoCavity
from labcore.stages.surrogate import TABLE_FORMAT, TABLE_VERSION, SurrogateTable
from labcore.core.surrogate_file import stamp
from sim.batch import BatchResult, TaskOutcome

LADDER = (2.0, 3.0, 4.5, 6.0)
LEVELS = {"sphere": ((0.0, 8.0, 14.0, 18.0, 21.0, 23.5),),
          "cuboid": ((0.0, 10.0, 17.0, 21.0, 23.5),) * 3,
          "pyramid": ((0.0, 12.0, 20.0, 23.5), (-23.5, -10.0, 5.0, 23.5), (-23.5, -10.0, 5.0, 23.5))}
COORDS = {"sphere": ["wall"], "cuboid": ["wall"] * 3, "pyramid": ["wall", "linear", "linear"]}
GROUPS = ("X:center", "Y:center", "Z:center")
SOLID_MM_PER_N = 0.6 / 3.0  # FEM-side depth per jaw per newton at E0


def _soft(wall_mm, cover):
    """Depth factor from the wall under the jaw and how much of the jaw it spans (0..1)."""
    return 1.0 + 2.5 * cover * np.exp(-wall_mm / 6.0)


def fake_depths(family, values, group):
    """(plus, minus) depth factor of a node for a centred grasp along group's axis."""
    a = "XYZ".index(group[0])
    if family == "sphere":
        (r,) = values
        if r <= 0:
            return 1.0, 1.0
        f = _soft(25 - r, min(1.0, r / 20.0) ** 2)
        return f, f
    if family == "cuboid":
        if min(values) <= 0:
            return 1.0, 1.0
        perp = [values[k] for k in range(3) if k != a]
        cover = min(1.0, perp[0] / 10.0) * min(1.0, perp[1] / 10.0)
        f = _soft(25 - values[a], cover)
        return f, f
    b, tb, ta = values
    if b <= 0 or ta <= tb:
        return 1.0, 1.0
    if a == 1:  # along the apex: + jaw over the apex (a point), − jaw over the base
        return _soft(25 - ta, 0.1), _soft(25 + tb, min(1.0, b / 10.0) ** 2)
    width = b * 0.5
    f = _soft(25 - width, 0.5 * min(1.0, (ta - tb) / 20.0))
    return f, f


def fake_table(gripper="G20", families=("sphere", "cuboid", "pyramid"), groups=GROUPS, validation=None,
               ladder=LADDER, levels=None) -> SurrogateTable:
    """The synthetic table at ``groups`` (an off-centre group reads as the centred one of its
    axis), with a ``validation`` block when given."""
    fam_out = {}
    for fam in families:
        lv = {**LEVELS, **(levels or {})}[fam]
        per_group = {}
        for g in groups:
            shape = tuple(len(v) for v in lv) + (len(ladder),)
            plus, minus = np.zeros(shape), np.zeros(shape)
            for idx in itertools.product(*[range(len(v)) for v in lv]):
                fp, fm = fake_depths(fam, [lv[k][i] for k, i in enumerate(idx)], g)
                for j, f in enumerate(ladder):
                    plus[idx + (j,)] = SOLID_MM_PER_N * f * fp
                    minus[idx + (j,)] = SOLID_MM_PER_N * f * fm
            per_group[g] = {"plus": plus.tolist(), "minus": minus.tolist(),
                            "extrapolated": np.zeros(shape, bool).tolist()}
        fam_out[fam] = {"params": [], "levels": [list(v) for v in lv], "coords": COORDS[fam], "groups": per_group}
    data = {"format": TABLE_FORMAT, "version": TABLE_VERSION, "engine": "fake", "gripper": gripper, "e0_mpa": 0.25,
            "ladder_n": list(ladder), "groups": list(groups), "families": fam_out, "build": {}}
    if validation is not None:
        data["validation"] = validation
    # stamped as `surrogate build` writes it, so that a test may write it to a file and pass it
    return SurrogateTable(stamp(data), "fake")


__all__ = ["fake_table", "fake_depths", "NoCavity"]


def fake_fem(monkeypatch, factor: float = 1.0):
    """The FEM of ``sim.surrogate_build`` (check, extend) replaced by the fake table's law (× ``factor``)
    for spheres; returns the list of the cavities it was asked to solve."""
    solved = []

    def fake_batch(tasks, **_kw):
        outs = []
        for t in tasks:
            solved.append(t.cavity)
            f, _ = fake_depths("sphere", [t.cavity.r], t.group)
            recs = [SimpleNamespace(force_n=v, depth_plus_mm=factor * SOLID_MM_PER_N * v * f,
                                    depth_minus_mm=factor * SOLID_MM_PER_N * v * f, squeeze_mm=0.0, extrapolated=False)
                    for _k, v in t.loads]
            outs.append(TaskOutcome(t, recs, None, seconds=1.0))
        return BatchResult(outs, 1.0, len(tasks), 0, "fake")

    monkeypatch.setattr(sb, "run_batch", fake_batch)
    return solved
