"""Time stage 2 (all families, BIC selection) on the six-location minimal set and on all 54.

The six-location case uses the measured M_* data of method.md §9. For 54 locations the
depths are synthetic: the influence model of the true reference cavity (ψ = 3) at every
location, so the fit has a known answer. Prints median wall times over repeated runs, and the
load average, since the figures are wall times and the machine is often shared.

    python bench/estimate.py                 # the batched solver (the default)
    python bench/estimate.py --solver scipy  # least_squares per start, for comparison
    python bench/estimate.py --samples 200   # then the CLI on 200 samples, each model (issue 21)

``--samples N`` then times the whole command, ``python -m labcore estimate TABLE``, on a table
of N simulated G25 samples (the three centred pairs, 10 repetitions per jaw: readings of the
G25 surrogate under the shipped measurement model, with noise; families and sizes drawn) and
on its first ``SMALL`` samples, for each stage-2 model: the influence model (``--model auto``,
which falls back to it: G25 has no calibration of its own) and the physics model (``--model
physics --calibration`` the shipped one). The cost per sample beyond start-up is
(T(N) − T(SMALL)) / (N − SMALL), in wall time and in the children's CPU time (user + system),
which other processes on a shared machine do not inflate. Goal (issue 21): ≤ 20 ms per sample.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from labcore.core.data import depths_by_location, load_measurements, load_samples, median_depths
from labcore.core.data import COLUMNS
from labcore.stages.estimation import (EstimationSettings, Observation, analytic_baseline, estimate, footprint_points,
                                       influence)
from labcore.core.geometry import REFERENCE_CUBES, CubeCavity, Cuboid, NoCavity, Pyramid, Sphere
from labcore.core.locations import GRIPPERS, LOCATIONS
from labcore.models.physics_session import builtin_calibration
from labcore.stages.physics_estimation import estimate_physics
from labcore.stages.surrogate import builtin_table

G20 = GRIPPERS["G20"]


def timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def synthetic_54(cavity, settings):
    h = G20.h_flat()
    base = [Observation(loc, h, h) for loc in LOCATIONS]
    rho = influence(cavity, 3.0, footprint_points(base, G20, settings.footprint), settings.lambda_b)
    return [Observation(loc, h * r, h) for loc, r in zip(LOCATIONS, rho)]


def main(repeats: int = 3, solver: str = "batched") -> None:
    settings = EstimationSettings(solver=solver)
    med, samples = median_depths(load_measurements()), load_samples()
    print(f"stage 2, all five families (pyramid: six orientations), footprint {settings.footprint}x{settings.footprint}, "
          f"solver {solver}, median of {repeats} runs; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"{'sample':10s} {'6 locations (s)':>16s} {'54 locations (s)':>17s}  families chosen (6 / 54)")
    six, all54 = [], []
    for name, ref in REFERENCE_CUBES.items():
        depths = depths_by_location(med, name, "G20")
        obs6 = [Observation(loc, d, b) for loc, d, b in
                ((loc, depths[loc], analytic_baseline([loc], G20)[loc]) for loc in sorted(depths))]
        t6, r6 = timed(lambda: estimate(obs6, G20, settings, samples[name].mass_g), repeats)
        obs54 = synthetic_54(ref.cavity, settings)
        t54, r54 = timed(lambda: estimate(obs54, G20, settings), repeats)
        six.append(t6)
        all54.append(t54)
        print(f"{name:10s} {t6:16.3f} {t54:17.3f}  {r6.best.family} / {r54.best.family}")
    print(f"median over samples: 6 locations {statistics.median(six):.3f} s, 54 locations {statistics.median(all54):.3f} s "
          "(paper: ~2 s and 25-34 s; our target 0.020 s and 0.300 s)")
    physics_times(med, repeats)


def physics_times(med, repeats):
    """The physics model (labcore.stages.physics_estimation) on the six centred jaws: all families
    through the built-in G20 surrogate and calibration (the evaluators warmed once). Wall
    and CPU time per sample: on a shared machine the wall time also counts other processes'
    turns, the CPU time only this one's work."""
    try:
        table, model = builtin_table("G20"), builtin_calibration().model_for("G20")
    except FileNotFoundError as exc:
        print(f"physics model: skipped ({exc})")
        return
    walls, cpus = [], []
    print(f"physics model (surrogate {table.source}, E = {model.e_mpa:.3f} MPa, δ₀ = {model.offset_mm:.3f} mm), "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}:")
    for name in REFERENCE_CUBES:
        depths = depths_by_location(med, name, "G20")
        obs = [Observation(loc, d, G20.h_flat()) for loc, d in sorted(depths.items())]
        estimate_physics(obs, G20, table, model)
        wall, cpu = [], []
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            res = estimate_physics(obs, G20, table, model)
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        walls.append(statistics.median(wall))
        cpus.append(statistics.median(cpu))
        print(f"  {name:10s} wall {1000 * walls[-1]:7.1f} ms, CPU {1000 * cpus[-1]:7.1f} ms  {res.best.family}")
    print(f"  median per sample: wall {1000 * statistics.median(walls):.1f} ms, CPU {1000 * statistics.median(cpus):.1f} ms "
          f"(goal ≤ 50 ms); load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


#: the small table whose command time stands for start-up (reading, model choice, imports)
SMALL = 5
SCALE_GRIPPER = "G25"
#: the two commands timed at scale: (label, extra arguments)
SCALE_MODELS = (
    ("influence (auto falls back to it)", ["--model", "auto"]),
    ("physics (shipped calibration)", ["--model", "physics", "--calibration", "labcore/data/calibration_G20.json"]),
)


def draw_cavity(rng):
    """A cavity of a random family, sized within the surrogate tables' support (half-lengths 4-18 mm)."""
    family = rng.choice(("none", "sphere", "cube", "cuboid", "pyramid"))
    u = lambda: float(rng.uniform(4.0, 18.0))  # noqa: E731
    if family == "none":
        return NoCavity()
    if family == "sphere":
        return Sphere(u())
    if family == "cube":
        a = u()
        return CubeCavity(a, a)
    if family == "cuboid":
        return Cuboid(u(), u(), u())
    b, t_base = u(), float(rng.uniform(-20.0, 10.0))
    t_apex = float(rng.uniform(t_base + 8.0, 22.0))
    axis, sign = int(rng.integers(3)), int(rng.choice((-1, 1)))
    return Pyramid(c=sign * t_base, b1=b, b2=b, h=t_apex - t_base, axis=axis, sign=sign)


def scale_table(n: int, seed: int = 0, repetitions: int = 10) -> pd.DataFrame:
    """``n`` simulated samples of ``SCALE_GRIPPER`` at the three centred pairs: the surrogate's
    depths under the shipped model, 3 % noise per sample and per reading."""
    table, model = builtin_table(SCALE_GRIPPER), builtin_calibration().model_for("G20")
    f_max = GRIPPERS[SCALE_GRIPPER].f_max_n
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        cavity, common = draw_cavity(rng), 0.03 * rng.standard_normal()
        for a in "XYZ":
            dp, dm, _ = table.depths(cavity, f"{a}:center", f_max, model.e_mpa)
            for sign, d in (("+", dp), ("-", dm)):
                mean = float(model.measured_depth(d, f_max)) * (1 + common)
                for r in range(repetitions):
                    rows.append((f"S{i:04d}", SCALE_GRIPPER, f"{sign}{a}:center", r + 1,
                                 round(mean * (1 + 0.03 * rng.standard_normal()), 4), ""))
    return pd.DataFrame(rows, columns=COLUMNS)


def run_command(args: list[str]) -> tuple[float, float]:
    """(wall s, CPU s of the child: user + system) of ``python -m labcore ARGS``."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "labcore", *args], capture_output=True, text=True)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if out.returncode != 0:
        raise SystemExit(f"python -m labcore {' '.join(args)} failed ({out.returncode}):\n{out.stderr}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def scale_times(n: int, repeats: int) -> None:
    """The whole ``estimate`` command on ``n`` and on ``SMALL`` samples, per model (see the docstring)."""
    if n <= SMALL:
        raise SystemExit(f"--samples must be more than {SMALL}")
    os.chdir(Path(__file__).resolve().parents[1])  # the calibration path is the repository's
    df = scale_table(n)
    with tempfile.TemporaryDirectory() as d:
        big, small = Path(d) / "big.csv", Path(d) / "small.csv"
        df.to_csv(big, index=False)
        df[df["sample"].isin(df["sample"].unique()[:SMALL])].to_csv(small, index=False)
        print(f"\nthe CLI at scale: `python -m labcore estimate TABLE` on {n} and on {SMALL} simulated "
              f"{SCALE_GRIPPER} samples (three centred pairs, 10 repetitions), median of {repeats} runs; "
              f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        for label, extra in SCALE_MODELS:
            per = {}
            for name, path in (("big", big), ("small", small)):
                runs = [run_command(["estimate", str(path), *extra, "--out", str(Path(d) / "out.json")])
                        for _ in range(repeats)]
                per[name] = (statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs))
            (wb, cb), (ws, cs) = per["big"], per["small"]
            print(f"  {label:36s} {n} samples: wall {wb:6.2f} s, CPU {cb:6.2f} s; {SMALL} samples: wall {ws:5.2f} s, "
                  f"CPU {cs:5.2f} s; per sample beyond start-up: wall {1000 * (wb - ws) / (n - SMALL):6.1f} ms, "
                  f"CPU {1000 * (cb - cs) / (n - SMALL):6.1f} ms (goal ≤ 20 ms)")
        print(f"  load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", choices=("batched", "scipy"), default="batched")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--samples", type=int, help="then time the CLI on this many samples, each model")
    parser.add_argument("--scale-only", action="store_true", help="with --samples: skip the in-process figures")
    args = parser.parse_args()
    if not args.scale_only:
        main(args.repeats, args.solver)
    if args.samples:
        scale_times(args.samples, args.repeats)
