"""``python -m labcore calibrate model DATA``: fit the measurement model on reference samples.

    python -m labcore calibrate model [DATA] [--samples TABLE] [--on M_full,M_sphere]
                                      [--out calibration.json] [--no-air] [--workers N]

Every sample named by ``--on`` (default: every sample of the sample table with a known
cavity) is replayed in FEM at its measured grasps: one force–squeeze response curve per
unique grasp (``sim.response``; the cube's symmetries shared, cached). The measurement
model (``labcore.measurement_model``) is fitted in its four variants (plain, +air, +offset,
+both) and the one with the lowest BIC is written, with values, 95 % intervals and every
jaw's residual, to the calibration file that ``estimate --model physics`` reads.
"""

from __future__ import annotations

import argparse
import math

from rich.console import Console
from rich.table import Table

from sim.baseline import Hypothesis, plan_baseline
from sim.cache import engine_digest
from sim.fem import Material
from sim.mesh import MeshSettings
from sim.response import FORCE_LADDER_N, AirResponse, response_curves

from .data import load_measurements, load_samples, median_depths
from .locations import parse_group, parse_location
from .measurement_model import VARIANTS, Calibration, CalibrationJaw, fit_all, select_variant

EXIT_OK = 0
out_console, err_console = Console(), Console(stderr=True)
#: [choice] E of the sealed-air curves: the air's share is interpolated in log E between them
AIR_E_MPA = (0.3, 0.7)


def calibration_jaws(medians, cavities: dict, gripper: str, settings=None, air: bool = True,
                     workers: int | None = None, progress=None, cache=True) -> list[CalibrationJaw]:
    """One ``CalibrationJaw`` per measured jaw of ``cavities`` (sample -> true cavity) with
    ``gripper``: FEM response curves solved (or read from the cache) for the unique grasps."""
    sel = medians[(medians["gripper"] == gripper) & medians["sample"].isin(list(cavities))]
    if sel.empty:
        raise ValueError(f"no readings with gripper {gripper} for the samples {', '.join(cavities)}")
    groups = sorted({parse_location(loc).group.name for loc in sel["location"]})
    hyps = [Hypothesis(s, c.family, c) for s, c in cavities.items()]
    plan = plan_baseline(hyps, [parse_group(g) for g in groups])
    reqs = [(c, gripper, g.name) for c, g in plan.solves]
    plain = response_curves(reqs, settings=settings, ladder=FORCE_LADDER_N, workers=workers, progress=progress,
                            cache=cache)
    forces = sorted({float(f) for f in sel["force_n"].fillna(7.5)})
    airs = {}
    if air:
        ladder = tuple(sorted({round(0.67 * forces[0], 3), *forces}))
        cav_idx = [k for k, (c, _g) in enumerate(plan.solves) if c.family != "none"]
        per_e = [response_curves([reqs[k] for k in cav_idx], settings=settings,
                                 material=Material(E=e, sealed_air=True), ladder=ladder, workers=workers,
                                 progress=progress, cache=cache) for e in AIR_E_MPA]
        for j, k in enumerate(cav_idx):
            airs[k] = AirResponse([curves[j] for curves in per_e])
    entry = {(e.hypothesis, e.group): e for e in plan.entries}
    jaws = []
    for r in sel.itertuples():
        loc = parse_location(r.location)
        e = entry[(r.sample, loc.group.name)]
        sign = -loc.sign if e.swapped else loc.sign
        force = 7.5 if (r.force_n is None or math.isnan(r.force_n)) else float(r.force_n)
        jaws.append(CalibrationJaw(r.sample, gripper, r.location, force, float(r.depth_mm), plain[e.solve], sign,
                                   airs.get(e.solve)))
    return jaws


def _failed_rungs(jaws) -> list[str]:
    out = set()
    for j in jaws:
        for resp in (j.response, j.air_response):
            for c in getattr(resp, "curves", [resp]) if resp is not None else []:
                for f, err in c.failed:
                    out.add(f"{c.cavity} {c.group} {f:g} N: {err}")
    return sorted(out)


def calibrate(data, samples_path, on, grippers=None, air=True, settings=None, workers=None, progress=True,
              cache=True, variants=None) -> Calibration:
    df = load_measurements(data)
    samples = load_samples(samples_path) if (samples_path or data is None) else {}
    known = {s: i.cavity for s, i in samples.items() if i.cavity is not None}
    names = on or [s for s in dict.fromkeys(df["sample"]) if s in known]
    unknown = [s for s in names if s not in known]
    if unknown:
        raise ValueError(f"--on: {', '.join(unknown)} has no known cavity in the sample table "
                         "(the calibration needs the true cavity of each sample)")
    if not names:
        raise ValueError("no sample of the data has a known cavity: give a sample table with a 'cavity' column")
    medians = median_depths(df)
    grippers = grippers or list(dict.fromkeys(medians["gripper"]))
    settings = settings or MeshSettings()
    cal = Calibration({}, samples=list(names), engine=engine_digest(), mesh=settings.to_dict(),
                      source=str(data or "built-in example"))
    for g in grippers:
        jaws = calibration_jaws(medians, {s: known[s] for s in names}, g, settings, air, workers, progress, cache)
        fits = fit_all(jaws, variants)
        best = select_variant(fits)
        cal.models[g] = best.model
        cal.selected[g] = best.variant
        cal.fits[g] = {k: f.summary() for k, f in fits.items()}
        cal.fits[g]["failed_rungs"] = _failed_rungs(jaws)
    return cal


def print_calibration(cal: Calibration, console) -> None:
    for g, fits in cal.fits.items():
        t = Table(title=f"Measurement model, {g} (calibrated on {', '.join(cal.samples)})")
        for c in ("variant", "E (MPa) [95 %]", "δ₀ (mm) [95 %]", "RMS rel.", "BIC", ""):
            t.add_column(c)
        for v, f in fits.items():
            if v not in VARIANTS:
                continue
            e, ci = f["estimate"], f["interval95"]
            off = (f"{e['offset_mm']:.3f} [{ci['offset_mm'][0]:.3f}, {ci['offset_mm'][1]:.3f}]"
                   if "offset_mm" in e else "0 (fixed)")
            t.add_row(v, f"{e['e_mpa']:.3f} [{ci['e_mpa'][0]:.3f}, {ci['e_mpa'][1]:.3f}]", off,
                      f"{100 * f['rms_rel']:.1f} %", f"{f['bic']:.2f}", "← selected" if v == cal.selected[g] else "")
        console.print(t)
        sel = fits[cal.selected[g]]
        r = Table(title=f"Residuals of the selected variant ({cal.selected[g]})")
        for c in ("sample", "jaw", "measured", "model", "rel. error", "Huber weight"):
            r.add_column(c)
        for row in sel["residuals"]:
            r.add_row(row["sample"], row["location"], f"{row['measured_mm']:.3f}", f"{row['predicted_mm']:.3f}",
                      f"{100 * row['rel_error']:+.1f} %", f"{row['huber_weight']:.2f}")
        console.print(r)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="fit the measurement model (E, offset, sealed air) on reference samples")
    sub = p.add_subparsers(dest="what", required=True)
    q = sub.add_parser("model", help="calibrate the measurement model and write a calibration file")
    q.add_argument("data", nargs="?", help="measurement table; default: the built-in G20 example")
    q.add_argument("--samples", help="sample table with the true cavities (sample,mass_g,cavity); default with the "
                                     "example: the reference cubes")
    q.add_argument("--on", help="comma-separated samples to calibrate on (default: every sample with a known cavity)")
    q.add_argument("--gripper", action="append", help="only this gripper (repeatable; default: all in the data)")
    q.add_argument("--no-air", action="store_true", help="skip the sealed-air variants (fewer FEM solves)")
    q.add_argument("--out", default="calibration.json", help="calibration file to write (default calibration.json)")
    q.add_argument("--workers", type=int, default=None, help="local FEM processes (default: all cores)")
    q.add_argument("--mesh-scale", type=float, default=1.0, help="scale all element sizes (default 1)")
    q.add_argument("--no-cache", action="store_true", help="do not read or write the grasp cache")
    q.set_defaults(func=run)


def run(args) -> int:
    on = [s.strip() for s in args.on.split(",") if s.strip()] if args.on else None
    cal = calibrate(args.data, args.samples, on, args.gripper, air=not args.no_air,
                    settings=MeshSettings().scaled(args.mesh_scale), workers=args.workers, progress=True,
                    cache=not args.no_cache)
    cal.save(args.out)
    print_calibration(cal, out_console)
    for g, fits in cal.fits.items():
        for line in fits.get("failed_rungs", []):
            err_console.print(f"warning: {g}: FEM rung failed and left out: {line}", markup=False)
    print(f"wrote {args.out}")
    return EXIT_OK
