"""``correct``: stage 2, then stage 3 with the FEM engine in the loop."""

from __future__ import annotations

import time

from rich.console import Console
from rich.table import Table

from sim.simulator import FemSimulator

from .. import session
from ..errors import InputError
from . import COMMANDS
from . import physics
from .console import EXIT_FAILURE, EXIT_OK, print_results, progress_reporter, say
from .estimate import estimate_from_args, inputs_from_args
from .options import add_estimation_arguments, add_fem_arguments, fem_config, missing_fem_modules


#: each step replays every grasp in FEM: minutes per step on 2 cores
MAX_ITERATIONS = 20


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("correct", help=COMMANDS["correct"].help)
    add_estimation_arguments(p)
    p.add_argument("--iterations", type=int, default=1,
                   help=f"correction steps, 1 to {MAX_ITERATIONS} (1 = the paper's single pass)")
    p.add_argument("--always-correct", action="store_true",
                   help="influence model: keep the corrected cavity even when it fits the data worse than the "
                        "estimate (the paper's; by default the better fit is kept, and the output says which)")
    add_fem_arguments(p, parallel=True)
    physics.add_arguments(p)
    p.set_defaults(func=run)


def _reporter(iterations: int):
    """Per-sample news on stderr; the scales of every step when there is more than one."""
    def on_step(event: session.CorrectionEvent) -> None:
        e = event.estimate
        if event.kind == "start":
            say(f"correcting {e.sample}/{e.gripper}: {e.result.best.cavity}")
        elif event.kind == "step" and iterations > 1:
            say(f"  {e.sample}/{e.gripper} step: scales "
                + ", ".join(f"{k}={v:.3f}" for k, v in event.step.scales.items()) + f" → {event.step.cavity_after}")
        elif event.kind == "failed":
            say(f"  correction failed: {event.error}")
    return on_step


def run(args) -> int:
    if not 1 <= args.iterations <= MAX_ITERATIONS:
        raise InputError(f"--iterations must be between 1 and {MAX_ITERATIONS}, got {args.iterations}")
    settings, material, cache = fem_config(args)
    fem_options = tuple(name for name, given in (("--E", args.young is not None), ("--sealed-air", args.sealed_air))
                        if given)
    if args.model == "physics" and fem_options:
        raise InputError("--E and --sealed-air do not apply to --model physics: its E, offset and air come "
                         "from the calibration (--calibration)")
    df, samples, choice = inputs_from_args(args, fem_options)
    if choice.model == "physics":
        if missing := missing_fem_modules():
            say(f"error: the FEM engine needs {', '.join(missing)}, which is not installed")
            return EXIT_FAILURE
        return physics.run_correct(args, settings, cache, df, samples, choice)
    say_uncalibrated_influence(material)
    estimates, est_settings = estimate_from_args(args, df, samples, choice)
    if missing := missing_fem_modules():
        say(f"error: the FEM engine needs {', '.join(missing)}, which is not installed")
        return EXIT_FAILURE
    sim = FemSimulator(settings, material, cache=cache, workers=args.workers, scheduler=args.scheduler)
    t0 = time.perf_counter()
    with progress_reporter("stage 3 replays") as progress:
        corrections = session.correct_samples(estimates, sim, iterations=args.iterations,
                                              on_step=_reporter(args.iterations), progress=progress,
                                              keep_better=not args.always_correct)
    fem = {"mesh_settings": settings.to_dict(), "material": material.to_dict(), **sim.stats()}
    payload = session.correct_payload(corrections, est_settings, args.iterations, fem, time.perf_counter() - t0)
    print_results(payload["results"], "Stage 3 — corrected cavities (FEM)")
    _print_corrections(payload["results"])
    for c in corrections:
        if (outcome := c.outcome()) is not None:
            level, text = outcome
            say(f"{'warning: ' if level == 'WARN' else ''}{c.estimate.sample}/{c.estimate.gripper}: {text}")
    session.write_json(args.out, payload)
    if args.record:
        from .. import recording  # lazy: rerun and pandas (~0.5 s), only for --record

        recording.record_corrections(args.record, corrections)
    failed = [f"{c.estimate.sample}/{c.estimate.gripper}" for c in corrections if c.error]
    if failed:
        say(f"error: the correction failed for {', '.join(failed)} (see above)")
        return EXIT_FAILURE
    return EXIT_OK


def say_uncalibrated_influence(material) -> None:
    """The influence model's stage 3 replays the grasps on the nominal FEM (no measurement
    model): say that its result rests on an uncalibrated model (issue 11)."""
    say(f"warning: {session.uncalibrated_influence_warning(material)}")


def _fit_cell(c: dict) -> str:
    """'before → after, kept' of a correction record ('–' for a fit that is unknown)."""
    if c.get("fit_before") is None:
        return c.get("kept", "–")
    after = "–" if c.get("fit_after") is None else f"{c['fit_after']:.3f}"
    return f"{c['fit_before']:.3f} → {after}, {c['kept']}"


def _print_corrections(records) -> None:
    t = Table(title="correction details (last step)")
    for c in ("sample", "steps", "stage 2 estimate", "scales X/Y/Z", "force ratios", "pinned", "fit before → after, kept"):
        t.add_column(c)
    for r in records:
        c = r["correction"]
        sc = c.get("scales", {})
        ratios = c.get("force_ratios", {})
        t.add_row(r["sample"], str(c["iterations"]), c["estimate"],
                  " / ".join(f"{sc[a]:.3f}" if a in sc else "–" for a in "XYZ"),
                  ", ".join(f"{g}: {v:.3f}" for g, v in ratios.items()) or ("–" if not c["error"] else c["error"][:40]),
                  ",".join(c.get("pinned_axes", [])) or "–",
                  _fit_cell(c))
    Console().print(t)
