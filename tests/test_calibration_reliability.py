"""Issue 22, items 1–3: calibration files checked by one validator (exit 2 naming the key
and its range, never a traceback or a default), calibration fits that end at a bound or
miss their references refused, list options that are empty refused, and readings beyond
what the calibrated model can produce read 'unexplained', not a cavity at the table's edge."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labcore.core.calibration_file import MODEL_KEYS
from labcore.commands.cli import main
from labcore.core.errors import InputError
from labcore.stages.measurement_model import load_calibration
from labcore.models.physics_session import builtin_calibration

SHIPPED = builtin_calibration().to_dict()


def _file(tmp_path, change, name="cal.json"):
    d = json.loads(json.dumps(SHIPPED))
    change(d)
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


def _model(**kw):
    def change(d):
        for k, v in kw.items():
            if v is KeyError:
                d["models"]["G20"].pop(k)
            else:
                d["models"]["G20"][k] = v
    return change


@pytest.mark.parametrize("change, fragment", [
    (_model(offset_mm=50), "models.G20.offset_mm = 50 is outside [-2.5, 5] mm"),
    (_model(offset_mm=-5), "models.G20.offset_mm = -5 is outside [-2.5, 5] mm"),
    (_model(e_mpa=-0.6), "models.G20.e_mpa = -0.6 is outside [0.02, 5] MPa"),
    (_model(e_mpa=1e6), "models.G20.e_mpa = 1e+06 is outside [0.02, 5] MPa"),
    (_model(e_mpa=0), "models.G20.e_mpa = 0 is outside [0.02, 5] MPa"),
    (_model(e_mpa=math.nan), "models.G20.e_mpa is NaN: must be a finite number in [0.02, 5] MPa"),
    (_model(e_mpa=math.inf), "models.G20.e_mpa is Infinity: must be a finite number"),
    (_model(offset_mm=math.nan), "models.G20.offset_mm is NaN"),
    (_model(e_mpa="0.6"), 'models.G20.e_mpa is "0.6": must be a number in [0.02, 5] MPa'),
    (_model(e_mpa=True), "models.G20.e_mpa is true: must be a number"),
    (_model(e_mpa=KeyError), "models.G20.e_mpa is missing"),
    (_model(model_rel_error=KeyError), "models.G20.model_rel_error is missing"),
    (_model(sample_rel_error=-0.1), "models.G20.sample_rel_error = -0.1 is outside [0, 0.5]"),
    (_model(model_rel_error=-0.01), "models.G20.model_rel_error = -0.01 is outside [0, 0.5]"),
    (_model(rel_sigma=0), "models.G20.rel_sigma = 0 is outside [0.001, 0.5]"),
    (_model(compliance_mm_per_n=-0.1), "models.G20.compliance_mm_per_n = -0.1 is outside [0, 0.666667] mm/N"),
    (_model(sealed_air="no"), 'models.G20.sealed_air is "no": must be true or false'),
    (_model(calibrated=1), "models.G20.calibrated is 1: must be true or false"),
    (_model(e_modulus=0.6), "models.G20: unknown key(s) 'e_modulus'"),
    (lambda d: d.update(samples=5), "samples is 5: must be a JSON array"),
    (lambda d: d.update(samples=None), "samples is null: must be a JSON array"),
    (lambda d: d.update(samples=[1]), "samples is [1]: must be a list of sample names"),
    (lambda d: d.update(version=True), "calibration version true"),
    (lambda d: d.update(version="1"), 'calibration version "1"'),
    (lambda d: d.update(models={}), "models is {}: must be a non-empty object"),
    (lambda d: d.update(models={"G30": d["models"]["G20"]}, selected={}), "models: unknown gripper 'G30'"),
    (lambda d: d.update(selected={"G20": "+magic"}), 'selected.G20 is "+magic": one of plain, +air'),
    (lambda d: d.update(selected={"G25": "+offset"}), "selected.G25: no model of gripper 'G25'"),
    (lambda d: d.update(selected={"G20": "+both"}), "which seals air, but models.G20.sealed_air is false"),
    (lambda d: d.update(air_free={"G20": {"variant": "+both", "model": d["models"]["G20"]}}),
     'air_free.G20.variant is "+both": one of the variants without air'),
])
def test_a_bad_calibration_file_is_refused_naming_the_key_and_range(tmp_path, capsys, change, fragment):
    p = _file(tmp_path, change)
    with pytest.raises(InputError) as exc:
        load_calibration(p)
    assert str(exc.value).startswith(str(p)) and fragment in str(exc.value), str(exc.value)
    assert main(["estimate", "--calibration", str(p), "--model", "physics"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert fragment in err and "Traceback" not in err


def test_the_shipped_calibration_and_a_saved_one_pass_the_validator(tmp_path):
    p = tmp_path / "c.json"
    builtin_calibration().save(p)
    assert load_calibration(p).models == builtin_calibration().models
    assert not list(tmp_path.glob("*.tmp"))  # written through a temporary file, renamed


def test_a_calibration_folder_or_binary_file_is_bad_input(tmp_path, capsys):
    assert main(["estimate", "--calibration", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    (tmp_path / "b.json").write_bytes(b"\xff\xfe{")
    assert main(["estimate", "--calibration", str(tmp_path / "b.json")]) == 2
    assert "not UTF-8" in capsys.readouterr().err


# -- fuzzing calibration files -------------------------------------------------------------------
VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10), st.booleans(), st.none(),
                   st.text(max_size=4), st.lists(st.integers(), max_size=2), st.sampled_from([0.3, 0.6, 1.0, 0.05]))
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(edits=st.lists(st.tuples(st.sampled_from(["models.G20." + k for k in MODEL_KEYS]
                                                + ["version", "samples", "selected", "air_free", "models",
                                                   "format", "models.G20", "selected.G20", "engine"]),
                                st.one_of(VALUES, st.just(KeyError))), max_size=3))
def test_fuzzed_calibration_files_load_in_range_or_fail_clearly(tmp_path_factory, edits):
    d = json.loads(json.dumps(SHIPPED))
    for path, value in edits:
        *parents, last = path.split(".")
        node = d
        for k in parents:
            node = node.get(k) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            continue
        if value is KeyError:
            node.pop(last, None)
        else:
            node[last] = value
    p = tmp_path_factory.mktemp("c") / "cal.json"
    p.write_text(json.dumps(d))
    try:
        cal = load_calibration(p)
    except InputError as exc:
        assert str(exc).startswith(str(p)) and len(str(exc)) > len(str(p)) + 10
        return
    for m in cal.models.values():  # what loads is physical in every value
        assert 0.02 <= m.e_mpa <= 5 and -2.5 <= m.offset_mm <= 5 and m.compliance_mm_per_n >= 0
        assert 0 < m.rel_sigma <= 0.5 and 0 <= m.sample_rel_error <= 0.5 and 0 <= m.model_rel_error <= 0.5
        assert isinstance(m.sealed_air, bool) and isinstance(m.calibrated, bool)
    assert all(isinstance(s, str) for s in cal.samples)


# -- calibration fits that cannot be trusted (item 2), without FEM -----------------------------
def _fake_calibration_jaws(calls):
    """``calibration_jaws`` on hand-made response curves: the solid cube's softer than none,
    a sphere's softer still; each measured jaw of the chosen samples read through its curve."""
    import labcore.models.model_calibration as mc
    from labcore.core.locations import parse_location
    from tests.test_physics import _curve

    def fake(medians, cavities, gripper, *rest, **kw):
        calls.append(dict(cavities))
        sel = medians[(medians["gripper"] == gripper) & medians["sample"].isin(list(cavities))]
        return [mc.CalibrationJaw(r.sample, gripper, r.location, 7.5, float(r.depth_mm),
                                  _curve(0.12 if cavities[r.sample].family == "none" else 0.3),
                                  parse_location(r.location).sign) for r in sel.itertuples()]
    return fake


@pytest.fixture
def two_refs(tmp_path, monkeypatch):
    """The example's M_full and M_sphere readings in a table of their own; FEM faked."""
    import pandas as pd

    import labcore.models.model_calibration as mc
    from labcore.core.data import example_measurements_path
    calls = []
    monkeypatch.setattr(mc, "calibration_jaws", _fake_calibration_jaws(calls))
    df = pd.read_csv(example_measurements_path())
    two = df[df["sample"].isin(["M_full", "M_sphere"])]
    two.to_csv(tmp_path / "two.csv", index=False)
    swapped = pd.concat([df[df["sample"] != "M_sphere"], two[two["sample"] == "M_full"].assign(sample="M_sphere")])
    swapped.to_csv(tmp_path / "swapped.csv", index=False)
    (tmp_path / "wrong.csv").write_text("sample,mass_g,cavity\nM_full,130,sphere:r=20\nM_sphere,100,none\n")
    return tmp_path, calls


def _err(capsys):
    return " ".join(capsys.readouterr().err.split())


def test_a_good_two_reference_calibration_says_its_cavities_come_from_names(two_refs, capsys):
    tmp, _calls = two_refs
    out = tmp / "cal.json"
    assert main(["calibrate", "model", str(tmp / "two.csv"), "--no-air", "--out", str(out)]) == 0
    err = _err(capsys)
    assert "the cavities of M_full, M_sphere are taken from their names" in err
    cal = load_calibration(out)
    assert "taken from their names" in cal.source and 0.02 < cal.models["G20"].e_mpa < 5


def test_a_reference_of_the_wrong_cavity_is_refused_naming_it(two_refs, capsys):
    tmp, _calls = two_refs
    out = tmp / "cal.json"
    argv = ["calibrate", "model", str(tmp / "two.csv"), "--samples", str(tmp / "wrong.csv"), "--no-air",
            "--out", str(out)]
    assert main(argv) == 2
    err = _err(capsys)
    assert err.startswith("error: calibration of G20 refused: +offset: E ends at the") and "bound" in err
    assert "M_sphere (none, from the sample table) reads 2.00 mm" in err
    assert "M_sphere (none) reads deeper than M_full (sphere:r=20)" in err and "Traceback" not in err
    assert not out.exists()


def test_the_own_calibration_of_a_table_whose_sphere_reads_solid_is_refused(two_refs, capsys):
    tmp, _calls = two_refs
    assert main(["estimate", str(tmp / "swapped.csv"), "--model", "auto"]) == 2
    err = _err(capsys)
    assert "calibration of G20 refused: +offset: E ends at the upper bound of its range (5 MPa)" in err
    assert "M_sphere (sphere:r=20, from its name)" in err and "M_sphere reads like M_full (none)" in err


def test_one_reference_at_one_force_is_refused_before_any_fem(two_refs, capsys):
    tmp, calls = two_refs
    for on in ("M_full", "M_sphere"):
        assert main(["calibrate", "model", str(tmp / "two.csv"), "--on", on, "--no-air",
                     "--out", str(tmp / "c.json")]) == 2
        err = _err(capsys)
        assert f"one reference ({on}) at one force cannot fix both E and δ₀" in err and "--on M_full,M_sphere" in err
    assert calls == []  # refused before the FEM curves


@pytest.mark.parametrize("argv, fragment", [
    (["calibrate", "model", "--on", ",", "--no-air"], "--on ',': no name given"),
    (["calibrate", "model", "--on", "", "--no-air"], "--on '': no name given"),
    (["calibrate", "model", "--on", "M_full,,M_sphere"], "--on 'M_full,,M_sphere': an empty name"),
    (["calibrate", "model", "--gripper", ","], "--gripper ',': no name given"),
    (["estimate", "--families", ","], "--families ',': no name given"),
    (["estimate", "--families", "sphere,,cube"], "an empty name in the list"),
    (["select", "--groups", ","], "--groups ',': no name given"),
    (["surrogate", "build", "--gripper", "G20", "--groups", ",", "--out", "x.json"], "--groups ',': no name given"),
    (["surrogate", "build", "--gripper", "G20", "--families", " , ", "--out", "x.json"], "--families ' , ': no name"),
])
def test_empty_or_malformed_lists_are_bad_input(argv, fragment, capsys, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert fragment in _err(capsys)
    assert not list(tmp_path.iterdir())


# -- readings beyond what the calibrated model can produce (item 3) ----------------------------
def _flat(tmp_path, depth):
    rows = ["sample,gripper,location,repetition,depth_mm,force_n"] + [
        f"S,G20,{s}{a}:center,1,{depth}," for a in "XYZ" for s in "+-"]
    p = tmp_path / f"flat_{depth}.csv"
    p.write_text("\n".join(rows) + "\n")
    return p


@pytest.mark.parametrize("depth, kind, fragment", [
    (0.5, "stiffer", "shallower than the solid cube reads"),
    (0.8, "stiffer", "shallower than the solid cube reads"),
    (0.001, "stiffer", "shallower than the solid cube reads"),
    (20.0, "softer", "deeper than any cavity of the surrogate table reads"),
])
def test_readings_beyond_the_models_reach_read_unexplained(tmp_path, capsys, depth, kind, fragment):
    out = tmp_path / "r.json"
    assert main(["estimate", str(_flat(tmp_path, depth)), "--model", "physics", "--out", str(out)]) == 0
    err = _err(capsys)
    assert f"unexplained: the readings are {fragment}" in err and "Not named: the closest family" in err
    rec = json.loads(out.read_text())["results"][0]
    assert rec["family"] == "unexplained" and rec["closest_family"] != "unexplained"
    u = rec["unexplained"]
    assert u["kind"] == kind and u["level"] == 0.001 and set(u["jaws"]) == {f"{s}{a}:center" for a in "XYZ" for s in "+-"}
    assert (u["z"] < -3.09) if kind == "stiffer" else (u["z"] > 3.09)


def test_readings_a_solid_cube_can_give_are_not_unexplained(tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["estimate", str(_flat(tmp_path, 1.28)), "--model", "physics", "--out", str(out)]) == 0
    rec = json.loads(out.read_text())["results"][0]
    assert rec["family"] == rec["closest_family"] and rec["unexplained"] is None


def test_a_calibration_without_a_measured_sample_error_still_allows_the_huber_scale(tmp_path):
    """A file whose per-sample error is 0 (no held-out samples) states s = 1 exactly; the range
    test floors it so that a solid cube reading within the Huber scale of its model is not
    unexplained, while one below δ₀ still is."""
    p = _file(tmp_path, _model(sample_rel_error=0.0))
    out = tmp_path / "r.json"
    for depth, family in ((1.2, "none"), (0.8, "unexplained")):
        assert main(["estimate", str(_flat(tmp_path, depth)), "--model", "physics", "--calibration", str(p),
                     "--out", str(out)]) == 0
        assert json.loads(out.read_text())["results"][0]["family"] == family, depth


@pytest.mark.parametrize("readings, fragment", [
    ({"A": 1.30, "B": 2.00}, None),  # the stated cavities read as they should: accepted
    ({"A": 1.30, "B": 1.30}, "E ends at the upper bound of its range (5 MPa)"),  # B reads solid
    ({"A": 1.30, "B": 9.00}, "offset_mm = -3.83333 is outside [-2.5, 5] mm"),  # B holds a larger cavity
])
def test_a_fit_at_a_bound_is_refused_and_a_good_one_is_not(readings, fragment):
    import labcore.models.model_calibration as mc
    from labcore.core.geometry import NoCavity, Sphere
    from tests.test_physics import _curve
    cavities = {"A": NoCavity(), "B": Sphere(20.0)}
    jaws = [mc.CalibrationJaw(s, "G20", f"{sg}X:center", 7.5, d, _curve(0.12 if s == "A" else 0.3), 1)
            for s, d in readings.items() for sg in "+-"]
    why = mc.refusal(mc.select_variant(mc.fit_all(jaws)), cavities, {"A": "name", "B": "sample table"})
    if fragment is None:
        assert why is None
    else:
        assert fragment in why and "A (none, from its name) reads 1.30 mm" in why and "B (sphere:r=20, from the sample table)" in why


def test_an_unexplained_sample_is_not_corrected(tmp_path, capsys):
    out = tmp_path / "c.json"
    assert main(["correct", str(_flat(tmp_path, 0.8)), "--model", "physics", "--out", str(out)]) == 0
    rec = json.loads(out.read_text())["results"][0]
    assert rec["family"] == "unexplained" and rec["correction"]["kept"] == "estimate"
    assert not rec["correction"]["replayed"] and "no cavity is named to correct" in _err(capsys)
