"""The one validator of calibration files (issue 22): every value a calibration file gives the
physics model is checked for its type, for being finite and for lying in a physical range
before anything reads it, and every key a model needs must be there. A file that fails is
bad input (``InputError``, exit 2) whose message names the key, the value and the range;
nothing is defaulted (a model that says ``calibrated: true`` without its ``e_mpa`` is refused,
not read at the nominal 0.25 MPa).

The same ranges check what ``calibrate model`` fits (``labcore.models.model_calibration``): a fit
that lands outside them is refused like a file that states it.

The ranges come from the silicone's and the bench's physics (method.md §1, fem.md), not from
any fitted value; each says why beside it. Pure Python: no schema library is a dependency of
cavitylab, and the checks that matter here (finite numbers in physical ranges, with a reason
in the message) are the part a schema would not write for us.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from .errors import InputError
from .geometry import HALF_SIDE
from .locations import F_MAX, GRIPPERS


@dataclass(frozen=True)
class Range:
    lo: float
    hi: float
    unit: str
    why: str

    def text(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"[{self.lo:g}, {self.hi:g}]{unit} ({self.why})"


#: [choice] Young's modulus of the cube: castable silicones run from the softest platinum
#: silicones (Ecoflex 00-10, ≈ 0.03–0.05 MPa) to stiff Shore-60A ones (≈ 3–5 MPa); the cube of
#: method.md is Dragon Skin 10 (nominal 0.25 MPa). The fit of ``calibrate model`` searches the
#: same range, so a value outside it is no fit's result.
E_RANGE = Range(0.02, 5.0, "MPa", "the Young's modulus of castable silicones, Ecoflex 00-10 to Shore 60A")
#: [choice] δ₀, the depth every jaw of every cube reads beyond the FEM's (servo yield, finger
#: bending under F_MAX, the joint-to-gap zero, the first-contact error). Deeper (δ₀ > 0): up to
#: 10 % of the cube's side L = 2·HALF_SIDE, already more than the solid cube's whole FEM depth
#: at the nominal E (0.77 mm at 7.5 N, fem.md); shallower (δ₀ < 0): up to 5 % of L, the
#: casting and contact tolerance (a negative δ₀ larger than the solid cube's depth would make
#: it read a negative depth). Beyond, the file describes no bench but a wrong zero.
OFFSET_RANGE = Range(-0.1 * HALF_SIDE, 0.2 * HALF_SIDE, "mm",
                     "a common depth error: at most 5 % of the cube's side shallower, 10 % deeper")
#: [choice] series compliance c: a spring in series (≥ 0: no spring shortens under load),
#: whose depth at F_MAX, c·F_MAX, stays within δ₀'s deeper bound (the same bench errors)
COMPLIANCE_RANGE = Range(0.0, OFFSET_RANGE.hi / F_MAX, "mm/N",
                         f"a series spring: ≥ 0, and c·F_MAX ({F_MAX:g} N) within δ₀'s {OFFSET_RANGE.hi:g} mm")
#: [choice] relative noise of one median reading: above 0.1 % (finer than any joint-state depth
#: resolves on a millimetre squeeze; 0 would make every interval zero wide) and at most 50 %
#: of the reading (beyond, a reading says nothing: the families differ by less)
NOISE_RANGE = Range(0.001, 0.5, "", "relative noise of a median reading: 0.1 % to 50 % of the depth")
#: [choice] the model's own errors (relative standard deviations, so ≥ 0; 0 = not measured),
#: at most 50 % of the reading, for the same reason as the noise
MODEL_ERROR_RANGE = Range(0.0, 0.5, "", "a relative standard deviation: 0 (not measured) to 50 % of the depth")

#: every key of a measurement model, with its range (None: a boolean); all are required, since
#: ``calibrate model`` writes them all and a missing one would otherwise take a default
MODEL_KEYS: dict[str, Range | None] = {
    "e_mpa": E_RANGE, "offset_mm": OFFSET_RANGE, "compliance_mm_per_n": COMPLIANCE_RANGE,
    "sealed_air": None, "calibrated": None, "rel_sigma": NOISE_RANGE,
    "sample_rel_error": MODEL_ERROR_RANGE, "model_rel_error": MODEL_ERROR_RANGE,
}


def show(v) -> str:
    """A value as the file spells it (JSON: null, true, "0.6"), cut short."""
    try:
        text = json.dumps(v)
    except (TypeError, ValueError):
        text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def is_number(v) -> bool:
    """A JSON number (a bool is not one, though Python counts it as an int)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def value_problem(key: str, v, rng: Range | None) -> str | None:
    """What is wrong with one model value, or None."""
    if rng is None:
        return None if isinstance(v, bool) else f"{key} is {show(v)}: must be true or false"
    if not is_number(v):
        return f"{key} is {show(v)}: must be a number in {rng.text()}"
    if not math.isfinite(v):
        return f"{key} is {show(v)}: must be a finite number in {rng.text()}"
    if not rng.lo <= v <= rng.hi:
        return f"{key} = {v:g} is outside {rng.text()}"
    return None


def model_problems(d, where: str) -> list[str]:
    """Every problem of one measurement model's dict (``MeasurementModel.to_dict``)."""
    if not isinstance(d, dict):
        return [f"{where} is {type(d).__name__}, not an object of {', '.join(MODEL_KEYS)}"]
    out = []
    unknown = sorted(set(d) - set(MODEL_KEYS))
    if unknown:
        out.append(f"{where}: unknown key(s) {', '.join(map(repr, unknown))} (known: {', '.join(MODEL_KEYS)})")
    for key, rng in MODEL_KEYS.items():
        if key not in d:
            out.append(f"{where}.{key} is missing (every model states it; a default would change the answer)")
            continue
        p = value_problem(key, d[key], rng)
        if p:
            out.append(f"{where}.{p}")
    return out


def calibration_problems(d: dict, fmt: str, version: int, variants: dict) -> list[str]:
    """Every problem of a calibration file's top-level object (``Calibration.to_dict``);
    ``variants``: variant name -> (sealed air, offset fitted), as ``measurement_model.VARIANTS``."""
    if d.get("format") != fmt:
        return [f"not a cavitylab calibration file (format {show(d.get('format'))}, expected {fmt!r})"]
    v = d.get("version")
    if not is_number(v) or v != version:
        return [(f"calibration version {show(v)}, this cavitylab reads {version}; recalibrate with "
                 "`python -m labcore calibrate model`")]
    out = []
    models = d.get("models")
    if not isinstance(models, dict) or not models:
        out.append(f"models is {show(models)}: must be a non-empty object, gripper -> model")
        models = {}
    for g, m in models.items():
        if g not in GRIPPERS:
            out.append(f"models: unknown gripper {g!r} (known: {', '.join(GRIPPERS)})")
        out.extend(model_problems(m, f"models.{g}"))
    for key, kind, name in (("samples", list, "array"), ("selected", dict, "object"), ("air_free", dict, "object"),
                            ("fits", dict, "object"), ("mesh", dict, "object"), ("engine", str, "string"),
                            ("source", str, "string")):
        if key in d and not isinstance(d[key], kind):
            out.append(f"{key} is {show(d[key])}: must be a JSON {name}")
    samples = d.get("samples", [])
    if isinstance(samples, list) and not all(isinstance(s, str) and s.strip() for s in samples):
        out.append(f"samples is {show(samples)}: must be a list of sample names")
    selected = d.get("selected", {})
    for g, name in (selected.items() if isinstance(selected, dict) else ()):
        if g not in models:
            out.append(f"selected.{g}: no model of gripper {g!r} in the file")
        elif not isinstance(name, str) or name not in variants:
            out.append(f"selected.{g} is {show(name)}: one of {', '.join(variants)}")
        elif isinstance(models[g], dict) and models[g].get("sealed_air") is not variants[name][0]:
            out.append(f"selected.{g} is {show(name)}, which {'seals' if variants[name][0] else 'has no'} air, but "
                       f"models.{g}.sealed_air is {show(models[g].get('sealed_air'))}")
    air_free = d.get("air_free", {})
    for g, a in (air_free.items() if isinstance(air_free, dict) else ()):
        where = f"air_free.{g}"
        if g not in models:
            out.append(f"{where}: no model of gripper {g!r} in the file")
        if not isinstance(a, dict) or set(a) != {"variant", "model"}:
            out.append(f"{where} is {show(a)}: must be an object of 'variant' and 'model'")
            continue
        if not isinstance(a["variant"], str) or a["variant"] not in variants or variants[a["variant"]][0]:
            out.append(f"{where}.variant is {show(a['variant'])}: one of the variants without air "
                       f"({', '.join(k for k, (air, _) in variants.items() if not air)})")
        out.extend(model_problems(a["model"], f"{where}.model"))
        if isinstance(a["model"], dict) and a["model"].get("sealed_air") is not False:
            out.append(f"{where}.model.sealed_air must be false (the variant kept for the tables without air)")
    return out


def check_calibration(d, where: str, fmt: str, version: int, variants: dict) -> None:
    """Raise ``InputError`` naming every problem of the calibration file ``d`` read from ``where``."""
    if not isinstance(d, dict):
        raise InputError(f"{where}: not a cavitylab calibration file (a JSON {type(d).__name__}, not an object)")
    problems = calibration_problems(d, fmt, version, variants)
    if problems:
        raise InputError(f"{where}: " + "; ".join(problems))
