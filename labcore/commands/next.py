"""``next``: which location group to grasp next, per sample, ranked by the expected information
gain of one more grasp about the cavity's family and size (``labcore.stages.next_grasp``), after the
physics model's stage 2 with the calibration and surrogate table ``estimate --model physics``
would use; and whether the sample is settled (the stopping rule)."""

from __future__ import annotations

import argparse
import json
import time

from rich.console import Console
from rich.table import Table

from ..stages import next_grasp
from ..models import physics_session
from ..workflow import session
from ..core.errors import InputError
from ..core.locations import GRIPPERS
from ..stages.physics_estimation import PhysicsSettings
from . import COMMANDS, physics
from .console import EXIT_OK, progress_reporter, say

out_console = Console()


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("next", help=COMMANDS["next"].help,
                              description="Rank the location groups of the surrogate table by the expected "
                                          "information gain (bits) of one more grasp, per sample, after stage 2 "
                                          "(physics); say whether each sample is settled.")
    p.add_argument("data", nargs="?", help="measurement table (CSV or Parquet); default: the built-in G20 example")
    p.add_argument("--samples", help="sample table (sample,mass_g[,cavity]); default with the example: the "
                                     "reference cubes")
    p.add_argument("--json", action="store_true", help="print the rankings as JSON on stdout")
    p.add_argument("--draws", type=int, default=next_grasp.DEFAULT_DRAWS,
                   help=f"posterior particles of the Monte Carlo estimate, 1 to {next_grasp.MAX_DRAWS} "
                        f"(default {next_grasp.DEFAULT_DRAWS})")
    p.add_argument("--seed", type=int, default=0, help="random seed of the particles and noise draws (default 0)")
    p.add_argument("--no-mass", action="store_true", help="ignore sample masses in stage 2 (depths only)")
    g = p.add_argument_group("model (as estimate --model physics)")
    g.add_argument("--calibration", help="calibration file from `calibrate model` (default as `estimate`)")
    g.add_argument("--surrogate", help="surrogate table file (default: the built-in table of the gripper)")
    g.add_argument("--uncalibrated", action="store_true", help="the nominal model (E = 0.25 MPa, no offset)")
    p.set_defaults(func=run)


def _model_args(args) -> argparse.Namespace:
    """The arguments ``estimate --model physics`` would hold, for its model choice."""
    return argparse.Namespace(**vars(args), model="physics", baseline_sample=None)


def check_args(args) -> None:
    if not 0 < args.draws <= next_grasp.MAX_DRAWS:
        raise InputError(f"--draws must be between 1 and {next_grasp.MAX_DRAWS}, got {args.draws}")


def estimates_from_args(args) -> list:
    """Stage 2 (physics) on DATA, with the calibration and table ``estimate --model physics`` picks."""
    df, samples = session.load_inputs(args.data, args.samples)
    _, problem = physics_session.surrogate_coverage(df, args.surrogate)
    if problem:  # the ranking reads the table: no table for the gripper or its groups, nothing to rank
        raise InputError(f"next: {problem}")
    margs = _model_args(args)
    choice = physics.choose_model_from_args(margs, df, samples)
    calibration = physics.stage2_calibration(args, choice)
    with progress_reporter("estimate (physics)") as progress:
        return session.estimate_samples(df, samples, None, None, progress, choice=choice, calibration=calibration,
                                        surrogate=args.surrogate,
                                        physics_settings=PhysicsSettings(use_mass=not args.no_mass))


def rank_all(args, estimates) -> list[dict]:
    """Every sample's ranking as its JSON record."""
    tables, out = {}, []
    for e in estimates:
        if e.gripper not in tables:
            tables[e.gripper] = physics_session.table_for(e.gripper, args.surrogate)[0]
        t0 = time.perf_counter()
        ng = next_grasp.rank_next_grasp(e.result, tables[e.gripper], GRIPPERS[e.gripper], draws=args.draws,
                                        seed=args.seed)
        best = e.result.best
        out.append({"sample": e.sample, "gripper": e.gripper, "family": e.result.family,
                    "closest_family": best.family, "probability": best.probability, "settled": ng.settled,
                    "stop": ng.stop, "next": [r.to_dict() for r in ng.ranking], "notes": ng.notes,
                    "draws": ng.draws, "seed": ng.seed, "seconds": time.perf_counter() - t0})
    return out


def ranking_table(title: str, ranking: list[dict]) -> Table:
    """One ranking (``GroupGain.to_dict`` rows) as the table ``next`` prints; the adaptive probe
    (``probe --adaptive``) prints each of its decisions with it."""
    t = Table(title=title)
    for c in ("rank", "group", "gain, bits", "± MC", "family, bits", "size, bits"):
        t.add_column(c, justify="right" if c != "group" else "left")
    for k, g in enumerate(ranking, 1):
        t.add_row(f"{k}{'=' if g['tied'] else ''}", g["group"], *(f"{g[c]:.3f}" for c in ("gain", "gain_se", "gain_family", "gain_size")))
    return t


def print_rankings(records: list[dict]) -> None:
    for r in records:
        named = (f"unexplained (closest {r['closest_family']} {r['probability']:.2f})" if r["family"] == "unexplained"
                 else f"{r['family']} ({r['probability']:.2f})")
        out_console.print(ranking_table(f"{r['sample']}/{r['gripper']}: {named} — "
                                        f"{'settled' if r['settled'] else 'not settled'}", r["next"]))
        say(f"{r['sample']}: {r['stop']}")
        for note in r["notes"]:
            say(f"note: {r['sample']}: {note}")


def run(args) -> int:
    check_args(args)
    records = rank_all(args, estimates_from_args(args))
    if args.json:
        print(json.dumps(records, indent=2))
    else:
        print_rankings(records)
        say(f"gain = family + size: the expected information of one more grasp of the group about the cavity, in "
            f"bits ({args.draws} particles, seed {args.seed}; ± MC: the Monte Carlo standard error); ranked by "
            "the gain; '=': tied with the first (within 2 standard errors of the paired difference)")
    return EXIT_OK
