"""Which jaw patterns can a cavity produce at all? The bounds of two pattern measures over random
cavities of every family, read through the shipped surrogate table on the calibrated
measurement model, beside the example's measured cubes (issue 11, item 8).

- asymmetry: the largest |d₊ − d₋| / mean(d₊, d₋) of a pair. The centred sphere, cube and
  cuboid are mirror-symmetric in every pair (0); only the pyramid reads its two jaws apart.
- low jaw: the lowest of the six readings over their median. A cavity only softens the cube,
  so a jaw reads far below the others only where its pair crosses much more solid than theirs.

No fit is made: this says whether *any* cavity of the families reads like a sample, which no
choice of estimator can change. Both measures are ratios within a sample, so a casting's own
modulus (a common scale of its readings) does not move them.

``--air``: the surrogate has no sealed air, so the FEM itself reads six apex-+Y pyramids (the
true one among them) with the cavity sealed, at the calibration's E and δ₀ (12 grasps, about
5 minutes on 2 cores the first time, cached after).

    python bench/pattern_bounds.py [DATA] [--n 1000] [--gripper G20] [--seed 0] [--air]

DATA: a measurement table (default: the built-in G20 example); its samples of ``--gripper``
with the three centred pairs are printed.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from labcore.data import depths_by_location, load_measurements, median_depths
from labcore.geometry import parse_cavity
from labcore.measurement_model import load_calibration
from labcore.physics_estimation import family_specs
from labcore.physics_session import builtin_calibration
from labcore.surrogate import builtin_table

FAMILIES = ["sphere", "cube", "cuboid", "pyramid"]
#: apex +Y, base toward -Y as the example's M_pyramid (the first): bases nearer and farther
#: from the -Y face, larger and smaller
AIR_PYRAMIDS = ["pyramid:base=40,h=40,offset=-20,apex=+Y", "pyramid:base=40,h=30,offset=-15,apex=+Y",
                "pyramid:base=30,h=30,offset=-10,apex=+Y", "pyramid:base=40,h=20,offset=-10,apex=+Y",
                "pyramid:base=30,h=32,offset=-12,apex=+Y", "pyramid:base=46,h=20,offset=-8,apex=+Y"]


def measures(pairs: list[tuple[float, float]]) -> tuple[float, float]:
    """(asymmetry, low jaw) of one sample's readings, one (d₊, d₋) per pair."""
    vals = np.array([d for pair in pairs for d in pair])
    asym = max(abs(p - m) / (0.5 * (p + m)) for p, m in pairs)
    return float(asym), float(vals.min() / np.median(vals))


def family_bounds(table, model, n: int, rng) -> dict[str, list[tuple[float, float]]]:
    """family -> the (asymmetry, low jaw) of n random cavities over its table range."""
    out: dict[str, list[tuple[float, float]]] = {}
    for spec in family_specs(FAMILIES, table):
        lo, hi = np.asarray(spec.lo), np.asarray(spec.hi)
        for theta in lo + rng.random((n, len(lo))) * (hi - lo):
            cav = spec.cavity(theta)
            pairs = [tuple(float(model.measured_depth(d, 7.5)) for d in table.depths(cav, g, 7.5, model.e_mpa)[:2])
                     for g in table.groups]
            out.setdefault(spec.family, []).append(measures(pairs))
    return out


def sealed_air_rows(model, gripper: str) -> list[tuple[str, float, float]]:
    """(cavity, asymmetry, low jaw) of ``AIR_PYRAMIDS`` read by the FEM with sealed air (the
    cube's symmetries shared between grasps, as everywhere: ``plan_baseline``)."""
    from labcore.locations import parse_group
    from sim.baseline import Hypothesis, plan_baseline
    from sim.fem import Material
    from sim.response import response_curves

    rows = []
    for text in AIR_PYRAMIDS:
        cav = parse_cavity(text)
        plan = plan_baseline([Hypothesis("c", cav.family, cav)], [parse_group(f"{a}:center") for a in "XYZ"])
        curves = response_curves([(c, gripper, g.name) for c, g in plan.solves], None,
                                 Material(E=model.e_mpa, sealed_air=True), (5.0, 7.5), workers=2)
        pairs = []
        for e in plan.entries:
            dp, dm, _ = curves[e.solve].depths_at(7.5)
            pairs.append(tuple(float(model.measured_depth(v, 7.5)) for v in ((dm, dp) if e.swapped else (dp, dm))))
        rows.append((text, *measures(pairs)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="?", help="measurement table (default: the built-in G20 example)")
    ap.add_argument("--n", type=int, default=1000, help="random cavities per family (the pyramid: per orientation)")
    ap.add_argument("--gripper", default="G20")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration", help="calibration file (`calibrate model`); default: the shipped G20 one")
    ap.add_argument("--air", action="store_true", help="also six pyramids with the cavity sealed, by the FEM")
    args = ap.parse_args(argv)
    calibration = load_calibration(args.calibration) if args.calibration else builtin_calibration()
    try:
        model, _note = calibration.model_without_air(args.gripper)  # what the surrogate is read with
    except KeyError as exc:
        ap.error(str(exc).strip("'\""))
    table = builtin_table(args.gripper)
    print(f"{args.gripper}: E = {model.e_mpa:.3f} MPa, δ₀ = {model.offset_mm:.3f} mm ({args.calibration or 'shipped calibration'}); "
          f"{args.n} random cavities per family through {table.source}")
    bounds = family_bounds(table, model, args.n, np.random.default_rng(args.seed))
    print(f"\n{'family':8} {'asymmetry max':>14} {'low jaw min':>12} {'low jaw min where asymmetry > 0.2':>34}")
    for fam, rows in bounds.items():
        a, low = np.array(rows).T
        skew = low[a > 0.2]
        print(f"{fam:8} {a.max():14.3f} {low.min():12.3f} {(f'{skew.min():.3f}' if skew.size else '–'):>34}")
    if args.air:
        print("\nsealed air (FEM, at the same E and δ₀)")
        for text, asym, low in sealed_air_rows(model, args.gripper):
            print(f"{text:45} asymmetry {asym:.3f}  low jaw {low:.3f}")
    medians = median_depths(load_measurements(args.data))
    medians = medians[medians["gripper"] == args.gripper]
    print(f"\n{args.data or 'the example'}: samples read with {args.gripper} at the three centred pairs (medians)")
    for sample in dict.fromkeys(medians["sample"]):
        d = {loc.name: v for loc, v in depths_by_location(medians, sample, args.gripper).items()}
        if all(f"{s}{a}:center" in d for a in "XYZ" for s in "+-"):
            asym, low = measures([(d[f"+{a}:center"], d[f"-{a}:center"]) for a in "XYZ"])
            print(f"{sample:10} asymmetry {asym:.3f}  low jaw {low:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
