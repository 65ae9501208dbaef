"""Time stage 2 (all families, BIC selection) on the six-location minimal set and on all 54.

The six-location case uses the measured M_* data of method.md §9. For 54 locations the
depths are synthetic: the influence model of the true reference cavity (ψ = 3) at every
location, so the fit has a known answer. Prints median wall times over repeated runs, and the
load average, since the figures are wall times and the machine is often shared.

    python bench/estimate.py                 # the batched solver (the default)
    python bench/estimate.py --solver scipy  # least_squares per start, for comparison
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from labcore.data import depths_by_location, load_measurements, load_samples, median_depths
from labcore.estimation import EstimationSettings, Observation, analytic_baseline, estimate, footprint_points, influence
from labcore.geometry import REFERENCE_CUBES
from labcore.locations import GRIPPERS, LOCATIONS
from labcore.physics_session import builtin_calibration
from labcore.physics_estimation import estimate_physics
from labcore.surrogate import builtin_table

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
    """The physics model (labcore.physics_estimation) on the six centred jaws: all families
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


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", choices=("batched", "scipy"), default="batched")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    main(args.repeats, args.solver)
