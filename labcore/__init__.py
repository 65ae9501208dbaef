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

import importlib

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
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}


def __getattr__(name: str):
    if name not in _MODULE_OF:
        raise AttributeError(f"module 'labcore' has no attribute {name!r}")
    value = getattr(importlib.import_module(_MODULE_OF[name], __name__), name)
    globals()[name] = value  # the next look-up is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF})


__version__ = "0.1.0"

__all__ = sorted(_MODULE_OF)
