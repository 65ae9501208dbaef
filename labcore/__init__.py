"""cavitylab's algorithms: cavity geometry, minimal-set selection, estimation, correction.

What a script uses, by layer (each imports only the ones before it):

- core: cavities (``parse_cavity``, ``Sphere`` …), locations and grippers, measurement
  tables (``load_measurements``, ``MeasurementLog``), the error metrics (``compare``);
- stages of one sample: ``select_minimal_set`` (1), ``estimate_influence`` (2, the paper's
  model on a list of observations), ``correct`` (3, its scale correction) with a ``Simulator``;
- whole tables, with the default model choice as the CLI's: ``estimate(measurements,
  samples, model="auto")`` (``labcore.workflow.api``: the calibrated physics model where a surrogate
  table and a calibration cover the data, else the influence model) and ``correct_samples``;
  ``choose_model`` says which model auto picks and why; ``labcore.models`` is the registry
  of the models (``models.names()``). The workflow behind them is ``labcore.workflow.session``, and
  ``labcore.recording`` writes Rerun files. They sit above the FEM engine (``sim``) and load
  on first use, like every name here.
"""

from .core.lazy import lazy_exports

# The names below load on first use (PEP 562), not at ``import labcore``: the stages pull in
# scipy, pandas and trimesh (over a second), which the CLI's help and a script that needs
# only the geometry must not pay for. ``dir(labcore)`` and ``from labcore import *`` see them all.
_EXPORTS = {
    ".stages.correction": ("BatchSimulator", "CorrectionSettings", "InfluenceSimulator", "Simulator", "correct"),
    ".core.data": ("DataError", "MeasurementLog", "load_measurements", "load_samples", "median_depths"),
    ".core.errors": ("InputError",),
    ".workflow.api": ("estimate", "estimate_influence", "correct_samples"),
    ".stages.estimation": ("EstimationSettings", "Observation", "analytic_baseline", "make_observations"),
    ".models.choice": ("choose_model",),
    ".workflow.session": ("estimate_samples",),
    ".core.geometry": ("FAMILIES", "REFERENCE_CUBES", "Cavity", "CubeCavity", "Cuboid", "NoCavity", "Pyramid", "Sphere",
                       "parse_cavity"),
    ".core.locations": ("GRIPPERS", "Gripper", "Location", "LocationGroup", "parse_group", "parse_gripper",
                        "parse_location"),
    ".core.metrics": ("compare",),
    ".stages.selection": ("select_minimal_set",),
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)

__version__ = "0.1.0"
