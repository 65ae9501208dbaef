"""Batch entry point: ``python -m labcore COMMAND``.

    estimate [DATA] [--out results.json] [--record run.rrd]   stage 2 on measurements
    squeeze / select / correct                                 FEM-backed (labcore.sim_commands)

Exit codes: 0 success, 2 bad input (message on stderr), 1 a failure while computing.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from .data import DataError, depths_by_location, load_measurements, load_samples, median_depths
from .estimation import EstimationResult, EstimationSettings, analytic_baseline, estimate, make_observations
from .geometry import Cavity
from .locations import GRIPPERS
from . import physics_command

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
err_console = Console(stderr=True)


class InputError(ValueError):
    """Bad command-line input: reported on stderr with exit code 2."""


@dataclass
class SampleEstimate:
    sample: str
    gripper: str
    result: EstimationResult
    mass_g: float | None
    truth: Cavity | None


# -- shared by the commands --------------------------------------------------------------
def progress_bar(total: int, description: str) -> Progress:
    """A progress bar on stderr; rich prints nothing animated when stderr is not a terminal."""
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[item]}"), TimeElapsedColumn(), console=err_console, transient=False,
    )


def baseline_for(medians, sample: str, gripper_name: str, baseline_sample: str | None, obs_locations):
    """Homogeneous depths per location: a measured calibration sample when given, else h_flat."""
    gripper = GRIPPERS[gripper_name]
    if baseline_sample is None:
        return analytic_baseline(obs_locations, gripper)
    base = depths_by_location(medians, baseline_sample, gripper_name)
    if not base:
        raise InputError(f"baseline sample {baseline_sample!r} has no readings with gripper {gripper_name}")
    missing = [loc.name for loc in obs_locations if loc not in base]
    if missing:
        raise InputError(f"baseline sample {baseline_sample!r} lacks {', '.join(missing)} for {sample}/{gripper_name}")
    return base


def load_inputs(data: str | None, samples_path: str | None):
    """Measurements (validated) and sample info; the built-in example when ``data`` is None."""
    df = load_measurements(data)
    samples = load_samples(samples_path) if (samples_path or data is None) else {}
    return df, samples


def estimate_all(df, samples, settings: EstimationSettings, baseline_sample: str | None = None,
                 use_progress: bool = True) -> list[SampleEstimate]:
    """Stage 2 for every (sample, gripper) in the table, with a progress bar."""
    medians = median_depths(df)
    keys = list(dict.fromkeys(zip(medians["sample"], medians["gripper"])))
    keys = [k for k in keys if k[0] != baseline_sample]
    out = []
    with progress_bar(len(keys), "estimate") as bar:
        task = bar.add_task("estimate", total=len(keys), item="")
        for sample, gripper_name in keys:
            bar.update(task, item=f"{sample}/{gripper_name}")
            depths = depths_by_location(medians, sample, gripper_name)
            base = baseline_for(medians, sample, gripper_name, baseline_sample, list(depths))
            obs = make_observations(depths, base)
            info = samples.get(sample)
            mass = info.mass_g if info else None
            res = estimate(obs, GRIPPERS[gripper_name], settings, mass)
            out.append(SampleEstimate(sample, gripper_name, res, mass, info.cavity if info else None))
            bar.advance(task)
    return out


def result_record(sample: str, gripper: str, cavity: Cavity, fit, extra: dict | None = None) -> dict:
    """One entry of the results JSON (the form shared by ``estimate`` and ``correct``)."""
    rec = {
        "sample": sample,
        "gripper": gripper,
        "family": cavity.family,
        "cavity": str(cavity),
        "params": {n: float(v) for n, v in zip(cavity.PARAMS, cavity.params())},
        "dimensions_mm": cavity.dimensions_mm(),
        "bic": fit.bic if fit is not None else None,
        "huber_weights": fit.huber_weights if fit is not None else {},
    }
    if extra:
        rec.update(extra)
    return rec


def estimate_record(e: SampleEstimate) -> dict:
    best = e.result.best
    extra = {
        "bic_by_family": e.result.bic_by_family(),
        "fits": {f: fit.summary() for f, fit in e.result.fits.items()},
        "pyramid_orientations": {k: v.bic for k, v in e.result.pyramid_fits.items()},
        "orientation_tie": e.result.orientation_tie,
        "energy_history": best.energy_history,
        "ratios": {o.location.name: o.ratio for o in e.result.observations},
        "mass_g": e.mass_g,
        "mass_volume_mm3": e.result.mass_volume_mm3,
    }
    if e.truth is not None:
        from .metrics import compare

        extra["truth"] = str(e.truth)
        extra["metrics"] = compare(best.cavity, e.truth)
    return result_record(e.sample, e.gripper, best.cavity, best, extra)


def _fmt_dims(d: dict) -> str:
    parts = []
    for k, v in d.items():
        if isinstance(v, list):
            parts.append(f"{k}={'x'.join(f'{x:.1f}' for x in v)}")
        elif isinstance(v, float):
            parts.append(f"{k}={v:.1f}")
        else:
            parts.append(f"{k}={v}")
    return ", ".join(parts) or "–"


def print_results(records: list[dict], title: str) -> None:
    table = Table(title=title)
    for col in ("sample", "gripper", "family", "dimensions (mm, full lengths)", "BIC", "truth"):
        table.add_column(col)
    for r in records:
        truth = r.get("truth", "")
        mark = "" if not truth else (" ✓" if r.get("metrics", {}).get("family_correct") else " ✗")
        table.add_row(r["sample"], r["gripper"], r["family"], _fmt_dims(r["dimensions_mm"]),
                      "" if r["bic"] is None else f"{r['bic']:.2f}", truth + mark)
    Console().print(table)


def write_json(path: str | None, payload: dict) -> None:
    if path is None:
        return
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2, allow_nan=True))
    tmp.replace(p)  # atomic: a crash never leaves half a results file


def settings_from_args(args) -> EstimationSettings:
    s = EstimationSettings(footprint=args.footprint, use_mass=not args.no_mass)
    if args.footprint < 1:
        raise InputError(f"--footprint must be ≥ 1, got {args.footprint}")
    return s


def record_estimates(path: str, estimates: list[SampleEstimate]) -> None:
    from . import recording

    rec = recording.open_recording(path)
    recording.log_cube(rec)
    for e in estimates:
        root = f"{e.sample}/{e.gripper}"
        recording.log_measurements(rec, root, e.result.observations, GRIPPERS[e.gripper])
        recording.log_estimation(rec, root, e.result)
        if e.truth is not None:
            recording.log_cavity(rec, f"world/{root}/truth", e.truth, [120, 120, 120, 120])
    recording.close_recording(rec)


# -- commands ----------------------------------------------------------------------------
def add_estimation_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", nargs="?", help="measurement table (CSV or Parquet); default: the built-in G20 example")
    p.add_argument("--samples", help="sample table (sample,mass_g[,cavity]); default with the example: the reference cubes")
    p.add_argument("--baseline-sample", help="use this measured homogeneous sample as the baseline depth (calibration)")
    p.add_argument("--no-mass", action="store_true", help="ignore sample masses (depth ratios only, as in the paper)")
    p.add_argument("--footprint", type=int, default=EstimationSettings.footprint,
                   help="n×n points per jaw footprint in the influence model (1 = jaw centre only, as in the paper)")
    p.add_argument("--out", help="write results JSON here")
    p.add_argument("--record", help="write a Rerun recording (.rrd) here")


def cmd_estimate(args) -> int:
    if args.model == "physics":
        return physics_command.run_estimate(args)
    df, samples = load_inputs(args.data, args.samples)
    if args.baseline_sample and args.baseline_sample not in set(df["sample"]):
        raise InputError(f"--baseline-sample {args.baseline_sample!r} is not a sample of the data")
    estimates = estimate_all(df, samples, settings_from_args(args), args.baseline_sample)
    records = [estimate_record(e) for e in estimates]
    print_results(records, "Stage 2 — estimated cavities")
    for e in estimates:
        if e.result.orientation_tie and e.result.best.family == "pyramid":
            err_console.print(f"note: {e.sample}/{e.gripper}: pyramid orientations {', '.join(e.result.orientation_tie)} "
                              "fit equally well; the base was put toward the softer jaw (README: stage 2)")
    write_json(args.out, {"command": "estimate", "settings": settings_from_args(args).to_dict(), "results": records})
    if args.record:
        record_estimates(args.record, estimates)
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m labcore", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("estimate", help="stage 2: cavity family and size from measured depths")
    add_estimation_arguments(p)
    physics_command.add_arguments(p)
    p.set_defaults(func=cmd_estimate)
    try:
        from . import calibrate_command, sim_commands, surrogate_command
    except ImportError as exc:  # the FEM commands need sim/ (gmsh, felupe)
        sim_commands = None
        _missing = str(exc)
    if sim_commands is not None:
        sim_commands.register(sub)
        calibrate_command.add_parser(sub)
        surrogate_command.add_parser(sub)
    else:
        for name in ("squeeze", "select", "correct", "calibrate", "surrogate"):
            q = sub.add_parser(name, help=f"(unavailable: {_missing})")
            q.set_defaults(func=lambda a, m=_missing: _unavailable(m))
    return parser


def _unavailable(reason: str) -> int:
    err_console.print(f"error: this command needs the FEM engine, which failed to import: {reason}")
    return EXIT_FAILURE


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or EXIT_OK)
    except (InputError, DataError, ValueError, FileNotFoundError) as exc:
        err_console.print(f"error: {exc}", markup=False, highlight=False)
        return EXIT_BAD_INPUT


