"""Calibrating the physics model's measurement model on reference samples (issue 11): every
chosen sample is replayed in FEM at its measured grasps, one force–squeeze response curve per
unique grasp (``sim.response``; the cube's symmetries shared, cached), and the measurement
model (``labcore.measurement_model``) is fitted in its four variants (plain, +air, +offset,
+both); the one with the lowest BIC is kept. ``python -m labcore calibrate model`` runs this
and writes the calibration file that ``estimate --model physics`` reads.
"""

from __future__ import annotations

import math
from dataclasses import replace

from sim.baseline import Hypothesis, plan_baseline
from sim.cache import engine_digest
from sim.fem import Material
from sim.mesh import MeshSettings
from sim.response import FORCE_LADDER_N, AirResponse, response_curves

from .data import load_measurements, load_samples, median_depths
from .errors import InputError
from .locations import parse_group, parse_location
from .measurement_model import Calibration, CalibrationJaw, fit_all, select_variant, validate
from .reference import REFERENCE_CUBES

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
    (``labcore.reference``: the five cubes every bench of the paper measured)."""
    out = {}
    for name in names:
        info = samples.get(name)
        if info is not None and info.cavity is not None:
            out[name] = info.cavity
        elif name in REFERENCE_CUBES:
            out[name] = REFERENCE_CUBES[name].cavity
    return out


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
    known = known_cavities(measured, samples)
    names = on or list(known)
    missing = [s for s in names if s not in measured]
    if missing:
        raise InputError(f"--on: {', '.join(missing)} not in the measurements (they have {', '.join(measured)})")
    unknown = [s for s in names if s not in known]
    if unknown:
        raise InputError(f"--on: {', '.join(unknown)} has no known cavity: neither the sample table nor the "
                         "reference cubes (labcore.reference) give it (the calibration needs the true cavity of "
                         "each sample; give --samples with a 'cavity' column)")
    if not names:
        raise InputError("no sample of the data has a known cavity: give a sample table with a 'cavity' column")
    absent = [g for g in (grippers or []) if g not in benches]
    if absent:
        raise InputError(f"--gripper: no readings with {', '.join(absent)} (the measurements have {', '.join(benches)})")
    held_out = {s: known[s] for s in measured if s in known and s not in names}
    return calibrate_table(df, {s: known[s] for s in names}, grippers, air, settings, workers, progress, cache,
                           variants, source=str(data or "built-in example"),
                           held_out=held_out if validate_held_out else None)


def calibrate_table(df, cavities: dict, grippers=None, air=True, settings=None, workers=None, progress=None,
                    cache=True, variants=None, source: str = "measurements", held_out: dict | None = None) -> Calibration:
    """The calibration of every gripper of the measurement table ``df`` (or ``grippers``) on
    the samples of ``cavities`` (sample -> true cavity); the samples of ``held_out`` (sample ->
    true cavity, not fitted) validate it (``measurement_model.validate``)."""
    medians = median_depths(df)
    grippers = grippers or list(dict.fromkeys(medians["gripper"]))
    settings = settings or MeshSettings()
    cal = Calibration({}, samples=list(cavities), engine=engine_digest(), mesh=settings.to_dict(), source=source)
    for g in grippers:
        jaws = calibration_jaws(medians, cavities, g, settings, air, workers, progress, cache)
        fits = fit_all(jaws, variants)
        best = select_variant(fits)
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
