"""Finite-element engine for a parallel-jaw gripper squeezing a soft cube.

Modules
-------
- :mod:`sim.mesh`  — gmsh meshing of the (sub-)cube with the cavity cut out and the jaw
  footprints imprinted; quadratic tetrahedra; symmetry detection.
- :mod:`sim.fem`   — Newton solver with load stepping on felupe's nearly-incompressible
  (P2/P0/P0) Neo-Hookean body; sparse Cholesky; optional sealed air in the cavity.
- :mod:`sim.grasp` — depth- and force-controlled grasps.
- :mod:`sim.cache`, :mod:`sim.batch` — the content-addressed grasp cache; many grasps over
  local processes or Dask, with a ``progress(done, total, label)`` callback.
- :mod:`sim.simulator` — ``FemSimulator``, labcore's stage-3 ``Simulator`` on the engine.
- :mod:`sim.baseline` — stage 1's FEM baseline table.

The engine depends on labcore's core (geometry, locations) only, never prints, and reports
failures as values (``TaskOutcome.error``) or exceptions (``ConvergenceError``).

Typical use::

    from sim import FemSimulator, squeeze
    res = squeeze(cavity, "G20", "X:center", 2.6)      # 1.3 mm per jaw
    res.force_n, res.depth_plus_mm, res.depth_minus_mm
    FemSimulator().depth_at_force(cavity, "G20", "X:center", 7.5)   # cached
"""

from .baseline import MAX_SQUEEZE_MM, BaselineResult, build_baseline_table
from .batch import BatchResult, GraspTask, Progress, TaskOutcome, run_batch
from .cache import GraspCache, GraspRecord
from .fem import ConvergenceError, Material, SolverSettings, Unstable
from .grasp import GraspModel, GraspResult, squeeze, squeeze_to_force
from .mesh import MeshingError, MeshSettings
from .simulator import FemSimulator

__all__ = [
    "MAX_SQUEEZE_MM",
    "BaselineResult",
    "BatchResult",
    "FemSimulator",
    "GraspCache",
    "GraspRecord",
    "GraspTask",
    "Progress",
    "TaskOutcome",
    "Unstable",
    "build_baseline_table",
    "run_batch",
    "ConvergenceError",
    "GraspModel",
    "GraspResult",
    "Material",
    "MeshSettings",
    "MeshingError",
    "SolverSettings",
    "squeeze",
    "squeeze_to_force",
]
