"""How ``estimate`` and ``correct`` show the influence model's results: its tables, notes and
results file (``labcore.commands.views`` finds this view by the model's name). The workflow
is ``labcore.workflow.session``; this module only prints and wires the FEM simulator."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from ..workflow import session
from .console import print_results, say
from .options import settings_from_args
from .views import GenericView, mesh_metrics


class InfluenceView(GenericView):
    """The influence model: the common results table, the orientation ties, the correction's
    scales per axis; its stage 3 on ``sim.FemSimulator`` (the generic view's)."""

    estimate_label = "estimate"
    correct_label = "stage 3 replays"

    def mass_note(self, args, estimates, samples) -> str | None:
        """For which samples the weighed mass was not used, and why."""
        return session.mass_note(estimates, settings_from_args(args), args.data is not None, args.samples is not None)

    def show_estimates(self, args, estimates) -> None:
        print_results([session.estimate_record(e, meshes=False) for e in estimates], "Stage 2 — estimated cavities")
        for e in estimates:
            tie = session.orientation_tie_note(e.result)
            if tie:
                say(f"warning: {e.sample}/{e.gripper}: {tie}")

    def estimate_payload(self, args, estimates, choice) -> dict:
        return session.estimate_payload(estimates, settings_from_args(args))

    # -- stage 3 ---------------------------------------------------------------------------
    def before_correct(self, args, material) -> None:
        """Its stage 3 replays the grasps on the nominal FEM (no measurement model): say so (issue 11)."""
        say(f"warning: {session.uncalibrated_influence_warning(material)}")

    def on_step(self, args):
        """Per-sample news on stderr; the scales of every step when there is more than one."""
        def report(event: session.CorrectionEvent) -> None:
            e = event.estimate
            if event.kind == "start":
                say(f"correcting {e.sample}/{e.gripper}: {e.result.best.cavity}")
            elif event.kind == "step" and (args.iterations or 1) > 1:
                say(f"  {e.sample}/{e.gripper} step: scales "
                    + ", ".join(f"{k}={v:.3f}" for k, v in event.step.scales.items()) + f" → {event.step.cavity_after}")
            elif event.kind == "failed":
                say(f"  correction failed: {event.error}")
        return report

    def correct_payload(self, args, corrections, choice, mesh_settings, material, sim, iterations: int,
                        seconds: float) -> dict:
        fem = {"mesh_settings": mesh_settings.to_dict(), "material": material.to_dict(), **sim.stats()}
        return session.correct_payload(corrections, settings_from_args(args), iterations, fem, seconds,
                                       meshes=mesh_metrics(args))

    def show_corrections(self, args, payload, corrections) -> None:
        print_results(payload["results"], "Stage 3 — corrected cavities (FEM)")
        _print_details(payload["results"])
        for c in corrections:
            if (outcome := c.outcome()) is not None:
                level, text = outcome
                say(f"{'warning: ' if level == 'WARN' else ''}{c.estimate.sample}/{c.estimate.gripper}: {text}")


def _fit_cell(c: dict) -> str:
    """'before → after, kept' of a correction record ('–' for a fit that is unknown)."""
    if c.get("fit_before") is None:
        return c.get("kept", "–")
    after = "–" if c.get("fit_after") is None else f"{c['fit_after']:.3f}"
    return f"{c['fit_before']:.3f} → {after}, {c['kept']}"


def _print_details(records) -> None:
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


VIEW = InfluenceView()
