import csv
import math
import warnings

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labcore.commands.cli import main
from labcore.core.data import (COLUMNS, FORCE_RTOL, DataError, MeasurementLog, SampleInfo, TornRowWarning,
                               check_force_at_f_max, depths_by_location, load_measurements, load_samples,
                               median_depths, uneven_repetitions)

HEADER = ",".join(COLUMNS)


def write(tmp_path, body, name="m.csv"):
    p = tmp_path / name
    p.write_text(HEADER + "\n" + body)
    return p


GOOD = "S,G20,+X:center,1,2.0,\nS,G20,-X:center,1,2.2,7.5\n"


def test_example_loads_and_medians():
    df = load_measurements()
    assert len(df) == 30 and set(df["sample"]) == {"M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid"}
    assert (df["force_n"] == 7.5).all()  # empty force means F_MAX
    med = median_depths(df)
    row = med[(med["sample"] == "M_pyramid") & (med["location"] == "-Y:center")]
    assert float(row["depth_mm"].iloc[0]) == 1.71
    assert set(load_samples()) == set(df["sample"])


def test_medians_over_repetitions(tmp_path):
    body = "".join(f"S,G20,{loc},{k},{d},\n" for k, d in enumerate([1.0, 5.0, 2.0], 1) for loc in ("+X:center", "-X:center"))
    med = median_depths(load_measurements(write(tmp_path, body)))
    assert list(med["depth_mm"]) == [2.0, 2.0] and list(med["repetitions"]) == [3, 3]


def test_uneven_repetitions_are_named(tmp_path, capsys):
    body = "".join(f"S,G20,{loc},{k},{d},\n" for k, d in enumerate([1.3, 1.4, 1.35], 1) for loc in ("+X:center", "-X:center"))
    path = write(tmp_path, body)
    assert uneven_repetitions(median_depths(load_measurements(path))) == []
    path = write(tmp_path, body.rsplit("S,G20,-X", 1)[0] + "T,G20,+X:center,1,1.3,\nT,G20,-X:center,1,1.3,\n")
    (line,) = uneven_repetitions(median_depths(load_measurements(path)))
    assert line.startswith("S/G20: jaws read unevenly (3 readings at most; -X:center ×2)")
    assert main(["estimate", str(path), "--model", "influence"]) == 0
    assert "note: S/G20: jaws read unevenly" in " ".join(capsys.readouterr().err.split())


def test_parquet_is_read(tmp_path):
    df = load_measurements(write(tmp_path, GOOD))
    p = tmp_path / "m.parquet"
    df.to_parquet(p)
    assert load_measurements(p).equals(df)


@pytest.mark.parametrize("body, fragment", [
    ("S,G30,+X:center,1,2.0,\n", "line 2, column 'gripper': unknown gripper 'G30'"),
    ("S,G20,+X:middle,1,2.0,\n", "line 2, column 'location'"),
    ("S,G20,+X:center,1,-1,\nS,G20,-X:center,1,1,\n", "line 2, column 'depth_mm': depth -1.0 is negative"),
    ("S,G20,+X:center,1,inf,\n", "line 2, column 'depth_mm': 'inf' is not finite"),
    ("S,G20,+X:center,1,abc,\n", "'abc' is not a number"),
    ("S,G20,+X:center,1,2.0,\n", "line 2, column 'location': S/G20 has +X:center but not its opposite jaw -X:center"),
    (GOOD + "S,G20,+X:center,1,2.1,\n", "line 4, column 'repetition': duplicated reading S/G20/+X:center repetition 1 (first at line 2)"),
    ("S,G20,+X:center,1,2.0,-3\n", "force -3.0 must be positive"),
])
def test_validation_names_file_row_and_column(tmp_path, body, fragment):
    p = write(tmp_path, body)
    with pytest.raises(DataError) as e:
        load_measurements(p)
    assert str(p) in str(e.value) and fragment in str(e.value)


def test_missing_column_and_missing_file(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("sample,gripper,location\nS,G20,+X:center\n")
    with pytest.raises(DataError, match="missing column"):
        load_measurements(p)
    with pytest.raises(DataError, match="no such file"):
        load_measurements(tmp_path / "absent.csv")
    p.write_text(";".join(COLUMNS) + "\nS;G20;+X:center;1;2,0;\n")
    with pytest.raises(DataError, match="semicolon-separated"):
        load_measurements(p)
    p.write_bytes(b"\xef\xbb\xbf" + (",".join(COLUMNS) + "\r\n" + GOOD.replace("\n", "\r\n")).encode())
    assert len(load_measurements(p)) == 2  # a byte-order mark and CRLF lines (a spreadsheet's export)


def test_log_is_durable_and_resumable(tmp_path):
    path = tmp_path / "session" / "m.csv"
    log = MeasurementLog(path)
    log.append("S", "G20", "+X:center", 1, 2.0)
    # a "crash": a fresh log object on the same file sees what was written and appends
    log2 = MeasurementLog(path)
    assert log2.done() == {("S", "G20", "+X:center", 1)}
    log2.append("S", "G20", "-X:center", 1, 2.1, 7.5)
    df = load_measurements(path)
    assert list(df["depth_mm"]) == [2.0, 2.1]
    with pytest.raises(DataError):
        log2.append("S", "G20", "-X:center", 2, float("nan"))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=2, max_size=2))
def test_property_a_depth_is_accepted_only_if_plausible(tmp_path_factory, depths):
    """Plausible: finite, > 0 (a jaw at F_MAX indents) and < the half-side (25 mm)."""
    tmp = tmp_path_factory.mktemp("p")
    body = f"S,G20,+Y:center,1,{depths[0]!r},\nS,G20,-Y:center,1,{depths[1]!r},\n"
    ok = all(math.isfinite(d) and 0 < d < 25 for d in depths)
    if ok:
        assert list(load_measurements(write(tmp, body))["depth_mm"]) == pytest.approx(depths)
    else:
        with pytest.raises(DataError, match="column 'depth_mm'"):
            load_measurements(write(tmp, body))


def test_sample_table_errors(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("sample,mass_g,cavity\nA,-3,\n")
    with pytest.raises(DataError, match="mass -3.0 must be positive"):
        load_samples(p)
    p.write_text("sample,mass_g,cavity\nA,30,sphere:r=x\n")
    with pytest.raises(DataError, match="column 'cavity'"):
        load_samples(p)
    p.write_text("sample,mass_g,cavity\nA,30,\nB,40,\nA,35,\n")
    with pytest.raises(DataError, match=r"line 4, column 'sample': sample 'A' is listed twice \(first at line 2\)"):
        load_samples(p)
    p.write_text("sample,mass_g\nA,200\n")  # heavier than the solid cube (131.25 g)
    with pytest.raises(DataError, match=r"line 2, column 'mass_g': mass 200 g .* cavity volume of -65476 mm³ < 0"):
        load_samples(p)
    p.write_text("sample,mass_g\nA,133\n,40\n")  # 1.3 % above nominal: within the density's uncertainty
    with pytest.raises(DataError, match="line 3, column 'sample': empty"):
        load_samples(p)
    p.write_text("sample,mass_g\nA,133\nB,\n")
    assert load_samples(p) == {"A": SampleInfo("A", 133.0), "B": SampleInfo("B", None)}


# -- plausibility, normalisation, null cells (issue 8: #2, #4, #13) --------------------------------
@pytest.mark.parametrize("depth, fragment", [
    ("0", "depth 0 mm: a jaw pushing with F_MAX always indents the cube"),
    ("0.0", "depth 0 mm"),
    ("25", "depth 25 mm is not plausible"),
    ("1e9", "depth 1e+09 mm is not plausible"),
])
def test_implausible_depths_are_refused_naming_the_rows(tmp_path, depth, fragment):
    body = GOOD + f"T,G20,+Y:center,1,3.0,\nT,G20,-Y:center,1,{depth},\nT,G20,+Z:center,1,{depth},\nT,G20,-Z:center,1,2,\n"
    with pytest.raises(DataError) as e:
        load_measurements(write(tmp_path, body))
    msg = str(e.value)
    assert "line 5, column 'depth_mm'" in msg and fragment in msg and "(2 rows fail this check" in msg


def test_just_plausible_depths_load(tmp_path):
    df = load_measurements(write(tmp_path, "S,G20,+X:center,1,0.001,\nS,G20,-X:center,1,24.99,\n"))
    assert list(df["depth_mm"]) == [0.001, 24.99]


def test_names_are_normalised_once_at_the_edge(tmp_path):
    df = load_measurements(write(tmp_path, "s1, g20 ,+x:CENTER,1,2.0,\ns1,G20,-X:center,1,2.2,\n"))
    assert list(df["location"]) == ["+X:center", "-X:center"] and list(df["gripper"]) == ["G20", "G20"]
    assert list(df["force_n"]) == [7.5, 7.5]
    med = median_depths(df)
    assert {loc.name for loc in depths_by_location(med, "s1", "G20")} == {"+X:center", "-X:center"}
    # a lowercase spelling of an existing reading is the same reading
    with pytest.raises(DataError, match="duplicated reading s1/G20/\\+X:center"):
        load_measurements(write(tmp_path, "s1,G20,+x:center,1,2.0,\ns1,G20,+X:center,1,2.0,\ns1,G20,-X:center,1,2.2,\n"))


def test_first_bad_row_then_first_bad_column(tmp_path):
    body = "S,G20,+X:center,1,2.0,\nS,G99,-X:center,1,-4,\nS,G20,-X:center,x,2.0,\n"
    with pytest.raises(DataError, match=r"line 3, column 'gripper': unknown gripper 'G99'"):
        load_measurements(write(tmp_path, body))
    body = "S,G20,+X:center,1,2.0,\nS,G20,-X:center,1,2.0,0\nS,G20,-X:center,x,2.0,\n"
    with pytest.raises(DataError, match=r"line 3, column 'force_n': force 0.0 must be positive"):
        load_measurements(write(tmp_path, body))
    with pytest.raises(DataError, match=r"line 2, column 'repetition': '1.5' is not a whole number"):
        load_measurements(write(tmp_path, "S,G20,+X:center,1.5,2.0,\n"))
    with pytest.raises(DataError, match=r"line 2, column 'repetition': repetition -1 is negative"):
        load_measurements(write(tmp_path, "S,G20,+X:center,-1,2.0,\n"))
    with pytest.raises(DataError, match=r"line 2, column 'location': empty"):
        load_measurements(write(tmp_path, "S,G20,,1,2.0,\n"))
    with pytest.raises(DataError, match=r"line 2, column 'sample': empty"):
        load_measurements(write(tmp_path, ",G20,+X:center,1,2.0,\n"))


def _parquet(tmp_path, **columns):
    base = {"sample": ["S", "S"], "gripper": ["G20", "G20"], "location": ["+X:center", "-X:center"],
            "repetition": [1, 1], "depth_mm": [2.0, 2.1], "force_n": [None, 7.5]}
    base.update(columns)
    p = tmp_path / "m.parquet"
    pd.DataFrame(base).to_parquet(p)
    return p


def test_parquet_nulls_and_types(tmp_path):
    with pytest.raises(DataError, match=r"m.parquet: row 1, column 'sample': empty \(2 rows"):
        load_measurements(_parquet(tmp_path, sample=[None, None]))
    with pytest.raises(DataError, match=r"row 2, column 'depth_mm': empty"):
        load_measurements(_parquet(tmp_path, depth_mm=[2.0, None]))
    with pytest.raises(DataError, match=r"row 1, column 'depth_mm': 'inf' is not finite"):
        load_measurements(_parquet(tmp_path, depth_mm=[math.inf, 2.0]))
    with pytest.raises(DataError, match=r"row 2, column 'repetition': 1.5 is not a whole number"):
        load_measurements(_parquet(tmp_path, repetition=[1.0, 1.5]))
    df = load_measurements(_parquet(tmp_path, gripper=["g20", "G20"]))
    assert list(df["force_n"]) == [7.5, 7.5] and list(df["gripper"]) == ["G20", "G20"]
    assert df["repetition"].dtype == np.int64


def test_unreadable_tables_are_bad_input(tmp_path):
    p = tmp_path / "m.csv"
    p.write_bytes((HEADER + "\nS\xe9,G20,+X:center,1,2.0,\n").encode("latin-1"))
    with pytest.raises(DataError, match="cannot read the table"):
        load_measurements(p)
    with pytest.raises(DataError, match="is a folder"):
        load_measurements(tmp_path)
    with pytest.raises(DataError, match="no readings"):
        load_measurements(write(tmp_path, ""))


# -- the force the method assumes (issue 8: #1) --------------------------------------------------------
def test_readings_not_at_f_max_are_refused_naming_the_rows(tmp_path):
    body = "S,G20,+X:center,1,2.0,3\nS,G20,-X:center,1,2.0,\nS,G20,+Y:center,1,2.0,7.5\nS,G20,-Y:center,1,2.0,7.4\n"
    df = load_measurements(write(tmp_path, body))  # the table itself is well formed
    with pytest.raises(DataError) as e:
        check_force_at_f_max(df)
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "m.csv")) and "2 reading(s) not taken at the gripper's F_MAX (±1%)" in msg
    assert "line 2 (3 N, G20 F_MAX 7.5 N)" in msg and "line 5 (7.4 N" in msg and "line 3" not in msg
    ok = load_measurements(write(tmp_path, "S,G20,+X:center,1,2.0,7.55\nS,G20,-X:center,1,2.0,\n"))
    check_force_at_f_max(ok)  # within 1 %
    edges = load_measurements(write(tmp_path, "S,G20,+X:center,1,2.0,7.425\nS,G20,-X:center,1,2.0,7.575\n"))
    check_force_at_f_max(edges)  # exactly 1 % off, in floats too
    check_force_at_f_max(load_measurements())  # the example: all at F_MAX
    with pytest.raises(DataError, match="row 1 \\(3 N"):
        check_force_at_f_max(load_measurements(_parquet(tmp_path, force_n=[3.0, 3.0])))
    assert FORCE_RTOL == 0.01


# -- the measurement log (issue 8: #9-#11) ---------------------------------------------------------------
ROW1 = ("S", "G20", "+X:center", 1, 2.0, None)
ROW2 = ("S", "G20", "-X:center", 1, 2.25, 7.5)


def test_a_torn_last_row_is_set_aside_at_every_byte_offset(tmp_path):
    ref = tmp_path / "ref.csv"
    log = MeasurementLog(ref)
    log.append(*ROW1)
    before = ref.read_bytes()
    log.append(*ROW2)
    last = ref.read_bytes()[len(before):]
    assert last.endswith(b"\r\n") and len(last) > 20
    for k in range(1, len(last)):  # k bytes of the last row reached the disk
        path = tmp_path / f"torn{k}.csv"
        path.write_bytes(before + last[:k])
        with pytest.warns(TornRowWarning, match="cut mid-way"):
            log = MeasurementLog(path)
        assert path.read_bytes() == before, k
        assert log.recovered == path.with_name(path.name + ".torn")
        assert log.recovered.read_bytes() == last[:k] + b"\n"
        assert log.done() == {("S", "G20", "+X:center", 1)}
        log.append(*ROW2)  # the session resumes: the re-taken reading is a clean row
        assert path.read_bytes() == before + last
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MeasurementLog(tmp_path / f"torn{len(last) - 1}.csv")  # complete now: no warning


def test_a_torn_header_is_set_aside_too(tmp_path):
    path = tmp_path / "m.csv"
    path.write_bytes(b"sample,grip")
    with pytest.warns(TornRowWarning):
        log = MeasurementLog(path)
    assert path.read_text().splitlines() == [HEADER] and log.readings().empty
    other = tmp_path / "other.csv"
    other.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(DataError, match="not a measurement log"):
        MeasurementLog(other)


@pytest.mark.parametrize("change, fragment", [
    (dict(force_n=float("nan")), "column 'force_n': 'nan' is not finite"),
    (dict(force_n=0.0), "force 0.0 must be positive"),
    (dict(repetition=1.5), "column 'repetition': '1.5' is not a whole number"),
    (dict(repetition="abc"), "'abc' is not a number"),
    (dict(sample=""), "column 'sample': empty"),
    (dict(sample="a\nb"), "holds a line break"),
    (dict(location="+X:middle"), "column 'location'"),
    (dict(gripper="G30"), "unknown gripper 'G30'"),
    (dict(depth_mm=0.0), "depth 0 mm"),
    (dict(depth_mm=np.float64(30.0)), "depth 30 mm is not plausible"),
    (dict(location="+x:center"), "duplicated reading S/G20/+X:center repetition 1 (already at line 2)"),
])
def test_append_refuses_what_the_loader_would_refuse(tmp_path, change, fragment):
    path = tmp_path / "m.csv"
    log = MeasurementLog(path)
    log.append(*ROW1)
    before = path.read_bytes()
    args = dict(zip(["sample", "gripper", "location", "repetition", "depth_mm", "force_n"], ROW1))
    args.update(change)
    with pytest.raises(DataError) as e:
        log.append(**args)
    assert fragment in str(e.value) and "not written" in str(e.value)
    assert path.read_bytes() == before  # nothing written
    MeasurementLog(path).readings()  # and the log still loads


CELLS = st.one_of(st.none(), st.integers(-3, 30), st.floats(allow_nan=True, allow_infinity=True),
                  st.sampled_from(["", " 2 ", "abc", "1e9", "+X:center", "-x:center", "g20", "G25", "S 1", "nan"]))


@settings(max_examples=150, deadline=None)
@given(st.tuples(CELLS, CELLS, CELLS, CELLS, CELLS, CELLS))
def test_property_append_accepts_exactly_what_the_loader_accepts(tmp_path_factory, values):
    tmp = tmp_path_factory.mktemp("a")
    by_hand = tmp / "hand.csv"
    with open(by_hand, "w", newline="") as f:
        csv.writer(f).writerows([COLUMNS, ["" if v is None else repr(float(v)) if isinstance(v, float) else str(v)
                                           for v in values]])
    try:
        expected = MeasurementLog(by_hand).readings()
    except DataError:
        expected = None
    log = MeasurementLog(tmp / "log.csv")
    try:
        log.append(*values)
    except DataError:
        assert expected is None
    else:
        assert expected is not None
        pd.testing.assert_frame_equal(log.readings(), expected)


def test_readings_are_typed_mid_pair_and_empty(tmp_path):
    log = MeasurementLog(tmp_path / "m.csv")
    empty = log.readings()
    assert list(empty.columns) == COLUMNS and empty.empty
    log.append("S", "g20", "+x:center", 1, 2.0)
    mid = log.readings()
    log.append("S", "G20", "-X:center", 1, 2.5, 7.5)
    full = log.readings()
    assert dict(mid.dtypes) == dict(full.dtypes) == dict(empty.dtypes) == dict(load_measurements(log.path).dtypes)
    assert mid.iloc[0].to_dict() == {"sample": "S", "gripper": "G20", "location": "+X:center", "repetition": 1,
                                     "depth_mm": 2.0, "force_n": 7.5}
    assert full["depth_mm"].tolist() == [2.0, 2.5]
