"""Wall time of one grasp (meshing + solve) per reference cube, of the stage-1 table cold and
from the cache, and a linear-solver comparison.

    python bench/fem_speed.py            # grasps, then the G20 stage-1 table (~5 min cold)
    python bench/fem_speed.py --no-table # grasps only
    python bench/fem_speed.py --solvers  # also time cvxopt / cholespy / SciPy on one tangent

Targets (issue 3): a grasp of any reference cube ≤ 5 s including meshing; the stage-1 table
of one gripper ≤ 10 min cold and ≤ 5 s from the cache. The table is built in a fresh
temporary cache, with the worker processes `select` uses.

Timings are noisy when other jobs share the 2 cores: run it on a quiet machine.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from labcore.geometry import REFERENCE_CUBES  # noqa: E402
from sim.fem import LINEAR_SOLVERS, _available, factorize, nested_dissection  # noqa: E402
from sim.grasp import GraspModel  # noqa: E402
from sim.mesh import MeshSettings  # noqa: E402


def grasp_times(settings: MeshSettings):
    print(f"\nG20 X:center, 1.3 mm per jaw, MeshSettings: {settings.to_dict()}")
    print(f"{'cube':10s} {'model':8s} {'tets':>7s} {'nodes':>7s} {'F (N)':>8s} {'Newton':>6s} {'factor':>6s}"
          f" {'mesh s':>7s} {'asm s':>6s} {'lin s':>6s} {'total s':>8s}")
    for name, ref in REFERENCE_CUBES.items():
        t = time.perf_counter()
        gm = GraspModel(ref.cavity, "G20", "X:center", settings)
        r = gm.squeeze(2.6)
        total = time.perf_counter() - t
        st = gm.problem.stats
        print(f"{name:10s} {r.model:8s} {r.elements:7d} {r.nodes:7d} {r.force_n:8.4f} {r.newton_iterations:6d}"
              f" {st.factorizations:6d} {gm.mesh_s:7.2f} {st.assembly_s:6.2f} {st.linear_s:6.2f} {total:8.2f}")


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
    grasp_times(s)
    force_control_times(s)
    if "--no-table" not in sys.argv:
        table_times("G20")
    if "--solvers" in sys.argv:
        solver_times()
