import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labcore.data import (
    COLUMNS, DataError, MeasurementLog, load_measurements, load_samples, median_depths,
)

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
def test_property_any_depth_is_accepted_only_if_finite_and_non_negative(tmp_path_factory, depths):
    tmp = tmp_path_factory.mktemp("p")
    body = f"S,G20,+Y:center,1,{depths[0]!r},\nS,G20,-Y:center,1,{depths[1]!r},\n"
    ok = all(d == d and abs(d) != float("inf") and d >= 0 for d in depths)
    if ok:
        assert list(load_measurements(write(tmp, body))["depth_mm"]) == pytest.approx(depths)
    else:
        with pytest.raises(DataError):
            load_measurements(write(tmp, body))


def test_sample_table_errors(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("sample,mass_g,cavity\nA,-3,\n")
    with pytest.raises(DataError, match="mass -3.0 must be positive"):
        load_samples(p)
    p.write_text("sample,mass_g,cavity\nA,30,sphere:r=x\n")
    with pytest.raises(DataError, match="column 'cavity'"):
        load_samples(p)
