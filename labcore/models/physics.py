"""The calibrated physics model (issue 11) as a registered model (``labcore.models``): stage 2
through the FEM surrogate table and the calibrated measurement model
(``labcore.models.physics_session``), stage 3 as Gauss–Newton on θ with FEM residuals
(``labcore.stages.physics_correction``).
"""

from __future__ import annotations

from pathlib import Path

from . import physics_session
from ..core.errors import InputError
from ..stages.estimation import EstimationSettings
from ..core.locations import GRIPPERS
from ..stages.physics_correction import estimate_kept
from ..stages.physics_estimation import PHYSICS_FAMILIES, PhysicsSettings
from .physics_session import (PhysicsEstimate, PhysicsSampleCorrection, correct_physics, correction_record,
                              estimate_physics_samples, load_model_calibration, record, surrogate_coverage, table_for)
from .base import BUILTIN, CorrectionOptions, EstimateRequest, Model, ModelChoice


def influence_only_options(request: EstimateRequest) -> tuple[str, ...]:
    """The options of ``request`` that only the influence model honours (``auto`` then keeps it)."""
    out = list(request.influence_only)
    if request.baseline_sample is not None:
        out.append("--baseline-sample")
    if request.settings is not None:
        if request.settings.footprint != EstimationSettings.footprint:
            out.append("--footprint")
        extra = [f for f in request.settings.families if f not in PHYSICS_FAMILIES]
        if extra:
            out.append(f"--families {','.join(extra)} (no surrogate)")
    return tuple(out)


def resolved_calibration(calibration):
    """A ``Calibration`` (or None, the nominal model) from what a request may hold: a
    ``Calibration``, a file, ``BUILTIN`` or None."""
    if isinstance(calibration, (str, Path)):
        return load_model_calibration(None if calibration == BUILTIN else str(calibration))
    return calibration


class PhysicsModel(Model):
    """The calibrated FEM surrogate: family probabilities and 95 % intervals (stage 2),
    Gauss–Newton on the calibrated FEM (stage 3)."""

    name = "physics"
    summary = "the calibrated FEM surrogate"
    #: Gauss–Newton steps; it stops sooner once the FEM matches within the noise
    default_iterations = 4
    needs_calibration = True
    mass_by_default = True  # the weighed mass when the sample table gives one (--no-mass: depths alone)

    def offer(self, measurements, request: EstimateRequest, coverage=None) -> ModelChoice | str:
        """Physics where every gripper of the data has a surrogate table covering its observed
        location groups and a calibration of its own (and ``AUTO_PICKS_PHYSICS``)."""
        only = influence_only_options(request)
        if only:
            return f"{', '.join(only)} apply to the influence model only"
        if not physics_session.AUTO_PICKS_PHYSICS:
            return "the influence model (the paper's) is the default (physics_session.AUTO_PICKS_PHYSICS is off)"
        sources, problem = coverage if coverage is not None else surrogate_coverage(measurements, request.surrogate)
        if problem:
            return problem
        calibration = resolved_calibration(request.calibration)
        if calibration is None:
            return ("no calibration of this bench's measurement model (the shipped one is the built-in example's "
                    "bench; give --calibration FILE from `calibrate model`)")
        for gname in sources:
            if gname not in calibration.models:
                return (f"the calibration has no {gname} model (only {', '.join(calibration.models)}; "
                        f"`python -m labcore calibrate model DATA` on {gname} readings)")
        fitted_on = f" fitted on {', '.join(calibration.samples)}" if calibration.samples else ""
        return ModelChoice(self.name, f"a surrogate table ({'; '.join(sources.values())}) and a calibration"
                                      f"{fitted_on} cover the data", calibration)

    def estimate(self, measurements, samples, request: EstimateRequest, progress=None) -> list[PhysicsEstimate]:
        if request.baseline_sample is not None:
            raise InputError("--baseline-sample is not used by the physics model (its measurement model replaces "
                             "the baseline ratio): drop it or use --model influence")
        settings = request.physics_settings
        if settings is None and request.settings is not None:
            settings = PhysicsSettings(families=request.settings.families)
        return estimate_physics_samples(measurements, samples or {}, resolved_calibration(request.calibration),
                                        request.surrogate, settings, progress)

    def check_correction(self, options: CorrectionOptions) -> None:
        if options.settings is not None:
            raise InputError("correction settings (the influence model's per-axis scale steps) do not apply to the "
                             "physics model: its stage 3 is Gauss–Newton on θ")
        if not options.keep_better:
            raise InputError("--always-correct applies to the influence model only: the physics model takes a "
                             "Gauss–Newton step only when it lowers the FEM misfit, so it never keeps a worse fit")

    def correct_one(self, estimate, simulator, iterations: int, options: CorrectionOptions) -> PhysicsSampleCorrection:
        e = estimate
        if e.result.unexplained is not None:  # no cavity named: none to replay or step (labcore.stages.unexplained)
            return PhysicsSampleCorrection(e, estimate_kept(
                e.result.best, [], "the readings are unexplained by the calibrated model (stage 2's note): no cavity "
                                   f"is named to correct; the closest family's fit ({e.result.best.family}) is kept "
                                   "unreplayed"))
        table, _ = table_for(e.gripper, options.surrogate, {o.location.group.name for o in e.result.observations})
        return PhysicsSampleCorrection(e, correct_physics(e.result.best, e.result.observations, GRIPPERS[e.gripper],
                                                          table, e.result.model, simulator, max_iterations=iterations))

    def failed(self, estimate, error: str, seconds: float) -> PhysicsSampleCorrection:
        return PhysicsSampleCorrection(estimate, estimate_kept(
            estimate.result.best, [f"the correction failed: {error}"],
            "the correction failed (see the warning): the stage-2 estimate is kept"), error=error)

    def record(self, estimate) -> dict:
        return record(estimate)

    def correction_record(self, correction) -> dict:
        return correction_record(correction)

    def write_recording(self, path, estimates) -> None:
        from .. import recording  # lazy: rerun (~0.5 s), only when a recording is asked for

        recording.record_physics_estimates(path, estimates)

    def write_correction_recording(self, path, corrections) -> None:
        from .. import recording  # lazy: rerun (~0.5 s), only when a recording is asked for

        recording.record_physics_corrections(path, corrections)


MODEL = PhysicsModel()
