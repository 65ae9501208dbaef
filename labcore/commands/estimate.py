"""``estimate``: stage 2 on a measurement table (the built-in example by default), with the
model ``--model`` names or ``auto`` picks (``labcore.models``), shown by that model's view
(``labcore.commands.views``)."""

from __future__ import annotations

from .. import models
from ..workflow import session
from ..core.data import median_depths, uneven_repetitions
from ..stages.physics_settings import PhysicsSettings
from . import COMMANDS, physics, views
from .console import EXIT_OK, progress_reporter, say
from .options import add_estimation_arguments, families_arg, settings_from_args


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("estimate", help=COMMANDS["estimate"].help)
    add_estimation_arguments(p)
    physics.add_arguments(p)
    p.set_defaults(func=run)


def inputs_from_args(args, influence_only: tuple[str, ...] = ()):
    """The checked output paths, the inputs and the model to use: (df, samples, ModelChoice)."""
    settings_from_args(args)  # bad options before any reading or computing
    session.check_output_path(args.out, "--out")
    session.check_output_path(args.record, "--record")
    df, samples = session.load_inputs(args.data, args.samples)
    for line in uneven_repetitions(median_depths(df)):
        say(f"note: {line}")
    return df, samples, physics.choose_model_from_args(args, df, samples, influence_only)


def estimate_from_args(args, df, samples, choice, view) -> list:
    """Stage 2 with the chosen model as the options ask; the mass note said."""
    calibration = physics.stage2_calibration(args, choice)
    with progress_reporter(view.estimate_label) as progress:
        estimates = session.estimate_samples(
            df, samples, settings_from_args(args), args.baseline_sample, progress, choice=choice,
            calibration=calibration, surrogate=args.surrogate,
            physics_settings=PhysicsSettings(use_mass=not args.no_mass, families=families_arg(args.families)))
    note = view.mass_note(args, estimates, samples)
    if note:
        say(note)
    return estimates


def run(args) -> int:
    df, samples, choice = inputs_from_args(args)
    view = views.for_model(choice.model)
    estimates = estimate_from_args(args, df, samples, choice, view)
    view.show_estimates(args, estimates)
    if args.out is not None:  # the payload only for the file: its metrics on meshes cost ~0.5 s (views.mesh_metrics)
        session.write_json(args.out, view.estimate_payload(args, estimates, choice))
    if args.record:
        models.get(choice.model).write_recording(args.record, estimates)
    return EXIT_OK
