"""Error of the surrogate table against fresh FEM solves at cavities it was not built on.

Check cavities: the reference cubes (between the grid's nodes) and seeded random cavities
per family, every coordinate at least 1 mm off the grid's levels
(``sim.surrogate_build.random_offgrid_cavities``). Each is solved on the table's own mesh
(per family) at the table's force rungs, so the error is the table's interpolation between
nodes and nothing else; grasps already cached, also under an engine digest that the table's
engine checks tie to the installed one, are read, not solved. The pyramid table is on a
1.5× coarser mesh than the default: M_pyramid's default-mesh curve (cached by the
calibration) gives the mesh's share of its error separately.

A table of other groups (``--kind off|edge``: the off-centre and edge grasps, 12 groups each)
is checked on the reference cubes and a set drawn off its own levels (seed 53), each cavity
at 4 of the table's groups, cycling through them so that every group is checked.

Printed: per cavity and grasp the FEM and table depths at the calibrated (E, 7.5 N); per
family and jaw the RMS and max error over every rung (the E range the table covers); the
table's build cost. ``--write`` stores the per-family summary in the table file as its
``validation`` block (read by the estimator as the surrogate's model error).

``--compare`` measures other interpolants (``CANDIDATES``) on the same cached FEM curves and
leaving one level out, solving nothing (run without it first). A rung the FEM failed on is
not cached, so a plain run solves it again: ``--cache-only`` solves nothing and leaves out
(and prints) what the cache does not hold.

    nice -n 5 python bench/surrogate_error.py [--gripper G20] [--kind center|off|edge] [--surrogate FILE]
                                              [--workers 1] [--write]
    python bench/surrogate_error.py --cache-only [--write]
    python bench/surrogate_error.py --compare [--family cuboid]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.interpolate import PchipInterpolator

from labcore.core.geometry import REFERENCE_CUBES, Cuboid
from labcore.core.locations import parse_group
from labcore.models.physics_session import builtin_calibration
from labcore.stages.surrogate import (BUILTIN_FILES, DEFAULT_INTERPOLATION, SurrogateTable, leave_one_level_out,
                                      summarize_validation, table_family)
from sim.baseline import Hypothesis, plan_baseline
from sim.batch import BatchResult, TaskOutcome
from sim.cache import GraspCache, canonical_json, default_cache_dir
from sim.mesh import MeshSettings
from sim.response import curve_from_outcome, curve_task
from sim.surrogate_build import (
    equivalent_engines,
    random_offgrid_cavities,
    read_equivalent,
    rung_depths,
    solve_or_read,
    write_table,
)

GROUPS = ["X:center", "Y:center", "Z:center"]
#: [choice] a table of more groups than these (the off-centre and edge tables, 12 groups each)
#: checks each cavity at this many of them, cycling through the table's groups so that every
#: group is checked: the FEM of every cavity at every group would cost three times as much
GROUPS_PER_CAVITY = 4
#: the check set of a table beyond the centred grasps: the reference cubes and a set drawn off
#: the table's own levels (seed 53), none of which any choice of those tables saw
OTHER_SEED = 53
N_OTHER = {"sphere": 2, "cuboid": 3, "pyramid": 3}
N_RANDOM = {"sphere": 4, "cuboid": 3, "pyramid": 3}
SEED = 11
#: [choice] the random cavities are drawn off the grid the shipped G20 table had when this
#: check was first run (sim.surrogate_build.LEVELS_MM before the levels of 'surrogate
#: extend'), so a table with more levels is measured on the same cavities as before
DRAW_LEVELS = {"sphere": ((0.0, 8.0, 14.0, 17.0, 21.0),), "cuboid": ((0.0, 10.0, 17.0, 21.0),) * 3,
               "pyramid": ((0.0, 12.0, 20.0), (-23.5, -10.0, 5.0, 23.5), (-23.5, -10.0, 5.0, 23.5))}
#: off-grid cavities solved already: one an earlier study left in the cache; one the same
#: generator drew off the extended cuboid grid (a fourth random box)
EXTRA = {"cuboid 19.94/17.13/19.94": Cuboid(19.941303267447378, 17.133530164986027, 19.941303267447378),
         "cuboid 19.7/15.3/14.5": Cuboid(19.7, 15.3, 14.5)}


def report(done: int, total: int, label: str) -> None:
    """FEM progress on stderr, one line per finished grasp."""
    print(f"  [{done}/{total}] {label}", file=sys.stderr, flush=True)


#: a second set drawn off the table's own (extended) levels after the levels were chosen
#: (names start with 'set29'); the box's interpolation was then chosen on it too
SECOND_SEED = 29
N_SECOND = {"sphere": 2, "cuboid": 2, "pyramid": 2}
#: the set drawn after every choice was made, the interpolants' included: the check no
#: choice saw (names start with 'fresh'; reported on its own as the table's ``fresh`` block)
FRESH_SEED = 41
N_FRESH = {"sphere": 2, "cuboid": 3, "pyramid": 2}


def check_cavities(table: SurrogateTable, random: bool = True) -> dict:
    """{name: cavity}: the reference cubes with a cavity, then the random off-grid ones
    (drawn off the first build's levels, then two sets off the table's own: seed 29, and the
    fresh set no choice saw)."""
    out = {k: v.cavity for k, v in REFERENCE_CUBES.items() if v.cavity.family != "none"}
    if random:
        out.update(EXTRA)
        fams = [f for f in N_RANDOM if f in table.families]
        for f in fams:
            new = random_offgrid_cavities(DRAW_LEVELS, N_RANDOM[f], SEED + fams.index(f), families=(f,))
            out.update({k: c for k, c in new.items() if c not in out.values()})  # a draw may repeat a reference
        levels = {f: d["levels"] for f, d in table.families.items()}
        for prefix, seed, n in (("set29", SECOND_SEED, N_SECOND), ("fresh", FRESH_SEED, N_FRESH)):
            for f in fams:
                new = random_offgrid_cavities(levels, n[f], seed + fams.index(f), families=(f,))
                out.update({f"{prefix} {k}": c for k, c in new.items() if c not in out.values()})
    return {k: c for k, c in out.items() if table_family(c.family) in table.families}


def other_cavities(table: SurrogateTable) -> dict:
    """The check set of a table beyond the centred grasps (``OTHER_SEED``)."""
    out = {k: v.cavity for k, v in REFERENCE_CUBES.items() if v.cavity.family != "none"}
    levels = {f: d["levels"] for f, d in table.families.items()}
    fams = [f for f in N_OTHER if f in table.families]
    for f in fams:
        new = random_offgrid_cavities(levels, N_OTHER[f], OTHER_SEED + fams.index(f), families=(f,))
        out.update({f"other {k}": c for k, c in new.items() if c not in out.values()})
    return {k: c for k, c in out.items() if table_family(c.family) in table.families}


def check_groups(table: SurrogateTable, cavs: dict) -> dict[str, list[str]]:
    """{name: the groups it is checked at}: every group of a centred table; else
    ``GROUPS_PER_CAVITY`` of them per cavity, the k-th cavity starting where the last left off."""
    groups = list(table.groups)
    n = min(GROUPS_PER_CAVITY, len(groups)) if len(groups) > len(GROUPS) else len(groups)
    return {name: [groups[(k * n + j) % len(groups)] for j in range(n)] for k, name in enumerate(cavs)}


class LegacyEntries:
    """Read-only index of grasp-cache entries of the older entry format (``cavitylab-grasp-1``,
    no checksums) under an engine digest the table's checks tie to the installed one: the
    shipped tables and the reference cubes' curves were solved then. Looked up by the job's
    content (cavity, mesh, material, solver, gripper, group, load); never moved or rewritten
    (``GraspCache.get`` would set such an entry aside as corrupt)."""

    def __init__(self, engines, root=None):
        self.index = {}
        root = Path(root) if root else default_cache_dir()
        for f in root.glob("*/*.json"):
            try:
                d = json.loads(f.read_text())
                job, summ = d["job"], d["summary"]
            except (OSError, ValueError, KeyError, TypeError):
                continue
            if job.get("version") == "cavitylab-grasp-1" and job.get("engine") in engines:
                self.index[self._key(job)] = summ

    @staticmethod
    def _key(payload: dict) -> str:
        return canonical_json({k: v for k, v in payload.items() if k not in ("version", "engine")})

    def __call__(self, task):
        recs = []
        for j in task.jobs():
            s = self.index.get(self._key(j.key_payload()))
            if s is None:
                return None
            recs.append(SimpleNamespace(**{k: s[k] for k in ("force_n", "depth_plus_mm", "depth_minus_mm",
                                                             "squeeze_mm")}, extrapolated=bool(s.get("extrapolated"))))
        return TaskOutcome(task, recs, None, cached=True)


def fem_rungs(table: SurrogateTable, cavs: dict, workers: int, mesh_of=None, ladder=None, solve: bool = True,
              checks: dict | None = None):
    """{(name, group): (plus (k,), minus (k,), flags (k,))} of fresh FEM at the table's rungs
    (``solve=False``: from the cache only; a rung not there reads NaN, like a failed one), at
    the groups ``checks`` names per cavity (default ``check_groups``)."""
    ladder = tuple(table.ladder) if ladder is None else ladder
    checks = check_groups(table, cavs) if checks is None else checks
    engines = equivalent_engines(table.data)
    groups = list(dict.fromkeys(g for gs in checks.values() for g in gs))
    plan = plan_baseline([Hypothesis(k, c.family, c) for k, c in cavs.items()], [parse_group(g) for g in groups])
    plan.entries = [e for e in plan.entries if e.group in checks[e.hypothesis]]
    fam_of = {k: c.family for k, c in cavs.items()}
    solve_mesh = {}
    for e in plan.entries:
        solve_mesh[e.solve] = mesh_of(fam_of[e.hypothesis]) if mesh_of else MeshSettings.from_dict(
            table.families[table_family(fam_of[e.hypothesis])].get("mesh", table.data["mesh"]))
    needed = sorted(solve_mesh)  # the solves the checked (cavity, group) pairs map onto
    tasks = [curve_task(c, table.gripper, g.name, solve_mesh[i], None, ladder, label=f"check {c} {g.name}")
             for i, (c, g) in ((i, plan.solves[i]) for i in needed)]
    lookup = LegacyEntries(engines)
    if solve:
        res = solve_or_read(tasks, engines, workers=workers, progress=report, lookup=lookup)
    else:
        cache = GraspCache()
        res = BatchResult([read_only(t, engines, cache, lookup) for t in tasks], 0.0, 0, len(tasks), "cache",
                          cache.stats())
    curves = dict(zip(needed, (curve_from_outcome(o) for o in res.outcomes)))
    out = {}
    for e in plan.entries:
        dp, dm, fl = rung_depths(curves[e.solve], ladder)
        out[(e.hypothesis, e.group)] = (dm, dp, fl) if e.swapped else (dp, dm, fl)
    cpu = sum(o.seconds for o in res.outcomes if not o.cached)
    return out, curves, res, cpu


def read_only(task, engines, cache, lookup) -> TaskOutcome:
    """The task's records from the cache rung by rung (None where a rung is not there: a
    failed solve is not cached, so a rerun would solve it again)."""
    recs = []
    for load in task.loads:
        sub = dataclasses.replace(task, loads=(load,))
        got = read_equivalent(sub, engines, cache) or lookup(sub)
        recs.append(got.records[0] if got else None)
    return TaskOutcome(task, recs, None if all(recs) else "not in the grasp cache", cached=True)


def error_rows(table: SurrogateTable, cavs: dict, fem: dict) -> list[dict]:
    """One row per (cavity, group checked, jaw, rung): FEM depth, table depth, relative error."""
    rows = []
    for name, cav in cavs.items():
        for g in (g for (n, g) in fem if n == name):
            dp, dm, fl = fem[(name, g)]
            for k, q in enumerate(table.ladder):
                if not (np.isfinite(dp[k]) and np.isfinite(dm[k])):
                    continue  # a rung the FEM did not solve (print_cases and main say which)
                tp, tm, tfl = table.depths(cav, g, float(q), table.e0)
                for jaw, f, t in (("+", dp[k], tp), ("-", dm[k], tm)):
                    rows.append({"cavity": name, "family": cav.family, "group": g, "jaw": jaw, "force_n": float(q),
                                 "jaw_label": jaw_label(cav, g, jaw),
                                 "fem_mm": float(f), "table_mm": float(t), "rel": (t - f) / f,
                                 "flagged": bool(tfl or fl[k])})
    return rows


def jaw_label(cav, group: str, jaw: str) -> str:
    """The jaws that differ: the pyramid's apex, base and across jaws, the box's axis (its two
    jaws alike by symmetry), every jaw of a sphere or cube cavity alike."""
    if cav.family == "pyramid" and "XYZ".index(group[0]) == cav.axis:
        return "apex" if (jaw == "+") == (cav.sign > 0) else "base"
    if cav.family == "pyramid":
        return "across"
    return f"{group[0]}±" if cav.family == "cuboid" else "all"


def print_cases(table, cavs, fem, f_n, e_mpa) -> None:
    q = f_n * table.e0 / e_mpa
    print(f"\n{table.gripper} at F = {f_n} N, E = {e_mpa:.3f} MPa ({q:.2f} N of the E0 rungs)")
    print(f"{'cavity':34} {'grasp':9} {'FEM +/−':>13} {'table +/−':>13} {'err % +/−':>14}")
    lad = np.concatenate([[0.0], table.ladder])
    for name, cav in cavs.items():
        for g in (g for (n, g) in fem if n == name):
            dp, dm, fl = fem[(name, g)]
            if not np.isfinite(np.concatenate([dp, dm])).all():
                bad = [f"{f:g}" for f, d in zip(table.ladder, dp + dm) if not np.isfinite(d)]
                print(f"{name:34} {g:9} no FEM depth at {', '.join(bad)} N (failed: left out)")
                continue
            fp, fm = (float(PchipInterpolator(lad, np.concatenate([[0.0], d]))(q)) for d in (dp, dm))
            tp, tm, tfl = table.depths(cav, g, f_n, e_mpa)
            mark = " (extrapolated)" if tfl or fl.any() else ""
            print(f"{name:34} {g:9} {fp:6.3f}/{fm:6.3f} {tp:6.3f}/{tm:6.3f} {100 * (tp - fp) / fp:+6.2f}/"
                  f"{100 * (tm - fm) / fm:+6.2f}{mark}")


def print_summary(rows) -> None:
    print("\nper family and jaw, every unflagged rung (|error| % of the FEM depth):")
    print(f"{'family':10} {'jaw':7} {'n':>4} {'RMS %':>7} {'max %':>7} {'mean %':>8}")
    keys = {}
    for r in rows:
        keys.setdefault((r["family"], r["jaw_label"]), []).append(100 * r["rel"])
    for (fam, jaw), v in sorted(keys.items()):
        v = np.asarray(v)
        print(f"{fam:10} {jaw:7} {len(v):4d} {np.sqrt(np.mean(v ** 2)):7.2f} {np.abs(v).max():7.2f} {v.mean():+8.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gripper", default="G20")
    ap.add_argument("--surrogate", help="a table file (default: the built-in table of --gripper and --kind)")
    ap.add_argument("--kind", choices=list(BUILTIN_FILES), default="center",
                    help="which built-in table: the centred pairs, the off-centre or the edge grasps")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--no-random", action="store_true", help="only the reference cubes")
    ap.add_argument("--write", action="store_true", help="store the validation block in the table file")
    ap.add_argument("--compare", action="store_true", help="measure the CANDIDATES interpolants (cache only)")
    ap.add_argument("--cache-only", action="store_true", help="solve nothing: rungs not in the cache are left out")
    ap.add_argument("--family", action="append", help="with --compare: only these table families")
    args = ap.parse_args(argv)
    path = (Path(args.surrogate) if args.surrogate else Path(__file__).parents[1] / "labcore" / "data" / "surrogate"
            / BUILTIN_FILES[args.kind].format(gripper=args.gripper))
    table = SurrogateTable.load(path)
    cal = builtin_calibration()
    model = cal.models.get(args.gripper) or next(iter(cal.models.values()))
    centred = table.groups == GROUPS
    cavs = check_cavities(table, random=not args.no_random) if centred else other_cavities(table)
    if args.compare:
        return compare(table, cavs, fem_rungs(table, cavs, args.workers, solve=False)[0], args.family)
    fem, _curves, res, cpu = fem_rungs(table, cavs, args.workers, solve=not args.cache_only)
    print_cases(table, cavs, fem, 7.5, model.e_mpa)
    rows = error_rows(table, cavs, fem)
    held = [r for r in rows if not r["flagged"]]
    print_summary(held)
    for r in rows:
        if r["flagged"]:
            print(f"  flagged (extrapolated, left out): {r['cavity']} {r['group']} {r['jaw']} at {r['force_n']:g} N: "
                  f"{100 * r['rel']:+.2f} %")
    block = summarize_validation(held, {k: c.family for k, c in cavs.items()})
    print(f"\nall families (unflagged): RMS {block['rms_pct']:.2f} %, max {block['max_pct']:.2f} % over "
          f"{block['points']} cavities ({len(held)} jaw-rungs; goal ≤ 2 % of depth)")
    flagged = [r for r in rows if r["flagged"]]
    if flagged:  # where the table says it extrapolates: measured too, kept apart
        block["flagged"] = summarize_validation(flagged, {k: c.family for k, c in cavs.items()})
        print(f"flagged rows (left out above): RMS {block['flagged']['rms_pct']:.2f} %, max "
              f"{block['flagged']['max_pct']:.2f} % over {len(flagged)} jaw-rungs")
    fresh = [r for r in held if r["cavity"].startswith("fresh ")]
    if fresh:
        block["fresh"] = summarize_validation(fresh, {k: c.family for k, c in cavs.items()})
        print(f"of which the fresh set (drawn off this table's levels, seed {FRESH_SEED}): RMS "
              f"{block['fresh']['rms_pct']:.2f} %, max {block['fresh']['max_pct']:.2f} % over "
              f"{block['fresh']['points']} cavities; per family: " + ", ".join(
                  f"{f} {d['rms_pct']:.2f}/{d['max_pct']:.2f}" for f, d in block["fresh"]["families"].items()))
    print(f"FEM for this check: {res.solved_tasks} curves solved ({cpu:.0f} s), {res.cached_tasks} read from the cache")
    missing = [f"{o.task.describe()} at {f:g} N" for o in res.outcomes
               for (_, f), r in zip(o.task.loads, o.records) if r is None]
    if missing:
        print(f"  no FEM depth (failed, or not in the cache with --cache-only), left out: {'; '.join(missing)}")
    print("\nleave one level out (each interior level predicted from the others; no FEM):")
    for f in table.families:
        st = loo_stats(table, f)
        print(f"  {f:8} RMS {st['rms_pct']:.2f} %, max {st['max_pct']:.2f} % ({st['nodes_rungs']} node-rungs)")
    mesh_share(table, args.workers)
    b = table.data.get("build", {})
    print(f"table build: {b.get('unique_grasps')} unique grasps for {b.get('grid_grasps')} grid grasps, "
          f"{b.get('cpu_seconds', float('nan')):.0f} s of solver time, {b.get('seconds', float('nan')):.0f} s wall "
          f"[{b.get('backend')}]; engine {table.engine}")
    ext = b.get("extensions", [])
    if ext:
        print(f"  extended ({len(ext)} times, `surrogate extend`): {sum(e['unique_grasps'] for e in ext)} new grasps, "
              f"{sum(e['cpu_seconds'] for e in ext):.0f} s of solver time")
    if args.write:
        write_block(table, path, block, flagged=len(rows) - len(held), centred=centred)
    return 0


def write_block(table: SurrogateTable, path: Path, block: dict, flagged: int, centred: bool = True) -> None:
    """Store ``block`` as the table's ``validation``, with what it was measured on."""
    drawn = ({"seed": SEED, "random_per_family": N_RANDOM, "second_seed": SECOND_SEED, "second_per_family": N_SECOND,
              "fresh_seed": FRESH_SEED, "fresh_per_family": N_FRESH} if centred else
             {"seed": OTHER_SEED, "random_per_family": N_OTHER, "groups_per_cavity": GROUPS_PER_CAVITY})
    block = {**block, "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
             **drawn, "command": "bench/surrogate_error.py --write",
             "flagged_left_out": flagged, "engine": table.engine,
             "grid": {f: {"levels": d["levels"], "interpolation": d.get("interpolation", DEFAULT_INTERPOLATION)}
                      for f, d in table.families.items()},
             "leave_one_level_out": {f: loo_stats(table, f) for f in table.families}}
    write_table({**table.data, "validation": block}, path)
    print(f"wrote the validation block to {path}")


#: interpolants measured against the table's own (``--compare``): PCHIP/cubic of the depth or
#: its log, in other coordinates per axis (labcore.stages.surrogate AXIS_MAPS: the box's half-length
#: across the grasp instead of −log of its wall; the pyramid's base and apex positions as −log
#: of the wall they leave) and scattered-data fits through every node (thin-plate or cubic
#: radial basis functions with a linear polynomial, scipy's RBFInterpolator)
CANDIDATES = {
    "cuboid": [{"kind": "pchip", "values": "log"}, {"kind": "pchip", "values": "linear"},
               {"kind": "cubic", "values": "log"}, {"kind": "pchip", "values": "excess_cbrt"},
               {"kind": "pchip", "values": "log", "axes": ["size"] * 3},
               {"kind": "cubic", "values": "log", "axes": ["size"] * 3},
               {"kind": "pchip", "values": "log", "along": "grid", "across": "size"},
               {"kind": "cubic", "values": "log", "along": "grid", "across": "size"},
               {"kind": "rbf", "values": "log", "kernel": "thin_plate_spline", "degree": 1},
               {"kind": "rbf", "values": "log", "kernel": "cubic", "degree": 1}],
    "pyramid": [{"kind": "pchip", "values": "log"}, {"kind": "pchip", "values": "linear"},
                {"kind": "pchip", "values": "log", "axes": ["grid", "wall_below", "wall_above"]},
                {"kind": "pchip", "values": "log", "axes": ["grid", "wall_below", "grid"]},
                {"kind": "pchip", "values": "log", "axes": ["size", "grid", "grid"]},
                {"kind": "rbf", "values": "log", "kernel": "thin_plate_spline", "degree": 1},
                {"kind": "rbf", "values": "log", "kernel": "thin_plate_spline", "degree": 1,
                 "axes": ["grid", "wall_below", "wall_above"]}],
}


def compare(table: SurrogateTable, cavs: dict, fem: dict, families=None) -> int:
    """Per candidate interpolant of each family: held-out RMS/max % per jaw on the cached FEM
    and leave-one-level-out RMS/max % (rows the table flags left out, as above)."""
    for fam, cands in CANDIDATES.items():
        if fam not in table.families or (families and fam not in families):
            continue
        sub = {k: c for k, c in cavs.items() if table_family(c.family) == fam}
        print(f"\n{fam}: held out on {len(sub)} cavities (RMS/max % per jaw), leave one level out (RMS/max %)")
        own = table.families[fam].get("interpolation", DEFAULT_INTERPOLATION)
        for how in [own] + [c for c in cands if c != own]:
            data = {**table.data, "families": {**table.families, fam: {**table.families[fam], "interpolation": how}}}
            trial = SurrogateTable(data, table.source)
            jaws = {}
            for r in error_rows(trial, sub, fem):
                if not r["flagged"]:
                    jaws.setdefault(f"{r['family']} {r['jaw_label']}", []).append(100 * r["rel"])
            lolo = loo_stats(trial, fam)
            print(f"  {json.dumps(how)}{' (the table’s own)' if how is own else ''}\n    " + ", ".join(
                f"{j} {np.sqrt(np.mean(np.square(v))):.2f}/{np.abs(v).max():.1f}" for j, v in sorted(jaws.items()))
                + f"; LOLO {lolo['rms_pct']:.2f}/{lolo['max_pct']:.1f}", flush=True)
    return 0


def loo_stats(table: SurrogateTable, family: str) -> dict:
    e = 100 * np.abs(leave_one_level_out(table, family))
    return {"nodes_rungs": int(e.size), "rms_pct": float(np.sqrt(np.mean(e ** 2))), "max_pct": float(e.max())}


def mesh_share(table: SurrogateTable, workers: int) -> None:
    """The pyramid table's coarser mesh: M_pyramid on the default mesh vs the table's mesh."""
    if "pyramid" not in table.families or table.groups != GROUPS:  # measured on the centred table
        return
    cav = {"M_pyramid": REFERENCE_CUBES["M_pyramid"].cavity}
    fine, *_ = fem_rungs(table, cav, workers, mesh_of=lambda f: MeshSettings())
    coarse, *_ = fem_rungs(table, cav, workers)
    print("\nM_pyramid, the table's mesh vs the default mesh (FEM vs FEM, every rung):")
    for g in GROUPS:
        for k, jaw in ((0, "+"), (1, "-")):
            d = 100 * (coarse[("M_pyramid", g)][k] - fine[("M_pyramid", g)][k]) / fine[("M_pyramid", g)][k]
            print(f"  {g} {jaw}: {', '.join(f'{x:+.2f}' for x in d)} %")


if __name__ == "__main__":
    sys.exit(main())
