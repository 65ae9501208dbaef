"""``python -m labcore calibrate model [DATA]``: fit the physics model's measurement model on
reference samples and write a calibration file (values, 95 % intervals, residuals).

    python -m labcore calibrate model [DATA] [--samples TABLE] [--on M_full,M_sphere]
                                      [--out calibration.json] [--no-air] [--workers N]

``calibrate`` is one command (its parser is in ``hardware.commands``, beside the bench's
gripper, hand-eye and camera kinds); this module adds the model kind's options and runs it
(the work is ``labcore.models.model_calibration``).
"""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from ..core.errors import InputError
from ..stages.measurement_model import VARIANTS, Calibration
from ..models.model_calibration import calibrate
from ..core.outputs import check_output_path
from .console import EXIT_OK, progress_reporter, say
from .options import fem_config, gripper_arg, name_list

#: the options only the model kind takes, with their defaults (the bench kinds refuse them)
MODEL_ONLY = {"data": None, "samples": None, "on": None, "no_air": False, "out": None, "workers": None,
              "mesh_scale": 1.0, "no_cache": False}


def add_model_arguments(c) -> None:
    """The model kind's options on the one ``calibrate`` parser."""
    c.add_argument("data", nargs="?", help="model: measurement table; default: the built-in G20 example")
    g = c.add_argument_group("model (the physics model's measurement model)")
    g.add_argument("--samples", help="sample table with the true cavities (sample,mass_g,cavity); default with the "
                                     "example: the reference cubes")
    g.add_argument("--on", help="comma-separated samples to calibrate on (default: every sample with a known cavity)")
    g.add_argument("--no-air", action="store_true", help="skip the sealed-air variants (fewer FEM solves)")
    g.add_argument("--out", help="calibration file to write (default calibration.json)")
    g.add_argument("--workers", type=int, default=None, help="local FEM processes (default: all cores)")
    g.add_argument("--mesh-scale", type=float, default=1.0, help="scale all element sizes (default 1)")
    g.add_argument("--no-cache", action="store_true", help="do not read or write the grasp cache")


def bench_kind_misuse(args) -> str | None:
    """The model-only option given to a bench kind, if any."""
    for name, default in MODEL_ONLY.items():
        if getattr(args, name, default) != default:
            return f"calibrate {args.what}: {'DATA' if name == 'data' else '--' + name.replace('_', '-')} " \
                   "is an option of `calibrate model` only"
    return None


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
        for key, which in (("validation", cal.selected[g]), ("air_free_validation", "the variant without air")):
            if key in fits:
                console.print(validation_text(fits[key], which))


def validation_text(v: dict, which: str) -> str:
    """One paragraph on a held-out validation (``measurement_model.validate``)."""
    per = ", ".join(f"{s} {100 * m:+.1f} %" for s, m in v["sample_median_rel"].items())
    return (f"held out ({which}): {', '.join(v['samples'])}: RMS {100 * v['rms_rel']:.1f} % over {v['n']} jaws; "
            f"each sample's median error {per}; model error {100 * v['sample_rel_error']:.1f} % per sample, "
            f"{100 * v['model_rel_error']:.1f} % per jaw (kept in the file: they widen every estimate's intervals)")


def run(args) -> int:
    on = name_list(args.on, "--on") if args.on is not None else None
    grippers = [gripper_arg(g).name for g in name_list(args.gripper, "--gripper")] if args.gripper is not None else None
    if args.out_dir != "calibrations":
        raise InputError("calibrate model: --out-dir is for the bench kinds; give the file with --out")
    if args.bench or args.gap_only or args.force_only:
        raise InputError("calibrate model: --bench, --gap and --force are for the bench kinds; the model is fitted "
                         "on measured data (DATA)")
    args.young, args.sealed_air, args.cache_dir = None, False, None  # fem_config's other options
    settings, _material, cache = fem_config(args)
    out = args.out or "calibration.json"
    check_output_path(out, "--out")  # before the FEM work
    with progress_reporter("calibrate model") as progress:
        cal = calibrate(args.data, args.samples, on, grippers, air=not args.no_air, settings=settings,
                        workers=args.workers, progress=progress, cache=cache)
    cal.save(out)
    print_calibration(cal, Console())
    for note in cal.notes:
        say(f"note: {note}")
    for g, fits in cal.fits.items():
        for line in fits.get("failed_rungs", []):
            say(f"warning: {g}: FEM rung failed and left out: {line}")
    for g, (variant, m) in cal.air_free.items():
        say(f"note: {g}: the selected {cal.selected[g]} seals air, which the surrogate and stage-1 tables do not "
            f"model: they use the best variant without air, {variant} (E = {m.e_mpa:.3f} MPa, δ₀ = {m.offset_mm:.3f} mm), "
            "kept in the file beside it")
    say(f"wrote {out}")
    return EXIT_OK
