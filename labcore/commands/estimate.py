"""``estimate``: stage 2 on a measurement table (the built-in example by default)."""

from __future__ import annotations

from .. import session
from ..data import median_depths, uneven_repetitions
from . import COMMANDS
from . import physics
from .console import EXIT_OK, print_results, progress_reporter, say
from .options import add_estimation_arguments, settings_from_args


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("estimate", help=COMMANDS["estimate"].help)
    add_estimation_arguments(p)
    physics.add_arguments(p)
    p.set_defaults(func=run)


def say_orientation_ties(estimates) -> None:
    """A pyramid whose orientations tie in BIC: each with its BIC, and which one is shown."""
    for e in estimates:
        note = session.orientation_tie_note(e.result)
        if note:
            say(f"warning: {e.sample}/{e.gripper}: {note}")


def inputs_from_args(args, influence_only: tuple[str, ...] = ()):
    """The checked output paths, the inputs and the model to use: (df, samples, ModelChoice)."""
    settings_from_args(args)  # bad options before any reading or computing
    session.check_output_path(args.out, "--out")
    session.check_output_path(args.record, "--record")
    df, samples = session.load_inputs(args.data, args.samples)
    for line in uneven_repetitions(median_depths(df)):
        say(f"note: {line}")
    return df, samples, physics.choose_model_from_args(args, df, samples, influence_only)


def estimate_from_args(args, df, samples, choice) -> tuple[list[session.SampleEstimate], object]:
    """Stage 2 (influence model) as the options of ``add_estimation_arguments`` ask; (estimates, settings)."""
    settings = settings_from_args(args)
    with progress_reporter("estimate") as progress:
        estimates = session.estimate_samples(df, samples, settings, args.baseline_sample, progress=progress,
                                             model="influence")
    for e in estimates:
        e.model_reason = choice.reason
    note = session.mass_note(estimates, settings, args.data is not None, args.samples is not None)
    if note:
        say(note)
    return estimates, settings


def run(args) -> int:
    df, samples, choice = inputs_from_args(args)
    if choice.model == "physics":
        return physics.run_estimate(args, df, samples, choice)
    estimates, settings = estimate_from_args(args, df, samples, choice)
    payload = session.estimate_payload(estimates, settings)
    print_results(payload["results"], "Stage 2 — estimated cavities")
    say_orientation_ties(estimates)
    session.write_json(args.out, payload)
    if args.record:
        from .. import recording  # lazy: rerun and pandas (~0.5 s), only for --record

        recording.record_estimates(args.record, estimates)
    return EXIT_OK
