"""``estimate --model physics``: stage 2 through the calibrated FEM surrogate (issue 11).

The session-level glue between the measurement table, the calibration file, the surrogate
table and ``labcore.physics_estimation``: it picks the table and the measurement model for
each gripper, says so when either is a fallback (another gripper's calibration, a table
built by another FEM engine), prints the families with their probabilities and every
dimension with its 95 % interval, and writes the JSON.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from rich.console import Console
from rich.table import Table

from .data import depths_by_location, load_measurements, load_samples, median_depths
from .estimation import Observation
from .locations import GRIPPERS
from .measurement_model import NOMINAL, Calibration, MeasurementModel, load_calibration
from .physics_estimation import PhysicsResult, PhysicsSettings, estimate_physics
from .surrogate import SurrogateTable, builtin_table

try:  # the FEM engine's digest versions the tables; labcore works without sim installed
    from sim.cache import engine_digest
except ImportError:  # pragma: no cover - exercised only without the FEM extras
    engine_digest = None

MODELS = ("physics", "influence")
#: [choice] estimate: physics (on the example it names the families from depths alone and sizes the
#: held-out cubes better than the influence model, README); correct: influence (the paper's
#: IRLS) until the FEM Gauss–Newton has been run on more than the example
DEFAULT_MODEL = "physics"
DEFAULT_CORRECT_MODEL = "influence"
out_console, err_console = Console(), Console(stderr=True)
BUILTIN_CALIBRATION = "calibration_G20.json"


@dataclass
class PhysicsEstimate:
    sample: str
    gripper: str
    result: PhysicsResult
    truth: object | None
    seconds: float
    notes: list[str]


def builtin_calibration() -> Calibration:
    """The calibration shipped with the package: the built-in G20 example, fitted on M_full
    and M_sphere only (``calibrate model --on M_full,M_sphere``), so the other three cubes
    stay held out."""
    ref = resources.files("labcore").joinpath("data", BUILTIN_CALIBRATION)
    return Calibration.from_dict(json.loads(ref.read_text()), f"labcore/data/{BUILTIN_CALIBRATION}")


def model_for(cal: Calibration | None, gripper: str) -> tuple[MeasurementModel, list[str]]:
    """The measurement model for ``gripper`` and notes on any fallback."""
    if cal is None:
        return NOMINAL, [f"{gripper}: no calibration: nominal model (E = 0.25 MPa, no offset)"]
    if gripper in cal.models:
        return cal.models[gripper], []
    other = next(iter(cal.models))
    return cal.models[other], [f"{gripper}: the calibration has no {gripper} model; using {other}'s (E is the material's, "
                               f"δ₀ the bench's): run `python -m labcore calibrate model DATA` on {gripper} readings"]


def table_for(gripper: str, path: str | None) -> tuple[SurrogateTable, list[str]]:
    table = SurrogateTable.load(path) if path else builtin_table(gripper)
    notes = []
    if engine_digest is not None:
        msg = table.engine_mismatch(engine_digest())
        if msg:
            notes.append(msg)
    return table, notes


def estimate_samples(df, samples, calibration: Calibration | None, table_path: str | None = None,
                     settings: PhysicsSettings | None = None) -> list[PhysicsEstimate]:
    settings = settings or PhysicsSettings()
    medians = median_depths(df)
    out = []
    for sample, gname in dict.fromkeys(zip(medians["sample"], medians["gripper"])):
        gripper = GRIPPERS[gname]
        depths = depths_by_location(medians, sample, gname)
        sel = medians[(medians["sample"] == sample) & (medians["gripper"] == gname)]
        force = {r.location: (7.5 if r.force_n is None or math.isnan(r.force_n) else float(r.force_n))
                 for r in sel.itertuples()}
        obs = [Observation(loc, d, gripper.h_flat()) for loc, d in sorted(depths.items())]
        model, notes = model_for(calibration, gname)
        table, tnotes = table_for(gname, table_path)
        t0 = time.perf_counter()
        info = samples.get(sample)
        res = estimate_physics(obs, gripper, table, model, settings, forces=[force[o.location.name] for o in obs],
                               mass_g=info.mass_g if info else None)
        out.append(PhysicsEstimate(sample, gname, res, info.cavity if info else None, time.perf_counter() - t0,
                                   notes + tnotes + res.warnings))
    return out


def _dims_with_intervals(fit) -> str:
    full = {"r": ("r", 1), "s": ("a", 2), "z": ("z", 2), "ax": ("x", 2), "ay": ("y", 2), "az": ("z", 2),
            "b": ("base", 2), "c": ("offset", 1), "h": ("h", 1)}
    vals = dict(zip(*fit_report(fit)))
    parts = []
    for k, v in vals.items():
        name, m = full.get(k, (k, 1))
        lo, hi = fit.interval95.get(k, (math.nan, math.nan))
        parts.append(f"{name}={m * v:.1f} [{m * lo:.1f}, {m * hi:.1f}]")
    if fit.family == "pyramid":
        parts.append(f"apex={fit.cavity.orientation}")
    return ", ".join(parts) or "–"


def fit_report(fit):
    """(names, values) of the reported dimensions (half-lengths; pyramid b, c, h)."""
    if fit.family == "pyramid":
        p = fit.cavity
        return ("b", "c", "h"), (p.b1, p.c, p.h)
    return tuple(fit.std), tuple(float(v) for v in fit.theta)


def record(e: PhysicsEstimate) -> dict:
    best = e.result.best
    names, vals = fit_report(best)
    rec = {
        "sample": e.sample, "gripper": e.gripper, "model": "physics", "family": best.family,
        "cavity": str(best.cavity), "dimensions_mm": best.cavity.dimensions_mm(),
        "params": dict(zip(names, map(float, vals))),
        "interval95": {k: list(v) for k, v in best.interval95.items()}, "std": best.std,
        "family_probabilities": e.result.probabilities(), "bic_by_family": e.result.bic_by_family(),
        "bic": best.bic, "huber_weights": best.huber_weights, "residuals": best.residuals,
        "extrapolated": best.extrapolated, "fits": {f: fit.summary() for f, fit in e.result.fits.items()},
        "pyramid_orientations": {k: v.bic for k, v in e.result.pyramid_fits.items()},
        "measurement_model": e.result.model.to_dict(), "notes": e.notes, "seconds": e.seconds,
    }
    if e.truth is not None:
        from .metrics import compare

        rec["truth"] = str(e.truth)
        rec["metrics"] = compare(best.cavity, e.truth)
    return rec


def print_estimates(estimates: list[PhysicsEstimate]) -> None:
    t = Table(title="Stage 2 (physics: calibrated FEM surrogate) — estimated cavities")
    for c in ("sample", "gripper", "family (p)", "dimensions, mm [95 %]", "other families", "truth"):
        t.add_column(c)
    for e in estimates:
        best = e.result.best
        probs = e.result.probabilities()
        others = ", ".join(f"{k} {v:.2f}" for k, v in sorted(probs.items(), key=lambda kv: -kv[1])
                           if k != best.family and v >= 0.005)
        truth = str(e.truth) if e.truth is not None else ""
        if e.truth is not None:
            truth += " ✓" if e.truth.family == best.family else " ✗"
        flag = " (extrapolated)" if best.extrapolated else ""
        t.add_row(e.sample, e.gripper, f"{best.family} ({probs.get(best.family, 0):.2f})",
                  _dims_with_intervals(best) + flag, others or "–", truth)
    out_console.print(t)
    for note in dict.fromkeys(n for e in estimates for n in e.notes):
        err_console.print(f"note: {note}", markup=False, highlight=False, soft_wrap=True)


def add_arguments(p, default: str | None = None) -> None:
    """``--model`` and ``--calibration`` for ``estimate`` and ``correct``."""
    default = default or DEFAULT_MODEL
    p.add_argument("--model", choices=MODELS, default=default,
                   help=f"stage-2 forward model (default {default}): physics = the calibrated FEM surrogate, "
                        "influence = the paper's ρ̂ = 1 + ψ·exp(−d/λ_b)")
    p.add_argument("--calibration", help="calibration file from `calibrate model` (default: the built-in G20 "
                                         "calibration, fitted on M_full and M_sphere of the example)")
    p.add_argument("--surrogate", help="surrogate table file (default: the built-in table of the gripper)")
    p.add_argument("--uncalibrated", action="store_true", help="physics with the nominal model (E = 0.25 MPa, no offset)")
    p.add_argument("--with-mass", action="store_true", help="physics: add the sample mass as one more residual "
                                                            "(off by default: families from depths alone)")


def calibration_from_args(args) -> Calibration | None:
    if getattr(args, "uncalibrated", False):
        return None
    return load_calibration(args.calibration) if args.calibration else builtin_calibration()


def run_estimate(args) -> int:
    df = load_measurements(args.data)
    samples = load_samples(args.samples) if (args.samples or args.data is None) else {}
    if getattr(args, "baseline_sample", None):
        err_console.print("note: --baseline-sample is not used by the physics model (the measurement model "
                          "replaces the baseline ratio)", markup=False)
    estimates = estimate_samples(df, samples, calibration_from_args(args), args.surrogate,
                                 PhysicsSettings(use_mass=bool(getattr(args, "with_mass", False))))
    print_estimates(estimates)
    if args.out:
        p = Path(args.out)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(json.dumps({"command": "estimate", "model": "physics", "results": [record(e) for e in estimates]},
                                  indent=2, allow_nan=True))
        tmp.replace(p)
    if args.record:
        err_console.print("note: --record is not yet written by the physics model", markup=False)
    return 0


def run_correct(args) -> int:
    """``correct --model physics``: stage 2 through the surrogate, then Gauss–Newton on θ with
    FEM residuals (labcore.physics_correction); before/after fits printed and in the JSON."""
    from sim.mesh import MeshSettings  # the FEM engine is optional for labcore (see the import guard above)
    from sim.response import FemResponseSimulator

    from .physics_correction import correct_physics

    df = load_measurements(args.data)
    samples = load_samples(args.samples) if (args.samples or args.data is None) else {}
    estimates = estimate_samples(df, samples, calibration_from_args(args), args.surrogate,
                                 PhysicsSettings(use_mass=bool(getattr(args, "with_mass", False))))
    sim = FemResponseSimulator(MeshSettings().scaled(getattr(args, "mesh_scale", 1.0)),
                               workers=getattr(args, "workers", None), progress=True)
    records = []
    t = Table(title="Stage 3 (physics): Gauss–Newton on the calibrated FEM")
    for c in ("sample", "estimate", "corrected", "kept", "FEM misfit before → after (RMS rel.)", "truth"):
        t.add_column(c)
    for e in estimates:
        best = e.result.best
        table, _ = table_for(e.gripper, args.surrogate)
        corr = correct_physics(best, e.result.observations, GRIPPERS[e.gripper], table, e.result.model, sim,
                               max_iterations=args.iterations if getattr(args, "iterations", 1) > 1 else 4)
        rec = record(e)
        rec["correction"] = corr.summary()
        rec["cavity"], rec["dimensions_mm"] = str(corr.cavity), corr.cavity.dimensions_mm()
        if e.truth is not None:
            from .metrics import compare

            rec["metrics_stage2"], rec["metrics"] = rec.get("metrics"), compare(corr.cavity, e.truth)
        records.append(rec)
        t.add_row(e.sample, str(best.cavity), str(corr.cavity), corr.kept,
                  f"{100 * corr.rms_before:.1f} % → {100 * corr.rms_after:.1f} %", str(e.truth or ""))
        for w in corr.warnings:
            err_console.print(f"note: {e.sample}/{e.gripper}: {w}", markup=False, soft_wrap=True)
    out_console.print(t)
    if args.out:
        Path(args.out).write_text(json.dumps({"command": "correct", "model": "physics", "results": records},
                                             indent=2, allow_nan=True))
    return 0
