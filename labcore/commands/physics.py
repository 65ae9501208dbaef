"""``--model`` and the physics model's options for ``estimate`` and ``correct``, the model's
choice from the arguments, and how the physics model's results are shown (its view, found by
``labcore.commands.views``): the tables printed and the results file. The workflow is
``labcore.workflow.session``; this module only parses, wires the FEM and prints.
"""

from __future__ import annotations

import argparse
import dataclasses

from rich.console import Console
from rich.table import Table

from sim.mesh import MeshSettings

from ..core import atomic
from .. import models
from ..workflow import session
from ..models.base import BUILTIN, weighing_note
from ..core.cavity_syntax import cavity_label
from ..core.errors import InputError
from .console import progress_reporter, say
from .options import settings_from_args
from .views import GenericView, mesh_metrics

out_console = Console()


def _physics_session():
    """``labcore.models.physics_session``, loaded on first use: the physics model's fit and
    surrogate tables (scipy, ~0.3 s), which a run of ``--model influence`` never reads."""
    from ..models import physics_session  # lazy: scipy (~0.3 s), only where the physics model runs

    return physics_session


def add_arguments(p) -> None:
    """``--model`` and the physics model's options, for ``estimate`` and ``correct``."""
    default = models.DEFAULT_MODEL
    g = p.add_argument_group("model")
    g.add_argument("--model", choices=models.CHOICES, default=default,
                   help=f"stage-2 forward model (default {default}: physics where the gripper has a surrogate "
                        "table for the measured groups and a calibration, else influence; the output says "
                        "which and why); influence = the paper's ρ̂ = 1 + ψ·exp(−d/λ_b); physics = the "
                        "calibrated FEM surrogate (README: physics-based estimation)")
    g.add_argument("--calibration", help="calibration file from `calibrate model`. Default: for the built-in "
                                         "example the shipped G20 calibration (fitted on its M_full and M_sphere); "
                                         "for a DATA table its own bench, calibrated on its M_full and M_sphere when "
                                         "it measured them (FEM curves, cached), else influence under --model auto "
                                         "and, under --model physics, the shipped calibration for G20 readings "
                                         "(refused for another gripper)")
    g.add_argument("--surrogate", help="physics: surrogate table file (default: the built-in table of the gripper)")
    g.add_argument("--uncalibrated", action="store_true",
                   help="physics: the nominal model (E = 0.25 MPa, no offset)")
    # the mass is used by default (issue 20 item 2; --no-mass leaves it out): --with-mass, its
    # former switch, is still accepted so that scripts written for it keep running
    g.add_argument("--with-mass", action="store_true", help=argparse.SUPPRESS)


def print_estimates(estimates) -> None:
    t = Table(title="Stage 2 (physics: calibrated FEM surrogate) — estimated cavities")
    for c in ("sample", "gripper", "family (p)", "dimensions, mm [95 %]", "other families", "truth"):
        t.add_column(c)
    starred = False
    for e in estimates:
        best = e.result.best
        probs = e.result.probabilities()
        fits = e.result.fits
        listed = [k for k, v in sorted(probs.items(), key=lambda kv: -kv[1]) if k != best.family and v >= 0.005]
        others = ", ".join(f"{k} {probs[k]:.2f}" + ("*" if fits[k].degenerate else "") for k in listed)
        starred = starred or any(fits[k].degenerate for k in listed)
        truth = str(e.truth) if e.truth is not None else ""
        if e.truth is not None:
            truth += " ✓" if e.truth.family == e.result.family else " ✗"
        flag = " (extrapolated)" if best.extrapolated else ""
        if e.result.unexplained is not None:  # no family named: the closest one beside it, no sizes
            family, dims = f"unexplained (closest {best.family} {probs.get(best.family, 0):.2f})", "–"
        else:
            family = f"{best.family} ({probs.get(best.family, 0):.2f})"
            dims = _physics_session().dims_with_intervals(best) + flag
        t.add_row(e.sample, e.gripper, family, dims, others or "–", truth)
    out_console.print(t)
    if starred:  # a degenerate fit is never named, but its family keeps its BIC weight
        say("* only the family's smallest sizes fit (a degenerate fit): such a cavity, too small to size, "
            "cannot be excluded")
    say_notes(estimates)


def say_notes(estimates) -> None:
    """Each note once: plain when every sample has it, else after the sample it concerns."""
    common = set.intersection(*(set(e.notes) for e in estimates)) if estimates else set()
    for note in dict.fromkeys(n for e in estimates for n in e.notes if n in common):
        say(f"note: {note}")
    for e in estimates:
        for note in dict.fromkeys(n for n in e.notes if n not in common):
            say(f"note: {e.sample}: {note}")


def _influence_only_options(request) -> tuple[str, ...]:
    """``labcore.models.physics.influence_only_options``, the physics model loaded on first use."""
    from ..models.physics import influence_only_options  # lazy: scipy (~0.3 s), only --model auto asks

    return influence_only_options(request)


def calibration_from_args(args):
    """The calibration the options name: --calibration FILE, the built-in one, or None (--uncalibrated)."""
    return _physics_session().load_model_calibration(args.calibration, args.uncalibrated)


def stage2_calibration(args, choice: models.ModelChoice):
    """What stage 2 reads its measurement model from: the choice's calibration
    (``choose_model_from_args`` sets it for a model that needs one), else --uncalibrated's nominal model (None), --calibration's file, or
    the shipped one (``BUILTIN``)."""
    if choice.calibration is not None:
        return choice.calibration
    return None if args.uncalibrated else (args.calibration or BUILTIN)


def choose_model_from_args(args, df, samples=None, influence_only: tuple[str, ...] = ()) -> models.ModelChoice:
    """``--model`` resolved for the data (``labcore.models.choice``), said on stderr.

    The calibration: --calibration FILE; for the built-in example the shipped one; for a DATA
    table without one, the table's own bench calibrated on its ``OWN_CALIBRATION_SAMPLES``
    when it measured them (FEM curves, cached), else none (auto: the influence model). The
    shipped calibration is the example's bench, not another's."""
    auto = args.model == models.AUTO
    settings = settings_from_args(args) if auto else None
    calibration, coverage = None, None
    request = models.EstimateRequest(settings, args.baseline_sample, influence_only=influence_only)
    if auto and not _influence_only_options(request):
        own_bench = args.data is None or args.calibration is not None or args.uncalibrated
        coverage = _physics_session().surrogate_coverage(df, args.surrogate)  # once: the choice reads it too
        calibration = calibration_from_args(args) if own_bench else own_calibration_from_args(args, df, samples,
                                                                                               coverage)
    elif not auto and models.get(args.model).needs_calibration and args.data is not None and args.calibration is None and not args.uncalibrated:
        coverage = _physics_session().surrogate_coverage(df, args.surrogate)
        calibration = own_calibration_from_args(args, df, samples, coverage)
        if calibration is None and coverage[1] is None:
            calibration = shipped_calibration_for(df)
    choice = session.resolve_model(args.model, df, settings, args.baseline_sample, calibration, args.surrogate,
                                   influence_only, coverage)
    if models.get(choice.model).needs_calibration and choice.calibration is None:  # the one stage 2 uses, recorded in the results file
        choice = dataclasses.replace(choice, calibration=calibration if calibration is not None
                                     else calibration_from_args(args))
    say(f"model: {choice.model} ({choice.reason})")
    return choice


def shipped_calibration_for(df):
    """``--model physics`` on a DATA table that cannot calibrate its own bench: the shipped
    calibration, said, when it has a model of every gripper of the table; refused otherwise
    (another gripper's δ₀ is another bench's)."""
    shipped = _physics_session().builtin_calibration()
    lacking = [g for g in df["gripper"].unique() if g not in shipped.models]  # distinct names, in order
    if lacking:
        raise InputError(f"--model physics: no calibration of the {', '.join(lacking)} bench: this table cannot "
                         "calibrate it (see the note above), and the shipped calibration is the example's "
                         f"{', '.join(shipped.models)} bench; give --calibration FILE (`python -m labcore calibrate "
                         "model DATA --on …` on samples of known cavity) or --uncalibrated (E = 0.25 MPa, no offset)")
    say(f"note: --model physics: the shipped calibration (labcore/data/{_physics_session().BUILTIN_CALIBRATION}, the "
        "example's bench) for this table; "
        "give --calibration FILE if it was measured on another bench")
    return shipped


def own_calibration_from_args(args, df, samples, coverage=None):
    """The DATA table's own bench calibrated on its reference samples, or None (said why).
    Nothing is solved when no surrogate table covers the data (``coverage``:
    ``_physics_session().surrogate_coverage`` of it, when known): the physics model could not run."""
    coverage = coverage if coverage is not None else _physics_session().surrogate_coverage(df, args.surrogate)
    if coverage[1] is not None:
        return None
    cavities = _physics_session().own_calibration_cavities(df, samples or {})
    if cavities is None:
        say(f"note: no calibration for this table: it lacks the samples {', '.join(_physics_session().OWN_CALIBRATION_SAMPLES)} "
            "with known cavities that its bench would be calibrated on; give --calibration FILE "
            "(`python -m labcore calibrate model DATA --on …`)")
        return None
    with progress_reporter("calibrate the measurement model (FEM curves)") as progress:
        cal = _physics_session().own_calibration(df, cavities, progress=progress, workers=getattr(args, "workers", None),
                                              samples=samples or {})
    for note in cal.notes:
        say(f"note: {note}")
    for g, m in cal.models.items():
        say(f"calibrated {g} on this table's {', '.join(cavities)} ({cal.selected[g]}): E = {m.e_mpa:.3f} MPa, "
            f"δ₀ = {m.offset_mm:.3f} mm; those samples are in-sample, the others held out. Its model error "
            f"({100 * m.sample_rel_error:.1f} % per sample, {100 * m.model_rel_error:.1f} % per jaw) is the shipped "
            "calibration's, measured on that bench's held-out cubes, since nothing here is validated. "
            f"`python -m labcore calibrate model DATA{' --samples ' + args.samples if args.samples else ''} --on "
            f"{','.join(cavities)} --no-air --out cal.json` fits the "
            "same E and δ₀ and measures that error on this table's other samples of known cavity instead "
            "(then --calibration cal.json)")
    return cal


def calibration_file(args, choice) -> str | None:
    """Where the calibration of ``choice`` came from: --calibration FILE, the shipped file, or
    None (fitted in this run on the table's own samples, or --uncalibrated)."""
    if choice.calibration is None:
        return None
    if args.calibration:
        return args.calibration
    if choice.calibration.to_dict() == _physics_session().builtin_calibration().to_dict():
        return f"labcore/data/{_physics_session().BUILTIN_CALIBRATION}"
    return None


def payload(command: str, records: list[dict], choice, calibration_file: str | None = None, **extra) -> dict:
    """The results file of the physics model's ``estimate`` and ``correct``; ``calibration``
    is always there (null: --uncalibrated, the nominal model) with the file and its content hash."""
    cal = choice.calibration
    # the models stage 2 read: a sealed-air selection's variant without air (model_without_air)
    used = None if cal is None else {"source": cal.source, "file": calibration_file,
                                     "sha256": atomic.content_sha256(cal.to_dict()),
                                     "samples": cal.samples, "selected": cal.selected,
                                     "models": {g: cal.model_without_air(g)[0].to_dict() for g in cal.models}}
    return session.results_payload(command, choice.model, choice.reason, records, calibration=used, **extra)


class PhysicsView(GenericView):
    """The physics model: family probabilities with 95 % intervals, the notes, the Gauss–Newton
    misfit before and after; its stage 3 on ``sim.FemResponseSimulator``."""

    estimate_label = "estimate (physics)"
    correct_label = "stage 3 (physics) FEM curves"

    def mass_note(self, args, estimates, samples) -> str | None:
        """For which samples the weighed mass was used, for which not, and why."""
        return weighing_note(estimates, [e.mass_used for e in estimates], args.no_mass, bool(samples))

    def show_estimates(self, args, estimates) -> None:
        print_estimates(estimates)

    def estimate_payload(self, args, estimates, choice) -> dict:
        return payload("estimate", [_physics_session().record(e) for e in estimates], choice,
                       calibration_file(args, choice))

    # -- stage 3 ---------------------------------------------------------------------------
    def after_estimate(self, estimates) -> None:
        say_notes(estimates)  # stage 2's (a detection limit, jaws no model explains) hold for what is corrected

    def simulator(self, args, mesh_settings: MeshSettings, material, cache, progress):
        """(the FEM response simulator, which reports the FEM curves' progress itself; None: the
        correction loop reports none)."""
        from sim.response import FemResponseSimulator  # lazy: scipy's interpolators, only for stage 3

        return FemResponseSimulator(mesh_settings, cache=cache, workers=args.workers, scheduler=args.scheduler,
                                    progress=progress), None

    def on_step(self, args):
        def report(event) -> None:
            if event.kind == "start":
                say(f"correcting {event.estimate.sample}/{event.estimate.gripper}: "
                    f"{cavity_label(event.estimate.result.best.cavity)}")
            elif event.kind == "failed":
                say(f"  correction failed: {event.error}")
        return report

    def correct_payload(self, args, corrections, choice, mesh_settings, material, sim, iterations: int,
                        seconds: float) -> dict:
        return payload("correct", [_physics_session().correction_record(c, mesh_metrics(args)) for c in corrections], choice,
                       calibration_file(args, choice), fem={"mesh_settings": mesh_settings.to_dict()},
                       iterations=iterations)

    def show_corrections(self, args, payload, corrections) -> None:
        calibrated = all(c.estimate.result.model.calibrated for c in corrections)
        t = Table(title=f"Stage 3 (physics): Gauss–Newton on the {'calibrated' if calibrated else 'UNCALIBRATED'} FEM")
        for c in ("sample", "estimate", "corrected", "kept", "FEM misfit before → after (RMS rel.)", "truth"):
            t.add_column(c, overflow="fold")  # a cavity is read whole, not cut at the terminal's width
        for c in corrections:
            e, corr = c.estimate, c.result
            t.add_row(e.sample, cavity_label(e.result.best.cavity), cavity_label(corr.cavity), corr.kept,
                      corr.misfit_text(), str(e.truth or ""))
            say(f"{e.sample}/{e.gripper}: fit of the data on the FEM (RMS relative) {corr.misfit_text()}: "
                f"kept the {corr.kept} ({corr.reason})")
            for w in corr.warnings:
                say(f"{'warning' if not e.result.model.calibrated else 'note'}: {e.sample}/{e.gripper}: {w}")
        out_console.print(t)


VIEW = PhysicsView()
