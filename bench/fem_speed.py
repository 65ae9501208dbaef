"""Wall and CPU time of one grasp (meshing + solve) per reference cube, in-process and through
the CLI (start-up included), of the stage-1 table cold and from the cache, and a
linear-solver comparison.

    python bench/fem_speed.py            # grasps, then the G20 stage-1 table (~5 min cold)
    python bench/fem_speed.py --no-table # grasps only
    python bench/fem_speed.py --no-cli   # grasps in-process only
    python bench/fem_speed.py --solvers  # also time cvxopt / cholespy / SciPy on one tangent

Targets: any converged grasp ≤ 5 s through the CLI, meshing and start-up included (issue 21;
issue 3 set it in-process); the stage-1 table of one gripper ≤ 10 min cold and ≤ 5 s from
the cache. The grasps are the stage-1 depth grasp (1.3 mm per jaw, G20) of every reference
cube at X:center, of M_pyramid at Y:center (its apex axis), and of M_cube at the off-centre
and edge grasps stage 1 also uses (X:off:+Y, X:edge:+Y: a quarter model, one symmetry plane fewer,
and the thin wall under the jaw). Through the CLI it is
`python -m labcore squeeze CUBE --gripper G20 --location GROUP --depth 1.3 --no-cache --json`,
timed from outside (wall, and the child's user + system CPU). The table is built in a fresh
temporary cache, with the worker processes `select` uses.

Timings are noisy when other jobs share the 2 cores: the CPU columns are the figures to
compare then (the engine runs on one core: CHOLMOD's BLAS calls stay single-threaded here).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from labcore.core.geometry import REFERENCE_CUBES  # noqa: E402
from sim.fem import LINEAR_SOLVERS, _available, factorize, nested_dissection  # noqa: E402
from sim.grasp import GraspModel  # noqa: E402
from sim.mesh import MeshSettings  # noqa: E402

DEPTH_MM = 1.3  # per jaw: the stage-1 depth grasp
#: (cube, group): every reference cube centred on X, the pyramid along its apex axis, and the
#: thin-walled cube off-centre and at the edge (stage 1's other kinds, the slowest grasps)
GRASPS = ([(name, "X:center") for name in REFERENCE_CUBES]
          + [("M_pyramid", "Y:center"), ("M_cube", "X:off:+Y"), ("M_cube", "X:edge:+Y")])


def grasp_times(settings: MeshSettings):
    print(f"\nin-process, G20, {DEPTH_MM} mm per jaw, MeshSettings: {settings.to_dict()}")
    print(f"{'cube':10s} {'group':9s} {'model':8s} {'tets':>6s} {'F (N)':>8s} {'Newton':>6s} {'factor':>6s}"
          f" {'mesh s':>6s} {'asm s':>6s} {'lin s':>6s} {'wall s':>7s} {'CPU s':>6s}")
    out = {}
    for name, group in GRASPS:
        t, c = time.perf_counter(), time.process_time()
        gm = GraspModel(REFERENCE_CUBES[name].cavity, "G20", group, settings)
        r = gm.squeeze(2 * DEPTH_MM)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        st = gm.problem.stats
        out[name, group] = r
        print(f"{name:10s} {group:9s} {r.model:8s} {r.elements:6d} {r.force_n:8.4f} {r.newton_iterations:6d}"
              f" {st.factorizations:6d} {gm.mesh_s:6.2f} {st.assembly_s:6.2f} {st.linear_s:6.2f} {wall:7.2f} {cpu:6.2f}")
    return out


def cli_times(in_process: dict | None):
    """Each grasp through the CLI in a fresh process, no cache: start-up, meshing, solve."""
    print(f"\nthrough the CLI (fresh process, --no-cache), G20, {DEPTH_MM} mm per jaw"
          + ("; ΔF: relative to the in-process solve, Δdepth: mm" if in_process else ""))
    print(f"{'cube':10s} {'group':9s} {'F (N)':>8s} {'depth+':>7s} {'depth-':>7s} {'solve s':>7s}"
          f" {'wall s':>7s} {'CPU s':>6s}" + (f" {'ΔF':>8s} {'Δdepth':>8s}" if in_process else ""))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    for name, group in GRASPS:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "labcore", "squeeze", name, "--gripper", "G20", "--location", group,
                               "--depth", str(DEPTH_MM), "--no-cache", "--json"],
                              capture_output=True, text=True, cwd=ROOT, env=env)
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if proc.returncode != 0:
            print(f"{name:10s} {group:9s} failed (exit {proc.returncode}): {proc.stderr.strip()[-300:]}")
            continue
        o = json.loads(proc.stdout)
        line = (f"{name:10s} {group:9s} {o['force_n']:8.4f} {o['depth_plus_mm']:7.4f} {o['depth_minus_mm']:7.4f}"
                f" {o['solve_seconds']:7.2f} {wall:7.2f} {cpu:6.2f}")
        r = (in_process or {}).get((name, group))
        if r is not None:
            line += (f" {o['force_n'] / r.force_n - 1:8.1e}"
                     f" {max(abs(o['depth_plus_mm'] - r.depth_plus_mm), abs(o['depth_minus_mm'] - r.depth_minus_mm)):8.1e}")
        print(line)


def force_control_times(settings: MeshSettings):
    print("\nforce-controlled at 7.5 N, G20 X:center (meshing included)")
    for name in ("M_full", "M_sphere"):
        t = time.perf_counter()
        gm = GraspModel(REFERENCE_CUBES[name].cavity, "G20", "X:center", settings)
        r = gm.squeeze_to_force(7.5)
        print(f"{name:10s} F={r.force_n:.4f} N  depth± = {r.depth_plus_mm:.4f} / {r.depth_minus_mm:.4f} mm"
              f"  Newton {r.newton_iterations}, factorisations {gm.problem.stats.factorizations},"
              f" {time.perf_counter() - t:.2f} s")


def table_times(gripper: str = "G20"):
    import tempfile

    from labcore.commands.console import progress_reporter
    from sim.baseline import build_baseline_table
    from sim.cache import GraspCache

    print(f"\nstage-1 baseline table, {gripper}, default mesh, fresh cache, {os.cpu_count()} worker processes")
    with tempfile.TemporaryDirectory() as d:
        cache = GraspCache(d)
        t = time.perf_counter()
        with progress_reporter(f"stage 1 {gripper}") as progress:
            cold = build_baseline_table(gripper, cache=cache, progress=progress)
        t_cold = time.perf_counter() - t
        t = time.perf_counter()
        warm = build_baseline_table(gripper, cache=cache)
        t_warm = time.perf_counter() - t
    s = cold.summary()
    slow = sorted(cold.solves, key=lambda x: -x["seconds"])[:3]
    print(f"  cold: {t_cold:.1f} s for {s['unique_solves']} unique grasps ({len(cold.table)} rows), "
          f"{s['extrapolated_solves']} with h_B extrapolated")
    print("  slowest: " + "; ".join(f"{x['cavity']} {x['group']} {x['seconds']:.0f} s" for x in slow))
    print(f"  from the cache: {t_warm:.2f} s ({warm.summary()['from_cache']} cached)")


def solver_times():
    print("\none tangent factorisation + solve (M_sphere, default mesh, octant)")
    gm = GraspModel(REFERENCE_CUBES["M_sphere"].cavity, "G20", "X:center")
    p = gm.problem
    p._residual()
    K, _ = p._tangent()
    K11, _ = p._partition(K)
    import numpy as np

    b = np.ones(K11.shape[0])
    t = time.perf_counter()
    nd = nested_dissection(p.mesh.cells, len(p.mesh.points), p.dof1)
    print(f"  METIS ordering of the node graph: {time.perf_counter() - t:.2f} s")
    for kind in LINEAR_SOLVERS:
        if not _available(kind):
            print(f"  {kind:9s} not installed")
            continue
        for label, perm in (("amd", None), ("metis", nd)):
            if label == "metis" and (kind != "cvxopt" or nd is None):
                continue
            t = time.perf_counter()
            x = factorize(K11, kind, {}, perm).solve(b)
            dt = time.perf_counter() - t
            print(f"  {kind:9s} {label:6s} n={K11.shape[0]:6d}  {dt:6.2f} s  residual {np.linalg.norm(K11 @ x - b):.1e}")


if __name__ == "__main__":
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    s = MeshSettings()
    results = grasp_times(s)
    if "--no-cli" not in sys.argv:
        cli_times(results)
    force_control_times(s)
    if "--no-table" not in sys.argv:
        table_times("G20")
    if "--solvers" in sys.argv:
        solver_times()
