"""Stage 3 — correction of the estimate with a forward simulator (method.md §6).

The estimated geometry replays every measured grasp (depth-controlled); the force ratio
against the homogeneous cube at its baseline depth says, per squeeze axis, whether the
estimate is too soft (ratio < 1: cavity too large) or too stiff. A robust (IRLS, Huber)
mean of the log ratios per axis gives a scale per axis, applied within the family.

The simulator is a small interface (``Simulator``): the FEM engine in ``sim`` implements it,
and ``InfluenceSimulator`` below is an analytic stand-in for tests and dry runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .estimation import Observation, influence
from ..core.cavities import W_MIN, Cavity, NoCavity
from ..core.locations import Gripper, LocationGroup


class Simulator(Protocol):
    """What stage 3 needs of a forward model."""

    def force_at_squeeze(self, cavity: Cavity, gripper: Gripper, group: LocationGroup, squeeze_mm: float) -> float:
        """Jaw force (N) when the two jaws of ``group`` close by ``squeeze_mm`` in total."""
        ...


@runtime_checkable
class BatchSimulator(Simulator, Protocol):
    """A simulator that can solve many grasps at once ahead of the sequential calls
    (``sim.FemSimulator``); ``requests`` are (cavity, gripper, group, 'squeeze'|'force', value)."""

    def prefetch(self, requests, progress=None):
        ...


@dataclass(frozen=True)
class InfluenceSimulator:
    """Analytic stand-in: a linear spring per grasp whose compliance is the influence model,
    F = k · squeeze / ρ̂(θ, ψ) with ρ̂ averaged over the two jaws. Not physics, but it has the
    right signs and monotonicity, so stage 3 can be tested without FEM."""

    stiffness_n_per_mm: float = 9.8 / 2  # per total squeeze ≈ the FEM homogeneous F/d (fem.md)
    psi: float = 3.0
    lambda_b: float = 3.0

    def force_at_squeeze(self, cavity, gripper, group, squeeze_mm):
        pts = np.stack([loc.point(gripper) for loc in group.locations()])[:, None, :]
        rho = influence(cavity, self.psi, pts, self.lambda_b).mean()
        return float(self.stiffness_n_per_mm * squeeze_mm / rho)


@dataclass(frozen=True)
class CorrectionSettings:
    delta_c: float = 0.30  # Huber threshold of the IRLS mean
    clip_c: float = 1.0  # |log ratio| clip [choice: a factor e per step at most]
    irls_iterations: int = 50
    irls_tol: float = 1e-10
    collapse_eta: float = 0.02  # |η| below this counts as a collapsed axis signal
    w_min: float = W_MIN


def irls_mean(x: np.ndarray, delta: float, iterations: int = 50, tol: float = 1e-10) -> tuple[float, np.ndarray, list[float]]:
    """Robust mean by IRLS with Huber weights ω_i = δ / max(δ, |x_i − η|), started at the median."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return 0.0, np.zeros(0), [0.0]
    eta = float(np.median(x))
    history = [eta]
    w = np.ones_like(x)
    for _ in range(iterations):
        w = delta / np.maximum(delta, np.abs(x - eta))
        new = float(np.sum(w * x) / np.sum(w))
        history.append(new)
        if abs(new - eta) < tol:
            eta = new
            break
        eta = new
    return eta, w, history


@dataclass
class GraspReplay:
    group: str
    squeeze_mm: float
    baseline_squeeze_mm: float
    force_n: float
    reference_force_n: float

    @property
    def ratio(self) -> float:
        return self.force_n / self.reference_force_n


@dataclass
class CorrectionStep:
    cavity_before: Cavity
    cavity_after: Cavity
    replays: list[GraspReplay]
    eta: dict[str, float]  # per axis 'X', 'Y', 'Z'
    scales: dict[str, float]
    weights: dict[str, float]  # IRLS weight per location
    pinned: list[str]  # axes held at a feasibility bound
    redistributed: bool


@dataclass
class CorrectionResult:
    cavity: Cavity
    steps: list[CorrectionStep] = field(default_factory=list)


# -- one correction step ------------------------------------------------------------------
def replay_loads(obs: list[Observation]) -> list[tuple[LocationGroup, float, float]]:
    """(group, measured squeeze, baseline squeeze) of every measured grasp, in mm (both jaws).
    ValueError when a grasp lacks one of its jaws."""
    by_group: dict[LocationGroup, dict[int, Observation]] = {}
    for o in obs:
        by_group.setdefault(o.location.group, {})[o.location.sign] = o
    out = []
    for group, jaws in by_group.items():
        if set(jaws) != {1, -1}:
            raise ValueError(f"grasp {group.name} needs both jaws measured to be replayed")
        out.append((group, jaws[1].depth_mm + jaws[-1].depth_mm, jaws[1].baseline_mm + jaws[-1].baseline_mm))
    return out


def replay(cavity: Cavity, obs: list[Observation], gripper: Gripper, simulator: Simulator) -> dict[LocationGroup, GraspReplay]:
    """Replay every measured grasp with ``cavity`` and with the homogeneous cube at baseline."""
    out = {}
    for group, squeeze, base in replay_loads(obs):
        f = simulator.force_at_squeeze(cavity, gripper, group, squeeze)
        f_ref = simulator.force_at_squeeze(NoCavity(), gripper, group, base)
        if not (f_ref > 0 and math.isfinite(f)):
            raise ValueError(f"simulator returned an unusable force for {group.name}: F={f}, F_ref={f_ref}")
        out[group] = GraspReplay(group.name, squeeze, base, max(f, 1e-12), f_ref)
    return out


def _axis_scales(obs, replays, settings) -> tuple[dict[int, float], dict[str, float], float]:
    """η per axis from the clipped log ratios of its locations; also the pooled η of all."""
    eta, weights = {}, {}
    all_x = []
    for axis in range(3):
        locs = [o.location for o in obs if o.location.axis == axis]
        if not locs:
            continue
        x = np.clip([math.log(replays[loc.group].ratio) for loc in locs], -settings.clip_c, settings.clip_c)
        all_x.extend(x)
        e, w, _ = irls_mean(x, settings.delta_c, settings.irls_iterations, settings.irls_tol)
        eta[axis] = e
        weights.update({loc.name: float(wi) for loc, wi in zip(locs, w)})
    pooled, _, _ = irls_mean(np.array(all_x), settings.delta_c, settings.irls_iterations, settings.irls_tol)
    return eta, weights, pooled


def correction_step(cavity: Cavity, obs: list[Observation], gripper: Gripper, simulator: Simulator,
                    settings: CorrectionSettings | None = None) -> CorrectionStep:
    settings = settings or CorrectionSettings()
    replays = replay(cavity, obs, gripper, simulator)
    eta, weights, pooled = _axis_scales(obs, replays, settings)
    first, pinned = cavity.scaled({a: math.exp(e) for a, e in eta.items()}, settings.w_min)
    # An axis pinned at a bound whose own signal collapsed cannot carry the discrepancy that
    # remains in the pooled ratio: hand it to the free axes (method.md §6.4).
    collapsed = [a for a in set(pinned) if abs(eta.get(a, 0.0)) < settings.collapse_eta]
    free = [a for a in eta if a not in pinned]
    redistributed = False
    if collapsed and free and abs(pooled) >= settings.collapse_eta:
        missing = pooled * len(eta) - sum(eta.values())
        eta = {a: (e + missing / len(free) if a in free else e) for a, e in eta.items()}
        first, pinned = cavity.scaled({a: math.exp(e) for a, e in eta.items()}, settings.w_min)
        redistributed = True
    names = "XYZ"
    return CorrectionStep(
        cavity_before=cavity, cavity_after=first,
        replays=[replays[g] for g in sorted(replays)],
        eta={names[a]: e for a, e in eta.items()},
        scales={names[a]: math.exp(e) for a, e in eta.items()},
        weights=weights, pinned=sorted({names[a] for a in pinned}), redistributed=redistributed,
    )


def correct(cavity: Cavity, obs: list[Observation], gripper: Gripper, simulator: Simulator,
            settings: CorrectionSettings | None = None, iterations: int = 1, tol: float = 0.01,
            progress=None) -> CorrectionResult:
    """Stage 3. ``iterations=1`` is the paper's single pass; more iterate FEM-in-the-loop
    (method.md §7) until every |log ratio| is below ``tol``, or until a step's cavity is one
    the simulator cannot replay (that cavity is the result; its replay fails again later).

    ``progress(step, more)`` is called after each step; ``more`` says whether another step
    follows (a caller may then start that step's grasps early)."""
    if isinstance(cavity, NoCavity):
        return CorrectionResult(cavity)  # nothing to scale: the family never changes here
    result = CorrectionResult(cavity)
    n = max(1, iterations)
    for i in range(n):
        try:
            step = correction_step(result.cavity, obs, gripper, simulator, settings)
        except (RuntimeError, ValueError):  # sim.ConvergenceError is a RuntimeError
            if not result.steps:
                raise  # the estimate itself has no replay: nothing to correct from
            break  # the last step's cavity has no replay: the caller's fit check says so
        result.steps.append(step)
        result.cavity = step.cavity_after
        converged = all(abs(math.log(r.ratio)) < tol for r in step.replays)
        if progress is not None:
            progress(step, not converged and i + 1 < n)
        if converged:
            break
    return result
