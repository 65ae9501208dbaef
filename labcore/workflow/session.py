"""The workflow every front end runs: stage 2 on a measurement table, stage 1's selection,
stage 2 → 3 with a simulator in the loop, and the result records (one JSON schema, written
here only). The CLI, the marimo apps and the robot's probe routine all call this module;
none of it prints. Progress and per-step news go to callbacks.

    from labcore.core.data import load_measurements, load_samples
    from labcore.workflow.session import estimate_samples, correct_samples
    estimates = estimate_samples(load_measurements(None), load_samples(None))
    corrections = correct_samples(estimates, simulator)      # any labcore.stages.correction.Simulator

Errors: ``InputError`` (labcore.core.errors) for bad input, naming the sample, gripper or
location; a failed correction of one sample does not stop the others: it is returned with
its error (``SampleCorrection.error``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from sim.baseline import MAX_SQUEEZE_MM, BaselineResult, baseline_hypotheses, build_baseline_table
from sim.batch import Progress
from sim.fem import Material

from .. import models
from ..core.cavities import PAPER_FAMILIES
from ..stages.correction import CorrectionSettings, Simulator
from ..core.data import check_force_at_f_max, load_measurements, load_samples
from ..core.errors import InputError
from ..stages.estimation import EstimationSettings
from ..core.locations import Gripper, as_gripper
from ..models.base import BUILTIN, CorrectionEvent, CorrectionOptions, EstimateRequest, ModelChoice, result_record
from ..models.choice import choose_model
from ..models.influence import (FitCheck, SampleCorrection, SampleEstimate, correction_record, estimate_record,
                                mass_note, orientation_tie_note, replay_requests, uncalibrated_influence_warning)
from ..core.outputs import check_output_path, write_json  # noqa: F401  (the commands' names for them)
from ..stages.physics_settings import PhysicsSettings
from ..stages.selection import SelectionResult, select_minimal_set

#: what ``--model`` accepts and its default (``labcore.models``)
DEFAULT_MODEL = models.DEFAULT_MODEL


# -- inputs ------------------------------------------------------------------------------------
def load_inputs(data: str | Path | None, samples_path: str | Path | None = None):
    """Measurements (validated) and sample info; the built-in example when ``data`` is None
    (its reference samples come with it)."""
    df = load_measurements(data)
    check_force_at_f_max(df)  # the method compares depths reached at F_MAX
    samples = load_samples(samples_path) if (samples_path or data is None) else {}
    return df, samples


# -- stage 2 -----------------------------------------------------------------------------------
def estimate_samples(measurements: pd.DataFrame, samples: dict | None = None,
                     settings: EstimationSettings | None = None, baseline_sample: str | None = None,
                     progress: Progress | None = None, *, model: str = DEFAULT_MODEL, calibration=BUILTIN,
                     surrogate: str | None = None, physics_settings: PhysicsSettings | None = None,
                     choice: ModelChoice | None = None) -> list:
    """Stage 2 for every (sample, gripper) of ``measurements`` (a validated table), in table
    order. ``samples`` (sample → SampleInfo) adds masses and true cavities; ``baseline_sample``
    names a measured homogeneous sample to use as the influence model's baseline (it is not
    estimated).

    ``model``: 'auto' (default: ``labcore.models.choice.choose_model`` picks a registered
    model for the data, and every estimate's ``model_reason`` says which and why) or a
    registered model's name: 'influence' (the paper's ρ̂ = 1 + ψ·exp(−d/λ_b), with
    ``settings``) or 'physics' (the calibrated FEM surrogate: ``calibration`` is a
    ``Calibration``, a calibration file, ``BUILTIN`` (the shipped G20 calibration) or None (the
    nominal model); ``surrogate`` a table file (default: the built-in table of the gripper);
    ``physics_settings`` its settings). ``choice``: the model already chosen (a front end
    that said it), instead of ``model``."""
    request = EstimateRequest(settings, baseline_sample, calibration, surrogate, physics_settings)
    choice = choice or choose_model(model, measurements, request)
    if choice.calibration is not None:  # the choice read it already
        request.calibration = choice.calibration
    out = models.get(choice.model).estimate(measurements, samples or {}, request, progress)
    for e in out:
        e.model_reason = choice.reason
    return out


def resolve_model(model: str, measurements: pd.DataFrame, settings: EstimationSettings | None = None,
                  baseline_sample: str | None = None, calibration=BUILTIN, surrogate: str | None = None,
                  influence_only: tuple[str, ...] = (), coverage=None) -> ModelChoice:
    """Which stage-2 model ``estimate_samples`` uses for these inputs, and why
    (``labcore.models.choice.choose_model``); ``coverage``: the surrogate coverage of the
    inputs when the caller has it already."""
    request = EstimateRequest(settings, baseline_sample, calibration, surrogate, influence_only=influence_only)
    return choose_model(model, measurements, request, coverage)


# -- stage 1 -----------------------------------------------------------------------------------
@dataclass
class SelectionRun:
    """Stage 1: the FEM baseline table and the selection made from it."""

    selection: SelectionResult
    baseline: BaselineResult
    measurement_model: object | None = None  # the calibrated model the table is on (None: nominal FEM)
    notes: list[str] = field(default_factory=list)  # on the model (a calibration's variant without air)

    def to_dict(self) -> dict:
        payload = self.selection.to_dict()
        payload["baseline"] = self.baseline.summary()
        payload["baseline"]["solves"] = self.baseline.solves
        payload["measurement_model"] = self.measurement_model.to_dict() if self.measurement_model else None
        payload["notes"] = self.notes
        return payload


def select_set(gripper: Gripper | str, mesh_settings=None, material=None, *, cache=True, scheduler=None,
               workers: int | None = None, max_squeeze_mm: float | None = MAX_SQUEEZE_MM,
               identifiability: bool = True, top: int = 10, families=PAPER_FAMILIES,
               progress: Progress | None = None, calibration=None, groups=None) -> SelectionRun:
    """Stage 1: build the FEM baseline table of ``families`` (batched, cached) and pick the
    minimal informative set. Raises ``RuntimeError`` when grasps of the table fail.

    ``calibration`` (a ``Calibration``, a calibration file or ``BUILTIN``): the table on the
    calibrated measurement model of the gripper (``labcore.workflow.calibrated_baseline``: readings with
    the fitted E and δ₀, from force–squeeze curves); None: the nominal FEM (E of ``material``,
    no offset). ``groups`` limits the candidate grasps (default all 27)."""
    g = as_gripper(gripper)
    notes: list[str] = []
    if calibration is not None:
        if material is not None and (material.sealed_air or material.E != Material().E):
            raise InputError("--E and --sealed-air do not apply with a calibration: its E, offset and air are used")
        if isinstance(calibration, (str, Path)):
            from ..models.physics_session import load_model_calibration  # lazy: scipy (~0.3 s), a calibrated table only

            calibration = load_model_calibration(None if calibration == BUILTIN else str(calibration))
        try:
            model, air_note = calibration.model_without_air(g.name)
        except KeyError as exc:
            raise InputError(str(exc).strip("'\"")) from None
        notes = [air_note] if air_note else []
        from .calibrated_baseline import calibrated_baseline_table  # lazy: scipy.optimize, FEM curves

        base = calibrated_baseline_table(g, model, mesh_settings, families=families, groups=groups, cache=cache,
                                         scheduler=scheduler, workers=workers, progress=progress,
                                         max_squeeze_mm=max_squeeze_mm)
    else:
        base = build_baseline_table(g, mesh_settings, material, cache=cache, scheduler=scheduler, workers=workers,
                                    progress=progress, max_squeeze_mm=max_squeeze_mm,
                                    hypotheses=baseline_hypotheses(families), groups=groups)
    sel = select_minimal_set(base.table, g, identifiability=identifiability, h_flat_mm=base.h_flat_mm, top=top)
    return SelectionRun(sel, base, model if calibration is not None else None, notes)


# -- stage 3 -----------------------------------------------------------------------------------
def correct_samples(estimates: list, simulator: Simulator, *, iterations: int | None = None,
                    settings: CorrectionSettings | None = None,
                    on_step: Callable[[CorrectionEvent], None] | None = None,
                    progress: Progress | None = None, model: str = models.AUTO,
                    surrogate: str | None = None, keep_better: bool = True) -> list:
    """Stage 3 on every estimate (cavity-free ones pass through unchanged) with the model the
    estimates were made with (``model='auto'``) or the one named, which must be theirs.

    Every model runs through this one loop: up to ``iterations`` steps (None: the model's
    ``default_iterations``: 1 for the influence model, the paper's single pass; 4 for the
    physics model's Gauss–Newton, which stops once the FEM matches within the noise), its
    ``settings`` (the influence model's; a model that cannot honour an option refuses it), a
    ``CorrectionEvent`` to ``on_step`` per sample start, step and failure, and a failure of
    one sample recorded with its error (``.error``) without stopping the others.

    A simulator that can batch (``prefetch``, as ``sim.FemSimulator``) gets every sample's
    first-step grasps at once, and ``progress(done, total, label)`` follows that batch;
    otherwise it follows the samples. With ``keep_better`` (default) a correction that fits
    the data worse than the estimate is not kept, and the record says so; ``keep_better=False``
    is the paper's rule (the corrected cavity, always), which only the influence model has."""
    model_obj = _model_of(estimates, model)
    options = CorrectionOptions(iterations, settings, keep_better, surrogate, on_step or (lambda event: None))
    steps = model_obj.default_iterations if iterations is None else iterations
    if steps < 1:
        raise InputError(f"--iterations must be ≥ 1, got {steps}")
    model_obj.check_correction(options)
    batched = model_obj.prefetch(estimates, simulator, progress)
    out = []
    for k, e in enumerate(estimates):
        out.append(_correct_isolated(model_obj, e, simulator, steps, options))
        if progress is not None and not batched:
            progress(k + 1, len(estimates), f"{e.sample}/{e.gripper}")
    return out


def _model_of(estimates: list, requested: str):
    """The model of ``estimates`` (all made by one), checked against ``requested``."""
    made_by = list(dict.fromkeys(e.model for e in estimates))
    if requested != models.AUTO:
        if requested not in models.names():
            raise InputError(f"--model: unknown model {requested!r} (known: {', '.join(models.CHOICES)})")
        wrong = [e.sample for e in estimates if e.model != requested]
        if wrong:
            raise InputError(f"correct_samples(model={requested!r}) needs {requested} estimates "
                             f"(estimate_samples(model={requested!r})); {', '.join(wrong)} are not")
        return models.get(requested)
    if len(made_by) > 1:
        raise InputError(f"correct_samples: the estimates come from several models ({', '.join(made_by)}): "
                         "correct each model's separately")
    return models.get(made_by[0] if made_by else models.names()[-1])


def _correct_isolated(model, e, simulator: Simulator, steps: int, options: CorrectionOptions):
    """One sample's correction; a simulator failure stops that sample only."""
    options.on_event(CorrectionEvent("start", e))
    t0 = time.perf_counter()
    try:
        return model.correct_one(e, simulator, steps, options)
    except (RuntimeError, ValueError) as exc:  # sim.ConvergenceError is a RuntimeError
        error = f"{type(exc).__name__}: {exc}"
        options.on_event(CorrectionEvent("failed", e, error=error))
        return model.failed(e, error, time.perf_counter() - t0)


# -- result records: the one JSON schema ----------------------------------------------------------
#: the results file's schema (``results_payload``): 1 = one form for every model and command —
#: ``schema``, ``command``, ``model_used`` and ``model_reason``, the run's own fields (settings,
#: calibration, FEM, iterations), then ``results``: one record per (sample, gripper), each
#: in the model's form around the fields every model's records share (``result_record``)
RESULTS_SCHEMA = 1


def results_payload(command: str, model_used: str | None, model_reason: str, records: list[dict],
                    **fields) -> dict:
    """The results file of ``command``: the one writer of the results JSON for every model."""
    return {"schema": RESULTS_SCHEMA, "command": command, "model_used": model_used, "model_reason": model_reason,
            **fields, "results": records}


def model_fields(estimates) -> dict:
    """``model_used`` and ``model_reason`` of a results file (one model per run)."""
    first = estimates[0] if estimates else None
    return {"model_used": first.model if first else None, "model_reason": first.model_reason if first else ""}


def estimate_payload(estimates: list, settings: EstimationSettings) -> dict:
    """The results file of ``estimate`` (influence model)."""
    return results_payload("estimate", **model_fields(estimates), records=[estimate_record(e) for e in estimates],
                           settings=settings.to_dict())


def correct_payload(corrections: list[SampleCorrection], settings: EstimationSettings, iterations: int,
                    fem: dict | None, seconds: float, meshes: bool = True) -> dict:
    """The results file of ``correct``; ``fem``: the simulator's settings and statistics;
    ``meshes=False``: without the metrics made on meshes (a payload only shown, not written)."""
    return results_payload("correct", **model_fields([c.estimate for c in corrections]),
                           records=[correction_record(c, meshes) for c in corrections], settings=settings.to_dict(),
                           iterations=iterations, fem=fem, seconds=seconds)
