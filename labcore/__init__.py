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

from .correction import BatchSimulator, CorrectionSettings, InfluenceSimulator, Simulator, correct
from .data import DataError, MeasurementLog, load_measurements, load_samples, median_depths
from .errors import InputError
from .estimation import EstimationSettings, Observation, analytic_baseline, estimate, make_observations
from .geometry import (FAMILIES, REFERENCE_CUBES, Cavity, CubeCavity, Cuboid, NoCavity, Pyramid, Sphere,
                       parse_cavity)
from .locations import GRIPPERS, Gripper, Location, LocationGroup, parse_group, parse_gripper, parse_location
from .metrics import compare
from .selection import select_minimal_set

__version__ = "0.1.0"

__all__ = [
    "BatchSimulator", "Cavity", "CorrectionSettings", "CubeCavity", "Cuboid", "DataError", "EstimationSettings",
    "FAMILIES", "GRIPPERS", "Gripper", "InfluenceSimulator", "InputError", "Location", "LocationGroup",
    "MeasurementLog", "NoCavity", "Observation", "Pyramid", "REFERENCE_CUBES", "Simulator", "Sphere",
    "analytic_baseline", "compare", "correct", "estimate", "load_measurements", "load_samples",
    "make_observations", "median_depths", "parse_cavity", "parse_group", "parse_gripper", "parse_location",
    "select_minimal_set",
]
