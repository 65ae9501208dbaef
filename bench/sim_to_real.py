"""Sim-to-real: the calibrated measurement model against the measured G20 depths (issue 11).

The honest protocol: the measurement model (labcore.stages.measurement_model: FEM depth at the
applied force for a fitted E, + offset δ₀, sealed air on/off) is calibrated on M_full and
M_sphere only, then predicts M_cuboid, M_cube and M_pyramid, which it never saw. Beside it,
the same model calibrated on all five cubes (in-sample). Four variants: plain (E only),
+air (E, sealed air), +offset (E, δ₀), +both; and the nominal model (E = 0.25 MPa, no
offset) for reference.

Printed: per cube and axis, the RMS relative error of its two jaws for every variant,
held-out beside in-sample; the overall held-out RMS on the jaws other than the pyramid's ±Y
pair (goal ≤ 15 %), and that pair on its own. Nothing is tuned per cube.

    python bench/sim_to_real.py [--no-air] [--workers N] [--mesh-scale 1] [--jaws] [--json out.json]

``--jaws``: also every jaw's reading beside what each variant, calibrated held-out, predicts
for the cube's true cavity (mm); the M_full rows are the solid cube's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from labcore.models.model_calibration import calibration_jaws
from labcore.core.data import load_measurements, load_samples, median_depths
from labcore.stages.measurement_model import NOMINAL, VARIANTS, fit_variant, predict
from sim.mesh import MeshSettings

CUBES = ["M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid"]
CALIBRATE_ON = ["M_full", "M_sphere"]
AXES = "XYZ"



def report(done: int, total: int, label: str) -> None:
    """FEM progress on stderr, one line per finished grasp."""
    print(f"  [{done}/{total}] {label}", file=sys.stderr, flush=True)

def rms(v) -> float:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else math.nan


def is_pyramid_y(j) -> bool:
    return j.sample == "M_pyramid" and j.location[1] == "Y"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--no-air", action="store_true", help="skip the sealed-air variants")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--mesh-scale", type=float, default=1.0)
    ap.add_argument("--jaws", action="store_true", help="print every jaw's reading beside the held-out predictions")
    ap.add_argument("--json", help="write all numbers here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    medians = median_depths(load_measurements())
    truth = {s: i.cavity for s, i in load_samples().items()}
    jaws = calibration_jaws(medians, {c: truth[c] for c in CUBES}, "G20", MeshSettings().scaled(args.mesh_scale),
                            air=not args.no_air, workers=args.workers, progress=report)
    train = [j for j in jaws if j.sample in CALIBRATE_ON]
    variants = [v for v in VARIANTS if not (args.no_air and VARIANTS[v][0])]
    meas = np.array([j.depth_mm for j in jaws])
    errors, models = {}, {}
    pred, _ = predict(jaws, NOMINAL)
    errors["nominal"] = {"held-out": (pred - meas) / meas}
    models["nominal"] = {"held-out": NOMINAL.to_dict()}
    for v in variants:
        errors[v], models[v] = {}, {}
        for name, subset in (("held-out", train), ("in-sample", jaws)):
            fit = fit_variant(subset, v)
            pred, _ = predict(jaws, fit.model)
            errors[v][name] = (pred - meas) / meas
            models[v][name] = {**fit.model.to_dict(), "interval95": fit.interval95}
    print(f"\ncalibrated on {' + '.join(CALIBRATE_ON)} (held-out) and on all five cubes (in-sample)")
    for v in errors:
        for name, m in models[v].items():
            ci = m.get("interval95", {})
            e_ci = ci.get("e_mpa")
            print(f"  {v:8} {name:9}: E = {m['e_mpa']:.3f} MPa" + (f" [{e_ci[0]:.3f}, {e_ci[1]:.3f}]" if e_ci else "")
                  + f", δ₀ = {m['offset_mm']:.3f} mm, sealed air {'on' if m['sealed_air'] else 'off'}")
    print("\nRMS relative error of the two jaws, per cube and axis: held-out / in-sample (* = calibration cube)")
    print(f"{'cube':10} {'axis':4} " + " ".join(f"{v:>15}" for v in errors))
    per = {}
    for c in CUBES:
        for a in AXES:
            idx = [k for k, j in enumerate(jaws) if j.sample == c and j.location[1] == a]
            cells = []
            for v in errors:
                ho = rms(errors[v]["held-out"][idx])
                ins = rms(errors[v]["in-sample"][idx]) if "in-sample" in errors[v] else math.nan
                per[f"{c}/{a}/{v}"] = {"held_out": ho, "in_sample": ins}
                cells.append(f"{100 * ho:6.1f}/{100 * ins:5.1f}%" if math.isfinite(ins) else f"{100 * ho:6.1f}%      ")
            star = "*" if c in CALIBRATE_ON else " "
            print(f"{c + star:10} {a:4} " + " ".join(f"{x:>15}" for x in cells))
    if args.jaws:
        _print_jaws(jaws, errors)
    summary = _summary(jaws, errors)
    print("\nRMS over jaws:                       " + " ".join(f"{v:>15}" for v in errors))
    for label, rows in summary.items():
        print(f"  {label:34} " + " ".join(f"{_fmt(rows[v])}" for v in errors))
    print(f"\ngoal: held-out RMS ≤ 15 % on the held-out jaws other than the pyramid's ±Y pair; "
          f"best variant: {min(variants, key=lambda v: summary['held-out cubes, w/o pyramid ±Y'][v][0]):s}")
    print(f"total {time.perf_counter() - t0:.1f} s")
    if args.json:
        out = {"calibrate_on": CALIBRATE_ON, "models": models, "per_cube_axis": per,
               "summary": {k: {v: list(x) for v, x in d.items()} for k, d in summary.items()},
               "jaws": [{"sample": j.sample, "location": j.location, "measured_mm": j.depth_mm,
                         **{f"{v}/{n}": float(e[k]) for v in errors for n, e in errors[v].items()}}
                        for k, j in enumerate(jaws)]}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def _summary(jaws, errors) -> dict:
    held = [k for k, j in enumerate(jaws) if j.sample not in CALIBRATE_ON]
    sets = {
        "held-out cubes, w/o pyramid ±Y": [k for k in held if not is_pyramid_y(jaws[k])],
        "pyramid ±Y pair alone": [k for k, j in enumerate(jaws) if is_pyramid_y(j)],
        "all 30 jaws": list(range(len(jaws))),
        "all, w/o pyramid ±Y (28 jaws)": [k for k, j in enumerate(jaws) if not is_pyramid_y(j)],
    }
    return {label: {v: (rms(errors[v]["held-out"][idx]),
                        rms(errors[v]["in-sample"][idx]) if "in-sample" in errors[v] else math.nan)
                    for v in errors} for label, idx in sets.items()}


def _print_jaws(jaws, errors) -> None:
    """Per jaw: the reading and each variant's held-out prediction for the true cavity (mm)."""
    print("\nper jaw, mm: the reading | each variant's held-out prediction for the cube's true cavity")
    print(f"{'cube':10} {'jaw':10} {'reading':>8} " + " ".join(f"{v:>8}" for v in errors))
    for k, j in enumerate(jaws):
        preds = " ".join(f"{j.depth_mm * (1 + errors[v]['held-out'][k]):8.3f}" for v in errors)
        print(f"{j.sample:10} {j.location:10} {j.depth_mm:8.3f} {preds}")


def _fmt(x) -> str:
    ho, ins = x
    return f"{100 * ho:6.1f}/{100 * ins:5.1f}%" if math.isfinite(ins) else f"{100 * ho:6.1f}%      "


if __name__ == "__main__":
    sys.exit(main())
