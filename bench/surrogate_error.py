"""Error of the surrogate table against fresh FEM solves at cavities it was not built on.

For each check cavity (the reference cubes, which lie between the grid's nodes, and a few
more off-grid points across the families) and each centred grasp, the FEM response curve
is solved (cached) and read at the calibrated (E, F); the table is read at the same point.
Printed: both jaw depths, the relative error of the table (of the FEM depth, and of the
reading depth_FEM + δ₀ that stage 2 fits), and the table's build cost.

    python bench/surrogate_error.py [--gripper G20] [--surrogate FILE] [--workers 2]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from labcore.geometry import REFERENCE_CUBES, Cuboid, Pyramid, Sphere
from labcore.locations import parse_group
from labcore.physics_session import builtin_calibration
from labcore.surrogate import SurrogateTable, builtin_table
from sim.baseline import Hypothesis, plan_baseline
from sim.response import FORCE_LADDER_N, response_curves
from sim.surrogate_build import SURROGATE_LADDER_N

GROUPS = ["X:center", "Y:center", "Z:center"]
#: off-grid checks beside the reference cubes (one per family; each costs 1-3 FEM curves)
EXTRA = {"sphere r=11": Sphere(11.0), "cuboid 14x8x19": Cuboid(14.0, 8.0, 19.0),
         "pyramid b=16": Pyramid(c=-15.0, b1=16.0, b2=16.0, h=27.0, axis=1, sign=1)}



def report(done: int, total: int, label: str) -> None:
    """FEM progress on stderr, one line per finished grasp."""
    print(f"  [{done}/{total}] {label}", file=sys.stderr, flush=True)

def check_cavities(families, extra: bool = True) -> dict:
    out = {k: v.cavity for k, v in REFERENCE_CUBES.items() if v.cavity.family != "none"}
    if extra:
        out.update(EXTRA)
    fam_of = {"cube": "cuboid"}
    return {k: c for k, c in out.items() if fam_of.get(c.family, c.family) in families}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gripper", default="G20")
    ap.add_argument("--surrogate")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-extra", action="store_true", help="only the reference cubes (no new FEM solves when "
                                                             "their curves are cached)")
    args = ap.parse_args(argv)
    table = SurrogateTable.load(args.surrogate) if args.surrogate else builtin_table(args.gripper)
    cal = builtin_calibration()
    model = cal.models.get(args.gripper) or next(iter(cal.models.values()))
    cavs = check_cavities(set(table.families), extra=not args.no_extra)
    plan = plan_baseline([Hypothesis(k, c.family, c) for k, c in cavs.items()], [parse_group(g) for g in GROUPS])
    # the reference cubes' curves hold the full ladder (cached by the calibration), so the check
    # includes the interpolation along the force ladder; the extra points hold the table's rungs
    reqs = [(c, args.gripper, g.name) for c, g in plan.solves]
    is_ref = [any(c == r.cavity for r in REFERENCE_CUBES.values()) for c, _ in plan.solves]
    full = response_curves([r for r, k in zip(reqs, is_ref) if k], ladder=FORCE_LADDER_N, workers=args.workers,
                           progress=report)
    extra = response_curves([r for r, k in zip(reqs, is_ref) if not k], ladder=SURROGATE_LADDER_N,
                            workers=args.workers, progress=report)
    it_full, it_extra = iter(full), iter(extra)
    curves = [next(it_full) if k else next(it_extra) for k in is_ref]
    entry = {(e.hypothesis, e.group): e for e in plan.entries}
    f, e = 7.5, model.e_mpa
    print(f"\n{args.gripper} at F = {f} N, E = {e:.3f} MPa (7.5 N read at {f * 0.25 / e:.2f} N of the E0 curves), "
          f"δ₀ = {model.offset_mm:.3f} mm")
    print(f"{'cavity':28} {'grasp':9} {'FEM +/−':>13} {'table +/−':>13} {'err FEM %':>10} {'err reading %':>14}")
    errs_fem, errs_read = [], []
    for name, cav in cavs.items():
        for g in GROUPS:
            en = entry[(name, g)]
            dp, dm, fl = curves[en.solve].depths_at(f, e)
            if en.swapped:
                dp, dm = dm, dp
            tp, tm, tfl = table.depths(cav, g, f, e)
            ef = [100 * (tp - dp) / dp, 100 * (tm - dm) / dm]
            er = [100 * (tp - dp) / (dp + model.offset_mm), 100 * (tm - dm) / (dm + model.offset_mm)]
            errs_fem += ef
            errs_read += er
            mark = " (extrapolated)" if (tfl or np.any(fl)) else ""
            print(f"{name:28} {g:9} {float(dp):6.3f}/{float(dm):6.3f} {tp:6.3f}/{tm:6.3f} "
                  f"{max(ef, key=abs):+10.2f} {max(er, key=abs):+14.2f}{mark}")
    ef, er = np.abs(errs_fem), np.abs(errs_read)
    print(f"\n|error| of the FEM depth: RMS {np.sqrt(np.mean(ef**2)):.2f} %, max {ef.max():.2f} %; of the reading: "
          f"RMS {np.sqrt(np.mean(er**2)):.2f} %, max {er.max():.2f} % (goal ≤ 2 % of depth)")
    b = table.data.get("build", {})
    print(f"table build: {b.get('unique_grasps')} unique grasps for {b.get('grid_grasps')} grid grasps, "
          f"{b.get('cpu_seconds', float('nan')):.0f} s of solver time, {b.get('seconds', float('nan')):.0f} s wall "
          f"[{b.get('backend')}]; engine {table.engine}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
