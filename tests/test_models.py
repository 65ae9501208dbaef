"""One model interface under one workflow (issue 19, items 1 and 2): both models run through
the same loops of ``labcore.workflow.session`` (settings, progress, iteration count, keep-the-better
rule, a failure isolated to its sample), and a third model is one object and one registry
entry — shown by ``ToyModel`` below, which the CLI, the workflow and auto then reach."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import pytest

from labcore import models
from labcore.workflow import session
from labcore.commands.cli import main
from labcore.stages.correction import CorrectionSettings, InfluenceSimulator
from labcore.core.errors import InputError
from labcore.core.geometry import NoCavity, Sphere
from labcore.models.base import Model, ModelChoice

from .surrogate_fakes import fake_table


# -- a third model: one object and one registry entry --------------------------------------------
@dataclass
class ToyEstimate:
    sample: str
    gripper: str
    cavity: object
    model_reason: str = ""
    model = "toy"


@dataclass
class ToyCorrection:
    estimate: ToyEstimate
    cavity: object
    steps: int
    error: str | None = None


class ToyModel(Model):
    """Names a sphere whose radius grows with the sample's median depth; its stage 3 asks the
    simulator once per step. Enough to run every layer, nothing more."""

    name = "toy"
    summary = "a test model"
    default_iterations = 2

    def offer(self, measurements, request, coverage=None):
        return ModelChoice(self.name, "the toy model runs on anything")

    def estimate(self, measurements, samples, request, progress=None):
        out = []
        keys = list(dict.fromkeys(zip(measurements["sample"], measurements["gripper"])))
        for k, (s, g) in enumerate(keys):
            depth = float(measurements[measurements["sample"] == s]["depth_mm"].median())
            out.append(ToyEstimate(s, g, Sphere(r=5.0 + depth)))
            if progress is not None:
                progress(k + 1, len(keys), f"{s}/{g}")
        return out

    def correct_one(self, estimate, simulator, iterations, options):
        for step in range(iterations):
            simulator.step(estimate)
            options.on_event(models.CorrectionEvent("step", estimate, step=step))
        return ToyCorrection(estimate, estimate.cavity, iterations)

    def failed(self, estimate, error, seconds):
        return ToyCorrection(estimate, estimate.cavity, 0, error)

    def record(self, estimate):
        return session.result_record(estimate.sample, estimate.gripper, estimate.cavity, None,
                                     {"model": self.name, "model_reason": estimate.model_reason})

    def correction_record(self, correction):
        return {**self.record(correction.estimate), "steps": correction.steps, "error": correction.error}


class StepSimulator:
    """Counts the steps it was asked for; fails for the samples named."""

    def __init__(self, fails=()):
        self.fails, self.steps = set(fails), []

    def step(self, estimate):
        if estimate.sample in self.fails:
            raise RuntimeError(f"no convergence for {estimate.sample}")
        self.steps.append(estimate.sample)


@pytest.fixture
def toy():
    models.register(ToyModel())
    yield models.get("toy")
    models.unregister("toy")


def test_a_third_model_is_one_object_and_one_registry_entry(toy, example_inputs):
    assert "toy" in models.names() and "toy" in models.CHOICES
    df, samples = example_inputs
    estimates = session.estimate_samples(df, samples, model="toy")
    assert [e.sample for e in estimates] == list(dict.fromkeys(df["sample"]))
    assert all(e.model_reason == "--model toy was asked for" for e in estimates)
    sim = StepSimulator()
    corrections = session.correct_samples(estimates, sim)  # auto: the estimates' model
    assert [c.steps for c in corrections] == [toy.default_iterations] * len(estimates)
    assert len(sim.steps) == toy.default_iterations * len(estimates)


def test_the_cli_reaches_a_registered_model_through_its_generic_view(toy, tmp_path, capsys):
    out = tmp_path / "toy.json"
    assert main(["estimate", "--model", "toy", "--out", str(out)]) == 0
    payload = json.loads(out.read_text())
    assert payload["model_used"] == "toy" and {r["model"] for r in payload["results"]} == {"toy"}
    assert "model: toy (--model toy was asked for)" in " ".join(capsys.readouterr().err.split())


def test_auto_takes_the_first_model_that_can_run_and_says_why_the_others_cannot(monkeypatch, example_inputs):
    df, _ = example_inputs

    class Never(ToyModel):
        name = "never"

        def offer(self, measurements, request, coverage=None):
            return "never runs"

    monkeypatch.setattr(models, "REGISTRY", {"never": "unused"})
    models.register(Never())
    models.register(ToyModel())
    try:
        choice = models.choice.choose_model("auto", df)
        assert choice.model == "toy" and choice.reason == "auto: never runs"
    finally:
        models.unregister("never")
        models.unregister("toy")
    with pytest.raises(InputError, match="unknown model 'fem'"):
        models.choice.choose_model("fem", df)


# -- one workflow: every model through the same loop ---------------------------------------------
class _TableSimulator:
    """The physics model's FEM stand-in: a surrogate table's readings (no FEM). Raises, as an
    FEM that does not converge does, while it corrects one of the samples named (the workflow
    says which sample starts: ``start``)."""

    def __init__(self, table, fails=(), scale=1.0):
        self.table, self.fails, self.sample, self.scale = table, set(fails), None, scale

    def depths(self, cavity, gripper, groups, force_n, e_mpa):
        if self.sample in self.fails:
            raise RuntimeError("the FEM did not converge")
        out = {}
        for g in groups:  # ``scale``: an FEM that reads deeper or shallower than the surrogate table
            plus, minus, extrapolated = self.table.depths(cavity, g, force_n, e_mpa)
            out[g] = (self.scale * plus, self.scale * minus, extrapolated)
        return out


@pytest.fixture(scope="module")
def physics_estimates(tmp_path_factory):
    table = tmp_path_factory.mktemp("t") / "table.json"
    table.write_text(json.dumps(fake_table().data))
    df, samples = session.load_inputs(None)
    (sphere,) = [e for e in session.estimate_samples(df, samples, model="physics", surrogate=str(table))
                 if e.sample == "M_sphere"]
    assert sphere.result.family == "sphere"
    # the same readings as a second sample, so that one can fail while the other goes on
    return [sphere, dataclasses.replace(sphere, sample="M_sphere_again")], str(table)


def test_physics_correction_takes_the_iterations_asked(physics_estimates):
    # before: iterations=1 became 4 Gauss–Newton steps without a word
    # on an FEM 15 % softer than the table, Gauss–Newton needs a step and then one more look to
    # know it has converged: one iteration takes the step and stops there, unconverged
    est, table = physics_estimates
    one = session.correct_samples(est[:1], _TableSimulator(fake_table(), scale=0.85), iterations=1, surrogate=table)
    assert len(one[0].result.steps) == 1 and not one[0].result.converged
    default = session.correct_samples(est[:1], _TableSimulator(fake_table(), scale=0.85), surrogate=table)
    assert len(default[0].result.steps) <= models.get("physics").default_iterations and default[0].result.converged


def test_physics_correction_reports_progress_and_refuses_what_it_cannot_honour(physics_estimates):
    # before: progress, settings and keep_better were ignored by the physics branch
    est, table = physics_estimates
    seen = []
    session.correct_samples(est, _TableSimulator(fake_table()), surrogate=table,
                            progress=lambda done, total, label: seen.append((done, total, label)))
    assert seen == [(k + 1, len(est), f"{e.sample}/{e.gripper}") for k, e in enumerate(est)]
    with pytest.raises(InputError, match="--always-correct applies to the influence model only"):
        session.correct_samples(est, _TableSimulator(fake_table()), surrogate=table, keep_better=False)
    with pytest.raises(InputError, match="do not apply to the physics model"):
        session.correct_samples(est, _TableSimulator(fake_table()), surrogate=table, settings=CorrectionSettings())


def test_one_failing_sample_does_not_stop_the_others_for_either_model(physics_estimates, example_inputs):
    # before: the physics branch had no failure isolation: one ConvergenceError ended the run
    est, table = physics_estimates
    events = []
    sim = _TableSimulator(fake_table(), fails=("M_sphere_again",))

    def on_step(event):
        events.append(event)
        sim.sample = event.estimate.sample

    out = session.correct_samples(est, sim, surrogate=table, on_step=on_step)
    failed = [c for c in out if c.error]
    assert [c.estimate.sample for c in failed] == ["M_sphere_again"] and "did not converge" in failed[0].error
    assert failed[0].result.kept == "estimate" and failed[0].cavity == failed[0].estimate.result.best.cavity
    assert out[0].error is None and out[0].result.replayed
    assert [ev.kind for ev in events].count("failed") == len(failed)
    record = models.get("physics").correction_record(failed[0])
    assert record["correction"]["kept"] == "estimate" and "failed" in " ".join(record["correction"]["warnings"])

    df, samples = example_inputs

    class Flaky(InfluenceSimulator):
        def force_at_squeeze(self, cavity, gripper, group, squeeze_mm):
            if not isinstance(cavity, NoCavity) and cavity.family == "sphere":
                raise RuntimeError("the FEM did not converge")
            return super().force_at_squeeze(cavity, gripper, group, squeeze_mm)

    influence = session.estimate_samples(df, samples, model="influence")
    out = session.correct_samples(influence, Flaky())
    assert any(c.error for c in out) and any(c.error is None and c.result is not None for c in out)


def test_every_models_results_file_has_one_schema_from_one_writer(tmp_path, toy):
    heads = {}
    for model in ("influence", "physics", "toy"):
        out = tmp_path / f"{model}.json"
        assert main(["estimate", "--model", model, "--out", str(out)]) == 0
        payload = json.loads(out.read_text())
        assert payload["schema"] == session.RESULTS_SCHEMA and payload["command"] == "estimate"
        assert payload["model_used"] == model and list(payload)[-1] == "results"
        heads[model] = list(payload)[:4]
        shared = {"sample", "gripper", "family", "cavity", "params", "dimensions_mm", "bic"}
        assert all(shared <= set(r) for r in payload["results"]), model
    assert len({tuple(h) for h in heads.values()}) == 1, heads


def test_correct_samples_refuses_an_unknown_model_by_name(physics_estimates):
    est, _ = physics_estimates
    with pytest.raises(InputError, match="unknown model 'fem'"):
        session.correct_samples(est, None, model="fem")
