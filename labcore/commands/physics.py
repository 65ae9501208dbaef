"""``estimate --model physics`` and ``correct --model physics`` (issue 11): the options, the
tables printed and the results file. The workflow is ``labcore.session`` (``model="physics"``,
which calls ``labcore.physics_session``); this module only parses and prints.
"""

from __future__ import annotations


from rich.console import Console
from rich.table import Table

from sim.mesh import MeshSettings
from sim.response import FemResponseSimulator

from .. import physics_session, session
from ..physics_estimation import PhysicsSettings
from .console import EXIT_OK, progress_reporter, say
from .options import families_arg

out_console = Console()


def add_arguments(p) -> None:
    """``--model`` and the physics model's options, for ``estimate`` and ``correct``."""
    default = physics_session.DEFAULT_MODEL
    g = p.add_argument_group("model")
    g.add_argument("--model", choices=physics_session.MODELS, default=default,
                   help=f"stage-2 forward model (default {default}, the paper's ρ̂ = 1 + ψ·exp(−d/λ_b)); "
                        "physics = the calibrated FEM surrogate (README: physics-based estimation)")
    g.add_argument("--calibration", help="physics: calibration file from `calibrate model` (default: the built-in "
                                         "G20 calibration, fitted on M_full and M_sphere of the example)")
    g.add_argument("--surrogate", help="physics: surrogate table file (default: the built-in table of the gripper)")
    g.add_argument("--uncalibrated", action="store_true",
                   help="physics: the nominal model (E = 0.25 MPa, no offset)")
    g.add_argument("--with-mass", action="store_true", help="physics: add the sample mass as one more residual "
                                                            "(off by default: families from depths alone)")


def print_estimates(estimates) -> None:
    t = Table(title="Stage 2 (physics: calibrated FEM surrogate) — estimated cavities")
    for c in ("sample", "gripper", "family (p)", "dimensions, mm [95 %]", "other families", "truth"):
        t.add_column(c)
    for e in estimates:
        best = e.result.best
        probs = e.result.probabilities()
        others = ", ".join(f"{k} {v:.2f}" for k, v in sorted(probs.items(), key=lambda kv: -kv[1])
                           if k != best.family and v >= 0.005)
        truth = str(e.truth) if e.truth is not None else ""
        if e.truth is not None:
            truth += " ✓" if e.truth.family == best.family else " ✗"
        flag = " (extrapolated)" if best.extrapolated else ""
        t.add_row(e.sample, e.gripper, f"{best.family} ({probs.get(best.family, 0):.2f})",
                  physics_session.dims_with_intervals(best) + flag, others or "–", truth)
    out_console.print(t)
    for note in dict.fromkeys(n for e in estimates for n in e.notes):
        say(f"note: {note}")


def estimate_from_args(args):
    """Stage 2 (physics) as the options ask: the estimates."""
    session.check_output_path(args.out, "--out")
    df, samples = session.load_inputs(args.data, args.samples)
    calibration = physics_session.load_model_calibration(args.calibration, args.uncalibrated)
    with progress_reporter("estimate (physics)") as progress:
        return session.estimate_samples(df, samples, baseline_sample=args.baseline_sample, progress=progress,
                                        model="physics", calibration=calibration, surrogate=args.surrogate,
                                        physics_settings=PhysicsSettings(use_mass=args.with_mass,
                                                                         families=families_arg(args.families)))


def run_estimate(args) -> int:
    estimates = estimate_from_args(args)
    print_estimates(estimates)
    session.write_json(args.out, {"command": "estimate", "model": "physics",
                                  "results": [physics_session.record(e) for e in estimates]})
    if args.record:
        say("note: --record is not yet written by the physics model")
    return EXIT_OK


def run_correct(args, settings: MeshSettings, cache) -> int:
    """Stage 2 through the surrogate, then Gauss–Newton on θ with FEM residuals; the fits of
    the data before and after are printed and in the JSON."""
    estimates = estimate_from_args(args)
    with progress_reporter("stage 3 (physics) FEM curves") as progress:
        sim = FemResponseSimulator(settings, cache=cache, workers=args.workers, scheduler=args.scheduler,
                                   progress=progress)
        corrections = session.correct_samples(
            estimates, sim, iterations=args.iterations, model="physics", surrogate=args.surrogate,
            on_step=lambda ev: say(f"correcting {ev.estimate.sample}/{ev.estimate.gripper}: "
                                   f"{ev.estimate.result.best.cavity}"))
    t = Table(title="Stage 3 (physics): Gauss–Newton on the calibrated FEM")
    for c in ("sample", "estimate", "corrected", "kept", "FEM misfit before → after (RMS rel.)", "truth"):
        t.add_column(c)
    for c in corrections:
        e, corr = c.estimate, c.result
        t.add_row(e.sample, str(e.result.best.cavity), str(corr.cavity), corr.kept,
                  f"{100 * corr.rms_before:.1f} % → {100 * corr.rms_after:.1f} %", str(e.truth or ""))
        for w in corr.warnings:
            say(f"note: {e.sample}/{e.gripper}: {w}")
    out_console.print(t)
    session.write_json(args.out, {"command": "correct", "model": "physics", "fem": {"mesh_settings": settings.to_dict()},
                                  "results": [physics_session.correction_record(c) for c in corrections]})
    return EXIT_OK
