"""What a stage-2/3 model is to the workflow (``labcore.workflow.session``) and the front ends.

``Model`` is the interface; ``labcore.models.influence`` and ``labcore.models.physics``
implement it. The workflow owns the loops — samples in chunks with their progress, every
correction with its failure isolated to its sample, the iteration count — and a model
supplies one sample's work and its records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

#: ``--model auto``: the first registered model that can run on the data (``labcore.models.choice``)
AUTO = "auto"
#: ``calibration=BUILTIN``: the calibration shipped with the package
BUILTIN = "builtin"


@dataclass(frozen=True)
class ModelChoice:
    """The stage-2 model a run uses and why, for the output; the calibration the model is to
    use when the choice read or made one."""

    model: str
    reason: str
    calibration: Any = None


@dataclass
class EstimateRequest:
    """What stage 2 is asked with, for any model; each model reads the fields that concern it
    and ``Model.offer`` says when a field given is one it cannot honour.

    ``settings``: the influence model's ``EstimationSettings`` (its families are every model's);
    ``baseline_sample``: a measured homogeneous sample as the influence model's baseline;
    ``calibration``: a ``Calibration``, a calibration file, ``BUILTIN`` or None (the nominal
    measurement model), for the physics model; ``surrogate``: a surrogate table file;
    ``physics_settings``: the physics model's ``PhysicsSettings``; ``influence_only``: options
    a front end was given that only the influence model honours (``--E``, ``--sealed-air``)."""

    settings: Any = None
    baseline_sample: str | None = None
    calibration: Any = BUILTIN
    surrogate: str | None = None
    physics_settings: Any = None
    influence_only: tuple[str, ...] = ()


@dataclass(frozen=True)
class CorrectionEvent:
    """What ``session.correct_samples`` reports as it goes: ``kind`` is 'start' (a sample
    begins), 'step' (one correction step done: ``step``) or 'failed' (``error``)."""

    kind: str
    estimate: Any
    step: Any = None
    error: str | None = None


@dataclass
class CorrectionOptions:
    """Stage 3 as asked, for any model: the steps (None: the model's ``default_iterations``),
    the influence model's ``CorrectionSettings``, whether a correction that fits the data worse
    is refused (``keep_better``), the surrogate table file, and where each step is reported."""

    iterations: int | None = None
    settings: Any = None
    keep_better: bool = True
    surrogate: str | None = None
    on_event: Any = field(default=lambda event: None)


class Model:
    """A stage-2/3 model. Subclasses set ``name`` and ``summary`` and implement the methods
    that raise ``NotImplementedError``; the others have a default that fits a model without
    batching."""

    name: str = ""
    summary: str = ""  # one line for ``--model``'s help
    #: stage-3 steps when the caller does not say (``CorrectionOptions.iterations`` None)
    default_iterations: int = 1
    #: stage 2 reads a calibrated measurement model (``EstimateRequest.calibration``): a front
    #: end finds one for the data before it runs (``labcore.commands.physics.choose_model_from_args``)
    needs_calibration: bool = False
    #: stage 2 takes a sample's weighed mass unless told not to (``--no-mass``); a model that
    #: cannot use a mass says False (both shipped models use it: issue 20 item 2)
    mass_by_default: bool = True

    # -- stage 2 ---------------------------------------------------------------------------
    def offer(self, measurements, request: EstimateRequest, coverage=None) -> ModelChoice | str:
        """Under ``--model auto``: a ``ModelChoice`` of this model when it can run on
        ``measurements`` as asked, else the reason it cannot (a clause). ``coverage``: the
        surrogate coverage of the data when the caller has it already."""
        return ModelChoice(self.name, f"the {self.name} model")

    def estimate(self, measurements, samples: dict, request: EstimateRequest, progress=None) -> list:
        """Stage 2 for every (sample, gripper) of ``measurements``, in table order; each
        estimate has ``model`` (this model's name), ``sample``, ``gripper`` and ``model_reason``."""
        raise NotImplementedError

    # -- stage 3 ---------------------------------------------------------------------------
    def check_correction(self, options: CorrectionOptions) -> None:
        """``InputError`` for an option of ``options`` this model cannot honour (a model that
        ignored it would answer another question than the one asked)."""

    def prefetch(self, estimates: list, simulator, progress=None) -> bool:
        """Start the first step's simulations of every estimate at once, where the simulator
        can batch; True when ``progress`` was given to that batch (the loop then does not
        report per sample)."""
        return False

    def correct_one(self, estimate, simulator, iterations: int, options: CorrectionOptions):
        """Stage 3 on one estimate (``iterations`` steps at most); raises ``RuntimeError`` or
        ``ValueError`` when the simulator cannot go on: the workflow records the failure for
        that sample (``failed``) and goes on with the others."""
        raise NotImplementedError

    def failed(self, estimate, error: str, seconds: float):
        """The correction of ``estimate`` that stopped with ``error``: the estimate kept."""
        raise NotImplementedError

    # -- records ---------------------------------------------------------------------------
    def record(self, estimate) -> dict:
        """One entry of the results JSON for a stage-2 estimate."""
        raise NotImplementedError

    def correction_record(self, correction) -> dict:
        """One entry of the results JSON for a stage-3 correction."""
        raise NotImplementedError

    def write_recording(self, path, estimates: list) -> None:
        """A Rerun file of the estimates (``labcore.recording``)."""
        raise NotImplementedError

    def write_correction_recording(self, path, corrections: list) -> None:
        """A Rerun file of the corrections (``labcore.recording``)."""
        raise NotImplementedError


def result_record(sample: str, gripper: str, cavity, fit, extra: dict | None = None) -> dict:
    """One entry of the results JSON in the form every model's records share (``estimate``
    and ``correct``): the sample, the cavity named and its sizes, the fit's BIC and weights."""
    rec = {
        "sample": sample,
        "gripper": gripper,
        "family": cavity.family,
        "cavity": str(cavity),
        "params": {n: float(v) for n, v in zip(cavity.PARAMS, cavity.params())},
        "dimensions_mm": cavity.dimensions_mm(),
        "bic": fit.bic if fit is not None else None,
        "huber_weights": fit.huber_weights if fit is not None else {},
    }
    if extra:
        rec.update(extra)
    return rec


#: samples a model fits together (``estimate_in_chunks``): enough to spread numpy's per-call
#: overhead over many samples, few enough for the progress to move
ESTIMATE_CHUNK = 64


def estimate_in_chunks(keys: list, fit_chunk, progress=None) -> list:
    """Stage 2 over the (sample, gripper) ``keys`` in chunks of ``ESTIMATE_CHUNK``: ``fit_chunk``
    fits one chunk (in one batch of its solver) and yields its estimates in order;
    ``progress(done, total, 'sample/gripper')`` follows each estimate."""
    out: list = []
    for start in range(0, len(keys), ESTIMATE_CHUNK):
        for e in fit_chunk(keys[start:start + ESTIMATE_CHUNK]):
            out.append(e)
            if progress is not None:
                progress(len(out), len(keys), f"{e.sample}/{e.gripper}")
    return out


def weighing_note(estimates, used: list[bool], no_mass: bool, sample_table: bool) -> str | None:
    """The one line every model's output gives on the weighing (issue 20 item 2): for which
    samples the weighed mass entered the fit (``used``, one per estimate: a Gaussian residual
    of σ from the density and the scale, ``labcore.core.weighing``), and for which not and why:
    ``no_mass`` (--no-mass), no ``sample_table``, or no mass for them in it. None without
    estimates."""
    if not estimates:
        return None
    names = list(dict.fromkeys(e.sample for e in estimates))
    unused = list(dict.fromkeys(e.sample for e, u in zip(estimates, used) if not u))
    with_mass = [n for n in names if n not in unused]
    parts = []
    if with_mass:
        parts.append(f"weighed masses used for {len(with_mass)} of {len(names)} sample(s) (a Gaussian residual, σ from "
                     "the density ±2 % and the scale; --no-mass leaves them out)")
    if unused:
        parts.append(f"masses not used for {len(unused)} of {len(names)} sample(s) ({', '.join(unused)}): "
                     f"{_why_no_mass(no_mass, sample_table)}")
    return "note: " + "; ".join(parts)


def _why_no_mass(no_mass: bool, sample_table: bool) -> str:
    if no_mass:
        return "--no-mass"
    if not sample_table:
        return "no sample table: give --samples (masses come with the built-in example only when DATA is omitted)"
    return "no mass for them in the sample table"
