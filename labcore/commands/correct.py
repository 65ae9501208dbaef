"""``correct``: stage 2, then stage 3 with the FEM engine in the loop, for the model
``--model`` names or ``auto`` picks (``labcore.models``), shown by that model's view
(``labcore.commands.views``)."""

from __future__ import annotations

import time

from .. import models
from ..workflow import session
from ..core.errors import InputError
from . import COMMANDS, physics, views
from .console import EXIT_FAILURE, EXIT_OK, progress_reporter, say
from .estimate import estimate_from_args, inputs_from_args
from .options import add_estimation_arguments, add_fem_arguments, fem_config, missing_fem_modules

#: each step replays every grasp in FEM: minutes per step on 2 cores
MAX_ITERATIONS = 20
#: the options only the nominal FEM of the influence model's stage 3 honours
FEM_OPTIONS = ("--E", "--sealed-air")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("correct", help=COMMANDS["correct"].help)
    add_estimation_arguments(p)
    p.add_argument("--iterations", type=int, default=None,
                   help=f"correction steps, 1 to {MAX_ITERATIONS} (default: the model's: 1 for influence, the "
                        "paper's single pass; 4 for physics, whose Gauss–Newton stops sooner once the FEM matches)")
    p.add_argument("--always-correct", action="store_true",
                   help="influence model: keep the corrected cavity even when it fits the data worse than the "
                        "estimate (the paper's; by default the better fit is kept, and the output says which)")
    add_fem_arguments(p, parallel=True)
    physics.add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if args.iterations is not None and not 1 <= args.iterations <= MAX_ITERATIONS:
        raise InputError(f"--iterations must be between 1 and {MAX_ITERATIONS}, got {args.iterations}")
    mesh_settings, material, cache = fem_config(args)
    fem_options = tuple(name for name, given in zip(FEM_OPTIONS, (args.young is not None, args.sealed_air)) if given)
    if fem_options and args.model != models.AUTO and models.get(args.model).needs_calibration:
        raise InputError(f"{' and '.join(FEM_OPTIONS)} do not apply to --model {args.model}: its E, offset and air "
                         "come from the calibration (--calibration)")
    df, samples, choice = inputs_from_args(args, fem_options)
    model, view = models.get(choice.model), views.for_model(choice.model)
    if missing := missing_fem_modules():
        say(f"error: the FEM engine needs {', '.join(missing)}, which is not installed")
        return EXIT_FAILURE
    view.before_correct(args, material)
    estimates = estimate_from_args(args, df, samples, choice, view)
    view.after_estimate(estimates)
    iterations = args.iterations or model.default_iterations
    t0 = time.perf_counter()
    with progress_reporter(view.correct_label) as progress:
        sim, loop_progress = view.simulator(args, mesh_settings, material, cache, progress)
        corrections = session.correct_samples(estimates, sim, iterations=iterations, on_step=view.on_step(args),
                                              progress=loop_progress, surrogate=args.surrogate,
                                              keep_better=not args.always_correct)
    payload = view.correct_payload(args, corrections, choice, mesh_settings, material, sim, iterations,
                                   time.perf_counter() - t0)
    view.show_corrections(args, payload, corrections)
    session.write_json(args.out, payload)
    if args.record:
        model.write_correction_recording(args.record, corrections)
    failed = [f"{c.estimate.sample}/{c.estimate.gripper}" for c in corrections if c.error]
    if failed:
        say(f"error: the correction failed for {', '.join(failed)} (see above)")
        return EXIT_FAILURE
    return EXIT_OK
