"""Acceptance on the built-in G20 example, depths only (issue 11, item 8): physics stage 2,
then the physics correction (stage 3: Gauss–Newton on θ with FEM residuals, the better fit
of before/after kept), and per cube the mean dimension error after each beside the paper's
corrected minimal-set values (sphere 9.6 %, cuboid 10.1 %, cube 0.25 %, pyramid 26.6 %),
and the kept cavity's own 95 % intervals (issue 20 §6): per dimension whether the truth lies
inside and the half-width in % of the value; a cube meets §6 when its corrected error is no
worse than the paper's, or when every interval holds the truth with a half-width ≤ 5 %.

Mean dimension error: the mean over a cube's dimensions of |estimate − truth| / truth
(sphere r; cube a, z; cuboid x, y, z; pyramid base, height, offset); a wrong family or
pyramid orientation is 'wrong'. No masses. The measurement model is the shipped
calibration (fitted on M_full and M_sphere only: the other three cubes are held out).

FEM: the default mesh, per grasp the rung at the calibrated equivalent force F·E0/E (the
only force the correction reads), cached under ~/.cache/cavitylab/grasps; progress on stderr.
Printed: the FEM curves solved and the CPU seconds they took.

    nice -n 5 python bench/acceptance_example.py [--iterations 2] [--workers 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from labcore.core.data import load_measurements, load_samples, median_depths
from labcore.core.locations import GRIPPERS
from labcore.stages.physics_correction import correct_physics
from labcore.stages.physics_estimation import estimate_physics
from labcore.models.physics_session import builtin_calibration, full_dimensions
from labcore.stages.surrogate import builtin_table
from physics_estimate import PAPER_CORRECTED_PCT, correction_simulator, mean_dimension_error, observations

G20 = GRIPPERS["G20"]


def report(done: int, total: int, label: str) -> None:
    print(f"  [{done}/{total}] {label}", file=sys.stderr, flush=True)


def fmt(err) -> str:
    return "wrong" if err is None else f"{err:.1f}"


def interval_check(corr, truth):
    """([(dimension, truth inside?, half-width %)], whether any were compared) of the kept
    cavity's 95 % intervals against the truth, dimensions named as ``Cavity.dimensions_mm``."""
    if corr.family != truth.family:
        return [], False
    true = truth.dimensions_mm()
    out = []
    for name, (value, lo, hi, _sd) in full_dimensions(corr).items():
        t = true.get(name)
        if isinstance(t, list):  # a pyramid's base sides
            t = t[0]
        if t is None or not value:
            continue
        out.append((name, lo <= t <= hi, 50.0 * (hi - lo) / abs(value)))
    return out, bool(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=2, help="Gauss–Newton steps per cube (each: 1-3 FEM grasps)")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    cal, table = builtin_calibration(), builtin_table("G20")
    model = cal.model_for("G20")
    sim, rung = correction_simulator(model, args.workers, report)
    med, samples = median_depths(load_measurements()), load_samples()
    print(f"G20 example, depths only; model E = {model.e_mpa:.3f} MPa, δ₀ = {model.offset_mm:.3f} mm (calibrated on "
          f"{', '.join(cal.samples)}); FEM default mesh, rung {rung:g} N at E0; load "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}\n")
    print(f"{'cube':10} {'family (p)':16} {'stage 2 %':>9} {'corrected %':>11} {'paper %':>8}  {'kept':9} "
          f"{'FEM rms before→after':>22}  result")
    t0, c0 = time.perf_counter(), time.process_time()
    rows = []
    for name, info in samples.items():
        obs = observations(med, name)
        res = estimate_physics(obs, G20, table, model)
        best = res.best
        err2 = mean_dimension_error(best.cavity, info.cavity)
        corr = correct_physics(best, obs, G20, table, model, sim, max_iterations=args.iterations)
        err3 = mean_dimension_error(corr.cavity, info.cavity)
        paper = PAPER_CORRECTED_PCT.get(name)
        rows.append((name, best.family == info.cavity.family, err3, paper))
        print(f"{name:10} {best.family + f' ({best.probability:.2f})':16} {fmt(err2):>9} {fmt(err3):>11} "
              f"{'' if paper is None else f'{paper:g}':>8}  {corr.kept:9} "
              f"{corr.misfit_text():>22}  {corr.cavity}", flush=True)
        covered, widths = interval_check(corr, info.cavity)
        rows[-1] += (covered, widths)
        if widths:
            print(f"{'':12}95 % intervals: " + ", ".join(
                f"{k} {'holds' if ok else 'misses'} the truth, ±{w:.1f} %" for k, ok, w in covered))
        for w in res.warnings + corr.warnings:
            print(f"{'':12}! {w}")
    right = sum(r[1] for r in rows)
    met = [r[0] for r in rows if r[3] is not None and r[2] is not None and r[2] <= r[3]]
    tight = [r[0] for r in rows if r[3] is not None and r[1] and r[5] and all(ok and w <= 5.0 for _, ok, w in r[4])]
    print(f"\nfamilies right {right}/{len(rows)}; corrected error no worse than the paper's: {', '.join(met) or 'none'} "
          f"(of {sum(r[3] is not None for r in rows)}); truth inside 95 % intervals of half-width ≤ 5 %: "
          f"{', '.join(tight) or 'none'}")
    print(f"FEM curves read {sim.curves_solved} (cached or solved); {time.perf_counter() - t0:.0f} s wall, "
          f"{time.process_time() - c0:.0f} s CPU in this process (workers {args.workers})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
