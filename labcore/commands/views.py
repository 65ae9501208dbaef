"""How ``estimate`` and ``correct`` show a model's results, found by the model's name.

A view prints a model's tables and notes, builds its results file and wires the simulator
its stage 3 needs (``labcore.commands.influence``, ``labcore.commands.physics``). A model
registered without a view of its own (``labcore.models.register``) is shown by
``GenericView``: the common results table and the model's own records.
"""

from __future__ import annotations

import importlib

from .. import models
from ..workflow import session
from .console import print_results, say

#: model name -> the module holding its ``VIEW``
VIEWS = {"influence": "labcore.commands.influence", "physics": "labcore.commands.physics"}


def mesh_metrics(args) -> bool:
    """Whether a payload gets the metrics made on meshes (IoU, surface distance): only when
    it is written (--out); the tables on the terminal show neither, and trimesh, manifold3d
    and the meshing cost ~0.5 s."""
    return args.out is not None


class GenericView:
    """Any registered model: its records in the common table, its JSON entries in the file."""

    estimate_label = "estimate"
    correct_label = "stage 3"

    def mass_note(self, args, estimates, samples) -> str | None:
        return None

    def show_estimates(self, args, estimates) -> None:
        model = models.of(estimates[0]) if estimates else None
        print_results([model.record(e) for e in estimates] if model else [], "Stage 2 — estimated cavities")

    def estimate_payload(self, args, estimates, choice) -> dict:
        model = models.get(choice.model)
        return session.results_payload("estimate", choice.model, choice.reason, [model.record(e) for e in estimates])

    def before_correct(self, args, material) -> None:
        pass

    def after_estimate(self, estimates) -> None:
        pass

    def simulator(self, args, mesh_settings, material, cache, progress):
        """(the FEM simulator, the progress the correction loop reports to)."""
        from sim.simulator import FemSimulator  # lazy: the FEM engine, only for stage 3

        return FemSimulator(mesh_settings, material, cache=cache, workers=args.workers,
                            scheduler=args.scheduler), progress

    def on_step(self, args):
        def report(event) -> None:
            if event.kind == "failed":
                say(f"  correction failed: {event.error}")
        return report

    def correct_payload(self, args, corrections, choice, mesh_settings, material, sim, iterations: int,
                        seconds: float) -> dict:
        model = models.get(choice.model)
        return session.results_payload("correct", choice.model, choice.reason,
                                       [model.correction_record(c) for c in corrections], iterations=iterations,
                                       seconds=seconds)

    def show_corrections(self, args, payload, corrections) -> None:
        print_results(payload["results"], "Stage 3 — corrected cavities")


def for_model(name: str):
    """The view of the model ``name`` (``GenericView`` for a model without one)."""
    module = VIEWS.get(name)
    return importlib.import_module(module).VIEW if module else GenericView()

