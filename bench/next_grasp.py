"""What one next-grasp decision costs, per sample of the built-in example (issue 20 item 4: ≤ 1 s).

    python bench/next_grasp.py [--draws 400] [--seed 0] [--repeat 3]

A decision is stage 2 (physics, the shipped calibration and G20 table, as ``next`` runs it)
on the sample alone, then the ranking of the table's groups (``labcore.stages.next_grasp``). Each
figure is the best of ``--repeat`` runs after one untimed warm-up (the table's fine grids are
resampled on first use). Prints one line per sample: the two parts, their sum and the top
group with its gain.
"""

from __future__ import annotations

import argparse
import time

from labcore.stages import next_grasp
from labcore.models import physics_session
from labcore.workflow import session
from labcore.stages.estimation import Observation
from labcore.core.locations import F_MAX, GRIPPERS, LOCATIONS_BY_NAME
from labcore.stages.physics_estimation import estimate_physics
from labcore.stages.surrogate import builtin_table


def cases():
    """(sample, observations, mass) of the built-in example, as the physics workflow reads them."""
    df, samples = session.load_inputs(None)
    g = GRIPPERS["G20"]
    medians = df.groupby(["sample", "location"], sort=False)["depth_mm"].median()
    out = []
    for sample in dict.fromkeys(df["sample"]):
        obs = [Observation(LOCATIONS_BY_NAME[name], float(d), g.h_flat())
               for name, d in sorted(medians[sample].items())]
        out.append((sample, obs, samples[sample].mass_g))
    return out


def best_of(fn, repeat: int):
    fn()  # warm-up
    times, value = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t0)
    return min(times), value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=next_grasp.DEFAULT_DRAWS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    g, table = GRIPPERS["G20"], builtin_table("G20")
    model, _ = physics_session.model_for(physics_session.builtin_calibration(), "G20")
    print(f"{'sample':10} {'stage 2 s':>9} {'ranking s':>9} {'decision s':>10}  top group (gain bits)")
    for sample, obs, mass in cases():
        t2, res = best_of(lambda: estimate_physics(obs, g, table, model, forces=[F_MAX] * len(obs), mass_g=mass),
                          args.repeat)
        tr, ng = best_of(lambda: next_grasp.rank_next_grasp(res, table, g, draws=args.draws, seed=args.seed),
                         args.repeat)
        top = ng.ranking[0]
        print(f"{sample:10} {t2:9.3f} {tr:9.3f} {t2 + tr:10.3f}  {top.group} ({top.gain:.3f} ± {top.gain_se:.3f})")


if __name__ == "__main__":
    main()
