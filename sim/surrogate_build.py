"""Build the surrogate table of the FEM response (read by ``labcore.stages.surrogate``).

For one gripper and a set of location groups, every family's parameters are laid on a grid;
every grid node is one cavity, and every (cavity, group) one response curve (``sim.response``:
the force ladder at E0, cached per rung). The 48 signed axis permutations of the cube
(``sim.baseline.plan_baseline``) map most (cavity, group) pairs onto others already planned:
a cuboid squeezed along X is a permuted cuboid squeezed along Z, a sphere is the same on
every centred axis, a box's two perpendicular half-lengths are interchangeable. Only the
unique grasps are solved; the others are read off them (jaws swapped where a mirror flips
the squeeze axis). A node with a zero half-length is the solid cube.

Grid levels are dense toward the thin-wall end (the depth grows steeply as the wall thins),
and the top level stops short of the feasibility bound (a 1.25 mm wall): between the top
level and the bound the table extrapolates, flagged. Rungs where 7.5 N·E0/E lies beyond the
stable range (a buckling wall) are stored with their extrapolation flag from the force search.

    table = build_table("G20", ["X:center", "Y:center", "Z:center"], workers=2, progress=True)
    write_table(table, "surrogate_G20.json")
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from labcore.core import atomic
from labcore.core.geometry import Cuboid, NoCavity, Pyramid, Sphere
from labcore.core.locations import parse_group
from labcore.core.outputs import finite_json
from labcore.core.surrogate_file import stamp

from .baseline import Hypothesis, plan_baseline
from .batch import BatchResult, TaskOutcome, run_batch
from .cache import CODE_VERSION, GraspJob, as_cache, engine_digest
from .mesh import MeshSettings
from .response import E0_MPA, curve_from_outcome, curve_task

TABLE_FORMAT = "cavitylab-surrogate"
TABLE_VERSION = 1
#: force rungs of the surrogate (N at E0): a subset of ``sim.response.FORCE_LADDER_N``, so
#: they share cache entries with the reference curves. 7.5 N is read at 7.5·E0/E: the rungs
#: span E from 0.31 to 0.94 MPa without extrapolation (the bench's calibrated E is ≈ 0.5).
SURROGATE_LADDER_N = (2.0, 3.0, 4.5, 6.0)
#: half-length levels (mm); 0 is the solid cube. Walls: 25, 20, 15, 8, 6, 4 mm. [choice] The
#: top level stops at a 4 mm wall: walls of 1.5 mm (half-length 23.5) cost several times
#: more per solve (thin-wall meshes, buckling) and did not fit in the build budget of the
#: shipped tables; the band from 4 mm down to the 1.25 mm bound is extrapolated (PCHIP in
#: u = −log wall) and flagged. ``surrogate build`` takes other levels (``levels=``).
#: The levels beyond the first build's (cuboid 5 and 19, pyramid t_base −17 and t_apex 15)
#: were added by ``surrogate extend`` where fresh FEM off the grid showed the largest
#: errors (a thin slab, walls near 5 mm, the pyramid's apex and base jaws; README). The
#: shipped tables have more, added by later ``surrogate extend`` runs (each file's
#: ``levels`` and ``build.extensions`` say which).
LEVELS_MM = {"sphere": ((0.0, 8.0, 14.0, 17.0, 21.0),),
             "cuboid": ((0.0, 5.0, 10.0, 17.0, 19.0, 21.0),) * 3,
             # square-based pyramid, apex toward +Y: base half-side b, then the base's and
             # the apex's y (t_b < t_a; t_a ≤ t_b is the solid cube, h = 0)
             "pyramid": ((0.0, 12.0, 20.0), (-23.5, -17.0, -10.0, 5.0, 23.5), (-23.5, -10.0, 5.0, 15.0, 23.5))}
PARAMS = {"sphere": ("r",), "cuboid": ("ax", "ay", "az"), "pyramid": ("b", "t_base", "t_apex")}
#: interpolation coordinate per parameter: 'wall' (−log of the wall left) or 'linear'
COORDS = {"sphere": ("wall",), "cuboid": ("wall",) * 3, "pyramid": ("wall", "linear", "linear")}
#: how each family is interpolated between nodes (``labcore.stages.surrogate``; absent: PCHIP of
#: log depth). The sphere's depth is smooth in u: a not-a-knot cubic of the depth itself
#: was 3–14× closer than PCHIP of log depth, both held out (fresh FEM, RMS 0.34 vs 0.94 %)
#: and leaving one level out (0.31 vs 4.4 % on G20, 0.19 vs 4.0 % on G25); on the box and
#: the pyramid it was worse on one of the two, so they keep PCHIP (README). ``monotone``: a
#: cubic may dip below the solid just above r = 0 (by 0.6 %), which no cavity can do. A box
#: read in u along the grasp and the half-length across it was better on both measures on
#: G20's grid before its 14 mm level; with that level the default is as close or closer, so
#: the shipped tables and a build keep the default (README).
INTERPOLATION = {"sphere": {"kind": "cubic", "values": "linear", "monotone": True}}


def node_cavity(family: str, values) -> object:
    """The cavity of one grid node (the solid cube when a size is zero)."""
    if family != "pyramid" and any(v <= 0 for v in values):
        return NoCavity()
    if family == "pyramid" and values[0] <= 0:
        return NoCavity()
    if family == "sphere":
        return Sphere(float(values[0]))
    if family == "cuboid":
        return Cuboid(*map(float, values))
    if family == "pyramid":
        b, t_base, t_apex = map(float, values)
        if t_apex <= t_base:
            return NoCavity()
        return Pyramid(c=t_base, b1=b, b2=b, h=t_apex - t_base, axis=1, sign=1)
    raise ValueError(f"no surrogate grid for family {family!r}")


def plan_nodes(families, groups, levels=None):
    """(nodes, plan): nodes[family] = list of (index tuple, cavity); the symmetry plan over all."""
    levels = levels or LEVELS_MM
    nodes, hyps = {}, []
    for fam in families:
        lv = levels[fam]
        nodes[fam] = []
        for idx in itertools.product(*[range(len(v)) for v in lv]):
            cav = node_cavity(fam, [lv[k][i] for k, i in enumerate(idx)])
            name = f"{fam}:{','.join(map(str, idx))}"
            nodes[fam].append((idx, cav))
            hyps.append(Hypothesis(name, fam, cav))
    plan = plan_baseline(hyps, [parse_group(g) for g in groups])
    return nodes, plan


def build_table(gripper: str, groups, families=("sphere", "cuboid"), levels=None, ladder=SURROGATE_LADDER_N,
                settings: MeshSettings | None = None, workers: int | None = None, scheduler=None, progress=None,
                cache=True, cache_only: bool = False) -> dict:
    """Solve (or read from the cache) every unique grasp and assemble the table (JSON-ready).

    ``cache_only``: solve nothing; grasps missing from the cache become failed nodes (filled
    from their neighbours and flagged when the table is read) — a preview of a build that is
    still running, or a table from a cache that another machine filled.

    Interrupted (Ctrl-C), a build keeps what it finished: every solved grasp is in the cache
    already, and the table returned holds the groups whose grasps are all solved
    (``build.interrupted``, ``build.groups_left``); the same build run again solves only the
    rest. With nothing finished the interrupt goes on."""
    levels = {**LEVELS_MM, **(levels or {})}
    settings = settings or MeshSettings()
    groups = [parse_group(g).name for g in groups]
    t0 = time.perf_counter()
    nodes, plan = plan_nodes(families, groups, levels)
    tasks = [curve_task(cav, gripper, g.name, settings, None, ladder, label=f"surrogate {cav} {g.name}")
             for cav, g in plan.solves]
    interrupted = False
    if cache_only:
        res = _from_cache(tasks, as_cache(cache))
    else:
        try:
            res = run_batch(tasks, cache=cache, scheduler=scheduler, workers=workers, progress=progress)
        except KeyboardInterrupt:
            if cache is False:
                raise
            res, interrupted = _from_cache(tasks, as_cache(cache)), True
    entry = {(e.hypothesis, e.group): e for e in plan.entries}
    left = []
    if interrupted:
        left = [g for g in groups if not all(res.outcomes[entry[(f"{fam}:{','.join(map(str, idx))}", g)].solve].ok
                                             for fam in families for idx, _ in nodes[fam])]
        if len(left) == len(groups):
            raise KeyboardInterrupt
        groups = [g for g in groups if g not in left]
    curves = [curve_from_outcome(o) for o in res.outcomes]
    fam_out = {}
    for fam in families:
        lv = levels[fam]
        shape = tuple(len(v) for v in lv) + (len(ladder),)
        per_group = {}
        for g in groups:
            plus, minus, flag = np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, bool)
            for idx, _cav in nodes[fam]:
                e = entry[(f"{fam}:{','.join(map(str, idx))}", g)]
                dp, dm, fl = rung_depths(curves[e.solve], ladder)
                if e.swapped:
                    dp, dm = dm, dp
                plus[idx], minus[idx], flag[idx] = dp, dm, fl
            per_group[g] = {"plus": plus.tolist(), "minus": minus.tolist(), "extrapolated": flag.tolist()}
        fam_out[fam] = {"params": list(PARAMS[fam]), "levels": [list(v) for v in lv], "coords": list(COORDS[fam]),
                        "mesh": settings.to_dict(), "groups": per_group}
        if fam in INTERPOLATION:
            fam_out[fam]["interpolation"] = dict(INTERPOLATION[fam])
    failed = [{"grasp": o.task.describe(), "error": o.error} for o in res.outcomes if not o.ok and not interrupted]
    return {"format": TABLE_FORMAT, "version": TABLE_VERSION, "engine": engine_digest(), "code_version": CODE_VERSION,
            "mesh": settings.to_dict(), "gripper": gripper, "e0_mpa": E0_MPA, "ladder_n": list(ladder),
            "groups": groups, "families": fam_out,
            "build": {"unique_grasps": plan.n_unique, "grid_grasps": len(plan.entries), "solved": res.solved_tasks,
                      "from_cache": res.cached_tasks, "seconds": res.seconds, "backend": res.backend,
                      "cpu_seconds": float(sum(o.seconds for o in res.outcomes)), "failed": failed,
                      **({"interrupted": True, "groups_left": left} if interrupted else {})}}


def extend_table(table: dict, family: str, add_levels: dict, workers: int | None = None, scheduler=None,
                 progress=None, cache=True) -> dict:
    """The table with more grid levels for ``family`` (``add_levels``: {parameter: [mm, ...]}):
    the nodes already in the table keep their stored depths, only the new nodes are solved
    (or read from the cache), on the family's own mesh and the table's ladder, through the
    same symmetry plan. The table must be stamped with the installed engine (so old and new
    nodes come from one engine); the extension is recorded under ``build.extensions``."""
    if table.get("engine") != engine_digest():
        raise ValueError(f"the table was built by engine {table.get('engine')}, the installed one is "
                         f"{engine_digest()}: re-stamp it (surrogate check --fem) or rebuild it before extending")
    fam_old = table["families"][family]
    params = list(fam_old["params"])
    unknown = [k for k in add_levels if k not in params]
    if unknown:
        raise ValueError(f"{family} has no parameter {', '.join(unknown)} (it has {', '.join(params)})")
    old_lv = [list(map(float, v)) for v in fam_old["levels"]]
    new_lv = [sorted(set(v) | set(map(float, add_levels.get(p, ())))) for p, v in zip(params, old_lv)]
    ladder, groups = tuple(table["ladder_n"]), list(table["groups"])
    settings = MeshSettings.from_dict(fam_old.get("mesh", table["mesh"]))
    grid, values, old_idx = _stored_nodes(family, old_lv, new_lv)
    fresh = [idx for idx in grid if idx not in old_idx]
    hyps = [Hypothesis(f"{family}:{','.join(map(str, idx))}", family, node_cavity(family, values[idx])) for idx in fresh]
    plan = plan_baseline(hyps, [parse_group(g) for g in groups])
    tasks = [curve_task(cav, table["gripper"], g.name, settings, None, ladder, label=f"extend {cav} {g.name}")
             for cav, g in plan.solves]
    res = run_batch(tasks, cache=cache, scheduler=scheduler, workers=workers, progress=progress)
    curves = [curve_from_outcome(o) for o in res.outcomes]
    entry = {(e.hypothesis, e.group): e for e in plan.entries}
    shape = tuple(len(v) for v in new_lv) + (len(ladder),)
    per_group = {}
    for g in groups:
        old_g = fam_old["groups"][g]
        out = {k: np.full(shape, np.nan) for k in ("plus", "minus")}
        out["extrapolated"] = np.zeros(shape, bool)
        for idx in grid:
            if idx in old_idx:
                for k in out:
                    out[k][idx] = np.array(_at(old_g[k], old_idx[idx]), dtype=float)
                continue
            e = entry[(f"{family}:{','.join(map(str, idx))}", g)]
            dp, dm, fl = rung_depths(curves[e.solve], ladder)
            out["plus"][idx], out["minus"][idx] = (dm, dp) if e.swapped else (dp, dm)
            out["extrapolated"][idx] = fl
        per_group[g] = {k: v.tolist() for k, v in out.items()}
    failed = [{"grasp": o.task.describe(), "error": o.error} for o in res.outcomes if not o.ok]
    ext = {"family": family, "added_levels": {k: list(map(float, v)) for k, v in add_levels.items()},
           "from_levels": old_lv, "unique_grasps": plan.n_unique, "solved": res.solved_tasks,
           "from_cache": res.cached_tasks, "seconds": res.seconds,
           "cpu_seconds": float(sum(o.seconds for o in res.outcomes)), "engine": engine_digest(), "failed": failed}
    build = {**table.get("build", {})}
    build["extensions"] = [*build.get("extensions", []), ext]
    build["failed"] = [*build.get("failed", []), *failed]
    fams = {**table["families"], family: {**fam_old, "levels": new_lv, "groups": per_group}}
    out = {**table, "families": fams, "build": build}
    out.pop("validation", None)  # measured on the old grid: re-measure (bench/surrogate_error.py --write)
    return out


def _stored_nodes(family: str, old_lv, new_lv):
    """(grid indices, node values, {new index: stored index}) of an extended grid: a node
    whose every value is an old level is stored already; so is any new node that is the solid
    cube (it reads the table's solid node, index 0 of the size parameter)."""
    grid = list(itertools.product(*[range(len(v)) for v in new_lv]))
    values = {idx: [new_lv[k][i] for k, i in enumerate(idx)] for idx in grid}
    old_idx = {}
    for idx in grid:
        if all(x in o for x, o in zip(values[idx], old_lv)):
            old_idx[idx] = tuple(o.index(x) for x, o in zip(values[idx], old_lv))
        elif isinstance(node_cavity(family, values[idx]), NoCavity):
            old_idx[idx] = tuple(0 for _ in old_lv)
    return grid, values, old_idx


def _from_cache(tasks, cache) -> BatchResult:
    outcomes = []
    for t in tasks:
        recs = [cache.get(j) for j in t.jobs()]
        missing = sum(r is None for r in recs)
        outcomes.append(TaskOutcome(t, recs, f"{missing} of {len(recs)} rungs not in the cache" if missing else None,
                                    cached=not missing))
    done = sum(o.ok for o in outcomes)
    return BatchResult(outcomes, 0.0, 0, done, "cache only", cache.stats())


def rung_depths(curve, ladder):
    """Depths at the nominal rung forces (NaN for a rung that failed)."""
    dp, dm, fl = np.full(len(ladder), np.nan), np.full(len(ladder), np.nan), np.zeros(len(ladder), bool)
    for k, f in enumerate(ladder):
        hit = np.flatnonzero(np.isclose(curve.force_n, f, rtol=5e-3))
        if hit.size:
            i = hit[0]
            dp[k], dm[k], fl[k] = curve.depth_plus_mm[i], curve.depth_minus_mm[i], curve.extrapolated[i]
    return dp, dm, fl


def merge_tables(tables: list[dict]) -> dict:
    """One table from several builds of the same gripper, groups, ladder and engine (e.g. a
    family built later, or on another mesh: each family keeps its own ``mesh``)."""
    first = tables[0]
    out = {**first, "families": {}, "build": {"parts": []}}
    for t in tables:
        for key in ("gripper", "groups", "ladder_n", "engine", "e0_mpa"):
            if t[key] != first[key]:
                raise ValueError(f"cannot merge surrogate tables with different {key}: {t[key]!r} vs {first[key]!r}")
        for fam, d in t["families"].items():
            out["families"][fam] = {**d, "mesh": d.get("mesh", t["mesh"])}
        out["build"]["parts"].append({"families": list(t["families"]), **t["build"]})
    parts = out["build"]["parts"]
    for k in ("unique_grasps", "grid_grasps", "solved", "from_cache", "seconds", "cpu_seconds"):
        out["build"][k] = sum(p.get(k, 0) for p in parts)
    out["build"]["backend"] = ", ".join(dict.fromkeys(p.get("backend", "") for p in parts))
    out["build"]["failed"] = [f for p in parts for f in p.get("failed", [])]
    return out


def write_table(table: dict, path) -> None:
    """Write ``table`` to ``path`` with its ``content_sha256`` (non-finite depths as null),
    atomically (``labcore.core.atomic``: a reader sees the old table or the new, whole); a table
    written over keeps that file's mode."""
    text = json.dumps(stamp(finite_json(table)), separators=(",", ":"), allow_nan=False)
    path = Path(path)
    with atomic.replacing(path) as tmp:
        tmp.write_text(text)
        if path.exists():
            os.chmod(tmp, path.stat().st_mode & 0o777)


# -- re-checking a table against the installed engine ----------------------------------------
def check_points(table: dict, n_points: int = 3) -> list[tuple[str, tuple, str]]:
    """(family, node index, group) of ``n_points`` grid nodes to re-solve: per family in the
    table's order, the node at the middle level of every parameter (a cavity, not the solid
    cube), cycling through the table's groups."""
    out = []
    fams = list(table["families"])
    for k in range(n_points):
        fam = fams[k % len(fams)]
        lv = table["families"][fam]["levels"]
        if fam == "pyramid":  # base at its middle level, its base plane at the middle, the apex at the top
            idx = (len(lv[0]) // 2, len(lv[1]) // 2, len(lv[2]) - 1)
        else:
            idx = tuple(len(v) // 2 for v in lv)
        out.append((fam, idx, table["groups"][(k // len(fams)) % len(table["groups"])]))
    return out


def check_table(table: dict, points, workers: int | None = None, scheduler=None, progress=None, cache=True) -> list[dict]:
    """Solve the grid nodes ``points`` ((family, index, group), see ``check_points``) afresh with
    the installed engine, at the table's own mesh settings and force ladder, through the same
    symmetry plan as ``build_table``, and compare every rung with the table. One dict per point:
    its cavity, the table's and the fresh depths, and the largest relative difference (NaN
    where a rung failed)."""
    ladder = tuple(table["ladder_n"])
    tasks, where = [], []
    for fam, idx, group in points:
        fam_data = table["families"][fam]
        levels = {fam: tuple(tuple(v) for v in fam_data["levels"])}
        nodes, plan = plan_nodes([fam], [group], levels)
        e = next(e for e in plan.entries if e.hypothesis == f"{fam}:{','.join(map(str, idx))}" and e.group == group)
        cav, g = plan.solves[e.solve]
        settings = MeshSettings.from_dict(fam_data.get("mesh", table["mesh"]))
        tasks.append(curve_task(cav, table["gripper"], g.name, settings, None, ladder, label=f"check {cav} {g.name}"))
        where.append((fam, idx, group, e.swapped, str(dict(nodes[fam])[idx])))
    res = run_batch(tasks, cache=cache, scheduler=scheduler, workers=workers, progress=progress)
    out = []
    for (fam, idx, group, swapped, cav), o in zip(where, res.outcomes):
        dp, dm, _fl = rung_depths(curve_from_outcome(o), ladder)
        if swapped:
            dp, dm = dm, dp
        g = table["families"][fam]["groups"][group]
        tp, tm = (np.array(_at(g[k], idx), dtype=float) for k in ("plus", "minus"))
        fresh, stored = np.concatenate([dp, dm]), np.concatenate([tp, tm])
        rel = np.abs(fresh - stored) / np.maximum(np.abs(stored), 1e-9)
        out.append({"family": fam, "node": list(idx), "group": group, "cavity": cav, "ladder_n": list(ladder),
                    "table_plus_mm": tp.tolist(), "table_minus_mm": tm.tolist(),
                    "fresh_plus_mm": dp.tolist(), "fresh_minus_mm": dm.tolist(),
                    "max_rel_error": float(np.max(rel)) if np.all(np.isfinite(rel)) else math.nan,
                    "error": o.error, "from_cache": bool(o.cached), "seconds": float(o.seconds)})
    return out


def _at(nested, idx):
    for i in idx:
        nested = nested[i]
    return [math.nan if v is None else v for v in nested]


# -- fresh FEM at points off the grid (the table's validation) --------------------------------
def equivalent_engines(table: dict) -> list[str]:
    """The installed engine's digest, then every earlier digest that the table's passed
    ``engine_checks`` tie to it (a refactor re-solved with every rung agreeing within the
    check's tolerance): grasps cached under those digests are the same numbers. Empty chain
    beyond the installed digest when the table is not stamped with it."""
    chain = [engine_digest()]
    if table.get("engine") != chain[0]:
        return chain
    checks = [c for c in table.get("engine_checks", []) if c.get("max_rel_error", math.inf) <= c.get("tolerance", 0)]
    grew = True
    while grew:
        grew = False
        for c in checks:
            if c.get("to_engine") in chain and c.get("from_engine") not in chain:
                chain.append(c["from_engine"])
                grew = True
    return chain


@dataclasses.dataclass(frozen=True)
class _DigestJob(GraspJob):
    """A grasp job keyed under another (equivalent) engine digest: read-only lookups."""

    engine: str = ""

    def key_payload(self) -> dict:
        return {**super().key_payload(), "engine": self.engine}


def read_equivalent(task, engines, cache) -> TaskOutcome | None:
    """The task's records from the cache under any of ``engines`` (rung by rung), or None."""
    recs = []
    for j in task.jobs():
        rec = None
        for e in engines:
            rec = cache.get(j if e == engine_digest() else _DigestJob(**{f.name: getattr(j, f.name)
                                                                           for f in dataclasses.fields(j)}, engine=e))
            if rec is not None:
                break
        if rec is None:
            return None
        recs.append(rec)
    return TaskOutcome(task, recs, None, cached=True)


def solve_or_read(tasks, engines, cache=True, workers: int | None = 1, progress=None, lookup=None) -> BatchResult:
    """``run_batch`` over the tasks that no equivalent engine's cache entry answers (nor
    ``lookup(task)``, an optional further reader returning a ``TaskOutcome`` or None)."""
    cache = as_cache(cache)
    known = [read_equivalent(t, engines, cache) or (lookup(t) if lookup else None) for t in tasks]
    todo = [t for t, k in zip(tasks, known) if k is None]
    res = run_batch(todo, cache=cache, workers=workers, progress=progress)
    it = iter(res.outcomes)
    outcomes = [k if k is not None else next(it) for k in known]
    return BatchResult(outcomes, res.seconds, res.solved_tasks, len(tasks) - res.solved_tasks, res.backend,
                       cache.stats())


#: [choice] ranges of the random validation cavities: inside the grid's interpolated range
#: (top level 21 mm: past it the table extrapolates and says so), at least 1 mm off every
#: level; drawn uniformly in the table's own coordinate (u = −log wall for a size, so every
#: grid cell is sampled alike, not only the thick-walled ones)
RANDOM_RANGES_MM = {"sphere": ((4.0, 20.5),), "cuboid": ((4.0, 20.5),) * 3,
                    "pyramid": ((6.0, 19.5), (-23.0, 3.0), (8.0, 23.0))}  # b, t_base, t_apex − t_base (min 8)
OFF_GRID_MM = 1.0


def random_offgrid_cavities(levels: dict, n_per_family: int, seed: int = 11, families=("sphere", "cuboid", "pyramid")):
    """{name: cavity}: ``n_per_family`` seeded random cavities per family, every grid
    coordinate at least ``OFF_GRID_MM`` from the family's levels (points the table was not built on)."""
    rng = np.random.default_rng(seed)
    out = {}
    for fam in families:
        lv, k = levels[fam], 0
        while k < n_per_family:
            v = []
            for (lo, hi), kind in zip(RANDOM_RANGES_MM[fam], COORDS[fam]):
                if kind == "wall":  # uniform in u = −log(L/2 − a)
                    u = rng.uniform(-math.log(25.0 - lo), -math.log(25.0 - hi))
                    v.append(25.0 - math.exp(-u))
                else:
                    v.append(rng.uniform(lo, hi))
            if fam == "pyramid":
                v[2] = min(v[1] + v[2], 23.0)  # t_apex
            v = [round(x, 1) for x in v]
            if any(min(abs(x - np.asarray(l))) < OFF_GRID_MM for x, l in zip(v, lv)):
                continue
            out[f"{fam} {'/'.join(f'{x:g}' for x in v)}"] = node_cavity(fam, v)
            k += 1
    return out
