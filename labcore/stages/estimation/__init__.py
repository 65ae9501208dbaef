"""Stage 2 — cavity family and size from measured depths (method.md §5).

Each measured jaw depth d_i becomes a ratio ρ_i = d_i / d_base,i against the homogeneous
depth. Every family is fitted by a robust (Huber) nonlinear least-squares fit of the influence
model ρ̂_i = 1 + ψ·exp(−d_out(p_i; θ)/λ_b), with pair terms on opposite jaws and a feasibility
penalty; BIC picks the family.

Our additions (method.md §7, each optional and documented in the README):
- ``footprint``: d_out averaged over the jaw face instead of its centre point only, so a flat
  wall under the jaw counts more than a curved one or a pyramid's apex.
- ``mass``: the weighed mass of the sample gives the cavity volume V = L³ − m/ρ, used as one
  more residual. At the six face centres a sphere of radius r and a cube with s = z = r have
  identical d_out, so six centred ratios alone cannot separate the two families; the volume can.

The solver (``EstimationSettings.solver``): "batched", our Levenberg–Marquardt on the same Huber
cost as least_squares, run on every start of every family variant at once in numpy
(``labcore.core.robust_fit.lm_batch``, its default least_squares-like rule); "scipy",
least_squares(loss="huber") per start, as the paper did, kept for comparison
(tests/test_estimation_solver.py: batched reaches scipy's robust cost or lower).

Modules: ``settings`` (settings, observations, fits, results), ``problem`` (the influence
model, residuals and analytic Jacobian), ``fit`` (fitting the families, BIC selection, the
orientation tie); the Huber cost, the BIC and the solver are ``labcore.core.robust_fit``'s. What
each family means to the fit is defined on its class in ``labcore.core.cavities``.
"""

from .fit import _fit_families, _fit_none, estimate, estimate_many
from .problem import _affine_constraints, _bounds, _distance_model, _FitProblem, _starts, _templates, footprint_points, influence
from .settings import (DENSITY_G_PER_MM3, FAMILY_ORDER, EstimationResult, EstimationSettings, FamilyFit, Observation,
                       analytic_baseline, make_observations, mass_volume)

__all__ = [
    "DENSITY_G_PER_MM3", "FAMILY_ORDER", "EstimationResult", "EstimationSettings", "FamilyFit", "Observation",
    "analytic_baseline", "estimate", "estimate_many", "footprint_points", "influence", "make_observations", "mass_volume",
    # internals the tests reach (the fit's problem and the family fits)
    "_FitProblem", "_affine_constraints", "_bounds", "_distance_model", "_fit_families", "_fit_none",
    "_starts", "_templates",
]
