"""cavitylab's algorithms: cavity geometry, minimal-set selection, estimation, correction.

What a script uses, by layer (each imports only the ones before it):

- core: cavities (``parse_cavity``, ``Sphere`` …), locations and grippers, measurement
  tables (``load_measurements``, ``MeasurementLog``), the error metrics (``compare``);
- stages: ``select_minimal_set`` (1), ``estimate`` (2), ``correct`` (3) with a ``Simulator``;
- the workflow over whole tables: ``labcore.session`` (``estimate_samples``,
  ``select_set``, ``correct_samples``, the result records) and ``labcore.recording``
  (Rerun files). They sit above the FEM engine (``sim``), so ``import labcore`` does not
  load them: ``from labcore.session import estimate_samples``.
"""

from .lazy import lazy_exports

# The names below load on first use (PEP 562), not at ``import labcore``: the stages pull in
# scipy, pandas and trimesh (over a second), which the CLI's help and a script that needs
# only the geometry must not pay for. ``dir(labcore)`` and ``from labcore import *`` see them all.
_EXPORTS = {
    ".correction": ("BatchSimulator", "CorrectionSettings", "InfluenceSimulator", "Simulator", "correct"),
    ".data": ("DataError", "MeasurementLog", "load_measurements", "load_samples", "median_depths"),
    ".errors": ("InputError",),
    ".estimation": ("EstimationSettings", "Observation", "analytic_baseline", "estimate", "make_observations"),
    ".geometry": ("FAMILIES", "REFERENCE_CUBES", "Cavity", "CubeCavity", "Cuboid", "NoCavity", "Pyramid", "Sphere",
                  "parse_cavity"),
    ".locations": ("GRIPPERS", "Gripper", "Location", "LocationGroup", "parse_group", "parse_gripper",
                   "parse_location"),
    ".metrics": ("compare",),
    ".selection": ("select_minimal_set",),
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)

__version__ = "0.1.0"
