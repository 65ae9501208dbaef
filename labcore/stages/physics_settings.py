"""The physics model's settings (``PhysicsSettings``) and its families, apart from the fit
(``labcore.stages.physics_estimation``, which re-exports both): a front end builds them from
its options without loading the fit's scipy (~0.3 s), which a run of the influence model
never reads."""

from __future__ import annotations

from dataclasses import dataclass

from ..core.geometry import MIN_HALF
from ..core.locations import DENSITY_G_PER_MM3


PHYSICS_FAMILIES = ("none", "sphere", "cube", "cuboid", "pyramid")


@dataclass(frozen=True)
class PhysicsSettings:
    huber_scale: float = 0.15  # relative depth error where the loss turns linear (method.md δ_e)
    noise_floor: float = 0.025  # RSS/n floor (relative), the log(0) guard of the gaussian BIC
    families: tuple[str, ...] = PHYSICS_FAMILIES
    grid_points: int = 9  # per dimension of the coarse search that seeds the local fits
    starts: int = 2  # local fits per family, from the best distinct coarse points
    degenerate_mm: float = MIN_HALF + 0.25  # a half-length this small: the family is degenerate
    solver: str = "batched"  # our batched LM on all starts at once; "scipy": least_squares per start
    # [ours, issue 20 item 2] the weighed mass as one more residual, on by default when a
    # sample table gives one (--no-mass: depths alone). volume_noise None: the volume's
    # uncertainty from its physical sources, the density (±2 %) and the scale
    # (labcore.core.weighing, as the influence model's: 1.0–2.0 % of L³ on the example); a number:
    # that fixed fraction of L³. The residual is (V(θ) − V_mass)/σ_V in units of the per-jaw
    # noise, so one σ of volume weighs as much as one σ of a jaw, and it is Gaussian, not
    # Huber (robust_fit.gaussian_under_huber): the weighing's error is stated, not an outlier.
    # A void NONE_RULED_OUT_Z σ above zero rules out 'none'.
    use_mass: bool = True
    volume_noise: float | None = None
    density_g_mm3: float = DENSITY_G_PER_MM3
    #: relative interpolation error of the table per reading (None: the table's record)
    surrogate_error: float | None = None
    #: [ours] the sample's own stiffness scale s (reading = δ₀ + s·depth_FEM): a nuisance
    #: parameter profiled out of every family's fit (_Forward.residuals) with a prior of the
    #: std the calibration measured on held-out samples (``model.sample_rel_error``). A cube
    #: cast from another batch, or a bench whose FEM/bench mismatch is partly common to a
    #: sample's jaws, reads all its jaws deeper or shallower together; without s only a cavity
    #: family could absorb that (a solid cube read as a small sphere). On or off, that error
    #: also widens the intervals (delta method, _finish).
    common_scale: bool = True
    #: the pyramid family's BIC marginalised over its six orientations (_marginal_over_orientations)
    orientation_marginal: bool = True
    #: family (and orientation) selection: "huber" — n·log(2Σρ(rᵢ)/n) + q·log n, the BIC on the
    #: fit's own Huber loss, self-scaled like the gaussian one (2Σρ/n floored at noise_floor²);
    #: "robust" — Machado's robust BIC, 2·Σρ(rᵢ)/σ² + q·log n at the per-jaw σ the model
    #: states; "gaussian" — n·log(RSS/n) + q·log n. [measured] on 50 simulated held-out
    #: cavities (bench/estimation_study.py, FEM on a finer mesh, E and δ₀ drawn): huber 29/50
    #: families right, gaussian 29/50, robust 22/50 (its fixed σ is smaller than the real
    #: misfit, so the richer families win); the influence model 19/50.
    selection: str = "huber"
    #: the best orientation needs at least this BIC probability among the six, else the
    #: result warns that the data cannot decide it [choice: a 9:1 odds, the usual "strong"]
    orientation_confidence: float = 0.9
    #: [choice] the false-alarm probability of the reachable-range test (``reachable_range_test``),
    #: one-sided: it overrides the BIC's family, so it fires only where the calibrated noise
    #: makes the readings all but impossible (z = 3.09)
    range_level: float = 0.001
    #: [choice, issue 20 item 1] the false-alarm probability of the absolute test of the named
    #: family's fit (``misfit_test``): χ² of its residuals against the calibrated noise, model
    #: error and table error, when the model holds, exceeds its (1 − level) point this often.
    #: 1 in 100: a sample the model explains is called 'unexplained' once a hundred times;
    #: bench/estimation_study.py reports the rate it fires at (a level, not a tuned threshold)
    fit_level: float = 0.01

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}
