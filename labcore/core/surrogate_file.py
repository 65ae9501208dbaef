"""What a surrogate table must be before its depths answer anything (issue 22): its content
hash and its sanity checks.

The engine digest a table carries is a label: anyone can copy it onto edited depths. So a
table also carries ``content_sha256``, the SHA-256 of its contents computed canonically (the
grasp cache's idea, ``sim.cache``: an entry is served only when its checksum matches):

- first ``HASH_SCHEME``; then every key of the table except ``content_sha256`` and the depth
  arrays, as canonical JSON (keys sorted, no spaces, every number as a float by its shortest
  repr — exact through a JSON round trip, so 2 and 2.0 hash alike —, non-finite numbers as
  their repr): the gripper, E0, the ladder, the groups, each family's levels, coordinates,
  interpolation and mesh, the validation block (its errors feed the fit's noise), the engine
  and its checks, the build record;
- then, per family and group in sorted order and for ``plus``, ``minus``, ``extrapolated``
  in that order, a header ``family/group/key:dtype:shape`` and the array's bytes: depths as
  little-endian float64 (``<f8``; a missing node, JSON null, as NumPy's NaN), flags as one
  byte each (``|b1``), C order, shape = the family's level counts then the ladder's length.

A hash tells an edit or a corrupted copy from the file that ``surrogate build``, ``extend``
or ``check --restamp`` wrote (``sim.surrogate_build.write_table`` stamps it); it is not a
signature: whoever edits the depths can compute a new one. What vouches for the depths
themselves is the FEM: ``surrogate check --fem N`` re-solves grid nodes and compares.

The sanity checks hold for any table, hashed or not (a table built in memory too): the
structure (types, and every array the shape of its grid and ladder), the grid (levels
strictly increasing, sizes in [0, L/2), positions within ±L/2), and the depths (finite,
positive, below L/2, strictly increasing in force along each node's ladder among the rungs
present; a null rung is a grasp the FEM could not solve, which ``build.failed`` records and
the reader fills from the neighbours and flags; every rung needs one solved node).

Hand-written rather than a JSON-schema library: the checks are mostly numerical (monotone
ladders, increasing axes, shapes tied to other keys), which a schema cannot say, and the
messages must name the family, group, node and rung.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import shlex

import numpy as np

from .errors import InputError
from .geometry import HALF_SIDE

HASH_KEY = "content_sha256"
HASH_SCHEME = b"cavitylab-surrogate-content-1\n"
DEPTH_KEYS = ("plus", "minus")
ARRAY_KEYS = (*DEPTH_KEYS, "extrapolated")
COORD_KINDS = ("wall", "linear")
#: a jaw cannot go deeper than the cube's half-side (the grasp cache's bound alike)
MAX_DEPTH_MM = HALF_SIDE


class SurrogateError(ValueError):
    """The table cannot answer: unknown family, group, or a broken file."""


class SurrogateFileError(SurrogateError, InputError):
    """The table file itself is not one cavitylab reads: bad input (exit 2), naming the file."""


def restamp_command(source: str) -> str:
    return f"python -m labcore surrogate check --table {shlex.quote(source)} --fem N --restamp"


# -- structure -----------------------------------------------------------------------------------
def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _fail(source: str, what: str):
    raise SurrogateFileError(f"{source}: {what}")


def _finite_positive(source: str, name: str, v) -> float:
    if not _number(v) or not math.isfinite(v) or v <= 0:
        _fail(source, f"{name} is {v!r}, not a finite positive number")
    return float(v)


def _increasing(source: str, name: str, v, lo: float = -math.inf, hi: float = math.inf) -> list[float]:
    """A non-empty list of finite numbers, strictly increasing, within [lo, hi)."""
    if not isinstance(v, list) or not v or not all(_number(x) and math.isfinite(x) for x in v):
        _fail(source, f"{name} is {v!r}, not a list of finite numbers")
    for a, b in itertools.pairwise(v):
        if not b > a:
            _fail(source, f"{name} {v} is not strictly increasing ({b:g} after {a:g})")
    if v[0] < lo or v[-1] >= hi:
        _fail(source, f"{name} {v} leaves [{lo:g}, {hi:g})")
    return [float(x) for x in v]


def _leaves(source: str, where: str, nested, shape: tuple[int, ...], leaf_ok, leaf_kind: str) -> list:
    """The leaves of a nested list of exactly ``shape``, each passing ``leaf_ok``, in C order."""
    out = []

    def walk(v, depth, idx):
        if depth == len(shape):
            if not leaf_ok(v):
                _fail(source, f"{where} at index {list(idx)}: {v!r} is not {leaf_kind}")
            out.append(v)
            return
        if not isinstance(v, list) or len(v) != shape[depth]:
            got = f"a list of {len(v)}" if isinstance(v, list) else repr(v)[:40]
            _fail(source, f"{where}{' at index ' + str(list(idx)) if idx else ''}: {got} where the grid and ladder "
                          f"need a list of {shape[depth]} (shape {list(shape)})")
        for i, w in enumerate(v):
            walk(w, depth + 1, idx + (i,))

    walk(nested, 0, ())
    return out


def parse_arrays(data: dict, source: str) -> dict:
    """{(family, group, key): array} of every family's depths (float, NaN where null) and
    flags (bool), after the structure checks: the header keys, each family's grid and every
    array's shape and leaf types. ``SurrogateFileError`` naming what is wrong."""
    if not isinstance(data.get("gripper"), str) or not data["gripper"]:
        _fail(source, f"gripper is {data.get('gripper')!r}, not a gripper name")
    _finite_positive(source, "e0_mpa", data.get("e0_mpa"))
    ladder = _increasing(source, "ladder_n", data.get("ladder_n"), lo=0.0)
    if ladder[0] <= 0:
        _fail(source, f"ladder_n {ladder} must be positive forces (N)")
    groups = data.get("groups")
    if not isinstance(groups, list) or not groups or not all(isinstance(g, str) for g in groups) \
            or len(set(groups)) != len(groups):
        _fail(source, f"groups is {groups!r}, not a list of distinct location group names")
    families = data.get("families")
    if not isinstance(families, dict) or not families:
        _fail(source, f"families is {str(families)[:60]!r}, not an object of families")
    arrays = {}
    for fam, d in families.items():
        if not isinstance(d, dict):
            _fail(source, f"family {fam} is not an object")
        levels = d.get("levels")
        if not isinstance(levels, list) or not levels:
            _fail(source, f"{fam}: levels is {str(levels)[:60]!r}, not a list of grid axes")
        coords = d.get("coords", ["wall"] * len(levels))
        if not isinstance(coords, list) or len(coords) != len(levels) or any(c not in COORD_KINDS for c in coords):
            _fail(source, f"{fam}: coords {coords!r} must name one of {', '.join(COORD_KINDS)} per grid axis "
                          f"({len(levels)})")
        params = d.get("params", [])
        if not isinstance(params, list) or (params and len(params) != len(levels)):
            _fail(source, f"{fam}: params {params!r} must name each of the {len(levels)} grid axes")
        for k, (lv, c) in enumerate(zip(levels, coords)):
            name = f"{fam}: levels of {params[k] if params else f'axis {k}'}"
            # a size's coordinate is u = −log(L/2 − a): defined below the half-side only
            lo, hi = (0.0, HALF_SIDE) if c == "wall" else (-HALF_SIDE, HALF_SIDE + 1e-9)
            _increasing(source, name, lv, lo, hi)
            if len(lv) < 2:
                _fail(source, f"{name} {lv}: an axis needs two levels at least to be interpolated")
        shape = tuple(len(lv) for lv in levels) + (len(ladder),)
        per_group = d.get("groups")
        if not isinstance(per_group, dict):
            _fail(source, f"{fam}: groups is not an object")
        missing = [g for g in groups if g not in per_group]
        if missing:
            _fail(source, f"{fam}: no depths for group {', '.join(missing)} (the table lists {', '.join(groups)})")
        for g in groups:
            gd = per_group[g]
            if not isinstance(gd, dict):
                _fail(source, f"{fam} {g}: not an object of plus, minus, extrapolated")
            for key in ARRAY_KEYS:
                where = f"{fam} {g} {key}"
                if key not in gd:
                    _fail(source, f"{where}: missing")
                if key == "extrapolated":
                    leaves = _leaves(source, where, gd[key], shape, lambda v: isinstance(v, bool), "true or false")
                    arrays[fam, g, key] = np.array(leaves, dtype=bool).reshape(shape)
                else:
                    leaves = _leaves(source, where, gd[key], shape, lambda v: v is None or _number(v),
                                     "a depth (a number, or null where the FEM failed)")
                    arrays[fam, g, key] = np.array([math.nan if v is None else float(v) for v in leaves],
                                                   dtype="<f8").reshape(shape)
                    arrays[fam, g, key + ":missing"] = np.array([v is None for v in leaves], bool).reshape(shape)
    return arrays


# -- values --------------------------------------------------------------------------------------
def node_name(data: dict, fam: str, idx) -> str:
    """'sphere node r=14 (index [2])': a node by its parameters' values."""
    d = data["families"][fam]
    params = d.get("params") or [f"p{k}" for k in range(len(d["levels"]))]
    vals = ", ".join(f"{p}={d['levels'][k][i]:g}" for k, (p, i) in enumerate(zip(params, idx)))
    return f"{fam} node {vals} (index {list(idx)})"


def check_values(data: dict, arrays: dict, source: str) -> None:
    """The depths' sanity: finite, positive, below L/2, increasing in force along each
    node's ladder (rungs present), every rung solved at one node at least; the validation
    block's errors finite and ≥ 0. ``SurrogateFileError`` naming family, group, node, rung."""
    ladder = data["ladder_n"]
    for (fam, g, key), a in arrays.items():
        if key not in DEPTH_KEYS:
            continue
        where = f"{fam} {g} {key} jaw"
        present = ~arrays[fam, g, key + ":missing"]
        for mask, why in ((present & ~np.isfinite(a), "is not a finite number"),
                          (present & np.isfinite(a) & (a <= 0), "is not positive"),
                          (present & (a >= MAX_DEPTH_MM), f"is beyond the cube's half-side ({MAX_DEPTH_MM:g} mm)")):
            if mask.any():
                idx = tuple(int(i) for i in np.argwhere(mask)[0])
                _fail(source, f"{where}, {node_name(data, fam, idx[:-1])} at {ladder[idx[-1]]:g} N: depth "
                              f"{float(a[idx])!r} mm {why}")
        # along each node's ladder, every present rung deeper than the last present one below it
        last = np.full(a.shape[:-1], -np.inf)
        for k in range(a.shape[-1]):
            here = present[..., k]
            down = here & (a[..., k] <= last)
            if down.any():
                idx = tuple(int(i) for i in np.argwhere(down)[0])
                prev = max(j for j in range(k) if present[idx + (j,)])
                _fail(source, f"{where}, {node_name(data, fam, idx)}: depth {float(a[idx + (k,)])!r} mm at {ladder[k]:g} N "
                              f"is not deeper than {float(a[idx + (prev,)])!r} mm at {ladder[prev]:g} N (a depth grows "
                              "with the force)")
            last = np.where(here, a[..., k], last)
        solved = present.reshape(-1, a.shape[-1]).any(axis=0)
        if not solved.all():
            k = int(np.flatnonzero(~solved)[0])
            _fail(source, f"{where}: no node has a depth at {ladder[k]:g} N (nothing to fill the missing ones from)")
    if "validation" in data:
        val = data["validation"]
        fams = val.get("families", {}) if isinstance(val, dict) else None
        if not isinstance(fams, dict) or not all(isinstance(v, dict) for v in fams.values()):
            _fail(source, "validation: not an object of per-family errors")
        for f, v in fams.items():
            for k in ("rms_pct", "max_pct"):
                x = v.get(k)
                if k in v and (not _number(x) or not math.isfinite(x) or x < 0):
                    _fail(source, f"validation {f} {k} is {x!r}, not a finite error ≥ 0 (%)")
            if "rms_pct" not in v:
                _fail(source, f"validation {f}: no rms_pct")


# -- the hash ------------------------------------------------------------------------------------
def _canonical(obj):
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if _number(obj):
        v = float(obj)
        return repr(v) if not math.isfinite(v) else (0.0 if v == 0.0 else v)
    return repr(obj)


def content_hash(data: dict, arrays: dict | None = None) -> str:
    """SHA-256 (hex) of the table's contents as the module docstring defines it; ``arrays``:
    from ``parse_arrays`` (parsed here when not given)."""
    arrays = parse_arrays(data, "table") if arrays is None else arrays
    rest = {k: v for k, v in data.items() if k != HASH_KEY}
    groups = set(data["groups"])  # the arrays read (and hashed as bytes below); anything else as JSON
    rest["families"] = {f: {**d, "groups": {g: {k: v for k, v in gd.items() if g not in groups or k not in ARRAY_KEYS}
                                             for g, gd in d["groups"].items()}}
                        for f, d in data["families"].items()}
    h = hashlib.sha256(HASH_SCHEME)
    h.update(json.dumps(_canonical(rest), sort_keys=True, separators=(",", ":"), allow_nan=False).encode())
    for fam, g, key in itertools.product(sorted(data["families"]), sorted(data["groups"]), ARRAY_KEYS):
        a = np.ascontiguousarray(arrays[fam, g, key], dtype="<f8" if key in DEPTH_KEYS else "|b1")
        h.update(f"\n{fam}/{g}/{key}:{a.dtype.str}:{list(a.shape)}:".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def stamp(data: dict) -> dict:
    """The table with its ``content_sha256`` (the structure must hold; values are not judged:
    a build is written whatever its depths, then refused on read, never lost)."""
    return {**data, HASH_KEY: content_hash(data)}


def verify(data: dict, source: str, hashes: str = "require", also=None) -> tuple[str, bool]:
    """(content hash, whether the table carried it) after the structure and sanity checks.
    ``hashes``: 'require' (a file: the hash must be there and match), 'if-present' (a hash
    that is there must match: ``surrogate check``, which stamps the others), 'ignore' (a
    table built in memory: its builder's, computed only). ``also(data, source)``: a further
    check of the reader's (its interpolations), run before the hash, so a table that is wrong
    is told what is wrong rather than only that it changed."""
    arrays = parse_arrays(data, source)
    check_values(data, arrays, source)
    if also is not None:
        also(data, source)
    got = content_hash(data, arrays)
    stored = data.get(HASH_KEY)
    if hashes == "ignore":
        return got, stored == got
    if stored is None:
        if hashes == "require":
            _fail(source, f"no content hash ({HASH_KEY}): nothing tells its depths from edited ones (a table "
                          "written before cavitylab stamped its tables, or edited). Check it against the FEM and "
                          f"stamp it: `{restamp_command(source)}` (README: surrogate tables)")
        return got, False
    if stored != got:
        _fail(source, f"content hash mismatch: its values are not the ones `surrogate build`/`extend`/`check "
                      f"--restamp` wrote (stored {str(stored)[:16]}…, computed {got[:16]}…): it was edited or "
                      "corrupted; restore it or rebuild it (`python -m labcore surrogate build`)")
    return got, True
