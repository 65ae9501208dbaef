"""``--model auto`` (issue 11 item 3): physics where a surrogate table and a calibration cover
the data, the influence model otherwise, and the output says which and why; the physics
model's recordings. The tests set ``AUTO_PICKS_PHYSICS`` themselves, so they hold whichever
way that one line is decided."""

import json

import pandas as pd
import pytest
from rerun.chunk import RrdReader

from labcore.models import physics_session
from labcore.workflow import session
from labcore.commands.cli import main
from labcore.stages.estimation import EstimationSettings
from labcore.models import EstimateRequest
from labcore.models.choice import choose_model as choose
from labcore.models.physics_session import BUILTIN, builtin_calibration

from .surrogate_fakes import fake_table


@pytest.fixture
def physics_allowed(monkeypatch):
    monkeypatch.setattr(physics_session, "AUTO_PICKS_PHYSICS", True)


def choose_model(requested, readings, calibration):
    return choose(requested, readings, EstimateRequest(calibration=calibration))


def _readings(gripper="G20", locations=("+X:center", "-X:center", "+Y:center", "-Y:center")):
    return pd.DataFrame({"sample": "S", "gripper": gripper, "location": list(locations)})


def test_explicit_models_are_taken_as_asked():
    for model in ("influence", "physics"):
        choice = choose_model(model, _readings(), None)
        assert choice.model == model and f"--model {model}" in choice.reason
    with pytest.raises(session.InputError, match="unknown model 'fem'"):
        choose_model("fem", _readings(), None)


def test_auto_is_physics_only_where_a_table_and_a_calibration_cover_the_data(physics_allowed, centred_tables_only):
    cal = builtin_calibration()
    yes = choose_model("auto", _readings(), cal)
    assert yes.model == "physics" and "surrogate_G20.json" in yes.reason and "M_full, M_sphere" in yes.reason
    no_cal = choose_model("auto", _readings(), None)
    assert no_cal.model == "influence" and "no calibration" in no_cal.reason
    g25 = choose_model("auto", _readings("G25"), cal)  # G25 has a table but no calibration of its own
    assert g25.model == "influence" and "no G25 model" in g25.reason
    edge = choose_model("auto", _readings(locations=("+X:edge:+Y", "-X:edge:+Y")), cal)
    assert edge.model == "influence" and "lacks X:edge:+Y" in edge.reason
    mixed = pd.concat([_readings(), _readings("G25")])  # one model per run: every gripper must qualify
    assert choose_model("auto", mixed, cal).model == "influence"


def test_auto_reads_off_centre_grasps_through_the_shipped_off_centre_table(physics_allowed):
    off = choose_model("auto", _readings(locations=("+X:off:+Y", "-X:off:+Y", "+Y:center", "-Y:center")),
                       builtin_calibration())
    assert off.model == "physics" and "surrogate_G20_off.json" in off.reason and "X:off:+Y" in off.reason


def test_auto_keeps_the_influence_model_for_its_own_options(physics_allowed, example_inputs):
    df, _ = example_inputs
    assert session.resolve_model("auto", df).model == "physics"
    for kwargs, named in ((dict(baseline_sample="M_full"), "--baseline-sample"),
                          (dict(settings=EstimationSettings(footprint=1)), "--footprint"),
                          (dict(settings=EstimationSettings(families=("none", "ellipsoid"))), "ellipsoid"),
                          (dict(influence_only=("--E",)), "--E")):
        choice = session.resolve_model("auto", df, **kwargs)
        assert choice.model == "influence" and named in choice.reason, kwargs
    assert session.resolve_model("auto", df, calibration=None).model == "influence"


def test_the_switch_is_one_line(monkeypatch, example_inputs):
    df, _ = example_inputs
    monkeypatch.setattr(physics_session, "AUTO_PICKS_PHYSICS", False)
    choice = session.resolve_model("auto", df, calibration=BUILTIN)
    assert choice.model == "influence" and "AUTO_PICKS_PHYSICS" in choice.reason
    assert all(isinstance(e, session.SampleEstimate) for e in session.estimate_samples(*example_inputs))


@pytest.mark.parametrize("picks_physics", [True, False])
def test_estimate_says_which_model_and_why_on_stderr_and_in_the_json(tmp_path, capsys, monkeypatch, picks_physics):
    monkeypatch.setattr(physics_session, "AUTO_PICKS_PHYSICS", picks_physics)
    out = tmp_path / "r.json"
    assert main(["estimate", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    used = "physics" if picks_physics else "influence"
    assert payload["model_used"] == used and payload["model_reason"].startswith("auto:")
    assert all(r["model"] == used and r["model_reason"] == payload["model_reason"] for r in payload["results"])
    assert f"model: {used} (auto:" in " ".join(capsys.readouterr().err.split())
    assert main(["estimate", "--model", "influence", "--out", str(out)]) == 0  # the paper's method stays
    assert json.loads(out.read_text())["model_reason"] == "--model influence was asked for"


def test_correct_on_auto_follows_the_estimates_and_refuses_a_mismatch(example_inputs):
    df, samples = example_inputs
    influence = session.estimate_samples(df, samples, model="influence")
    with pytest.raises(session.InputError, match="needs influence estimates"):
        session.correct_samples(session.estimate_samples(df, samples, model="physics")[:1], None, model="influence")
    with pytest.raises(session.InputError, match="needs physics estimates"):
        session.correct_samples(influence[:1], None, model="physics")


def test_estimate_model_physics_writes_a_recording(tmp_path):
    """``estimate --model physics --record``: per sample the fitted cavity, the family
    probabilities and BIC, the measured and fitted depths and the summary, with a blueprint."""
    rrd = tmp_path / "phys.rrd"
    assert main(["estimate", "--model", "physics", "--record", str(rrd)]) == 0
    paths = set(RrdReader(str(rrd)).store().schema().entity_paths())
    for name in ("probability", "bic", "depth_mm", "depth_fitted_mm", "summary"):
        assert f"/plots/M_cube/G20/{name}" in paths, name
    assert {"/world/M_cube/G20/estimate", "/world/M_cube/G20/jaws", "/world/M_cube/G20/truth", "/world/cube"} <= paths
    assert "/world/M_full/G20/estimate" in paths  # cleared (no cavity), still logged


class _TableSimulator:
    """FEM stand-in: the readings of a cavity from a surrogate table (no FEM)."""

    def __init__(self, table):
        self.table = table

    def depths(self, cavity, gripper, groups, force_n, e_mpa):
        return {g: self.table.depths(cavity, g, force_n, e_mpa) for g in groups}


def test_physics_correction_recording_and_its_before_after(tmp_path):
    from labcore.recording import record_physics_corrections

    table = tmp_path / "table.json"
    table.write_text(json.dumps(fake_table().data))
    df, samples = session.load_inputs(None)
    est = [e for e in session.estimate_samples(df, samples, model="physics", surrogate=str(table))
           if e.sample in ("M_sphere", "M_cuboid")]
    corr = session.correct_samples(est, _TableSimulator(fake_table()), surrogate=str(table))  # auto: physics
    for c in corr:
        assert c.result.kept in ("estimate", "corrected") and c.result.rms_after <= c.result.rms_before
    rrd = tmp_path / "c.rrd"
    record_physics_corrections(rrd, corr)
    paths = set(RrdReader(str(rrd)).store().schema().entity_paths())
    assert {"/plots/M_cuboid/G20/fem_misfit", "/world/M_cuboid/G20/corrected", "/plots/M_sphere/G20/probability"} <= paths


def test_auto_calibrates_a_data_table_on_its_own_reference_samples(tmp_path, capsys, monkeypatch, physics_allowed,
                                                                  centred_tables_only):
    """Another table (another bench, the twin) is never read through the example's bench's E
    and δ₀: auto calibrates the table's own bench on its M_full and M_sphere (the held-out
    protocol); a table without them keeps the influence model unless --calibration names a
    file. (The FEM calibration itself is tested in test_measurement_model; here it is stood
    in for, so this test needs no FEM.)"""
    import pandas as pd

    from labcore.models import physics_session
    from labcore.core.data import example_measurements_path

    calls = []

    def fake_own_calibration(df, cavities, progress=None, workers=None, samples=None):
        calls.append({k: str(v) for k, v in cavities.items()})
        cal = builtin_calibration()
        cal.source = "own samples (stand-in)"
        return cal

    monkeypatch.setattr(physics_session, "own_calibration", fake_own_calibration)
    out = tmp_path / "r.json"
    assert main(["estimate", str(example_measurements_path()), "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert calls == [{"M_full": "none", "M_sphere": "sphere:r=20"}]
    assert payload["model_used"] == "physics" and payload["calibration"]["source"] == "own samples (stand-in)"

    df = pd.read_csv(example_measurements_path())
    no_sphere = tmp_path / "no_sphere.csv"
    df[df["sample"] != "M_sphere"].to_csv(no_sphere, index=False)
    assert main(["estimate", str(no_sphere), "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert payload["model_used"] == "influence" and "no calibration of this bench" in payload["model_reason"]
    assert "lacks the samples M_full, M_sphere" in capsys.readouterr().err
    cal = tmp_path / "cal.json"
    builtin_calibration().save(cal)
    assert main(["estimate", str(no_sphere), "--calibration", str(cal), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["model_used"] == "physics"
    assert len(calls) == 1  # a calibration file given: nothing calibrated

    # grasps no surrogate table covers: the physics model cannot run, so nothing is calibrated
    edges = tmp_path / "edges.csv"
    df.assign(location=df["location"].str.replace(":center", ":edge:+Y")
              .where(df["location"].str[1] == "X", df["location"])).to_csv(edges, index=False)
    capsys.readouterr()
    main(["estimate", str(edges), "--out", str(out)])  # the influence model then asks for a baseline there
    assert "model: influence (auto: the surrogate table" in capsys.readouterr().err.replace("\n", " ")
    assert len(calls) == 1


class _FakeResponse(_TableSimulator):
    """``FemResponseSimulator``'s place in ``correct --model physics``: the fake table, 10 % deeper."""

    def __init__(self, *args, **kwargs):
        super().__init__(fake_table())

    def depths(self, cavity, gripper, groups, force_n, e_mpa):
        return {g: (1.1 * dp, 1.1 * dm, fl) for g, (dp, dm, fl) in super().depths(cavity, gripper, groups, force_n,
                                                                                     e_mpa).items()}


@pytest.mark.parametrize("calibrated", [True, False])
def test_correct_reports_the_fit_before_and_after_and_warns_when_uncalibrated(tmp_path, capsys, monkeypatch,
                                                                             calibrated):
    """``correct --model physics``: the FEM misfit before and after and which result was kept,
    on stdout and in the JSON; without a calibration, a warning that the result rests on an
    uncalibrated model (and none with one). On M_sphere: the fake table holds no cavity as
    soft as M_cuboid, which reads 'unexplained' there and is not corrected."""
    monkeypatch.setattr("sim.response.FemResponseSimulator", _FakeResponse)  # the view imports it on use
    table = tmp_path / "table.json"
    table.write_text(json.dumps(fake_table().data))
    data = tmp_path / "sphere.csv"
    lines = (__import__("labcore.core.data", fromlist=["x"]).example_measurements_path()).read_text().splitlines()
    data.write_text("\n".join([lines[0], *[ln for ln in lines if ln.startswith("M_sphere,")]]) + "\n")
    out = tmp_path / "c.json"
    flags = [] if calibrated else ["--uncalibrated"]
    assert main(["correct", str(data), "--model", "physics", "--surrogate", str(table), "--out", str(out),
                 *flags]) == 0
    captured = capsys.readouterr()
    (r,) = json.loads(out.read_text())["results"]
    c = r["correction"]
    assert c["kept"] in ("estimate", "corrected") and c["fit_after"]["robust_cost"] <= c["fit_before"]["robust_cost"]
    assert r["cavity"] == (c["cavity"] if c["kept"] == "corrected" else c["estimate"])
    # stage 2's own dimensions and intervals apart from the result's, not beside them; the
    # result's intervals are the kept cavity's own (issue 20 §6: stage 2's when it is kept)
    assert r["stage2"]["cavity"] == c["estimate"] and "params" not in r
    assert set(r["stage2"]["interval95_mm"]) <= set(r["stage2"]["dimensions_mm"])
    assert r["interval95"] == c["interval95"] and set(r["interval95_mm"]) <= set(r["dimensions_mm"])
    if c["kept"] == "estimate":
        assert r["interval95_mm"] == r["stage2"]["interval95_mm"] and r["interval95"] == r["stage2"]["interval95"]
    err = " ".join(captured.err.split())
    assert (f"{100 * c['fit_before']['rms_rel']:.1f} % → {100 * c['fit_after']['rms_rel']:.1f} %: "
            f"kept the {c['kept']} ({c['reason']})") in err and c["reason"]
    assert ("warning: M_sphere/G20: the measurement model is not calibrated: this correction rests on E = 0.25 MPa"
            in err) == (not calibrated)
    assert ("UNCALIBRATED" in captured.out) == (not calibrated)


def test_model_physics_on_another_gripper_without_a_calibration_is_refused(tmp_path, capsys):
    # a G25 table without M_sphere cannot calibrate its own bench, and the shipped calibration
    # is G20's: explicit physics names the way out instead of reading G20's δ₀ for G25
    rows = [f"{s},G25,{sign}{a}:center,1,{d},7.5" for s, d in (("M_full", 1.05), ("M_pyramid", 1.4))
            for a in "XYZ" for sign in "+-"]
    data = tmp_path / "g25.csv"
    data.write_text("sample,gripper,location,repetition,depth_mm,force_n\n" + "\n".join(rows) + "\n")
    assert main(["estimate", str(data), "--model", "physics"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "no calibration of the G25 bench" in err and "--calibration FILE" in err and "--uncalibrated" in err
    assert main(["estimate", str(data), "--model", "physics", "--uncalibrated"]) == 0  # the nominal model, asked for
