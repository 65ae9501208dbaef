"""The physics model's workflow (issue 11): stage 2 through the calibrated FEM surrogate on a
measurement table, and stage 3 as Gauss–Newton on the calibrated FEM, for every front end
(``labcore.models.physics``, the registered model, calls this; so do the bench scripts). It picks the surrogate table and the measurement model for each gripper and
says in ``notes`` when either is a fallback (another gripper's calibration, a table built by
another FEM engine). Nothing here prints.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from importlib import resources

from sim.cache import engine_digest

from ..core.data import depths_by_sample, median_depths
from ..core.errors import InputError
from ..stages.estimation import Observation
from ..core.locations import F_MAX, GRIPPERS, LOCATIONS_BY_NAME
from ..stages.measurement_model import NOMINAL, Calibration, MeasurementModel, load_calibration
from ..core.metrics import compare
from .base import BUILTIN, estimate_in_chunks  # noqa: F401  (BUILTIN: the front ends' name for it)
from .model_calibration import calibrate_table, cavity_sources, from_names_note, known_cavities
from ..stages.physics_correction import PhysicsCorrection, correct_physics, estimate_kept  # noqa: F401  (models.physics)
from ..stages.physics_estimation import (PHYSICS_FAMILIES, PhysicsResult, PhysicsSettings, estimate_physics_many,
                                         json_std)
from ..stages.surrogate import SurrogateTable, builtin_table


#: [decision] THE ONE LINE THAT DECIDES ``--model auto`` (``labcore.models.physics.PhysicsModel.offer``): True = the physics model wherever it
#: can run (a surrogate table of the gripper for every observed location group and a
#: calibration of that gripper), False = always the influence model (the paper's method).
#: [measured] on 50 held-out simulated cavities (bench/estimation_study.py --n 50, FEM on a
#: finer mesh, E, δ₀ and noise drawn) physics names 29/50 families right, influence 19/50; on
#: the built-in example, depths only, physics 4/5 (M_pyramid's ±Y pair fits no model; README).
AUTO_PICKS_PHYSICS = True
BUILTIN_CALIBRATION = "calibration_G20.json"


@dataclass
class PhysicsEstimate:
    sample: str
    gripper: str
    result: PhysicsResult
    truth: object | None
    seconds: float
    notes: list[str]
    mass_used: bool = False  # the weighed mass entered the fit (PhysicsSettings.use_mass and a known mass)
    model_reason: str = ""  # why the physics model was used (``labcore.models.choice``)
    surrogate: dict | None = None  # the table the answer came from (``SurrogateTable.provenance``: file, hash)
    model = "physics"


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
    used = gripper if gripper in cal.models else next(iter(cal.models))
    model, air_note = cal.model_without_air(used)
    notes = [] if used == gripper else [
        f"{gripper}: the calibration has no {gripper} model; using {used}'s (E is the material's, δ₀ the bench's): "
        f"run `python -m labcore calibrate model DATA` on {gripper} readings"]
    return model, notes + ([air_note] if air_note else [])


def table_for(gripper: str, path: str | None, groups=None) -> tuple[SurrogateTable, list[str]]:
    """The surrogate table of ``path``, else the built-in one for ``gripper`` (its files for
    the location kinds of ``groups``; default every kind), and a note when an other FEM
    engine built it."""
    table = SurrogateTable.load(path) if path else builtin_table(gripper, groups)
    notes = []
    msg = table.engine_mismatch(engine_digest())
    if msg:
        notes.append(msg)
    return table, notes


#: [protocol] the samples a measurement table calibrates its own bench on when no calibration
#: file is given: a homogeneous cube and the sphere, the held-out protocol of issue 11
#: (bench/sim_to_real.py: calibrated on these two, the other cubes predicted to 14.5 % RMS), so
#: every other sample of the table stays held out.
OWN_CALIBRATION_SAMPLES = ("M_full", "M_sphere")


def own_calibration_cavities(df, samples: dict) -> dict | None:
    """sample -> true cavity of ``OWN_CALIBRATION_SAMPLES`` when the table measured all of them
    and their cavities are known (from the sample table, else the reference cubes of
    ``labcore.core.reference`` by name); None otherwise."""
    present = set(df["sample"].unique())  # the distinct names, not a loop over every reading
    out = known_cavities([s for s in OWN_CALIBRATION_SAMPLES if s in present], samples)
    return out if len(out) == len(OWN_CALIBRATION_SAMPLES) else None


def own_calibration(df, cavities: dict, progress=None, workers: int | None = None,
                    samples: dict | None = None) -> Calibration:
    """The measurement model fitted on the table's own calibration samples (plain and + offset;
    the sealed-air variants cost twice the FEM and are left to `calibrate model`).

    The model error is not validated here: the table's other samples are the ones this run
    estimates, and their truths (known by name for the reference cubes) must not set the error
    their own estimates use. The errors the shipped calibration measured on its held-out cubes
    are carried over (the FEM-vs-bench mismatch is the model's, not one bench's), and the
    calibration's source says so; `calibrate model` validates on the other known samples when
    asked to."""
    prior = next(iter(builtin_calibration().models.values()))
    sources = cavity_sources(list(cavities), samples or {})  # which cavities are taken from names
    note = from_names_note(sources)
    cal = calibrate_table(df, cavities, air=False, progress=progress, workers=workers,
                          source=f"own samples {', '.join(cavities)}" + (f"; {note}" if note else ""),
                          origins={s: origin for s, (_c, origin) in sources.items()},
                          stated_sample_error=prior.sample_rel_error)
    cal.notes += [note] if note else []
    for g, m in cal.models.items():
        if m.sample_rel_error == 0.0 and m.model_rel_error == 0.0:
            cal.models[g] = dataclasses.replace(m, sample_rel_error=prior.sample_rel_error,
                                                model_rel_error=prior.model_rel_error)
    cal.source += (f"; model error {100 * prior.sample_rel_error:.1f} % per sample, {100 * prior.model_rel_error:.1f} "
                   "% per jaw carried over from the shipped calibration's held-out validation")
    return cal


def groups_by_gripper(frame) -> dict[str, set[str]]:
    """gripper -> the location groups a table of readings (or of their medians) holds; the
    grippers in order of first appearance."""
    # the distinct (gripper, location) pairs first (pandas): a million readings hold a few
    # dozen, where a loop over the rows took seconds
    pairs = frame[["gripper", "location"]].drop_duplicates()
    out: dict[str, set[str]] = {}
    for gname, loc in zip(pairs["gripper"], pairs["location"]):
        out.setdefault(gname, set()).add(LOCATIONS_BY_NAME[loc].group.name)
    return out


def surrogate_coverage(measurements, table_path: str | None = None) -> tuple[dict[str, str], str | None]:
    """Per gripper of the data, the surrogate table that covers its observed location groups
    (gripper -> 'G20: <table> for <groups>'), and what is missing when one does not (else None)."""
    sources = {}
    for gname, groups in groups_by_gripper(measurements).items():
        try:
            table = SurrogateTable.load(table_path) if table_path else builtin_table(gname, groups)
        except FileNotFoundError:
            return sources, f"no surrogate table for {gname} (`python -m labcore surrogate build --gripper {gname}`)"
        missing = sorted(groups - set(table.groups))
        if table.gripper != gname or missing:
            what = f"is for {table.gripper}" if table.gripper != gname else f"lacks {', '.join(missing)}"
            return sources, (f"the surrogate table {table.source} {what} (`python -m labcore surrogate build "
                             f"--gripper {gname} --groups …`)")
        sources[gname] = f"{gname}: {table.source} for {', '.join(sorted(groups))}"
    return sources, None


def estimate_physics_samples(df, samples, calibration: Calibration | None, table_path: str | None = None,
                             settings: PhysicsSettings | None = None, progress=None) -> list[PhysicsEstimate]:
    """Stage 2 through the surrogate for every (sample, gripper) of ``df``, in table order;
    ``progress(done, total, label)`` as each is done."""
    settings = settings or PhysicsSettings()
    missing = [f for f in settings.families if f not in PHYSICS_FAMILIES]
    if missing:
        raise InputError(f"--families: the physics model has no surrogate for {', '.join(missing)} (it has "
                         f"{', '.join(PHYSICS_FAMILIES)}); use --model influence for it")
    medians = median_depths(df)
    depths_of = depths_by_sample(medians)
    forces_of: dict[tuple[str, str], dict[str, float]] = {}  # one pass, where a filter per sample scans the table
    for sample, gname, loc, f in zip(medians["sample"], medians["gripper"], medians["location"], medians["force_n"]):
        forces_of.setdefault((sample, gname), {})[loc] = F_MAX if f is None or math.isnan(f) else float(f)
    groups_of = groups_by_gripper(medians)  # the location groups each gripper read: the table files to load
    per_gripper = {}  # the measurement model and the surrogate table of each gripper, read once

    def fit_chunk(chunk):  # fitted together (estimate_physics_many: the same fits, less overhead)
        cases = []
        for sample, gname in chunk:
            gripper = GRIPPERS[gname]
            if gname not in per_gripper:
                per_gripper[gname] = (model_for(calibration, gname), table_for(gname, table_path, groups_of[gname]))
            (model, _), (table, _) = per_gripper[gname]
            obs = [Observation(loc, d, gripper.h_flat()) for loc, d in sorted(depths_of[(sample, gname)].items())]
            info = samples.get(sample)
            cases.append((obs, gripper, table, model, settings, [forces_of[(sample, gname)][o.location.name] for o in obs],
                          info.mass_g if info else None))
        t0 = time.perf_counter()
        results = estimate_physics_many(cases)
        seconds = (time.perf_counter() - t0) / len(chunk)  # per sample: the chunk is fitted as one
        for (sample, gname), res in zip(chunk, results):
            (_, notes), (table, tnotes) = per_gripper[gname]
            info = samples.get(sample)
            yield PhysicsEstimate(sample, gname, res, info.cavity if info else None, seconds,
                                  notes + tnotes + res.warnings,
                                  mass_used=bool(settings.use_mass and info and info.mass_g is not None),
                                  surrogate=table.provenance())

    return estimate_in_chunks(list(depths_of), fit_chunk, progress)


#: a reported parameter (``fit_report``: half-lengths; the pyramid's b, c, h) -> its name as a
#: full length in ``Cavity.dimensions_mm`` and the factor to it
FULL_LENGTH = {"r": ("r", 1), "s": ("a", 2), "z": ("z", 2), "ax": ("x", 2), "ay": ("y", 2), "az": ("z", 2),
               "b": ("base", 2), "c": ("offset", 1), "h": ("h", 1)}


def full_dimensions(fit) -> dict[str, tuple[float, float, float, float]]:
    """name -> (value, 95 % low, 95 % high, std) of the fitted dimensions in full lengths (mm),
    named as ``Cavity.dimensions_mm`` names them: what the tables print (std NaN: not estimated)."""
    out = {}
    for k, v in zip(*fit_report(fit)):
        name, m = FULL_LENGTH.get(k, (k, 1))
        lo, hi = fit.interval95.get(k, (math.nan, math.nan))
        out[name] = (m * float(v), m * lo, m * hi, m * float(fit.std.get(k, math.nan)))
    return out


def dims_with_intervals(fit) -> str:
    """The fitted dimensions in full lengths, each with its 95 % interval, for a table cell."""
    parts = [f"{name}={v:.1f} [{lo:.1f}, {hi:.1f}]" for name, (v, lo, hi, _sd) in full_dimensions(fit).items()]
    if fit.family == "pyramid":
        parts.append(f"apex={fit.cavity.orientation}")
    return ", ".join(parts) or "–"


def fit_report(fit):
    """(names, values) of the reported dimensions (half-lengths; pyramid b, c, h)."""
    if fit.family == "pyramid":
        p = fit.cavity
        return ("b", "c", "h"), (p.b1, p.c, p.h)
    return tuple(fit.std), tuple(float(v) for v in fit.theta)


def record(e: PhysicsEstimate, meshes: bool = True) -> dict:
    """One result of the JSON; ``meshes=False``: without the metrics made on meshes
    (``labcore.core.metrics.compare``), for a table that shows none."""
    best = e.result.best
    names, vals = fit_report(best)
    rec = {
        "sample": e.sample, "gripper": e.gripper, "model": "physics", "family": e.result.family,
        # the family the BIC names; beside 'unexplained', the closest one (labcore.stages.unexplained)
        "closest_family": best.family, "closest_probability": best.probability,
        "unexplained": e.result.unexplained.summary() if e.result.unexplained is not None else None,
        "cavity": str(best.cavity), "dimensions_mm": best.cavity.dimensions_mm(),
        "params": dict(zip(names, map(float, vals))),
        "interval95": {k: list(v) for k, v in best.interval95.items()}, "std": json_std(best.std),
        "interval95_mm": {k: [lo, hi] for k, (_v, lo, hi, _sd) in full_dimensions(best).items()},
        "family_probabilities": e.result.probabilities(), "bic_by_family": e.result.bic_by_family(),
        "bic": best.bic, "huber_weights": best.huber_weights, "residuals": best.residuals,
        "extrapolated": best.extrapolated, "fits": {f: fit.summary() for f, fit in e.result.fits.items()},
        "pyramid_orientations": {k: v.bic for k, v in e.result.pyramid_fits.items()},
        "pyramid_orientation_probabilities": e.result.orientation_probabilities(),
        "measurement_model": e.result.model.to_dict(), "notes": e.notes, "seconds": e.seconds,
        "mass_used": e.mass_used, "model_reason": e.model_reason,
        # the named family's absolute test of fit (labcore.stages.unexplained.FitTest; null: nominal model)
        "fit_test": e.result.fit_test.summary() if e.result.fit_test is not None else None,
        "none_ruled_out_by_mass": e.result.none_ruled_out,
        "sphere_detection_limit_mm": e.result.sphere_limit_mm, "surrogate": e.surrogate,
    }
    if e.truth is not None:
        rec["truth"] = str(e.truth)
        rec["metrics"] = compare(best.cavity, e.truth, meshes)
    return rec


def load_model_calibration(path: str | None, uncalibrated: bool = False) -> Calibration | None:
    """The calibration file at ``path`` (default: the built-in one); None = the nominal model."""
    if uncalibrated:
        return None
    return load_calibration(path) if path else builtin_calibration()


@dataclass
class PhysicsSampleCorrection:
    """Stage 3 (physics) on one estimate."""

    estimate: PhysicsEstimate
    result: PhysicsCorrection
    error: str | None = None  # the correction stopped (``labcore.models.physics.PhysicsModel.failed``)

    @property
    def cavity(self):
        return self.result.cavity


#: what a stage-2 record says of its fit alone: a correction record keeps them under "stage2",
#: beside the kept cavity's own (the corrected fit's intervals, or stage 2's where it is kept)
STAGE2_ONLY = ("cavity", "dimensions_mm", "params", "interval95", "interval95_mm", "std")


def correction_record(c: PhysicsSampleCorrection, meshes: bool = True) -> dict:
    """One result of the JSON; ``meshes``: as ``record``."""
    rec = record(c.estimate, meshes)
    rec["stage2"] = {k: rec.pop(k) for k in STAGE2_ONLY}
    rec["correction"] = c.result.summary()
    rec["cavity"], rec["dimensions_mm"] = str(c.cavity), c.cavity.dimensions_mm()
    kept = c.result
    rec["interval95"], rec["std"] = {k: list(v) for k, v in kept.interval95.items()}, json_std(kept.std)
    rec["interval95_mm"] = {k: [lo, hi] for k, (_v, lo, hi, _sd) in full_dimensions(kept).items()}
    if c.estimate.truth is not None:
        rec["metrics_stage2"], rec["metrics"] = rec.get("metrics"), compare(c.cavity, c.estimate.truth, meshes)
    return rec
