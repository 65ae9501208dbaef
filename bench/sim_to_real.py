"""Sim-to-real: FEM jaw depths at F_MAX = 7.5 N against the measured G20 depths (method.md §9).

For the five reference cubes and the centred grasps X, Y, Z (both jaws), the FEM depth at
7.5 N per jaw beside the measured median, under four physics variants:

  (a) E = 0.25 MPa, as given (method.md §1)
  (b) E calibrated on M_full alone: the one E at which the homogeneous FEM depth at 7.5 N
      is the measured 1.30 mm. At a fixed squeeze the Neo-Hookean stresses scale with E
      (μ and K both ∝ E at fixed ν), so F(s; E) = (E/E0)·F(s; E0) and a secant on E
      converges in one step; the bench runs the secant and checks it.
  (c) E = 0.25 MPa with the cavity's air sealed (isothermal ideal gas p·V = p0·V0)
  (d) calibrated E with sealed air (M_full has no cavity: the calibration is unchanged)

Prints the tables, the relative errors, and how much of the (a) gap each variant closes.
Nothing is tuned per cube: the gap that remains is the model's.

    python bench/sim_to_real.py [--mesh-scale 1] [--no-cache] [--workers N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from labcore.commands.console import progress_reporter
from labcore.data import load_measurements, median_depths
from labcore.geometry import REFERENCE_CUBES
from labcore.locations import parse_group
from sim.baseline import Hypothesis, plan_baseline
from sim.batch import GraspTask, run_batch
from sim.cache import GraspCache
from sim.fem import Material
from sim.mesh import MeshSettings

CUBES = ["M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid"]
AXES = "XYZ"
F_MAX = 7.5
E0 = 0.25


def measured() -> dict:
    """(cube, axis) -> (depth −, depth +) from the built-in G20 example."""
    med = median_depths(load_measurements())
    med = med[med["gripper"] == "G20"]
    d = {(r.sample, r.location): r.depth_mm for r in med.itertuples()}
    return {(c, a): (d[(c, f"-{a}:center")], d[(c, f"+{a}:center")]) for c in CUBES for a in AXES}


def calibrate_e(settings, cache, target_depth: float, log) -> tuple[float, list]:
    """Secant on E: the homogeneous depth per jaw at F_MAX equals ``target_depth``.

    F is imposed through the squeeze: at the target squeeze 2·target_depth, find E with
    F(E) = F_MAX; F is linear in E (exactly, without sealed air), so the secant through the
    origin lands on it in one step and the second solve only confirms it."""
    hist = []
    e = E0
    for _ in range(4):
        task = GraspTask(REFERENCE_CUBES["M_full"].cavity, "G20", "X:center", (("squeeze", 2 * target_depth),),
                         settings, Material(E=e))
        (o,) = run_batch([task], cache=cache, workers=1).outcomes
        if not o.ok:
            raise RuntimeError(f"calibration solve failed: {o.error}")
        f = o.records[0].force_n
        hist.append((e, f))
        log(f"  E = {e:.5f} MPa: homogeneous force at {target_depth:.3f} mm per jaw = {f:.4f} N")
        if abs(f - F_MAX) < 1e-4 * F_MAX:
            break
        if len(hist) == 1:
            e = e * F_MAX / f  # secant through the origin (F ∝ E)
        else:
            (e1, f1), (e2, f2) = hist[-2:]
            e = e2 + (F_MAX - f2) * (e2 - e1) / (f2 - f1)
    return e, hist


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh-scale", type=float, default=1.0)
    ap.add_argument("--no-cache", action="store_true")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--json", help="write all numbers here")
    ap.add_argument("--max-squeeze", type=float, default=30.0,
                    help="squeeze limit (mm, total) of the force search; beyond it the depth is extrapolated "
                         "along the secant and marked * (default 30: 15 mm per jaw; 0: no limit)")
    args = ap.parse_args(argv)
    settings = MeshSettings().scaled(args.mesh_scale)
    cache = GraspCache(enabled=not args.no_cache)
    meas = measured()
    t_start = time.perf_counter()
    print(f"mesh scale {args.mesh_scale}, cache {cache.root if cache.enabled else 'off'}", flush=True)

    print("(b) calibrating E on M_full (measured 1.30 mm per jaw at 7.5 N):", flush=True)
    e_cal, hist = calibrate_e(settings, cache, meas[("M_full", "X")][1], print)
    print(f"  → E = {e_cal:.4f} MPa ({e_cal / E0:.3f} × the nominal {E0})", flush=True)

    variants = {
        "a: E=0.25": Material(E=E0),
        f"b: E={e_cal:.3f}": Material(E=e_cal),
        "c: E=0.25+air": Material(E=E0, sealed_air=True),
        f"d: E={e_cal:.3f}+air": Material(E=e_cal, sealed_air=True),
    }
    hyps = [Hypothesis(c, REFERENCE_CUBES[c].cavity.family, REFERENCE_CUBES[c].cavity) for c in CUBES]
    groups = [parse_group(f"{a}:center") for a in AXES]
    plan = plan_baseline(hyps, groups)  # symmetry: 7 unique grasps per variant instead of 15
    tasks, index = [], {}
    for name, mat in variants.items():
        for k, (cav, g) in enumerate(plan.solves):
            index[(name, k)] = len(tasks)
            tasks.append(GraspTask(cav, "G20", g.name, (("force", F_MAX),), settings, mat,
                                   label=f"{name} {cav} {g.name}", max_squeeze_mm=args.max_squeeze or None))
    print(f"{len(tasks)} force-controlled grasps ({plan.n_unique} per variant after symmetry)", flush=True)
    with progress_reporter("sim-to-real") as progress:
        res = run_batch(tasks, cache=cache, workers=args.workers, progress=progress)
    print(f"solved {res.solved_tasks}, from cache {res.cached_tasks}, {res.seconds:.1f} s [{res.backend}]")

    # expand to (cube, axis) -> (d−, d+), mapping through the symmetry plan
    fem: dict = {}
    extrapolated = set()
    failures = {}
    for name in variants:
        for e in plan.entries:
            o = res.outcomes[index[(name, e.solve)]]
            axis = e.group[0]
            if not o.ok:
                fem[(name, e.hypothesis, axis)] = (math.nan, math.nan)
                failures[(name, e.hypothesis, axis)] = o.error
                continue
            r = o.records[0]
            if r.extrapolated:
                extrapolated.add((name, e.hypothesis, axis))
            dp, dm = (r.depth_minus_mm, r.depth_plus_mm) if e.swapped else (r.depth_plus_mm, r.depth_minus_mm)
            fem[(name, e.hypothesis, axis)] = (dm, dp)

    names = list(variants)
    print()
    head = f"{'cube':10} {'axis':4} {'measured −/+':>13} " + " ".join(f"{n:>21}" for n in names)
    print("FEM depth per jaw at 7.5 N (mm), − jaw / + jaw; relative error vs measured in brackets")
    limit = f" or the {args.max_squeeze:g} mm squeeze limit" if args.max_squeeze else ""
    print(f"(* = 7.5 N lies beyond the stable range{limit}: depth extrapolated along the secant)")
    print(head)
    print("-" * len(head))
    rel = {n: [] for n in names}
    rel_cube = {(n, c): [] for n in names for c in CUBES}
    for c in CUBES:
        for a in AXES:
            mm, mp = meas[(c, a)]
            cells = []
            for n in names:
                dm, dp = fem[(n, c, a)]
                em, ep = (dm - mm) / mm, (dp - mp) / mp
                rel[n] += [em, ep]
                rel_cube[(n, c)] += [em, ep]
                star = "*" if (n, c, a) in extrapolated else " "
                cells.append(f"{dm:5.2f}/{dp:5.2f}{star}({100 * (em + ep) / 2:+5.0f}%)")
            print(f"{c:10} {a:4} {mm:6.2f}/{mp:5.2f}  " + " ".join(f"{x:>21}" for x in cells))
    print()

    def rms(v):
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        return float(np.sqrt(np.mean(v**2))) if v.size else math.nan

    print("RMS relative depth error per cube (and over all 30 jaws):")
    print(f"{'':10} " + " ".join(f"{n:>16}" for n in names))
    for c in CUBES:
        print(f"{c:10} " + " ".join(f"{100 * rms(rel_cube[(n, c)]):15.1f}%" for n in names))
    print(f"{'all':10} " + " ".join(f"{100 * rms(rel[n]):15.1f}%" for n in names))
    n_ext = {n: 2 * sum(1 for k in extrapolated if k[0] == n) for n in names}
    print(f"{'(extrap.)':10} " + " ".join(f"{n_ext[n]:>10d} jaws" for n in names)
          + "   <- jaws with extrapolated depths (*), included above")
    print()
    base = rms(rel[names[0]])
    print("How much of the (a) gap each variant closes (1 − RMS/RMS_a, all jaws; per cube in brackets):")
    summary = {}
    for n in names[1:]:
        closed = 1 - rms(rel[n]) / base
        per = {}
        for c in CUBES:
            ref = rms(rel_cube[(names[0], c)])
            per[c] = 1 - rms(rel_cube[(n, c)]) / ref if ref else 0.0
        summary[n] = {"closed": closed, "per_cube": per}
        print(f"  {n:16} {100 * closed:+6.1f}%   (" + ", ".join(f"{c} {100 * v:+.0f}%" for c, v in per.items()) + ")")
    print()
    # signed mean errors: stiffer (−) or softer (+) than measured
    print("Signed mean relative error per cube (− = FEM too stiff, + = FEM too soft):")
    for c in CUBES:
        print(f"  {c:10} " + "  ".join(f"{n}: {100 * np.nanmean(rel_cube[(n, c)]):+6.1f}%" for n in names))
    if failures:
        print(f"\n{len(failures)} grasp(s) failed:")
        for k, v in failures.items():
            print(f"  {k}: {v}")
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s")
    if args.json:
        out = {"e_calibrated_mpa": e_cal, "calibration": hist, "mesh_scale": args.mesh_scale,
               "measured": {f"{c}/{a}": v for (c, a), v in meas.items()},
               "fem": {f"{n}/{c}/{a}": v for (n, c, a), v in fem.items()},
               "rms_rel_error": {n: rms(rel[n]) for n in names}, "gap_closed": summary,
               "failures": {"/".join(k): v for k, v in failures.items()},
               "extrapolated": ["/".join(k) for k in sorted(extrapolated)]}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, allow_nan=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
