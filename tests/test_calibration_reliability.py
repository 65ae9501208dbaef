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

from labcore.calibration_file import MODEL_KEYS
from labcore.cli import main
from labcore.errors import InputError
from labcore.measurement_model import load_calibration
from labcore.physics_session import builtin_calibration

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
