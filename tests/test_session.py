"""The session layer (labcore.workflow.session, labcore.recording) without the CLI: what the apps and
the probe routine call."""

import json
import os

import pandas as pd
import pytest
from rerun.chunk import RrdReader

import sim.simulator
from labcore.core.cavity_syntax import cavity_label
from labcore.commands.cli import main
from labcore.stages.correction import InfluenceSimulator
from labcore.core.errors import InputError
from labcore.stages.estimation import EstimationSettings
from labcore.core.geometry import NoCavity, Sphere
from apps.guided import SessionCorrection, correction_markdown
from labcore.recording import record_corrections, record_estimates
from labcore.workflow.session import (CorrectionEvent, correct_payload, correct_samples, correction_record,
                                      estimate_payload, estimate_samples, select_set, write_json)


@pytest.fixture
def example(example_inputs):
    return example_inputs


@pytest.fixture
def estimates(example_estimates):
    return example_estimates


def test_estimate_samples_reports_progress_and_keeps_table_order(example):
    seen = []
    out = estimate_samples(*example, progress=lambda done, total, label: seen.append((done, total, label)),
                           model="influence")
    assert [e.sample for e in out] == ["M_full", "M_sphere", "M_cuboid", "M_cube", "M_pyramid"]
    assert seen == [(k + 1, 5, f"{e.sample}/G20") for k, e in enumerate(out)]
    assert [e.result.best.family for e in out] == ["none", "sphere", "cuboid", "cube", "pyramid"]
    assert out[1].mass_g == 100.0 and str(out[1].truth) == "sphere:r=20"


def test_a_baseline_sample_is_used_and_not_estimated(example):
    df, samples = example
    out = estimate_samples(df, samples, baseline_sample="M_full")
    assert "M_full" not in [e.sample for e in out]
    # M_full's depths at the face centres: 1.3 mm everywhere, as h_flat is close to it
    assert all(o.baseline_mm == pytest.approx(1.3) for o in out[0].result.observations)
    with pytest.raises(InputError, match="'M_none' is not a sample"):
        estimate_samples(df, samples, baseline_sample="M_none")


class FailingFor(InfluenceSimulator):
    """The analytic stand-in, failing (as a non-converging FEM solve would) for one cavity family."""

    def __init__(self, family):
        super().__init__()
        object.__setattr__(self, "family", family)

    def force_at_squeeze(self, cavity, gripper, group, squeeze_mm):
        if cavity.family == self.family:
            raise RuntimeError("Newton did not converge")
        return super().force_at_squeeze(cavity, gripper, group, squeeze_mm)


def test_correct_samples_events_and_a_failure_that_does_not_stop_the_others(estimates):
    events = []
    out = correct_samples(estimates, FailingFor("cube"), iterations=2, on_step=events.append)
    assert [c.estimate.sample for c in out] == [e.sample for e in estimates]
    cube = next(c for c in out if c.estimate.sample == "M_cube")
    assert cube.result is None and cube.error == "RuntimeError: Newton did not converge"
    assert cube.cavity == cube.estimate.result.best.cavity  # the stage-2 estimate stands
    sphere = next(c for c in out if c.estimate.sample == "M_sphere")
    assert sphere.error is None and len(sphere.result.steps) == 2
    kinds = [(ev.kind, ev.estimate.sample) for ev in events]
    assert kinds.count(("start", "M_cube")) == 1 and ("failed", "M_cube") in kinds
    assert kinds.count(("step", "M_sphere")) == 2
    assert all(isinstance(ev, CorrectionEvent) for ev in events)
    none = next(c for c in out if c.estimate.sample == "M_full")
    assert none.result.steps == [] and isinstance(none.cavity, NoCavity)
    with pytest.raises(InputError, match="iterations must be ≥ 1"):
        correct_samples(estimates, InfluenceSimulator(), iterations=0)


class Batching(InfluenceSimulator):
    """The stand-in with a ``prefetch`` (a BatchSimulator): records what it is asked to solve."""

    def __init__(self):
        super().__init__()
        object.__setattr__(self, "batches", [])

    def prefetch(self, requests, progress=None):
        self.batches.append(list(requests))
        if progress is not None:
            progress(len(requests), len(requests), "done")


def test_a_batching_simulator_gets_the_first_steps_at_once_then_each_next_step(estimates):
    sim, seen = Batching(), []
    correct_samples(estimates, sim, iterations=2, progress=lambda d, n, label: seen.append((d, n)))
    first = sim.batches[0]
    # 4 samples with a cavity × 3 grasps × (estimate, homogeneous reference)
    assert len(first) == 4 * 3 * 2 and seen == [(24, 24)]
    assert {r[3] for r in first} == {"squeeze"} and any(isinstance(r[0], NoCavity) for r in first)
    # then per sample one batch for its second step (after the first is done) and one for the
    # replay of its corrected cavity (the fit after)
    assert len(sim.batches) == 1 + 4 * 2 and all(len(b) == 6 for b in sim.batches[1:])


def test_a_correction_that_fits_the_data_worse_is_not_kept(estimates):
    """The fit before/after (RMS of ln F_sim/F_ref) is reported; the worse one is not kept
    unless keep_better=False (the paper's)."""
    kept = correct_samples(estimates, InfluenceSimulator())
    paper = correct_samples(estimates, InfluenceSimulator(), keep_better=False)
    for k, p in zip(kept, paper):
        if k.fit is None:
            continue
        assert k.fit.before == p.fit.before and k.fit.after == p.fit.after
        assert p.cavity == p.result.cavity
        worse = k.fit.after > k.fit.before
        assert k.fit.kept == ("estimate" if worse else "corrected")
        assert k.cavity == (k.estimate.result.best.cavity if worse else k.result.cavity)
        assert correction_record(k)["correction"]["kept"] == k.fit.kept
        assert str(k.cavity) == correction_record(k)["cavity"]
    assert any(k.fit and k.fit.kept == "estimate" for k in kept)  # M_sphere on the stand-in


class FailsAfterTheStep(InfluenceSimulator):
    """The stand-in, except that the FEM has no answer for any cavity but the stage-2 estimates
    (walls that meet, as a step of the G20 pyramid's to h = 5.4 mm did)."""

    def __init__(self, solvable):
        super().__init__()
        object.__setattr__(self, "solvable", {str(c) for c in solvable})

    def force_at_squeeze(self, cavity, gripper, group, squeeze_mm):
        if not isinstance(cavity, NoCavity) and str(cavity) not in self.solvable:
            raise RuntimeError("ConvergenceError: the cavity walls interpenetrate")
        return super().force_at_squeeze(cavity, gripper, group, squeeze_mm)


def rrd_texts(path) -> list[tuple[str, str]]:
    """(level, text) of every TextLog in a recording."""
    out = []
    for chunk in RrdReader(str(path)).store().stream():
        batch = chunk.to_record_batch()
        if "TextLog:text" in batch.schema.names:
            levels = batch.column("TextLog:level").to_pylist()
            out += [(lv[0], tx[0]) for lv, tx in zip(levels, batch.column("TextLog:text").to_pylist())]
    return out


@pytest.mark.parametrize("iterations", [1, 2])  # the last step's replay fails in the fit check, or in the next step
@pytest.mark.parametrize("keep_better, kept", [(True, "estimate"), (False, "corrected")])
def test_a_corrected_cavity_the_fem_cannot_replay_is_a_warning_not_a_failure(estimates, keep_better, kept, iterations,
                                                                              tmp_path):
    sim = FailsAfterTheStep([e.result.best.cavity for e in estimates])
    corrections = correct_samples(estimates, sim, keep_better=keep_better, iterations=iterations)
    for c in corrections:
        if c.estimate.result.best.family == "none":
            continue
        assert len(c.result.steps) == 1  # the second step could not replay the first one's cavity
        assert c.error is None and c.fit.after is None and c.fit.kept == kept
        assert c.cavity == (c.estimate.result.best.cavity if kept == "estimate" else c.result.cavity)
        assert c.fit.note.startswith(f"the FEM could not replay the corrected cavity {cavity_label(c.result.cavity)}")
        assert c.fit.note.endswith("kept the estimate" if keep_better else "kept the corrected, unverified (--always-correct)")
        record = correction_record(c)["correction"]
        assert record["fit_after"] is None and record["kept"] == kept and record["fit_note"] == c.fit.note
    record_corrections(tmp_path / "c.rrd", corrections)
    warned = [t for level, t in rrd_texts(tmp_path / "c.rrd") if level == "WARN"]
    assert any(t.startswith("M_sphere/G20: the FEM could not replay the corrected cavity") for t in warned)


def test_a_correction_the_fem_cannot_start_still_fails(estimates):
    """The estimate itself has no replay: nothing was corrected, and the sample says why."""
    for c in correct_samples(estimates, FailsAfterTheStep([]), iterations=2):
        if c.estimate.result.best.family != "none":
            assert c.result is None and c.error == "RuntimeError: ConvergenceError: the cavity walls interpenetrate"
            assert c.cavity == c.estimate.result.best.cavity


def test_the_records_are_the_cli_schema_and_the_recordings_hold_the_run(estimates, tmp_path):
    corrections = correct_samples(estimates, InfluenceSimulator())
    payload = correct_payload(corrections, EstimationSettings(), 1, None, 0.0)
    rec = correction_record(corrections[1])
    assert rec["cavity"] == str(corrections[1].cavity) and rec["correction"]["iterations"] == 1
    assert set(rec) >= {"sample", "gripper", "family", "cavity", "params", "dimensions_mm", "bic", "huber_weights",
                        "stage", "correction", "truth", "metrics", "metrics_stage2"}
    assert payload["results"][1] == rec
    est = estimate_payload(estimates, EstimationSettings())
    assert est["command"] == "estimate" and est["results"][2]["family"] == "cuboid"
    write_json(tmp_path / "out/run.json", payload)
    assert json.loads((tmp_path / "out/run.json").read_text())["results"][1]["cavity"] == rec["cavity"]
    assert not list((tmp_path / "out").glob("*.tmp"))  # written atomically
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "out/run.json").stat().st_mode & 0o777 == 0o666 & ~umask  # as open() makes it, not 0600

    record_corrections(tmp_path / "c.rrd", corrections)
    record_estimates(tmp_path / "e.rrd", estimates)
    paths = set(RrdReader(str(tmp_path / "c.rrd")).store().schema().entity_paths())
    assert {"/world/M_sphere/G20/corrected", "/plots/M_sphere/G20/force_ratio/X\\:center",  # rerun escapes the colon
            "/world/M_sphere/G20/truth", "/world/M_sphere/G20/estimate"} <= paths
    assert "/world/M_sphere/G20/corrected" not in set(RrdReader(str(tmp_path / "e.rrd")).store().schema().entity_paths())


def test_select_set_with_a_fake_batch(monkeypatch):
    """Stage 1 through the session layer, the FEM batch replaced by the analytic stand-in
    of tests/test_cache_batch.py; --families reaches the hypotheses."""
    import sim.baseline
    from tests.test_cache_batch import fake_runner

    monkeypatch.setattr(sim.baseline, "run_batch", lambda tasks, **kw: fake_runner(tasks))
    run = select_set("G20", cache=False)
    d = run.to_dict()
    assert d["baseline"]["unique_solves"] == 27 and d["selected"]
    assert set(run.baseline.table["family"]) == {"none", "sphere", "cube", "cuboid", "pyramid"}
    wider = select_set("G20", cache=False, families=("none", "sphere", "ellipsoid"))
    assert set(wider.baseline.table["family"]) == {"none", "sphere", "ellipsoid"}


def test_the_operator_reads_an_unreplayed_correction_as_such():
    """The app's and the recording's words for a corrected cavity without an FEM replay: not
    'fitted the data worse' (its fit is unknown), and the warning that says why."""
    note = "the FEM could not replay the corrected cavity sphere:r=9.5 (walls meet): its fit is unknown; kept the estimate"
    out = SessionCorrection("influence", Sphere(19.0), Sphere(4.75), Sphere(19.0), "estimate", 0.8, None,
                            "RMS over the grasps of ln F_FEM/F_ref", [note], pd.DataFrame(), {})
    assert out.verdict() == "the corrected cavity has no FEM replay (see the warnings): kept the estimate (sphere:r=19)"
    text = correction_markdown(out)
    assert "fitted the data worse" not in text and f"⚠ {note}" in text
    worse = SessionCorrection("influence", Sphere(19.0), Sphere(4.75), Sphere(19.0), "estimate", 0.8, 0.9,
                              "RMS over the grasps of ln F_FEM/F_ref", [], pd.DataFrame(), {})
    assert "fitted the data worse and is not kept" in correction_markdown(worse)


def test_correct_exits_0_when_a_corrected_cavity_has_no_replay(example, monkeypatch, tmp_path, capsys):
    """The CLI on the example (influence model, no masses), its FEM replaced by the stand-in
    that cannot solve any cavity but the stage-2 estimates: warnings, the estimates kept, exit 0."""
    ests = estimate_samples(*example, EstimationSettings(use_mass=False), model="influence")

    class Fem(FailsAfterTheStep):
        def __init__(self, *args, **kwargs):
            super().__init__([e.result.best.cavity for e in ests])

        def stats(self):
            return {}

    monkeypatch.setattr(sim.simulator, "FemSimulator", Fem)  # the one the views build
    out = tmp_path / "c.json"
    assert main(["correct", "--model", "influence", "--no-mass", "--out", str(out)]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "warning: M_sphere/G20: the FEM could not replay the corrected cavity" in err
    records = {r["sample"]: r["correction"] for r in json.loads(out.read_text())["results"]}
    assert records["M_sphere"]["fit_after"] is None and records["M_sphere"]["kept"] == "estimate"
