"""``FemSimulator``: the FEM engine behind labcore's ``Simulator`` protocol, cached.

    sim = FemSimulator()                                   # default mesh, E = 0.25 MPa
    sim.force_at_squeeze(cavity, "G20", "X:center", 2.6)  # N, depth-controlled (squeeze = both jaws)
    sim.depth_at_force(cavity, "G20", "X:center", 7.5)    # (depth₊, depth₋) mm, force-controlled

Every grasp goes through the content-addressed cache (``sim.cache``): replaying the same
grasp again — the homogeneous reference of every correction step, a repeated CLI call —
costs a file read. ``prefetch`` solves a list of grasps in parallel (``sim.batch``) so that
the sequential calls of stage 3 then hit the cache.
"""

from __future__ import annotations

import time

from .batch import FORCE_RTOL, GraspTask, Progress, run_batch, run_task
from .cache import GraspRecord, as_cache
from .fem import ConvergenceError, Material, SolverSettings
from .mesh import MeshSettings


class FemSimulator:
    """Implements ``labcore.stages.correction.Simulator`` with the FEM engine.

    ``settings`` (``sim.mesh.MeshSettings``), ``material`` (``sim.fem.Material``), ``solver``
    (``sim.fem.SolverSettings``): None for the defaults. ``cache``: a ``GraspCache``, True
    (the default folder), False (no cache: ``--no-cache``) or a folder. ``workers`` and
    ``scheduler`` are used by ``prefetch``. ``on_solve(label, record)`` is called after
    every grasp that was actually solved (not for cache hits).
    """

    def __init__(self, settings=None, material=None, solver=None, cache=True, *, workers: int | None = None,
                 scheduler=None, rtol: float = FORCE_RTOL, on_solve=None):
        self.settings = settings or MeshSettings()
        self.material = material or Material()
        self.solver = solver or SolverSettings()
        self.cache = as_cache(cache)
        self.workers, self.scheduler, self.rtol = workers, scheduler, rtol
        self.on_solve = on_solve
        self.solves = 0  # grasps solved by this simulator (cache misses)
        self.hits = 0
        self.solve_seconds = 0.0
        self.log: list[dict] = []  # one entry per call: what, value, result, cached, seconds
        self._memo: dict[str, GraspRecord] = {}  # this run's results (also without a disk cache)
        self._failed: dict[str, str] = {}  # this run's failed solves: key -> error (not re-run)

    def __repr__(self) -> str:
        return f"FemSimulator(E={self.material.E}, sealed_air={self.material.sealed_air}, cache={self.cache!r})"

    # -- tasks ------------------------------------------------------------------------------
    def task(self, cavity, gripper, group, kind: str, value: float, with_fields: bool = False) -> GraspTask:
        # GraspTask takes names or Gripper/LocationGroup objects and canonicalises them
        return GraspTask(cavity, gripper, group, ((kind, value),), self.settings, self.material,
                         self.solver, with_fields=with_fields)

    def grasp(self, cavity, gripper, group, kind: str, value: float, with_fields: bool = False) -> GraspRecord:
        """One cached grasp (``kind`` 'squeeze': total squeeze mm; 'force': jaw force N).
        Raises ``sim.fem.ConvergenceError`` (or the meshing error) when the solve fails."""
        task = self.task(cavity, gripper, group, kind, value, with_fields)
        job = task.jobs()[0]
        t0 = time.perf_counter()
        key = job.key()
        if key in self._failed:  # the prefetch already failed on it: the solve is deterministic
            raise ConvergenceError(f"{job.describe()}: {self._failed[key]}")
        rec = self._memo.get(key)
        if rec is not None and with_fields and rec.fields is None:
            rec = None
        if rec is None:
            rec = self.cache.get(job, need_fields=with_fields)
        solved = False
        if rec is None:
            with self.cache.claim(job):  # one solver per grasp across processes
                rec = self.cache.get(job, need_fields=with_fields)  # solved meanwhile by whoever held it?
                if rec is None:
                    rec, solved = self._solve(task, job), True
        if not solved:
            self.hits += 1
            self._memo.setdefault(key, rec)
        self.log.append({"grasp": job.describe(), "kind": kind, "value": float(value), "force_n": rec.force_n,
                         "depth_plus_mm": rec.depth_plus_mm, "depth_minus_mm": rec.depth_minus_mm,
                         "cached": rec.cached, "seconds": time.perf_counter() - t0})
        return rec

    def _solve(self, task: GraspTask, job) -> GraspRecord:
        out = run_task(task, self.rtol)
        rec = out.records[0]
        if rec is None:
            raise ConvergenceError(f"{job.describe()}: {out.error}")
        self.cache.put(job, rec)
        self._memo[job.key()] = rec
        self.solves += 1
        self.solve_seconds += out.seconds
        if self.on_solve is not None:
            self.on_solve(job.describe(), rec)
        return rec

    # -- the Simulator protocol -------------------------------------------------------------
    def force_at_squeeze(self, cavity, gripper, group, squeeze_mm: float) -> float:
        """Jaw force (N) when the two jaws of ``group`` close by ``squeeze_mm`` in total."""
        return self.grasp(cavity, gripper, group, "squeeze", squeeze_mm).force_n

    def depth_at_force(self, cavity, gripper, group, force_n: float) -> tuple[float, float]:
        """(depth₊, depth₋) in mm of the two jaws when each pushes with ``force_n``."""
        rec = self.grasp(cavity, gripper, group, "force", force_n)
        return rec.depth_plus_mm, rec.depth_minus_mm

    # -- batching ---------------------------------------------------------------------------
    def prefetch(self, requests, progress: Progress | None = None):
        """Solve ``requests`` = [(cavity, gripper, group, kind, value), ...] in parallel and cache
        them, so that later calls are cache hits. Returns the ``BatchResult``; a failure is
        remembered and raised by the later (sequential) call, without solving it again."""
        tasks, keys = [], []
        for cavity, gripper, group, kind, value in requests:
            t = self.task(cavity, gripper, group, kind, value)
            k = t.jobs()[0].key()
            if k not in keys and k not in self._memo and k not in self._failed:
                keys.append(k)
                tasks.append(t)
        res = run_batch(tasks, cache=self.cache, scheduler=self.scheduler, workers=self.workers,
                        progress=progress, rtol=self.rtol)
        for k, o in zip(keys, res.outcomes):
            if o.ok:
                self._memo.setdefault(k, o.records[0])
            else:
                self._failed[k] = o.error
        self.solves += res.solved_tasks
        self.solve_seconds += sum(o.seconds for o in res.outcomes)
        return res

    def stats(self) -> dict:
        return {"solves": self.solves, "cache_hits": self.hits, "solve_seconds": self.solve_seconds,
                "cache": self.cache.stats()}
