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
- :mod:`sim.simulator` — ``FemSimulator``, the influence model's stage-3 ``Simulator`` on the engine.
- :mod:`sim.response` — ``FemResponseSimulator``, the physics model's: FEM readings of a
  cavity's grasps at a calibrated E and force, from cached force–squeeze curves.
- :mod:`sim.baseline` — stage 1's FEM baseline table.

The engine depends on labcore's core (geometry, locations) only, never prints, and reports
failures as values (``TaskOutcome.error``) or exceptions (``ConvergenceError``).

Typical use::

    from sim import FemSimulator, squeeze
    res = squeeze(cavity, "G20", "X:center", 2.6)      # 1.3 mm per jaw
    res.force_n, res.depth_plus_mm, res.depth_minus_mm
    FemSimulator().depth_at_force(cavity, "G20", "X:center", 7.5)   # cached
"""

from labcore.core.lazy import lazy_exports

# The names load on first use (PEP 562): gmsh, felupe and the solvers cost over a second to
# import, which a command that only reads the grasp cache (or the CLI's help) must not pay.
_EXPORTS = {
    ".baseline": ("MAX_SQUEEZE_MM", "BaselineResult", "build_baseline_table"),
    ".batch": ("BatchResult", "GraspTask", "Progress", "TaskOutcome", "run_batch"),
    ".cache": ("GraspCache", "GraspRecord"),
    ".fem": ("ConvergenceError", "Material", "SolverSettings", "Unstable"),
    ".grasp": ("GraspModel", "GraspResult", "squeeze", "squeeze_to_force"),
    ".mesh": ("MeshingError", "MeshSettings"),
    ".response": ("FemResponseSimulator",),
    ".simulator": ("FemSimulator",),
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
