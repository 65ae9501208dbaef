"""Where the time of one cold grasp through the CLI goes: wall and CPU per phase.

    python bench/fem_phases.py                      # M_cube X:center, M_pyramid X:center and Y:center
    python bench/fem_phases.py M_sphere:X:center    # CUBE:GROUP ...

Each grasp runs `python -m labcore squeeze CUBE --gripper G20 --location GROUP --depth 1.3
--no-cache --json` in a fresh process, with timers wrapped around the engine's phases (the
numbers are the same code's, only timed). Wall columns add up along the main thread; the
solver's imports run in a background thread while gmsh meshes (`sim.fem.preload_solver_modules`),
so "preload" is that thread's own span and overlaps "meshing"; likewise the METIS ordering runs
beside felupe's first residual and tangent (`sim.fem.Problem._start_ordering`). CPU counts all
threads.
Timings are noisy when other jobs share the 2 cores: compare CPU then.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# runs in the child: wrap the phases, run the CLI, print the table as JSON on stderr's last line
CHILD = r"""
import json, sys, threading, time
T0, C0 = time.perf_counter(), time.process_time()
acc = {}
def wrap(obj, name, label):
    f = getattr(obj, name)
    def g(*a, **k):
        t, c = time.perf_counter(), time.process_time()
        try:
            return f(*a, **k)
        finally:
            if threading.current_thread() is threading.main_thread():
                d = acc.setdefault(label, [0.0, 0.0, 0])
                d[0] += time.perf_counter() - t; d[1] += time.process_time() - c; d[2] += 1
    setattr(obj, name, g)
import labcore.commands.cli as cli
import labcore.commands.squeeze  # noqa: F401  (the command's imports)
import sim.cache, sim.fem, sim.grasp, sim.linsolve
acc["start-up and the command's imports"] = [time.perf_counter() - T0, time.process_time() - C0, 1]
span = {}
pre = sim.fem._import_quietly
def timed_preload(names):
    t = time.perf_counter(); pre(names); span["preload"] = (t - T0, time.perf_counter() - T0)
sim.fem._import_quietly = timed_preload
wrap(sim.grasp, "build_mesh", "meshing (gmsh, quadratic nodes)")
wrap(sim.fem.Problem, "__init__", "felupe body and boundary conditions")
wrap(sim.fem.Problem, "_residual", "residuals")
wrap(sim.fem.Problem, "_tangent", "tangents (felupe)")
wrap(sim.fem.Problem, "_split_fast", "free blocks of the tangent")
nd = sim.fem.nested_dissection
def timed_nd(*a, **k):  # in the engine's background thread (sim.fem.Problem._start_ordering)
    t = time.perf_counter()
    try:
        return nd(*a, **k)
    finally:
        span["METIS"] = (t - T0, time.perf_counter() - T0)
sim.fem.nested_dissection = timed_nd
wrap(sim.fem.Problem, "_linear_step", "triangular solves")
wrap(sim.grasp.GraspModel, "result", "result (mirroring, stresses, checks)")
import cvxopt.cholmod as ch
wrap(ch, "symbolic", "CHOLMOD symbolic"); wrap(ch, "numeric", "CHOLMOD numeric")
wrap(sim.linsolve._Factor, "_init_cvxopt", "_factor total")
rc = cli.main(sys.argv[1:])
sys.stdout.flush()
total = (time.perf_counter() - T0, time.process_time() - C0)
acc["CHOLMOD matrix set-up"] = [acc["_factor total"][0] - acc["CHOLMOD symbolic"][0] - acc["CHOLMOD numeric"][0],
                                acc["_factor total"][1] - acc["CHOLMOD symbolic"][1] - acc["CHOLMOD numeric"][1],
                                acc["_factor total"][2]]
del acc["_factor total"]
print("PHASES " + json.dumps({"acc": acc, "total": total, "span": span, "rc": rc}), file=sys.stderr)
"""


def phases(cube: str, group: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    t0 = __import__("time").perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, "squeeze", cube, "--gripper", "G20", "--location", group,
                           "--depth", "1.3", "--no-cache", "--json"], capture_output=True, text=True, cwd=ROOT, env=env)
    wall = __import__("time").perf_counter() - t0
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("PHASES ")]
    if proc.returncode != 0 or not line:
        raise RuntimeError(f"{cube} {group}: exit {proc.returncode}: {proc.stderr[-400:]}")
    out = json.loads(line[-1][7:])
    out["process_wall"] = wall
    out["force_n"] = json.loads(proc.stdout)["force_n"]
    return out


def show(cube: str, group: str, p: dict) -> None:
    print(f"\n{cube} {group}: F = {p['force_n']:.6f} N; process wall {p['process_wall']:.2f} s "
          f"(load {os.getloadavg()[0]:.2f})")
    print(f"  {'phase':42s} {'wall s':>7s} {'CPU s':>7s} {'calls':>5s}")
    for k, (w, c, n) in p["acc"].items():
        print(f"  {k:42s} {w:7.3f} {c:7.3f} {n:5d}")
    for key, label in (("preload", "preload thread (overlaps meshing)"),
                       ("METIS", "METIS thread (overlaps the first tangent)")):
        if key in p["span"]:
            a, b = p["span"][key]
            print(f"  {label:42s} {b - a:7.3f} {'':7s}       from {a:.2f} s to {b:.2f} s")
    w, c = p["total"]
    print(f"  {'total in the process':42s} {w:7.3f} {c:7.3f}")


if __name__ == "__main__":
    todo = [a.split(":", 1) for a in sys.argv[1:]] or [("M_cube", "X:center"), ("M_pyramid", "X:center"),
                                                       ("M_pyramid", "Y:center")]
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    for cube, group in todo:
        show(cube, group, phases(cube, group))
