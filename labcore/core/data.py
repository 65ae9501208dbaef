"""Measurement tables: reading, validating, durable appending, medians.

A measurement table has one row per jaw reading, columns
``sample,gripper,location,repetition,depth_mm,force_n`` (CSV or Parquet). ``force_n`` may be
empty, meaning the gripper's F_MAX. A sample table (optional) gives ``sample,mass_g`` and, for
reference cubes, the true ``cavity`` in the cavity syntax.

One validator (``validate_readings``) serves the table loader and ``MeasurementLog.append``,
so that nothing can be appended that the loader would later refuse. It works on whole columns
(pandas / pyarrow string kernels, numpy masks) and reports the first bad row and column, with
the reason, in the words of a row-by-row check. Names are normalised there, once: ``g20`` is
``G20``, ``+x:center`` is ``+X:center``, from then on every table holds canonical names.

The built-in example (``example_measurements``) is the G20 data of method.md §9: the published
median of ten squeezes per jaw at the three centred pairs (Table A2 of Morant et al. 2026),
stored as one reading per jaw; the raw repetitions were not published.
"""

from __future__ import annotations

import csv
import math
import os
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from .atomic import fsync_folder
from .geometry import HALF_SIDE, SIDE, Cavity, finite_float, parse_cavity
from .locations import DENSITY_G_PER_MM3, GRIPPERS, LOCATIONS_BY_NAME, Location, LocationError, parse_location
from .weighing import DENSITY_RTOL

COLUMNS = ["sample", "gripper", "location", "repetition", "depth_mm", "force_n"]
KEY = ["sample", "gripper", "location", "repetition"]  # one reading per key
EXAMPLE_MEASUREMENTS = "g20_centre_medians.csv"
EXAMPLE_SAMPLES = "reference_samples.csv"
#: ``check_force_at_f_max`` accepts a reading whose force is within this fraction of its
#: gripper's F_MAX. Depth grows about linearly with force at these loads, so 1 % of force is
#: about 1 % of depth: under the repetition spread of method.md §9 (std 0.9-8 % of the median).
FORCE_RTOL = 0.01
#: what a solid 50 mm cube weighs at the method's density (131.25 g)
SOLID_MASS_G = SIDE**3 * DENSITY_G_PER_MM3
#: a weighed mass may exceed ``SOLID_MASS_G`` by this fraction (the density is nominal: the
#: Dragon Skin 10 datasheet gives 1.07 g/cm³ where method.md uses 1.05) before it is refused
#: as implying a negative cavity volume (the same ±2 % as the mass residual's, labcore.core.weighing)
MASS_RTOL = DENSITY_RTOL
_OPPOSITE = {name: loc.opposite().name for name, loc in LOCATIONS_BY_NAME.items()}
_F_MAX = {name: g.f_max_n for name, g in GRIPPERS.items()}


class DataError(ValueError):
    """A measurement or sample table is malformed; the message names file, row and column."""


class TornRowWarning(UserWarning):
    """A measurement log ended in a row cut mid-way; it was set aside and the log repaired."""


def _data_path(name: str) -> Path:
    return Path(str(resources.files("labcore") / "data" / name))


def example_measurements_path() -> Path:
    return _data_path(EXAMPLE_MEASUREMENTS)


def example_samples_path() -> Path:
    return _data_path(EXAMPLE_SAMPLES)


@dataclass(frozen=True)
class RowNames:
    """How the rows of one table are named in messages: CSV line numbers (``first_line`` = the
    line of the first data row) or, for Parquet (``first_line`` None), row numbers from 1."""

    source: str
    first_line: int | None = 2

    def name(self, i: int) -> str:
        return f"line {i + self.first_line}" if self.first_line is not None else f"row {i + 1}"

    def where(self, i: int, column: str) -> str:
        return f"{self.source}: {self.name(i)}, column {column!r}"


def _read_table(path: Path) -> tuple[pd.DataFrame, RowNames]:
    """Read CSV (every cell as text) or Parquet (as stored)."""
    if not path.exists():
        raise DataError(f"{path}: no such file")
    if path.is_dir():
        raise DataError(f"{path}: is a folder, not a table")
    try:
        if path.suffix.lower() in (".parquet", ".pq"):
            return pd.read_parquet(path), RowNames(str(path), None)
        try:  # Arrow's reader: ~5x faster than pandas' C parser on a million rows
            raw = pd.read_csv(path, dtype=str, keep_default_na=False, engine="pyarrow")
        except (ValueError, pa.ArrowException):  # ragged rows, bad bytes …: the C parser says which line
            raw = pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
        raw.columns = [str(c).strip() for c in raw.columns]
        return raw, RowNames(str(path), 2)
    except (ValueError, OSError, pd.errors.ParserError) as exc:  # UnicodeDecodeError is a ValueError
        raise DataError(f"{path}: cannot read the table: {exc}") from None


# -- column kernels ----------------------------------------------------------------------------
# Whole columns at once, on Arrow arrays (pyarrow.compute string kernels, dictionary encoding
# for the few distinct names): a million rows in a few seconds and a few hundred MB, where
# a row-by-row check took a minute and 1.4 GB.
def _text(col: pd.Series) -> pa.Array:
    """The column as stripped Arrow text; nulls (Parquet) as empty text."""
    try:
        arr = pa.array(col, from_pandas=True)
        if not (pa.types.is_string(arr.type) or pa.types.is_large_string(arr.type)):
            raise pa.ArrowTypeError(str(arr.type))
    except (pa.ArrowInvalid, pa.ArrowTypeError):  # numbers, categories or mixed objects: their text
        arr = pa.array(col.astype("string"), from_pandas=True)
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    return pc.utf8_trim_whitespace(pc.fill_null(arr, ""))


def _mask(arr) -> np.ndarray:
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=bool)


def _series(arr: pa.Array) -> pd.Series:
    """An Arrow text array as a pandas text column (no copy with pandas ≥ 3)."""
    return pd.Series(pd.arrays.ArrowStringArray(arr)).astype(str)


def _encoded(text: pa.Array) -> tuple[list[str], np.ndarray]:
    """(distinct values, code of every row)."""
    d = text.dictionary_encode()
    return d.dictionary.to_pylist(), d.indices.to_numpy(zero_copy_only=False)


def _numbers(col: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """(values, empty): a numeric column as is (null = empty), a text column parsed; text that
    is not a number becomes NaN (not empty), so ``~isfinite & ~empty`` marks the bad cells."""
    if pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        v = col.to_numpy(dtype=float, na_value=np.nan)
        return v, np.isnan(v)
    text = _text(col)
    is_empty = pc.equal(text, "")
    try:  # Arrow's cast parses a million cells in ~40 ms, where to_numeric takes ~0.5 s
        v = pc.cast(pc.if_else(is_empty, pa.scalar(None, text.type), text), pa.float64())
        v = v.to_numpy(zero_copy_only=False)
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):  # some cell is not a number
        v = pd.to_numeric(_series(text), errors="coerce").to_numpy(dtype=float, na_value=np.nan)
    return np.asarray(v, dtype=float), _mask(is_empty)


def _cell_text(value) -> str:
    return "" if value is None or (isinstance(value, float) and math.isnan(value)) else str(value).strip()


def _number_reason(value) -> str:
    """Why a cell flagged by ``_numbers`` is not a finite number (the scalar check's words)."""
    text = _cell_text(value)
    if text == "":
        return "empty"
    try:
        finite_float(text)
    except ValueError as exc:
        return str(exc)
    return f"{text!r} is not a number"


def _canonical_locations(text: pa.Array) -> tuple[pa.Array, np.ndarray, dict[str, str]]:
    """(canonical names, bad rows, reason per bad spelling). Each distinct spelling is parsed
    once: a table holds a few dozen at most."""
    spellings, codes = _encoded(text)
    names, reasons = [], {}
    for spelling in spellings:
        try:
            if not spelling:
                raise LocationError("empty")
            names.append(parse_location(spelling).name)
        except LocationError as exc:
            names.append("")
            reasons[spelling] = str(exc)
    bad = np.array([n == "" for n in names], dtype=bool)[codes] if names else np.zeros(0, dtype=bool)
    return pc.take(pa.array(names, pa.large_string()), pa.array(codes)), bad, reasons


def _grippers(text: pa.Array) -> tuple[pa.Array, np.ndarray, np.ndarray]:
    """(upper-case names, bad rows, F_MAX of each row (NaN where bad))."""
    upper = pc.utf8_upper(text)
    names, codes = _encoded(upper)
    f_max = np.array([_F_MAX.get(n, np.nan) for n in names] + [np.nan])[codes]
    return upper, np.isnan(f_max), f_max


Check = tuple[str, np.ndarray, Callable[[int], str]]  # column, bad rows, reason for row i


def _raise_first(checks: list[Check], rows: RowNames, n: int) -> None:
    """Raise for the first bad row and, within it, the first failing check in ``checks``."""
    firsts = [(int(np.argmax(bad)) if bad.any() else n, k) for k, (_, bad, _) in enumerate(checks)]
    i, k = min(firsts)
    if i == n:
        return
    column, bad, reason = checks[k]
    count = int(bad.sum())
    more = f" ({count} rows fail this check; this is the first)" if count > 1 else ""
    raise DataError(f"{rows.where(i, column)}: {reason(i)}{more}")


# -- the validator -------------------------------------------------------------------------------
def validate_readings(raw: pd.DataFrame, rows: RowNames) -> pd.DataFrame:
    """Check every cell of a table of readings and return it typed, with canonical names and
    empty forces filled with the gripper's F_MAX. Raises ``DataError`` naming the first bad
    row and column. Row-level only: duplicates and pairs are ``check_table``'s business."""
    n = len(raw)
    sample = _text(raw["sample"])
    gripper, gripper_bad, f_max = _grippers(_text(raw["gripper"]))
    loc_text = _text(raw["location"])
    location, location_bad, loc_reasons = _canonical_locations(loc_text)
    rep, rep_empty = _numbers(raw["repetition"])
    depth, depth_empty = _numbers(raw["depth_mm"])
    force, force_empty = _numbers(raw["force_n"])
    force = np.where(force_empty, f_max, force)
    with np.errstate(invalid="ignore"):
        rep_bad = rep_empty | ~np.isfinite(rep) | (rep != np.round(rep)) | (rep < 0)
        depth_bad = depth_empty | ~np.isfinite(depth) | ~((depth > 0) & (depth < HALF_SIDE))
        force_bad = ~force_empty & ~(np.isfinite(force) & (force > 0))

    def raw_at(column):
        return lambda i: raw[column].iloc[i]

    def sample_reason(i):
        text = sample[i].as_py()
        return "empty" if text == "" else f"{text!r} holds a line break"

    checks: list[Check] = [
        ("sample", _mask(pc.equal(sample, "")) | _mask(pc.match_substring_regex(sample, "[\r\n]")), sample_reason),
        ("gripper", gripper_bad,
         lambda i: f"unknown gripper {raw_at('gripper')(i)!r} (expected one of {', '.join(GRIPPERS)})"),
        ("location", location_bad, lambda i: loc_reasons[loc_text[i].as_py()]),
        ("repetition", rep_bad, lambda i: _repetition_reason(raw_at("repetition")(i))),
        ("depth_mm", depth_bad, lambda i: _depth_reason(raw_at("depth_mm")(i))),
        ("force_n", force_bad, lambda i: _force_reason(raw_at("force_n")(i))),
    ]
    _raise_first(checks, rows, n)
    df = pd.DataFrame({"sample": _series(sample), "gripper": _series(gripper), "location": _series(location),
                       "repetition": rep.astype(np.int64), "depth_mm": depth, "force_n": force}, columns=COLUMNS)
    df.attrs["rows"] = {"source": rows.source, "first_line": rows.first_line}
    return df


def _repetition_reason(value) -> str:
    v = _parsed(value)
    if isinstance(v, str):
        return v
    if v != round(v):
        shown = repr(_cell_text(value)) if isinstance(value, str) else _cell_text(value)
        return f"{shown} is not a whole number"
    return f"repetition {v:g} is negative"


def _depth_reason(value) -> str:
    v = _parsed(value)
    if isinstance(v, str):
        return v
    if v < 0:
        return f"depth {v} is negative"
    if v == 0:
        return "depth 0 mm: a jaw pushing with F_MAX always indents the cube (a depth must be > 0)"
    return (f"depth {v:g} mm is not plausible: a jaw that went {HALF_SIDE:g} mm deep would have reached "
            f"the centre of the {SIDE:g} mm cube (a depth must be < {HALF_SIDE:g} mm)")


def _force_reason(value) -> str:
    v = _parsed(value)
    return v if isinstance(v, str) else f"force {v} must be positive"


def _parsed(value) -> float | str:
    """The cell as a finite float, or the reason it is not one."""
    try:
        return finite_float(_cell_text(value))
    except ValueError:
        return _number_reason(value)


# -- table-level checks ----------------------------------------------------------------------------
def _check_duplicates(df: pd.DataFrame, rows: RowNames) -> None:
    dup = df.duplicated(KEY, keep="first").to_numpy()
    if dup.any():
        i = int(np.argmax(dup))
        first = int(np.argmax((df[KEY] == df.loc[i, KEY]).all(axis=1).to_numpy()))
        r = df.loc[i]
        raise DataError(
            f"{rows.where(i, 'repetition')}: duplicated reading {r['sample']}/{r['gripper']}/"
            f"{r['location']} repetition {r['repetition']} (first at {rows.name(first)})"
        )


def _check_pairs(df: pd.DataFrame, rows: RowNames) -> None:
    """Each grasp squeezes two opposite faces: a jaw reading without its opposite is an error."""
    trip = df[["sample", "gripper", "location"]].drop_duplicates()  # keeps first rows, in order
    want = pd.MultiIndex.from_arrays([trip["sample"], trip["gripper"], trip["location"].map(_OPPOSITE)])
    missing = ~want.isin(pd.MultiIndex.from_frame(trip))
    if missing.any():
        j = int(np.argmax(missing))
        i = int(trip.index[j])
        s, g, loc = trip.iloc[j]
        raise DataError(f"{rows.where(i, 'location')}: {s}/{g} has {loc} but not its opposite jaw {_OPPOSITE[loc]}")


def check_force_at_f_max(df: pd.DataFrame, rtol: float = FORCE_RTOL) -> None:
    """Refuse readings not taken at their gripper's F_MAX.

    The method compares each depth with the homogeneous depth at F_MAX (h_flat, the stage-1
    table, the FEM replay all assume it): a depth reached at 3 N would pass for a stiff cube.
    ``rtol`` is the accepted relative difference (``FORCE_RTOL``, 1 %). The message names
    up to five of the rows (CSV lines or Parquet rows of the loaded table)."""
    f_max = df["gripper"].map(_F_MAX).to_numpy(dtype=float, na_value=np.nan)
    force = df["force_n"].to_numpy(dtype=float)
    bad = ~(np.abs(force - f_max) <= rtol * f_max * (1 + 1e-9))  # 7.425 N is within 1 % of 7.5 N, in floats too
    if not bad.any():
        return
    info = df.attrs.get("rows", {})
    rows = RowNames(info.get("source", "the table"), info.get("first_line"))
    idx = np.flatnonzero(bad)
    named = ", ".join(f"{rows.name(int(i))} ({force[i]:g} N, {df['gripper'].iloc[i]} F_MAX {f_max[i]:g} N)"
                      for i in idx[:5])
    more = f" and {len(idx) - 5} more" if len(idx) > 5 else ""
    raise DataError(
        f"{rows.source}: {len(idx)} reading(s) not taken at the gripper's F_MAX (±{rtol:.0%}): {named}{more}. "
        "The method compares depths reached at F_MAX; measure at F_MAX, or leave force_n empty if it was")


def check_table(df: pd.DataFrame, rows: RowNames, require_pairs: bool = True) -> None:
    """What a whole table must satisfy beyond its rows: one reading per key, and (a finished
    table) both jaws of every grasp."""
    _check_duplicates(df, rows)
    if require_pairs:
        _check_pairs(df, rows)


def _load(path: Path, require_pairs: bool, allow_empty: bool) -> pd.DataFrame:
    raw, rows = _read_table(path)
    missing = [c for c in COLUMNS if c not in raw.columns]
    if missing:
        hint = ("; the header looks semicolon-separated: save the table with commas"
                if len(raw.columns) == 1 and ";" in str(raw.columns[0]) else "")
        raise DataError(f"{path}: missing column(s) {', '.join(missing)}; expected {','.join(COLUMNS)}{hint}")
    if raw.empty and not allow_empty:
        raise DataError(f"{path}: the table has no readings")
    df = validate_readings(raw, rows)
    del raw
    pa.default_memory_pool().release_unused()  # the raw text's buffers, before the table checks
    check_table(df, rows, require_pairs)
    return df


def load_measurements(path: str | os.PathLike | None = None) -> pd.DataFrame:
    """Read and validate a measurement table (None: the built-in G20 example)."""
    path = Path(path) if path is not None else example_measurements_path()
    return _load(path, require_pairs=True, allow_empty=False)


# -- samples ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SampleInfo:
    sample: str
    mass_g: float | None = None
    cavity: Cavity | None = None  # ground truth, when known


def _mass(rows: RowNames, i: int, value) -> float | None:
    text = _cell_text(value)
    if text == "":
        return None
    try:
        mass = finite_float(text)
    except ValueError as exc:
        raise DataError(f"{rows.where(i, 'mass_g')}: {exc}") from None
    if mass <= 0:
        raise DataError(f"{rows.where(i, 'mass_g')}: mass {mass} must be positive")
    if mass > SOLID_MASS_G * (1 + MASS_RTOL):
        volume = SIDE**3 - mass / DENSITY_G_PER_MM3
        raise DataError(
            f"{rows.where(i, 'mass_g')}: mass {mass:g} g is more than a solid {SIDE:g} mm cube weighs "
            f"({SOLID_MASS_G:.4g} g at {DENSITY_G_PER_MM3 * 1e3:g} g/cm³): it implies a cavity volume of "
            f"{volume:.0f} mm³ < 0")
    return mass


def load_samples(path: str | os.PathLike | None = None) -> dict[str, SampleInfo]:
    """Read a sample table (``sample,mass_g[,cavity]``); None: the reference cubes."""
    path = Path(path) if path is not None else example_samples_path()
    raw, rows = _read_table(path)
    if "sample" not in raw.columns:
        raise DataError(f"{path}: missing column 'sample'")
    out: dict[str, SampleInfo] = {}
    first_at: dict[str, int] = {}
    for i, r in enumerate(raw.to_dict("records")):
        name = _cell_text(r["sample"])
        if not name:
            raise DataError(f"{rows.where(i, 'sample')}: empty")
        if name in first_at:
            raise DataError(f"{rows.where(i, 'sample')}: sample {name!r} is listed twice "
                            f"(first at {rows.name(first_at[name])}): which mass is right?")
        first_at[name] = i
        mass = _mass(rows, i, r.get("mass_g"))
        cavity = None
        text = _cell_text(r.get("cavity"))
        if text:
            try:
                cavity = parse_cavity(text)
            except ValueError as exc:
                raise DataError(f"{rows.where(i, 'cavity')}: {exc}") from None
            if not cavity.is_feasible(w_min=0.0):
                raise DataError(f"{rows.where(i, 'cavity')}: {text!r} does not fit inside the {SIDE:g} mm cube "
                                f"(or is below the smallest cavity size)")
        out[name] = SampleInfo(name, mass, cavity)
    return out


# -- medians -----------------------------------------------------------------------------------------
def median_depths(df: pd.DataFrame) -> pd.DataFrame:
    """Median depth and force over repetitions per (sample, gripper, location), with the count
    and the spread (std) kept for reporting."""
    g = df.groupby(["sample", "gripper", "location"], sort=False)
    out = g.agg(
        depth_mm=("depth_mm", "median"),
        depth_std_mm=("depth_mm", "std"),
        force_n=("force_n", "median"),
        repetitions=("depth_mm", "size"),
    ).reset_index()
    return out


def uneven_repetitions(medians: pd.DataFrame) -> list[str]:
    """One line per (sample, gripper) whose jaws were read a different number of times: the
    estimators weigh every jaw's median alike, yet a median of fewer readings is noisier."""
    out = []
    for (sample, gripper), g in medians.groupby(["sample", "gripper"], sort=False):
        n = g["repetitions"]
        if n.nunique() > 1:
            few = ", ".join(f"{loc} ×{k}" for loc, k in zip(g["location"], n) if k < n.max())
            out.append(f"{sample}/{gripper}: jaws read unevenly ({n.max()} readings at most; {few}): "
                       "every jaw's median is weighed alike, the noisier ones too")
    return out


def depths_by_location(medians: pd.DataFrame, sample: str, gripper: str) -> dict[Location, float]:
    sel = medians[(medians["sample"] == sample) & (medians["gripper"] == gripper)]
    return {LOCATIONS_BY_NAME[loc]: float(d) for loc, d in zip(sel["location"], sel["depth_mm"])}


def depths_by_sample(medians: pd.DataFrame) -> dict[tuple[str, str], dict[Location, float]]:
    """(sample, gripper) -> ``depths_by_location`` of it, for every pair in table order: one
    pass over the medians, where a filter per sample scans the whole table each time."""
    out: dict[tuple[str, str], dict[Location, float]] = {}
    for s, g, loc, d in zip(medians["sample"], medians["gripper"], medians["location"], medians["depth_mm"]):
        out.setdefault((s, g), {})[LOCATIONS_BY_NAME[loc]] = float(d)
    return out


# -- the measurement log -------------------------------------------------------------------------------
def _complete_length(f, size: int) -> int:
    """Offset just past the last newline of the open binary file ``f`` (0 when none)."""
    block = 4096
    end = size
    while end > 0:
        start = max(0, end - block)
        f.seek(start)
        k = f.read(end - start).rfind(b"\n")
        if k >= 0:
            return start + k + 1
        end, block = start, block * 4
    return 0


def _csv_cell(value) -> str:
    """A value as the log will hold it: None → empty (F_MAX for a force), floats by repr."""
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return str(value)


class MeasurementLog:
    """Append jaw readings to a CSV as they arrive, flushed and fsynced row by row, so that a
    crash mid-session loses nothing and the session can resume from the file.

    On open, a last row cut mid-way (power loss, full disk: the file does not end in a newline)
    is moved to ``<log>.torn`` (appended there, with a newline), the log truncated to its last
    complete row, and a ``TornRowWarning`` issued; ``recovered`` then names the side file.
    ``append`` runs the loader's validator on the exact text it is about to write and refuses a
    reading already in the log, so that the log always loads."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.recovered: Path | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists():
            self._check_header()  # before any repair: a file that is not a log is never touched
            self._repair_torn_tail()
        if not self.path.exists() or self.path.stat().st_size == 0:
            self._write_header()
        self._check_header()
        self._done = {tuple(k): i for i, k in enumerate(self.readings()[KEY].itertuples(index=False, name=None))}

    def _write_header(self) -> None:
        with open(self.path, "w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)
            f.flush()
            os.fsync(f.fileno())
        fsync_folder(self.path.parent)

    def _check_header(self) -> None:
        """Refuse a file whose first line is not the log's header (reading only). A file
        without a complete line passes only when it is the header cut short (a crash while
        the log was created), which the torn-tail repair then rewrites."""
        with open(self.path, "rb") as f:
            head = f.read(4096)
        if b"\n" not in head:
            if not (",".join(COLUMNS) + "\r\n").encode().startswith(head):
                raise DataError(f"{self.path}: not a measurement log (its only line, {head[:60]!r}, is not the "
                                f"header {','.join(COLUMNS)}); the file was left as it is")
            return
        with open(self.path, newline="", encoding="utf-8", errors="replace") as f:
            header = next(csv.reader(f), [])
        if header != COLUMNS:
            raise DataError(f"{self.path}: not a measurement log (header {','.join(header)!r}, "
                            f"expected {','.join(COLUMNS)})")

    def _repair_torn_tail(self) -> None:
        with open(self.path, "r+b") as f:
            size = f.seek(0, os.SEEK_END)
            keep = _complete_length(f, size)
            if keep == size:
                return
            f.seek(keep)
            fragment = f.read()
            side = self.path.with_name(self.path.name + ".torn")
            with open(side, "ab") as s:  # the fragment is kept (durably) before the log loses it
                s.write(fragment + b"\n")
                s.flush()
                os.fsync(s.fileno())
            fsync_folder(side.parent)
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
        self.recovered = side
        warnings.warn(f"{self.path}: the last row was cut mid-way ({len(fragment)} bytes: {fragment[:80]!r}); "
                      f"kept in {side}, the log truncated to its last complete row", TornRowWarning, stacklevel=3)

    def append(self, sample: str, gripper: str, location: str, repetition: int, depth_mm: float,
               force_n: float | None = None) -> None:
        """Validate, then write one reading and fsync it; ``DataError`` (nothing written) when
        the loader would refuse it or it is already in the log."""
        values = [sample, gripper, location, repetition, depth_mm, force_n]
        raw = pd.DataFrame([[_csv_cell(v) for v in values]], columns=COLUMNS, dtype=str)
        line = len(self._done) + 2
        rows = RowNames(f"{self.path} (new reading, not written)", line)
        row = validate_readings(raw, rows).iloc[0]
        key = (row["sample"], row["gripper"], row["location"], int(row["repetition"]))
        if key in self._done:
            raise DataError(f"{rows.where(0, 'repetition')}: duplicated reading {'/'.join(key[:3])} repetition "
                            f"{key[3]} (already at line {self._done[key] + 2})")
        force_text = "" if raw["force_n"].iloc[0].strip() == "" else repr(float(row["force_n"]))
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([*key, repr(float(row["depth_mm"])), force_text])
            f.flush()
            os.fsync(f.fileno())
        self._done[key] = len(self._done)

    def readings(self) -> pd.DataFrame:
        """What has been recorded so far, validated and typed as ``load_measurements`` gives it
        (a resumed session starts from this); a grasp may still lack its second jaw."""
        return _load(self.path, require_pairs=False, allow_empty=True)

    def done(self) -> set[tuple[str, str, str, int]]:
        """(sample, gripper, location, repetition) of every reading in the log."""
        return {(s, g, loc, int(r)) for s, g, loc, r in self.readings()[KEY].itertuples(index=False, name=None)}
