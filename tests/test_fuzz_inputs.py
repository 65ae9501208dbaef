"""Fuzzing the table readers and the cavity syntax (issue 8): every input gives either a table
that is plausible in every cell, or a ``DataError`` / ``ValueError`` whose message names the
file; never another exception (a traceback for the user), never success on an implausible
table. The CLI-level version (exit code 2) belongs with the CLI."""

from __future__ import annotations

import csv
import io
import math

import pandas as pd
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from labcore.core.data import COLUMNS, SOLID_MASS_G, DataError, load_measurements, load_samples
from labcore.core.geometry import Cavity, parse_cavity
from labcore.core.locations import GRIPPERS, LOCATIONS_BY_NAME

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

SAMPLES = st.one_of(st.sampled_from(["S", "T", "", " S ", "None", "a,b", "x\ny", "nan"]), st.text(max_size=4))
GRIPPER_NAMES = st.one_of(st.sampled_from(["G20", "g25", "G30", "", " G20 "]), st.text(max_size=3))
LOCATION_NAMES = st.one_of(
    st.sampled_from(["+X:center", "-X:center", "+y:CENTER", "-Z:off:+Y", "+X:middle", "", "X:center",
                     "+X:edge:+X", "+Z:edge:-x"]), st.text(max_size=10))
REPETITIONS = st.one_of(st.sampled_from(["1", "2", "1.5", "-1", "abc", "", "1e3", "0"]),
                        st.integers(-2, 5).map(str))
DEPTHS = st.one_of(st.sampled_from(["0", "25", "24.9", "nan", "inf", "-1", "1e9", "", "2", "-0.0"]),
                   st.floats(-5, 40).map(repr), st.floats().map(repr))
FORCES = st.one_of(st.sampled_from(["", "7.5", "3", "0", "-1", "nan", "7.45", "x"]), st.floats().map(repr))
ROW = st.tuples(SAMPLES, GRIPPER_NAMES, LOCATION_NAMES, REPETITIONS, DEPTHS, FORCES)
#: rows that are valid on their own, so that some fuzzed tables load (then they must be plausible)
GOOD_ROW = st.tuples(st.sampled_from(["S", "T"]), st.sampled_from(["G20", "g25"]),
                     st.sampled_from(["+X:center", "-y:center", "+Z:off:-X"]), st.sampled_from(["1", "2"]),
                     st.floats(0.01, 24.9).map(repr), st.sampled_from(["", "7.5", "3"]))


def _with_opposites(rows, mirror):
    """Add the opposite jaw of some rows, so that some fuzzed tables are complete."""
    out = []
    for row, m in zip(rows, mirror):
        out.append(list(row))
        loc = LOCATIONS_BY_NAME.get(row[2])
        if m and loc is not None:
            out.append([row[0], row[1], loc.opposite().name, row[3], row[4], row[5]])
    return out


def _assert_plausible(df: pd.DataFrame) -> None:
    assert list(df.columns) == COLUMNS and len(df) > 0
    assert df["depth_mm"].map(math.isfinite).all() and ((df["depth_mm"] > 0) & (df["depth_mm"] < 25)).all()
    assert df["force_n"].map(math.isfinite).all() and (df["force_n"] > 0).all()
    assert df["gripper"].isin(list(GRIPPERS)).all() and df["location"].isin(list(LOCATIONS_BY_NAME)).all()
    assert (df["sample"].str.strip() == df["sample"]).all() and (df["sample"] != "").all()
    assert (df["repetition"] >= 0).all() and str(df["repetition"].dtype) == "int64"
    assert not df.duplicated(["sample", "gripper", "location", "repetition"]).any()
    present = set(zip(df["sample"], df["gripper"], df["location"]))
    assert all((s, g, LOCATIONS_BY_NAME[loc].opposite().name) in present for s, g, loc in present)


def _load(path):
    try:
        df = load_measurements(path)
    except DataError as exc:
        msg = str(exc)
        assert msg.startswith(str(path)) and len(msg) > len(str(path)) + 8, msg
        event("refused")
        return None
    _assert_plausible(df)
    event("loaded")
    return df


@settings(FUZZ, max_examples=100)
@given(rows=st.one_of(st.lists(GOOD_ROW, min_size=1, max_size=4), st.lists(st.one_of(ROW, GOOD_ROW), min_size=1, max_size=8)),
       mirror=st.lists(st.sampled_from([True, True, True, False]), min_size=8, max_size=8),
       fmt=st.sampled_from(["csv", "parquet"]))
def test_fuzzed_tables_load_plausibly_or_fail_clearly(tmp_path_factory, rows, mirror, fmt):
    rows = _with_opposites(rows, mirror)
    path = tmp_path_factory.mktemp("f") / f"m.{fmt}"
    if fmt == "csv":
        buf = io.StringIO()
        csv.writer(buf).writerows([COLUMNS, *rows])
        path.write_text(buf.getvalue())
    else:
        pd.DataFrame(rows, columns=COLUMNS).to_parquet(path)
    _load(path)


@FUZZ
@given(body=st.binary(max_size=200), keep_header=st.booleans())
def test_fuzzed_bytes_fail_clearly(tmp_path_factory, body, keep_header):
    path = tmp_path_factory.mktemp("b") / "m.csv"
    path.write_bytes(((",".join(COLUMNS) + "\n").encode() if keep_header else b"") + body)
    _load(path)


@settings(FUZZ, max_examples=100)
@given(lines=st.lists(st.lists(st.sampled_from(["S", "G20", "+X:center", "-X:center", "1", "2.0", "", '"', "7.5"]),
                               max_size=8), min_size=1, max_size=5))
def test_fuzzed_csv_shapes_fail_clearly(tmp_path_factory, lines):
    """Wrong field counts, stray quotes, short rows: text joined by hand, not by csv.writer."""
    path = tmp_path_factory.mktemp("s") / "m.csv"
    path.write_text(",".join(COLUMNS) + "\n" + "\n".join(",".join(cells) for cells in lines) + "\n")
    _load(path)


CAVITY_TEXT = st.one_of(
    st.text(alphabet="spherecubodiyamfnt:=,.+-xXYZ0123456789 a_M", max_size=40),
    st.builds(lambda fam, kv: f"{fam}:{kv}", st.sampled_from(["sphere", "cube", "cuboid", "pyramid", "none"]),
              st.text(alphabet="rabhzxyoffsetapex=,.+-XYZ0123456789e", max_size=30)),
    st.text(max_size=12))


@FUZZ
@given(text=CAVITY_TEXT)
def test_fuzzed_cavity_syntax_parses_or_fails_clearly(text):
    try:
        cavity = parse_cavity(text)
    except ValueError as exc:
        assert str(exc)
        return
    assert isinstance(cavity, Cavity)
    assert parse_cavity(str(cavity)) == cavity or str(parse_cavity(str(cavity))) == str(cavity)


@FUZZ
@given(rows=st.lists(st.tuples(SAMPLES, st.one_of(st.sampled_from(["", "100", "0", "-3", "200", "131", "133.8", "nan"]),
                                                  st.floats().map(repr)),
                               st.one_of(CAVITY_TEXT, st.sampled_from(["sphere:r=20", "sphere:r=60", "cube:a=49.9",
                                                                         "M_cube", ""]))),
                     min_size=1, max_size=5))
def test_fuzzed_sample_tables_are_plausible_or_fail_clearly(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("s") / "s.csv"
    buf = io.StringIO()
    csv.writer(buf).writerows([["sample", "mass_g", "cavity"], *rows])
    path.write_text(buf.getvalue())
    try:
        out = load_samples(path)
    except DataError as exc:
        assert str(exc).startswith(str(path))
        return
    assert len(out) == len(rows)  # no sample silently replaced by a later row
    for info in out.values():
        assert info.mass_g is None or 0 < info.mass_g <= SOLID_MASS_G * 1.02
        assert info.cavity is None or info.cavity.is_feasible(w_min=0.0)
