"""The adaptive probe (issue 20 item 4): squeeze one location group at a time, the group the
sequential design picks (``labcore.stages.next_grasp.decide``) after stage 2 (physics) on the
readings so far, until the stopping rule holds, the budget of grasps is spent or no candidate
group is left.

Every squeeze goes through the probe routine (``hardware.probe.ProbeRun``) unchanged: the
calibrations checked before anything moves, limits before the wire, timeouts, a fault stops
the arm and ends the run with ``ProbeAborted``. What this adds is the choice of the next group.

Durability. A grasp is one group with its R repetitions; the k-th grasp of a group takes the
repetitions (k−1)·R+1 … k·R of its two jaws, so the measurement table alone says which grasps
are done and which one a crash cut. Each decision (the ranking with its gains, the group
chosen, or why the run stops) is appended, fsynced, to ``<out>.adaptive.jsonl`` before its
grasp starts. A run started again on the same files first finishes the grasp the crash cut
(the group its readings name; ``ProbeRun`` completes a half-written grasp from its raw line),
then decides on from the readings logged. A decision is taken from the file again only when it
was made on the same grasps and budget (the design is deterministic for a seed, so a decision
lost with a torn line is made again the same).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pandas as pd

from labcore.core.locations import F_MAX, GRIPPERS, LOCATIONS_BY_NAME
from labcore.models import physics_session
from labcore.stages import next_grasp
from labcore.stages.measurement_model import Calibration
from labcore.stages.next_grasp import Decision
from labcore.stages.physics_estimation import PhysicsSettings
from labcore.stages.surrogate import SurrogateTable

from .probe import ProbeAborted, RawLog


def decisions_path(log_path: str | Path) -> Path:
    """The decisions beside the measurement table: ``run.csv`` -> ``run.csv.adaptive.jsonl``."""
    p = Path(log_path)
    return p.with_name(p.name + ".adaptive.jsonl")


# -- which grasps the table holds ---------------------------------------------------------------
def block(k: int, repetitions: int) -> range:
    """The repetition numbers of a group's k-th grasp (k = 1, 2, …)."""
    return range((k - 1) * repetitions + 1, k * repetitions + 1)


def grasps_done(readings: pd.DataFrame, repetitions: int) -> tuple[dict[str, int], tuple[str, int] | None]:
    """(group -> complete grasps, the grasp a crash cut as (group, k) or None) of one sample's
    readings. A grasp is complete when both jaws of each of its repetitions are logged."""
    jaws: dict[str, dict[int, int]] = {}
    for loc, rep in zip(readings["location"], readings["repetition"]):
        per = jaws.setdefault(LOCATIONS_BY_NAME[loc].group.name, {})
        per[int(rep)] = per.get(int(rep), 0) + 1
    done, cut = {}, None
    for g, per in jaws.items():
        top = (max(per) - 1) // repetitions + 1
        complete = [k for k in range(1, top + 1) if all(per.get(r) == 2 for r in block(k, repetitions))]
        done[g] = len(complete)
        if len(complete) < top and cut is None:  # grasps run one after the other: one is cut at most
            cut = (g, next(k for k in range(1, top + 1) if k not in complete))
    return {g: n for g, n in done.items() if n}, cut


# -- the decision -------------------------------------------------------------------------------
@dataclass
class Decider:
    """Stage 2 (physics, through ``calibration`` and the gripper's surrogate table, as ``next``
    runs it) on one sample's readings, then ``next_grasp.decide``."""

    calibration: Calibration
    gripper: str
    max_grasps: int = next_grasp.DEFAULT_MAX_GRASPS
    draws: int = next_grasp.DEFAULT_DRAWS
    seed: int = 0
    table_path: str | None = None  # None: the gripper's built-in table
    settings: PhysicsSettings = field(default_factory=lambda: PhysicsSettings(use_mass=False))
    _table: SurrogateTable | None = None

    @property
    def table(self) -> SurrogateTable:
        if self._table is None:
            self._table = physics_session.table_for(self.gripper, self.table_path)[0]
        return self._table

    @property
    def candidates(self) -> list[str]:
        """The groups the design may pick: those the surrogate table covers."""
        return list(self.table.groups)

    def identity(self) -> dict:
        """What makes two adaptive runs decide alike (``hardware.probe_log``'s identity)."""
        return {"max_grasps": self.max_grasps, "draws": self.draws, "seed": self.seed,
                "surrogate": self.table.content_hash, "model_calibration": self.calibration.to_dict()}

    def prepare(self) -> None:
        """Build the surrogate's interpolants at this measurement model's E once, before the arm
        moves: the first stage 2 would otherwise pay for them (about 0.9 s on 2 cores) inside a
        decision. They are kept with the table (the built-in one is loaded once per process;
        a ``table_path`` is read again by each stage 2, so nothing is kept for it)."""
        if self.table_path is not None:
            return
        model = physics_session.model_for(self.calibration, self.gripper)[0]
        for family in [*self.table.families, "none"]:
            for group in self.table.groups:
                if self.table.supports(family, group):
                    self.table.evaluator(family, group, model.e_mpa, F_MAX)

    def decide(self, readings: pd.DataFrame, squeezed: dict[str, int]) -> Decision:
        t0 = time.perf_counter()
        if not squeezed:
            d = next_grasp.first_decision(self.table)
        else:
            (e,) = physics_session.estimate_physics_samples(readings, {}, self.calibration, self.table_path,
                                                            settings=self.settings)
            d = next_grasp.decide(e.result, self.table, GRIPPERS[self.gripper], squeezed, self.max_grasps,
                                  draws=self.draws, seed=self.seed)
            d.notes = list(dict.fromkeys(e.notes + d.notes))
        d.seconds = time.perf_counter() - t0
        return d


# -- the loop -----------------------------------------------------------------------------------
def history(logged: list[dict], acted: int) -> list[Decision]:
    """The logged decisions of the grasps already taken (steps 1 … ``acted``, the last made on
    each), in order: what an earlier start decided and did."""
    by_step = {}
    for r in logged:
        d = Decision.from_dict(r["decision"])
        if d.step <= acted and d.chosen is not None:
            by_step[d.step] = d
    return [by_step[k] for k in sorted(by_step)]


OnDecision = Callable[[Decision, bool], None]  # (decision, taken from the log of an earlier start)


@dataclass
class AdaptiveProbe:
    """The adaptive loop around a probe routine. ``probe`` is a ``ProbeRun`` (or anything with
    its ``log``, ``sample``, ``settings.repetitions``, ``progress`` and ``run(groups,
    repetitions)``: the tests' fake); ``gripper`` the bench's gripper name."""

    probe: object
    decider: Decider
    gripper: str
    on_decision: OnDecision | None = None
    decisions: list[Decision] = field(default_factory=list)

    def __post_init__(self):
        self.file = RawLog(decisions_path(self.probe.log.path))

    @property
    def repetitions(self) -> int:
        return self.probe.settings.repetitions

    def readings(self) -> pd.DataFrame:
        df = self.probe.log.readings()
        return df[(df["sample"] == self.probe.sample) & (df["gripper"] == self.gripper)]

    def run(self) -> list[Decision]:
        """Probe until a decision stops the run; the decisions in order (those of an earlier
        start, taken from the log, first)."""
        logged = self.file.records()
        self.decider.prepare()
        squeezed, cut = grasps_done(self.readings(), self.repetitions)
        for d in history(logged, sum(squeezed.values()) + (cut is not None)):
            self._emit(d, True)
        while True:
            squeezed, cut = grasps_done(self.readings(), self.repetitions)
            if cut is not None:  # a crash cut this grasp: finish it, as it was decided
                self._squeeze(*cut, sum(squeezed.values()))
                continue
            d = self._decision(squeezed, logged)
            if d.stops:
                return self.decisions
            self._squeeze(d.chosen, squeezed.get(d.chosen, 0) + 1, sum(squeezed.values()))

    def _emit(self, d: Decision, from_log: bool) -> None:
        self.decisions.append(d)
        if self.on_decision is not None:
            self.on_decision(d, from_log)

    def _basis(self, squeezed: dict[str, int]) -> dict:
        return {"squeezed": dict(sorted(squeezed.items())), "max_grasps": self.decider.max_grasps}

    def _decision(self, squeezed: dict[str, int], logged: list[dict]) -> Decision:
        """The decision on these grasps: from the log when one was made on the same grasps and
        budget (what was acted on, said as it was), else made now and logged before acting."""
        basis = self._basis(squeezed)
        old = next((r for r in reversed(logged) if r.get("basis") == basis), None)
        if old is not None:
            d = Decision.from_dict(old["decision"])
        else:
            d = self.decider.decide(self.readings(), squeezed)
            self.file.append({"basis": basis, "decision": d.to_dict()})
        self._emit(d, old is not None)
        return d

    def _squeeze(self, group: str, k: int, grasps_before: int) -> None:
        """The k-th grasp of ``group`` through the probe routine; its progress counted over the
        whole budget."""
        reps = self.repetitions
        inner = self.probe.progress
        total = max(self.decider.max_grasps, grasps_before + 1) * reps
        if inner is not None:
            self.probe.progress = lambda i, n, text: inner(grasps_before * reps + i, total,
                                                           f"grasp {grasps_before + 1} ({group}): {text}")
        try:
            self.probe.run([group], repetitions=block(k, reps))
        finally:
            self.probe.progress = inner
        if grasps_done(self.readings(), reps)[0].get(group, 0) < k:  # never loop on a grasp that logs nothing
            raise ProbeAborted(f"{group}: grasp {k} ended without its {reps} repetitions logged in "
                               f"{self.probe.log.path}")
