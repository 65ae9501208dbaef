"""Batch runner: many grasps over local processes or a Dask cluster, cached as they arrive.

A ``GraspTask`` is one meshed grasp (cavity, gripper, location group, mesh settings,
material) with one or more loads applied in order on the same mesh — e.g. the stage-1
protocol ``(('squeeze', 2·h_flat), ('force', F_MAX))``: mesh once, solve twice, each solve
restarting from the last. Every load is one cache entry (``sim.cache.GraspJob``).

``run_batch(tasks)``:
- looks every load up in the cache; fully cached tasks are not run at all, partly cached
  ones run only their missing loads;
- fans the rest out over a ``ProcessPoolExecutor`` (``workers`` processes, default
  ``os.cpu_count()``; BLAS limited to ``cpu_count // workers`` threads per process) or, when
  ``scheduler`` is given (an address such as ``tcp://10.0.0.5:8786`` or a
  ``distributed.Client``), over a Dask distributed cluster;
- stores each result in the cache **in this process** as soon as its task completes, so an
  interrupted batch resumes where it stopped (only finished tasks are kept);
- reports progress through ``progress(done, total, label)``, a callback (the CLI draws a
  progress bar with it); the engine itself never prints.

A task that fails (``ConvergenceError``, meshing error) does not stop the batch: its
outcome carries the error message and nothing is cached for the failed load.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

from .cache import Claim, GraspCache, GraspJob, GraspRecord, as_cache
from .fem import ConvergenceError
from .grasp import FORCE_RTOL, MAX_TOTAL_SQUEEZE_MM, ForceNotReached, GraspModel

log = logging.getLogger(__name__)

_BLAS_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class GraspTask:
    """One grasp meshed once, with ``loads`` = ((kind, value), ...) applied in order."""

    cavity: object
    gripper: str
    group: str
    loads: tuple = (("squeeze", 2.6),)
    settings: object = None
    material: object = None
    solver: object = None
    with_fields: bool = False  # keep (and cache) the full fields of every load
    label: str = ""
    #: force loads only: never squeeze beyond this (mm, total); if the force is not reached
    #: there, the depths at the target force are extrapolated along the secant (flagged)
    max_squeeze_mm: float | None = None

    def __post_init__(self):
        loads = tuple((str(k), float(v)) for k, v in self.loads)
        if not loads:
            raise ValueError("a grasp task needs at least one load")
        object.__setattr__(self, "loads", loads)
        j = self.jobs()[0]  # validates and canonicalises names, fills default settings
        for name in ("gripper", "group", "settings", "material", "solver"):
            object.__setattr__(self, name, getattr(j, name))

    def jobs(self) -> list[GraspJob]:
        return [GraspJob(self.cavity, self.gripper, self.group, k, v, self.settings, self.material, self.solver,
                         max_squeeze_mm=self.max_squeeze_mm if k == "force" else None)
                for k, v in self.loads]

    def describe(self) -> str:
        return self.label or f"{self.cavity} {self.group}"


@dataclass
class TaskOutcome:
    """Records (one per load, None where the load failed) and the first error, if any."""

    task: GraspTask
    records: list
    error: str | None = None
    cached: bool = False  # every load came from the cache
    seconds: float = 0.0  # wall time of the run (0 when fully cached)

    @property
    def ok(self) -> bool:
        return self.error is None and all(r is not None for r in self.records)


@dataclass
class BatchResult:
    outcomes: list[TaskOutcome]
    seconds: float
    solved_tasks: int  # tasks that ran (not fully cached)
    cached_tasks: int
    backend: str
    cache: dict = field(default_factory=dict)

    @property
    def errors(self) -> list[tuple[GraspTask, str]]:
        return [(o.task, o.error) for o in self.outcomes if not o.ok]

    def raise_errors(self) -> None:
        errs = self.errors
        if errs:
            lines = "\n".join(f"  {t.describe()}: {e}" for t, e in errs[:10])
            more = f"\n  … and {len(errs) - 10} more" if len(errs) > 10 else ""
            raise RuntimeError(f"{len(errs)} of {len(self.outcomes)} grasp(s) failed:\n{lines}{more}")


# -- one task, in whatever process runs it ----------------------------------------------------
def run_task(task: GraspTask, rtol: float = FORCE_RTOL) -> TaskOutcome:
    """Mesh once and apply the loads in order (a fresh mesh after a failed load).
    Picklable: this is what worker processes and Dask workers run."""
    t0 = time.perf_counter()
    model, records, error = None, [], None
    for kind, value in task.loads:
        try:
            if model is None:
                model = GraspModel(task.cavity, task.gripper, task.group, task.settings, task.material, task.solver)
            if kind == "squeeze":
                rec = GraspRecord.from_result(model.squeeze(value), time.perf_counter() - t0,
                                              with_fields=task.with_fields)
            else:
                try:
                    res = model.squeeze_to_force(value, rtol, max_squeeze_mm=task.max_squeeze_mm)
                    rec = GraspRecord.from_result(res, time.perf_counter() - t0, with_fields=task.with_fields)
                except ForceNotReached as far:
                    rec = _extrapolated(model, far, time.perf_counter() - t0, task.with_fields)
            records.append(rec)
        except Exception as exc:  # ConvergenceError, MeshingError, ValueError …: reported, not raised
            records.append(None)
            error = error or f"{kind}={value:g}: {type(exc).__name__}: {exc}"
            model = None
    return TaskOutcome(task, records, error, cached=False, seconds=time.perf_counter() - t0)


def _extrapolated(model, far: ForceNotReached, seconds: float, with_fields: bool) -> GraspRecord:
    """A record at the target force from the state at the squeeze limit, depths scaled along
    the secant (the split between the jaws kept); flagged ``extrapolated``."""
    s_ext = far.extrapolated_squeeze()
    if not (math.isfinite(s_ext) and s_ext < MAX_TOTAL_SQUEEZE_MM):
        raise ConvergenceError(f"{far}; the force does not grow toward the target: no extrapolation")
    res = model.result()
    rec = GraspRecord.from_result(res, seconds, with_fields=with_fields)
    k = s_ext / rec.squeeze_mm
    f_cap = rec.force_n
    rec.depth_plus_mm *= k
    rec.depth_minus_mm *= k
    rec.squeeze_mm = s_ext
    rec.force_n = far.force_n
    rec.extrapolated = True
    where = (f"the {far.limit_mm:g} mm squeeze limit" if far.unstable_mm is None else
             f"the stable range ({far.limit_mm:.4g} mm; unstable at {far.unstable_mm:.4g} mm)")
    rec.note = (f"{far.force_n:g} N lies beyond {where} ({f_cap:.4g} N there): depths extrapolated along "
                f"the secant to {s_ext:.4g} mm, a lower bound if the wall softens; fields are those at the limit")
    return rec


# -- the batch ------------------------------------------------------------------------------
@contextmanager
def _blas_threads(n: int | None):
    """Set the BLAS/OpenMP thread count inherited by processes spawned inside the block."""
    if n is None:
        yield
        return
    old = {k: os.environ.get(k) for k in _BLAS_VARS}
    try:
        for k in _BLAS_VARS:
            os.environ[k] = str(n)
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


#: Progress callback: ``progress(done, total, label)`` after every finished (or cached) grasp.
Progress = Callable[[int, int, str], None]


class _Counter:
    """Counts finished grasps and passes each to the caller's ``progress`` callback (if any)."""

    def __init__(self, progress: Progress | None, total: int):
        if progress is not None and not callable(progress):
            raise TypeError(f"progress must be a callable(done, total, label) or None, got {progress!r}")
        self.total, self.done, self.callback = total, 0, progress

    def advance(self, label: str) -> None:
        self.done += 1
        if self.callback is not None:
            self.callback(self.done, self.total, label)

    def cached(self, n: int) -> None:
        self.done = n
        if self.callback is not None:
            self.callback(n, self.total, f"{n} cached")


def _lookup(task: GraspTask, cache: GraspCache) -> list:
    return [cache.get(j, need_fields=task.with_fields) for j in task.jobs()]


def _claim(task: GraspTask, cache: GraspCache, wait: bool) -> list[Claim] | None:
    """Claims on every key ``task`` would solve (sorted, so two processes claim in the same
    order), or None (nothing held) when ``wait`` is False and another process holds one."""
    claims = []
    for job in sorted({j.key(): j for j in task.jobs()}.items()):
        c = cache.acquire(job[1], wait=wait)
        if c is None:
            for held in claims:
                held.release()
            return None
        claims.append(c)
    return claims


def _cost(task: GraspTask) -> float:
    """Rough relative cost, to start the slow grasps first (better load balance)."""
    fam = getattr(task.cavity, "family", "none")
    base = {"none": 1.0, "sphere": 1.5, "ellipsoid": 1.5, "cube": 4.0, "cuboid": 4.0, "pyramid": 3.0}.get(fam, 2.0)
    return base * (1.0 if ":center" in task.group else 2.0) * len(task.loads)


def run_batch(tasks, cache=True, scheduler=None, workers: int | None = None, progress: Progress | None = None,
              rtol: float = FORCE_RTOL) -> BatchResult:
    """Run ``tasks`` (GraspTask), cached; outcomes in the order of ``tasks``.

    ``cache``: a ``GraspCache``, True (default folder), False (no cache) or a folder.
    ``scheduler``: None (local processes), a Dask scheduler address, or a ``distributed.Client``.
    ``workers``: local processes (default ``os.cpu_count()``; 1 runs in this process).
    ``progress(done, total, label)``: called as grasps finish (see ``Progress``).

    Every grasp to solve is claimed first (``GraspCache.acquire``). A task with a grasp that
    another process is solving waits until the rest are done, then for that claim, and is
    looked up again: normally a hit; if the other process failed or died, it is solved here.
    """
    t0 = time.perf_counter()
    tasks = list(tasks)
    cache = as_cache(cache)
    outcomes, pending = _split_cached(tasks, cache)
    counter = _Counter(progress, len(tasks))
    if len(tasks) > len(pending):
        counter.cached(len(tasks) - len(pending))
    claims: dict[int, list[Claim]] = {}

    def finish(i: int, sub: GraspTask, known: list, out: TaskOutcome) -> None:
        """Store the new records in the cache (in this process), release their claims and
        merge them with the known ones."""
        it = iter(zip(sub.jobs(), out.records))
        merged = []
        for r in known:
            if r is not None:
                merged.append(r)
                continue
            job, rec = next(it)
            if rec is not None:
                cache.put(job, rec)
            merged.append(rec)
        for c in claims.pop(i, ()):  # stored: a process waiting for these grasps finds them now
            c.release()
        outcomes[i] = TaskOutcome(tasks[i], merged, out.error, cached=False, seconds=out.seconds)
        counter.advance(tasks[i].describe() + (" — FAILED" if out.error else ""))

    ready, busy = [], []
    for p in sorted(pending, key=lambda p: -_cost(p[1])):
        held = _claim(p[1], cache, wait=False)
        if held is None:
            busy.append(p)
        else:
            claims[p[0]] = held
            ready.append(p)
    try:
        backend = _dispatch(ready, scheduler, workers, finish, rtol) if ready else "cache"
        for i, sub, known in busy:  # solved by another process meanwhile, unless it failed
            backend = _after_the_other_process(i, sub, known, tasks, cache, claims, outcomes, counter,
                                               finish, rtol, backend)
    finally:
        for held in claims.values():
            for c in held:
                c.release()
    solved = sum(1 for o in outcomes if not o.cached)
    return BatchResult(outcomes, time.perf_counter() - t0, solved, len(tasks) - solved, backend, cache.stats())


def _after_the_other_process(i, sub, known, tasks, cache, claims, outcomes, counter, finish, rtol, backend) -> str:
    """Wait for the claims on task ``i``'s grasps, look them up again, and solve (here, at
    once, while holding the claims) whatever the other process did not store."""
    claims[i] = _claim(sub, cache, wait=True)
    recs = [r if r is not None else cache.get(j, need_fields=tasks[i].with_fields)
            for r, j in zip(known, tasks[i].jobs())]
    if all(r is not None for r in recs):
        for c in claims.pop(i):
            c.release()
        outcomes[i] = TaskOutcome(tasks[i], recs, cached=True)
        counter.advance(tasks[i].describe() + " (solved by another process)")
        return backend
    sub = _missing(tasks[i], recs)
    finish(i, sub, recs, run_task(sub, rtol))
    return "serial" if backend == "cache" else backend


def _missing(task: GraspTask, recs: list) -> GraspTask:
    """``task`` reduced to the loads without a record."""
    return replace(task, loads=tuple(load for load, r in zip(task.loads, recs) if r is None))


def _split_cached(tasks: list[GraspTask], cache: GraspCache):
    """Outcomes of the fully cached tasks (None elsewhere), and the rest as (index, the task
    with only its missing loads, the records known so far)."""
    outcomes: list[TaskOutcome | None] = [None] * len(tasks)
    pending: list[tuple[int, GraspTask, list]] = []
    for i, t in enumerate(tasks):
        recs = _lookup(t, cache)
        if all(r is not None for r in recs):
            outcomes[i] = TaskOutcome(t, recs, cached=True)
        else:
            pending.append((i, _missing(t, recs), recs))
    return outcomes, pending


def _dispatch(order, scheduler, workers: int | None, finish, rtol: float) -> str:
    """Run the pending tasks on Dask, in local processes or in this process; the backend's name."""
    if scheduler is not None:
        return _run_dask(order, scheduler, finish, rtol)
    n = max(1, min(workers or os.cpu_count() or 1, len(order)))
    if n == 1:
        for i, sub, known in order:
            finish(i, sub, known, run_task(sub, rtol))
        return "serial"
    _run_local(order, n, finish, rtol)
    return f"processes({n})"


def _run_local(order, n: int, finish, rtol) -> None:
    threads = max(1, (os.cpu_count() or 1) // n)
    ctx = mp.get_context("spawn")  # gmsh keeps global state: no fork of a process that used it
    with _blas_threads(threads):
        ex = ProcessPoolExecutor(max_workers=n, mp_context=ctx)
        try:
            futures = {ex.submit(run_task, sub, rtol): (i, sub, known) for i, sub, known in order}
            remaining = set(futures)
            while remaining:
                done, remaining = wait(remaining, return_when=FIRST_COMPLETED)
                for f in done:
                    i, sub, known = futures[f]
                    try:
                        out = f.result()
                    except Exception as exc:  # a worker died (e.g. out of memory)
                        msg = f"{type(exc).__name__}: {exc}"
                        if type(exc).__name__ == "BrokenProcessPool":
                            msg += (" (out of memory? or, from a script, the batch was started without an "
                                    "`if __name__ == '__main__':` guard: workers are spawned processes)")
                        out = TaskOutcome(sub, [None] * len(sub.loads), msg)
                    finish(i, sub, known, out)
        except BaseException:  # an error, Ctrl-C or SIGTERM (labcore.commands.cli): no worker may outlive the batch
            _stop_workers(ex)
            raise
        ex.shutdown(wait=True)


def _stop_workers(ex: ProcessPoolExecutor, grace_s: float = 5.0) -> None:
    """Cancel what has not started and end the worker processes now. ``shutdown(wait=False)``
    alone lets a running FEM solve go on (minutes) after its caller has gone; Python 3.14's
    ``terminate_workers`` does this, 3.11's executor has only its private ``_processes`` map."""
    processes = list((getattr(ex, "_processes", None) or {}).values())
    manager = getattr(ex, "_executor_manager_thread", None)  # shutdown() sets it to None
    ex.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + grace_s
    for p in processes:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)
    _forget_manager_thread(manager)


def _forget_manager_thread(thread, timeout_s: float = 5.0) -> None:
    """Let the executor's manager thread see its dead workers and end, then drop it from the
    module's exit hook. Python 3.11's hook (``concurrent.futures.process._python_exit``) writes
    to that thread's wake-up pipe at interpreter exit; once the thread has closed the pipe the
    write fails, and the user reads an "Exception ignored … Bad file descriptor" traceback after
    "interrupted" (fixed in 3.12 by a lock in ``_ThreadWakeup``; private names, as above).
    ``thread`` is taken before ``shutdown``, which drops the executor's reference to it."""
    import concurrent.futures.process as cfp

    if thread is None:
        return
    thread.join(timeout_s)
    if not thread.is_alive():
        getattr(cfp, "_threads_wakeups", {}).pop(thread, None)


def _run_dask(order, scheduler, finish, rtol) -> str:
    # imported here, not at the top: distributed takes ~1 s to import and only --scheduler needs it
    from distributed import Client, as_completed

    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        futures = {}
        for i, sub, known in order:
            f = client.submit(run_task, sub, rtol, pure=False)
            futures[f] = (i, sub, known)
        try:
            for f in as_completed(list(futures)):
                i, sub, known = futures[f]
                try:
                    out = f.result()
                except Exception as exc:  # the worker raised or died
                    out = TaskOutcome(sub, [None] * len(sub.loads), f"{type(exc).__name__}: {exc}")
                finish(i, sub, known, out)
        except BaseException:
            client.cancel(list(futures))
            raise
        return f"dask({client.scheduler.address})"
    finally:
        if own:
            client.close()
