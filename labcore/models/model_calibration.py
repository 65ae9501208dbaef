"""Calibrating the physics model's measurement model on reference samples (issue 11): every
chosen sample is replayed in FEM at its measured grasps, one force–squeeze response curve per
unique grasp (``sim.response``; the cube's symmetries shared, cached), and the measurement
model (``labcore.stages.measurement_model``) is fitted in its four variants (plain, +air, +offset,
+both); the one with the lowest BIC is kept. ``python -m labcore calibrate model`` runs this
and writes the calibration file that ``estimate --model physics`` reads.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from sim.baseline import Hypothesis, plan_baseline
from sim.cache import engine_digest
from sim.fem import Material
from sim.mesh import MeshSettings
from sim.response import FORCE_LADDER_N, AirResponse, response_curves

from ..core.calibration_file import MODEL_KEYS, value_problem
from ..core.cavity_syntax import cavity_label
from ..core.data import load_measurements, load_samples, median_depths
from ..core.errors import InputError
from ..core.locations import parse_group, parse_location
from ..stages.measurement_model import (E_BOUNDS_MPA, HUBER_SCALE, NOISE_FLOOR, Z95, Calibration, CalibrationFit,
                                        CalibrationJaw, fit_all, select_variant, validate)
from ..core.reference import REFERENCE_CUBES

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


def failed_rungs(jaws) -> list[str]:
    out = set()
    for j in jaws:
        for resp in (j.response, j.air_response):
            for c in getattr(resp, "curves", [resp]) if resp is not None else []:
                for f, err in c.failed:
                    out.add(f"{c.cavity} {c.group} {f:g} N: {err}")
    return sorted(out)


def known_cavities(names, samples: dict) -> dict:
    """sample -> true cavity for those of ``names`` whose cavity is known: from the sample
    table (``samples``, name -> SampleInfo), else the reference cube of that name
    (``labcore.core.reference``: the five cubes every bench of the paper measured)."""
    return {name: cav for name, (cav, _origin) in cavity_sources(names, samples).items()}


def cavity_sources(names, samples: dict) -> dict:
    """sample -> (true cavity, where it came from: 'sample table' or 'name') for those of
    ``names`` whose cavity is known. The sample table wins; a name is only a guess (a table's
    M_sphere may hold another cube), so the output says which were taken from names."""
    out = {}
    for name in names:
        info = samples.get(name)
        if info is not None and info.cavity is not None:
            out[name] = (info.cavity, "sample table")
        elif name in REFERENCE_CUBES:
            out[name] = (REFERENCE_CUBES[name].cavity, "name")
    return out


def from_names_note(sources: dict) -> str | None:
    """The sentence the output carries when some references' cavities come from their names."""
    named = [s for s, (_c, origin) in sources.items() if origin == "name"]
    if not named:
        return None
    what = ", ".join(f"{s} = {cavity_label(sources[s][0])}" for s in named)
    return (f"the cavities of {', '.join(named)} are taken from their names (the reference cubes of "
            f"labcore.core.reference: {what}), not from a sample table: give --samples TABLE with a 'cavity' column "
            "if these samples are other cubes")


def calibrate(data, samples_path, on, grippers=None, air=True, settings=None, workers=None, progress=None,
              cache=True, variants=None, validate_held_out=True) -> Calibration:
    """The calibration of every gripper of ``data`` (or ``grippers``) on the samples ``on``
    (default: every sample with a known cavity); ``progress(done, total, label)`` follows the
    FEM solves. Samples of known cavity left out of ``on`` validate the fitted model
    (``measurement_model.validate``): their residual scale becomes the model's
    ``model_rel_error``, which widens every estimate's intervals."""
    df = load_measurements(data)
    samples = load_samples(samples_path) if (samples_path or data is None) else {}
    measured, benches = list(dict.fromkeys(df["sample"])), list(dict.fromkeys(df["gripper"]))
    sources = cavity_sources(measured, samples)
    known = {name: cav for name, (cav, _origin) in sources.items()}
    names = on or list(known)
    missing = [s for s in names if s not in measured]
    if missing:
        raise InputError(f"--on: {', '.join(missing)} not in the measurements (they have {', '.join(measured)})")
    unknown = [s for s in names if s not in known]
    if unknown:
        raise InputError(f"--on: {', '.join(unknown)} has no known cavity: neither the sample table nor the "
                         "reference cubes (labcore.core.reference) give it (the calibration needs the true cavity of "
                         "each sample; give --samples with a 'cavity' column)")
    if not names:
        raise InputError("no sample of the data has a known cavity: give a sample table with a 'cavity' column")
    absent = [g for g in (grippers or []) if g not in benches]
    if absent:
        raise InputError(f"--gripper: no readings with {', '.join(absent)} (the measurements have {', '.join(benches)})")
    held_out = {s: known[s] for s in measured if s in known and s not in names}
    note = from_names_note({s: sources[s] for s in names})
    cal = calibrate_table(df, {s: known[s] for s in names}, grippers, air, settings, workers, progress, cache,
                           variants, source=str(data or "built-in example") + (f"; {note}" if note else ""),
                           held_out=held_out if validate_held_out else None,
                           origins={s: sources[s][1] for s in names})
    cal.notes += [note] if note else []
    return cal


def calibrate_table(df, cavities: dict, grippers=None, air=True, settings=None, workers=None, progress=None,
                    cache=True, variants=None, source: str = "measurements", held_out: dict | None = None,
                    origins: dict | None = None, stated_sample_error: float = 0.0) -> Calibration:
    """The calibration of every gripper of the measurement table ``df`` (or ``grippers``) on
    the samples of ``cavities`` (sample -> true cavity); the samples of ``held_out`` (sample ->
    true cavity, not fitted) validate it (``measurement_model.validate``). A fit that cannot
    be trusted is refused (``InputError``, ``refusal``), before any held-out FEM work:
    ``origins`` (sample -> 'sample table' | 'name') and ``stated_sample_error`` (the per-sample
    model error the calibration will state, when known before validation) go into that check."""
    medians = median_depths(df)
    grippers = grippers or list(dict.fromkeys(medians["gripper"]))
    settings = settings or MeshSettings()
    for g in grippers:
        check_identifiable(medians[medians["gripper"] == g], cavities, g)
    cal = Calibration({}, samples=list(cavities), engine=engine_digest(), mesh=settings.to_dict(), source=source)
    for g in grippers:
        jaws = calibration_jaws(medians, cavities, g, settings, air, workers, progress, cache)
        fits = fit_all(jaws, variants)
        best = select_variant(fits)
        problem = refusal(best, cavities, origins or {}, stated_sample_error)
        if problem:
            raise InputError(f"calibration of {g} refused: {problem}")
        cal.selected[g] = best.variant
        cal.fits[g] = {k: f.summary() for k, f in fits.items()}
        cal.fits[g]["failed_rungs"] = failed_rungs(jaws)
        held = {s: held_out[s] for s in dict.fromkeys(medians.loc[medians["gripper"] == g, "sample"])
                if s in (held_out or {})}
        cal.models[g], v = _validated(best.model, medians, held, g, settings, workers, progress, cache)
        if v is not None:
            cal.fits[g]["validation"] = v
        if best.model.sealed_air and any(not f.model.sealed_air for f in fits.values()):
            # the surrogate and stage-1 tables model no air: they need the best variant without it
            alt = select_variant(fits, without_air=True)
            problem = refusal(alt, cavities, origins or {}, stated_sample_error)
            if problem:
                raise InputError(f"calibration of {g} refused (its variant without air, {alt.variant}): {problem}")
            model, v = _validated(alt.model, medians, held, g, settings, workers, progress, cache)
            cal.air_free[g] = (alt.variant, model)
            if v is not None:
                cal.fits[g]["air_free_validation"] = v
    return cal


def _validated(model, medians, held: dict, gripper: str, settings, workers, progress, cache):
    """``model`` with the model errors measured on the held-out samples ``held`` (sample ->
    true cavity), and that validation; the model as it is and None when none is held out."""
    if not held:
        return model, None
    jaws = calibration_jaws(medians, held, gripper, settings, model.sealed_air, workers, progress, cache)
    v = validate(jaws, model)
    return replace(model, sample_rel_error=v["sample_rel_error"], model_rel_error=v["model_rel_error"]), v


# -- fits that cannot be trusted ---------------------------------------------------------------
#: [choice] E counts as ended at a bound of its range within 1 % of it (in log E, the fitted
#: coordinate): the optimiser stopped there, not at a minimum
AT_BOUND_LOG = 0.01


def check_identifiable(medians, cavities: dict, gripper: str) -> None:
    """One reference at one force cannot fix E and δ₀: its jaws read one FEM response, and a
    stiffer E with a larger δ₀ reads the same depth (the fit then runs to a bound or off to
    overflow). Refused before any FEM work."""
    sel = medians[medians["sample"].isin(list(cavities))]
    forces = {round(float(f), 6) for f in sel["force_n"].fillna(7.5)}
    refs = list(dict.fromkeys(sel["sample"]))
    if len(refs) == 1 and len(forces) <= 1:
        raise InputError(f"calibration of {gripper}: one reference ({refs[0]}) at one force cannot fix both E and "
                         "δ₀ (a stiffer E with a larger δ₀ reads the same depths): calibrate on two references of "
                         "different cavities (e.g. --on M_full,M_sphere), or with readings at several forces")


def refusal(fit: CalibrationFit, cavities: dict, origins: dict, stated_sample_error: float = 0.0) -> str | None:
    """Why the fitted variant cannot be used, or None: E ended at a bound of its range, a
    fitted value lies outside the physical ranges of a calibration file
    (``calibration_file``), or a reference's jaws miss the fit by more than the stated model
    error. The message names the references, what each reads and what it reads like."""
    problems = []
    e = fit.model.e_mpa
    for bound, side in ((E_BOUNDS_MPA[0], "lower"), (E_BOUNDS_MPA[1], "upper")):
        if abs(math.log(e / bound)) < AT_BOUND_LOG:
            problems.append(f"E ends at the {side} bound of its range ({bound:g} MPa)")
    for key in ("offset_mm", "compliance_mm_per_n"):  # the fit leaves them unbounded; a file may not
        p = value_problem(key, getattr(fit.model, key), MODEL_KEYS[key])
        problems += [p] if p else []
    misses = sample_misses(fit, stated_sample_error)
    problems += [f"{s} reads {100 * abs(m):.0f} % {'shallower' if m > 0 else 'deeper'} than the fit predicts "
                 f"(beyond {100 * limit:.0f} %, the stated model error)" for s, (m, limit) in misses.items()]
    if not problems:
        return None
    return (f"{fit.variant}: {'; '.join(problems)} (E = {e:.3f} MPa, δ₀ = {fit.model.offset_mm:.3f} mm). "
            f"{references_text(fit, cavities, origins)} Check the references' cavities (--samples TABLE with a "
            "'cavity' column) or calibrate on others (--on)")


def _sample_medians(fit: CalibrationFit) -> dict[str, tuple[float, float, float]]:
    """sample -> (median reading, median prediction, median relative residual) of ``fit``."""
    out = {}
    for s in dict.fromkeys(r["sample"] for r in fit.residuals):
        rows = [r for r in fit.residuals if r["sample"] == s]
        out[s] = tuple(float(np.median([r[k] for r in rows])) for k in ("measured_mm", "predicted_mm", "rel_error"))
    return out


def sample_misses(fit: CalibrationFit, stated_sample_error: float = 0.0) -> dict[str, tuple[float, float]]:
    """Reference samples whose median relative residual exceeds the model error the
    calibration states: sample -> (that residual, the limit). The limit is the 95 % level of a
    sample's error, Z95·√(stated per-sample error² + σ_jaw²/n), never below the Huber scale
    (method.md's δ_e, where the calibration's own loss calls a reading inconsistent)."""
    out = {}
    for s, (_meas, _pred, med) in _sample_medians(fit).items():
        n = sum(r["sample"] == s for r in fit.residuals)
        limit = max(HUBER_SCALE, Z95 * math.sqrt(stated_sample_error**2 + fit.model.rel_sigma**2 / n))
        if abs(med) > limit:
            out[s] = (med, limit)
    return out


def references_text(fit: CalibrationFit, cavities: dict, origins: dict) -> str:
    """What each reference reads against the fit, and which read alike though their cavities
    differ (within the noise of two median readings, √2·Z95·NOISE_FLOOR: the data cannot tell
    them apart, so one of the stated cavities is likely wrong)."""
    med = _sample_medians(fit)

    def named(s):
        how = "from its name" if origins.get(s) == "name" else "from the sample table" if origins.get(s) else "given"
        return f"{s} ({cavity_label(cavities[s])}, {how})" if s in cavities else s

    parts = [f"{named(s)} reads {m:.2f} mm, the fit {p:.2f} mm" for s, (m, p, _r) in med.items()]
    alike = []
    names = list(med)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if (a in cavities and b in cavities and str(cavities[a]) != str(cavities[b])
                    and abs(med[a][0] - med[b][0]) <= math.sqrt(2) * Z95 * NOISE_FLOOR * max(med[a][0], med[b][0])):
                later = b if origins.get(b) == "name" or origins.get(a) != "name" else a
                other = a if later == b else b
                alike.append(f"{later} reads like {other} ({cavity_label(cavities[other])}): the data cannot tell "
                             "them apart")
            for solid, hollow in ((a, b), (b, a)):  # a solid cube is stiffer than any hollow one
                if (solid in cavities and hollow in cavities and cavities[solid].family == "none"
                        and cavities[hollow].family != "none"
                        and med[solid][0] > med[hollow][0] * (1 + math.sqrt(2) * Z95 * NOISE_FLOOR)):
                    alike.append(f"{solid} (none) reads deeper than {hollow} ({cavity_label(cavities[hollow])}), "
                                 "which no solid cube does beside a hollow one")
    return "The references (median of their jaws): " + "; ".join(parts) + "." + (
        f" {'; '.join(alike)}." if alike else "")
