"""The cavity syntax, written in full lengths (mm):

    none | sphere:r=20 | cube:a=40 | cube:a=40,z=36 | cuboid:x=40,y=30,z=40
    pyramid:base=40,h=40,offset=-20,apex=+Y | pyramid:base=40x36,... | ellipsoid:x=40,y=30,z=36
    M_sphere ... (a reference cube by name)

Spheres, boxes and ellipsoids may add an off-centre origin with ``cx=``, ``cy=``, ``cz=``.
Each family declares its keys and reads and writes its own parameters (``SYNTAX_KEYS``,
``from_syntax``, ``syntax_parts`` in ``labcore.core.cavities``); this module splits the text.
"""

from __future__ import annotations

import re
from dataclasses import fields

from .cavities import FAMILIES, Cavity, CavitySyntaxError
from .reference import REFERENCE_CUBES


def _key_values(body: str, spec: str, allowed: frozenset[str], required: frozenset[str]) -> dict[str, str]:
    kv: dict[str, str] = {}
    for item in filter(None, (s.strip() for s in body.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not value.strip():
            raise CavitySyntaxError(f"{spec!r}: expected key=value, got {item!r}")
        if key not in allowed:
            raise CavitySyntaxError(f"{spec!r}: unknown key {key!r} (allowed: {', '.join(sorted(allowed))})")
        if key in kv:
            raise CavitySyntaxError(f"{spec!r}: key {key!r} given twice")
        kv[key] = value.strip()
    missing = required - kv.keys()
    if missing:
        raise CavitySyntaxError(f"{spec!r}: missing {', '.join(sorted(missing))}")
    return kv


def parse_cavity(spec: str) -> Cavity:
    """Read a cavity written in the cavity syntax (full lengths, mm) or a reference name."""
    text = spec.strip()
    if text in REFERENCE_CUBES:
        return REFERENCE_CUBES[text].cavity
    family, _, body = text.partition(":")
    cls = FAMILIES.get(family.strip().lower())
    if cls is None:
        names = ", ".join([*FAMILIES, *REFERENCE_CUBES])
        raise CavitySyntaxError(f"{spec!r}: unknown cavity family {family.strip().lower()!r} (expected one of {names})")
    if not cls.SYNTAX_KEYS and body.strip():
        raise CavitySyntaxError(f"{spec!r}: {cls.family!r} takes no parameters")
    return cls.from_syntax(_key_values(body, spec, cls.SYNTAX_KEYS, cls.SYNTAX_REQUIRED), spec)


def format_cavity(cavity: Cavity) -> str:
    """Write a cavity in the cavity syntax (full lengths); ``parse_cavity`` reads it back."""
    if not isinstance(cavity, Cavity):
        raise TypeError(f"not a cavity: {cavity!r}")
    return str(cavity)


_DECIMAL = re.compile(r"-?\d+(?:\.\d+)?e[-+]?\d+|-?\d+\.\d+")  # 12.345, 4e-05, 1.5e-07


def cavity_label(cavity: Cavity | str, digits: int = 1) -> str:
    """A cavity in the cavity syntax with its lengths rounded to ``digits`` decimals, for a
    sentence a person reads (``format_cavity`` keeps every digit, for files). Rounded on the
    text: the cavity classes' own formatting is part of the FEM engine's digest."""
    def rounded(m) -> str:
        text = f"{float(m.group()):.{digits}f}"
        return text.lstrip("-") if float(text) == 0.0 else text  # -0.04 reads 0.0, not -0.0

    return _DECIMAL.sub(rounded, str(cavity))


def cavity_from_dict(d: dict) -> Cavity:
    """Inverse of ``cavity_to_dict``: a cavity from its family and θ (half-lengths)."""
    cls = FAMILIES.get(d.get("family", ""))
    if cls is None:
        raise ValueError(f"unknown cavity family {d.get('family')!r}")
    kwargs = {f.name: d[f.name] for f in fields(cls) if f.name in d}
    if "center" in kwargs:
        kwargs["center"] = tuple(float(v) for v in kwargs["center"])
    return cls(**kwargs)


def cavity_to_dict(cavity: Cavity) -> dict:
    """Family and every field (θ as half-lengths, discrete orientation, centre)."""
    out = {"family": cavity.family}
    for f in fields(cavity):
        v = getattr(cavity, f.name)
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out
