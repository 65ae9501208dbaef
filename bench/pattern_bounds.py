"""Which jaw patterns can a cavity produce at all? The extremes of two pattern measures over
every family's whole table range, read through the shipped surrogate table on the calibrated
measurement model, beside a table's measured samples (issue 11, item 8).

- asymmetry: the largest |d₊ − d₋| / mean(d₊, d₋) of a pair. The centred sphere, cube and
  cuboid are mirror-symmetric in every pair (0); only the pyramid reads its two jaws apart.
- low jaw: the lowest of the six readings over their median. A cavity only softens the cube,
  so a jaw reads far below the others only where its pair crosses much more solid than theirs.

Both are ratios within one sample; their extremes over the family's bounds are searched by a
Sobol sample and differential evolution (scipy; one pyramid orientation stands for all six, the
measures being the same under the cube's rotations). No fit is made: this says whether *any* cavity of the families reads like
a sample, which no choice of estimator can change. The ratios depend on the measurement model
only through the share of the offset δ₀ in a reading, so they are also given with the FEM part
scaled by a casting's own modulus (the calibration's per-sample spread, ±2σ) and with δ₀ = 0.

``--air``: the surrogate has no sealed air, so the FEM itself reads six apex-+Y pyramids (the
true one among them) with the cavity sealed, at the E and δ₀ of the calibration's sealed-air
variant (12 grasps, about 5 minutes on 2 cores the first time, cached after).

    python bench/pattern_bounds.py [DATA] [--gripper G20] [--calibration FILE] [--seed 0]
                                   [--air] [--workers N]

DATA: a measurement table (default: the built-in G20 example); its samples of ``--gripper``
with the three centred pairs are printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
from scipy.optimize import differential_evolution
from scipy.stats import qmc

from labcore.core.data import depths_by_location, load_measurements, median_depths
from labcore.core.geometry import parse_cavity
from labcore.core.locations import parse_group
from labcore.stages.measurement_model import MeasurementModel, load_calibration
from labcore.stages.physics_estimation import family_specs
from labcore.models.physics_session import builtin_calibration
from labcore.stages.surrogate import builtin_table
from sim.baseline import Hypothesis, plan_baseline
from sim.fem import Material
from sim.response import response_curves

FAMILIES = ["sphere", "cube", "cuboid", "pyramid"]
AXES = "XYZ"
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


def readings(table, model: MeasurementModel, cavity, fem_scale: float = 1.0) -> list[tuple[float, float]]:
    """The three centred pairs' readings at F_MAX: δ₀ + (FEM depth × ``fem_scale``)."""
    return [tuple(float(model.measured_depth(fem_scale * d, 7.5))
                  for d in table.depths(cavity, f"{a}:center", 7.5, model.e_mpa)[:2]) for a in AXES]


def extremes(table, model, spec, fem_scale: float, seed: int) -> tuple[float, float]:
    """(largest asymmetry, lowest low jaw) of ``spec``'s cavities over its bounds: a Sobol
    sample of 2048 cavities, then differential evolution started from the sample's best 40
    (DE alone, from its own start, missed the cube family's flat plates on the G25 table)."""
    lo, hi = np.asarray(spec.lo, float), np.asarray(spec.hi, float)
    m = lambda theta: measures(readings(table, model, spec.cavity(theta), fem_scale))
    pts = lo + qmc.Sobol(len(lo), seed=seed).random(2048) * (hi - lo)
    values = np.array([m(p) for p in pts])
    out = []
    for k, sign in ((0, -1.0), (1, 1.0)):  # maximise the asymmetry, minimise the low jaw
        f = lambda t, k=k, sign=sign: sign * m(t)[k]
        start = pts[np.argsort(sign * values[:, k])[:40]]
        res = differential_evolution(f, list(zip(lo, hi)), init=start, seed=seed, tol=1e-7, maxiter=300)
        out.append(sign * min(res.fun, float(np.min(sign * values[:, k]))))
    return out[0], out[1]


def sealed_air_rows(model: MeasurementModel, gripper: str, workers: int | None) -> list[tuple[str, float, float]]:
    """(cavity, asymmetry, low jaw) of ``AIR_PYRAMIDS`` read by the FEM with sealed air (the
    cube's symmetries shared between grasps, as everywhere: ``plan_baseline``)."""
    rows = []
    for text in AIR_PYRAMIDS:
        cav = parse_cavity(text)
        plan = plan_baseline([Hypothesis("c", cav.family, cav)], [parse_group(f"{a}:center") for a in AXES])
        curves = response_curves([(c, gripper, g.name) for c, g in plan.solves], None,
                                 Material(E=model.e_mpa, sealed_air=True), (5.0, 7.5), workers=workers)
        pairs = []
        for e in plan.entries:
            dp, dm, _ = curves[e.solve].depths_at(7.5)
            pairs.append(tuple(float(model.measured_depth(v, 7.5)) for v in ((dm, dp) if e.swapped else (dp, dm))))
        rows.append((text, *measures(pairs)))
    return rows


def sealed_variant(calibration, gripper: str) -> tuple[str, MeasurementModel] | None:
    """The calibration's best-BIC variant with sealed air for ``gripper`` (None: none fitted)."""
    fits = {k: v for k, v in calibration.fits.get(gripper, {}).items()
            if isinstance(v, dict) and v.get("model", {}).get("sealed_air")}
    if not fits:
        return None
    name = min(fits, key=lambda k: fits[k]["bic"])
    return name, MeasurementModel.from_dict(fits[name]["model"])


def print_samples(data, gripper: str) -> None:
    medians = median_depths(load_measurements(data))
    medians = medians[medians["gripper"] == gripper]
    print(f"\n{data or 'the example'}: samples read with {gripper} at the three centred pairs (medians)")
    for sample in dict.fromkeys(medians["sample"]):
        d = {loc.name: v for loc, v in depths_by_location(medians, sample, gripper).items()}
        if all(f"{s}{a}:center" in d for a in AXES for s in "+-"):
            asym, low = measures([(d[f"+{a}:center"], d[f"-{a}:center"]) for a in AXES])
            print(f"{sample:10} asymmetry {asym:.3f}  low jaw {low:.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="?", help="measurement table (default: the built-in G20 example)")
    ap.add_argument("--gripper", default="G20")
    ap.add_argument("--calibration", help="calibration file (`calibrate model`); default: the shipped G20 one")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--air", action="store_true", help="also six pyramids with the cavity sealed, by the FEM")
    ap.add_argument("--workers", type=int, default=None, help="FEM processes for --air (default: one per core)")
    args = ap.parse_args(argv)
    calibration = load_calibration(args.calibration) if args.calibration else builtin_calibration()
    try:
        model, _note = calibration.model_without_air(args.gripper)  # what the surrogate is read with
    except KeyError as exc:
        ap.error(str(exc).strip("'\""))
    table = builtin_table(args.gripper)
    spread = model.sample_rel_error
    scales = {"calibrated": (model, 1.0)}
    if spread > 0:  # the calibration measured a per-sample spread: a casting's own modulus
        scales.update({f"FEM ×{1 + 2 * spread:.2f}": (model, 1 + 2 * spread),
                       f"FEM ×{1 - 2 * spread:.2f}": (model, 1 - 2 * spread)})
    scales["δ₀ = 0"] = (dataclasses.replace(model, offset_mm=0.0), 1.0)
    print(f"{args.gripper}: E = {model.e_mpa:.3f} MPa, δ₀ = {model.offset_mm:.3f} mm, per-sample spread "
          f"{100 * spread:.1f} % ({args.calibration or 'shipped calibration'}); {table.source}")
    print("\nlargest asymmetry / lowest low jaw over each family's table range (Sobol sample + differential evolution)")
    print(f"{'family':8} " + " ".join(f"{k:>16}" for k in scales))
    specs = {}
    for spec in family_specs(FAMILIES, table):
        specs.setdefault(spec.family, spec)  # one pyramid orientation stands for all six
    for fam, spec in specs.items():
        cells = [extremes(table, m, spec, s, args.seed) for m, s in scales.values()]
        print(f"{fam:8} " + " ".join(f"{a:7.3f} / {low:5.3f} " for a, low in cells))
    if args.air:
        found = sealed_variant(calibration, args.gripper)
        if found is None:
            print("\nsealed air: the calibration fitted no variant with sealed air")
        else:
            name, air_model = found
            print(f"\nsealed air (FEM; the calibration's {name}: E = {air_model.e_mpa:.3f} MPa, "
                  f"δ₀ = {air_model.offset_mm:.3f} mm)")
            for text, asym, low in sealed_air_rows(air_model, args.gripper, args.workers):
                print(f"{text:45} asymmetry {asym:.3f}  low jaw {low:.3f}")
    print_samples(args.data, args.gripper)
    return 0


if __name__ == "__main__":
    sys.exit(main())
