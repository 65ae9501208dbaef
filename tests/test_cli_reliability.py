"""The CLI's side of issue 8: readings not at F_MAX, whether masses were used, outputs checked
before computing and written as strict JSON, bounded options, exit 2 only for input — and
a fuzz of the table reader through the CLI (exit 0 or 2 with a message, never a traceback)."""

from __future__ import annotations

import csv
import io
import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labcore.workflow import session
from labcore.commands.cli import main
from labcore.core.data import COLUMNS, check_force_at_f_max, example_measurements_path, load_measurements

HEADER = ",".join(COLUMNS)
SIX = [f"S,G20,{s}{a}:center,1,{d},{{f}}" for a, d in zip("XYZ", (2.0, 2.2, 2.1)) for s in "+-"]


def _table(tmp_path, rows, name="m.csv"):
    p = tmp_path / name
    p.write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    return p


def _strict_json(path):
    def refuse(name):
        raise AssertionError(f"{name} in strict JSON")
    return json.loads(path.read_text(), parse_constant=refuse)


def test_readings_not_at_f_max_are_bad_input(tmp_path, capsys):
    p = _table(tmp_path, [r.format(f=3) for r in SIX[:2]] + [r.format(f="") for r in SIX[2:]])
    assert main(["estimate", str(p)]) == 2
    err = capsys.readouterr().err
    assert "not taken at the gripper's F_MAX" in err and "line 2 (3 N" in err and "line 3 (3 N" in err


def test_whether_masses_were_used_is_said_on_stderr_and_in_the_json(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["estimate", str(example_measurements_path()), "--model", "influence", "--out", str(out)]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "masses not used for 5 of 5 sample(s)" in err and "--samples" in err
    results = _strict_json(out)["results"]
    assert {r["sample"]: r["mass_used"] for r in results} == dict.fromkeys(
        ["M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid"], False)
    assert main(["estimate", "--model", "influence", "--out", str(out)]) == 0  # the example with its masses
    assert "masses not used" not in capsys.readouterr().err
    assert all(r["mass_used"] for r in _strict_json(out)["results"])
    assert main(["estimate", "--model", "influence", "--no-mass", "--out", str(out)]) == 0
    assert "--no-mass" in capsys.readouterr().err


@pytest.mark.parametrize("argv, fragment", [
    (["estimate", "--out", "{tmp}"], "--out {tmp}: is a folder"),
    (["estimate", "--out", "{tmp}/file.txt/r.json"], "is not a folder"),
    (["estimate", "--record", "{tmp}"], "--record {tmp}: is a folder"),
    (["select", "--out", "{tmp}"], "--out {tmp}: is a folder"),
    (["select", "--table", "{tmp}"], "--table {tmp}: is a folder"),
    (["squeeze", "M_sphere", "--force", "7.5", "--record", "{tmp}"], "--record {tmp}: is a folder"),
])
def test_outputs_are_checked_before_computing(tmp_path, capsys, argv, fragment):
    (tmp_path / "file.txt").write_text("x")
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert fragment.format(tmp=tmp_path) in err
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.parametrize("argv, fragment", [
    (["estimate", "--footprint", "200"], "--footprint must be between 1 and 9, got 200"),
    (["estimate", "--footprint", "0"], "--footprint must be between 1 and 9"),
    (["correct", "--iterations", "500"], "--iterations must be between 1 and 20, got 500"),
    (["correct", "--workers", "1000"], "--workers must be between 1 and 64, got 1000"),
    (["select", "--top", "0"], "--top must be between 1 and 1000"),
    (["select", "--max-squeeze", "60"], "--max-squeeze must be between 0 mm (no limit) and 50 mm"),
    (["squeeze", "M_sphere", "--force", "1000"], "--force must be a jaw force in (0, 50] N, got 1000"),
    (["squeeze", "M_sphere", "--depth", "30"], "--depth is the depth per jaw in mm and must be in (0, 25)"),
])
def test_options_are_bounded_and_say_their_bound(capsys, argv, fragment):
    assert main(argv) == 2
    assert fragment in " ".join(capsys.readouterr().err.split())


def test_results_json_is_strict_atomic_and_leaves_no_temporary_file(tmp_path):
    out = tmp_path / "sub" / "r.json"
    session.write_json(out, {"a": math.nan, "b": [1.0, math.inf], "c": {"d": -math.inf}, "e": "x"})
    assert _strict_json(out) == {"a": None, "b": [1.0, None], "c": {"d": None}, "e": "x"}
    assert [p.name for p in out.parent.iterdir()] == ["r.json"]
    with pytest.raises(TypeError):  # a payload that cannot be written leaves the old file as it was
        session.write_json(out, {"a": object()})
    assert _strict_json(out)["e"] == "x" and [p.name for p in out.parent.iterdir()] == ["r.json"]


# -- the table reader through the CLI ------------------------------------------------------------------------
CELL = {
    "sample": st.sampled_from(["S", "T", "", "None"]),
    "gripper": st.sampled_from(["G20", "g20", "G30", ""]),
    "location": st.sampled_from(["+X:center", "-X:center", "+y:center", "-Y:center", "+X:middle", ""]),
    "repetition": st.sampled_from(["1", "2", "1.5", "x"]),
    "depth_mm": st.one_of(st.sampled_from(["0", "2.0", "1e9", "nan", "-1", ""]), st.floats(0.5, 8).map(repr)),
    "force_n": st.sampled_from(["", "", "7.5", "3", "0"]),
}
ROWS = st.lists(st.tuples(*CELL.values()), min_size=1, max_size=6)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rows=ROWS, mirror=st.booleans())
def test_fuzzed_tables_through_the_cli_exit_0_or_2_never_a_traceback(tmp_path_factory, capsys, rows, mirror):
    rows = [list(r) for r in rows]
    if mirror:  # add the opposite jaws, so that some tables are complete
        rows += [[r[0], r[1], ("-" if r[2][:1] == "+" else "+") + r[2][1:], *r[3:]] for r in rows if r[2]]
    path = tmp_path_factory.mktemp("cli") / "m.csv"
    buf = io.StringIO()
    csv.writer(buf).writerows([COLUMNS, *rows])
    path.write_text(buf.getvalue())
    code = main(["estimate", str(path), "--footprint", "1"])
    err = capsys.readouterr().err
    assert code in (0, 2), err
    if code == 2:
        assert "error: " in err and str(path) in "".join(err.split())  # rich wraps long lines
    else:  # success only on a table that passes every check
        check_force_at_f_max(load_measurements(path))
