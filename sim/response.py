"""Force–squeeze response curves of one grasp, and the depth at any force for any E.

A *response curve* is the grasp of (cavity, gripper, location group) driven along a ladder
of jaw forces on one mesh, each load restarting from the last (``sim.batch.GraspTask``,
every load one cache entry). It holds, per rung, the force, both depths in the cube's frame
and the total squeeze, plus the flag of a rung whose depth had to be extrapolated (a thin
wall buckling before the force is reached, see ``sim.grasp.solve_to_force``).

Why curves and not points: with ν fixed, the compressible Neo-Hookean stress is linear in E
(μ and K both ∝ E), so at a fixed squeeze F(s; E) = (E/E0)·F(s; E0) exactly. One curve at
E0 therefore gives the depths at force F for every E: read it at F·E0/E. Sealed air (p0
absolute) breaks that scaling: an air curve holds only for its own E
(``ResponseCurve.scalable`` is False), and callers interpolate between curves at several E.

    curve = response_curve(cavity, "G20", "X:center")           # cached, E0 = 0.25 MPa
    d_plus, d_minus = curve.depths_at(7.5, e_mpa=0.56)
    curves = response_curves([(cav, "G20", "X:center"), ...], workers=2)   # fanned out

Interpolation between rungs is monotone (PCHIP in force through the origin), so the depth
never overshoots between two solved states. Beyond the last rung the curve is continued
along the secant of its last two rungs and the result is flagged as extrapolated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import PchipInterpolator

from labcore.core.locations import parse_group

from .baseline import Hypothesis, plan_baseline
from .batch import GraspTask, run_batch
from .fem import Material
from .mesh import MeshSettings

E0_MPA = 0.25  # the reference modulus of the stored curves (method.md §1)
#: jaw forces (N) of the ladder at E0. The depth at 7.5 N is read at 7.5·E0/E, so the
#: ladder covers E from 7.5·0.25/9.5 = 0.2 MPa upward (stiffer is read low on the curve).
FORCE_LADDER_N = (1.0, 2.0, 3.0, 4.5, 6.0, 7.5, 9.5)
#: a force rung never squeezes beyond this (mm, total); past it the depth is extrapolated
MAX_SQUEEZE_MM = 30.0


@dataclass
class ResponseCurve:
    """Solved rungs of one grasp (force ascending), at modulus ``e_mpa`` (with air: only there)."""

    cavity: str
    gripper: str
    group: str
    e_mpa: float
    sealed_air: bool
    force_n: np.ndarray  # (k,) jaw force of each rung
    depth_plus_mm: np.ndarray  # (k,)
    depth_minus_mm: np.ndarray  # (k,)
    squeeze_mm: np.ndarray  # (k,)
    extrapolated: np.ndarray  # (k,) bool
    failed: list = field(default_factory=list)  # (force, error) of rungs with no result
    #: the splines of ``_interp`` and the rungs they were built from (built once per curve)
    _splines: tuple | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def scalable(self) -> bool:
        """True when F ∝ E at fixed squeeze (no sealed air): one curve serves every E."""
        return not self.sealed_air

    @property
    def max_force_n(self) -> float:
        return float(self.force_n[-1]) if len(self.force_n) else 0.0

    def _interp(self):
        # built once and kept while the rungs are the same: a calibration reads every curve at
        # each least-squares step, and building the two PCHIPs cost more than reading them
        key = (self.force_n.tobytes(), self.depth_plus_mm.tobytes(), self.depth_minus_mm.tobytes())
        if self._splines is None or self._splines[0] != key:
            f = np.concatenate([[0.0], self.force_n])
            ys = [np.concatenate([[0.0], y]) for y in (self.depth_plus_mm, self.depth_minus_mm)]
            self._splines = (key, (f, [PchipInterpolator(f, y, extrapolate=False) for y in ys], ys))
        return self._splines[1]

    def depths_at(self, force_n, e_mpa: float | None = None):
        """(depth₊, depth₋, extrapolated) in mm at jaw force ``force_n`` (scalar or array)
        for modulus ``e_mpa`` (default: the curve's own). Raises ValueError for another E
        on a curve that is not scalable (sealed air)."""
        e = self.e_mpa if e_mpa is None else float(e_mpa)
        if not self.scalable and not math.isclose(e, self.e_mpa, rel_tol=1e-9):
            raise ValueError(f"a sealed-air curve holds only at its own E ({self.e_mpa} MPa), not {e}")
        if len(self.force_n) < 2:
            raise ValueError(f"{self.cavity} {self.gripper} {self.group}: fewer than two solved rungs")
        q = np.asarray(force_n, float) * (self.e_mpa / e)  # the same squeeze at the curve's E
        f, splines, ys = self._interp()
        out = []
        for spl, y in zip(splines, ys):
            v = spl(np.clip(q, 0.0, f[-1]))
            slope = (y[-1] - y[-2]) / (f[-1] - f[-2])
            out.append(np.where(q > f[-1], y[-1] + (q - f[-1]) * slope, v))
        flag = (q > f[-1]) | self._flag_at(q)
        return out[0], out[1], flag

    def _flag_at(self, q):
        """A force at or above the first extrapolated rung inherits its flag."""
        bad = self.force_n[self.extrapolated]
        return np.asarray(q) >= (bad.min() if bad.size else np.inf) - 1e-12

    def squeeze_at(self, force_n, e_mpa: float | None = None):
        dp, dm, flag = self.depths_at(force_n, e_mpa)
        return dp + dm, flag

    def to_dict(self) -> dict:
        return {"cavity": self.cavity, "gripper": self.gripper, "group": self.group, "e_mpa": self.e_mpa,
                "sealed_air": self.sealed_air, "force_n": self.force_n.tolist(),
                "depth_plus_mm": self.depth_plus_mm.tolist(), "depth_minus_mm": self.depth_minus_mm.tolist(),
                "squeeze_mm": self.squeeze_mm.tolist(), "extrapolated": self.extrapolated.tolist(),
                "failed": [list(x) for x in self.failed]}


def curve_task(cavity, gripper, group, settings: MeshSettings | None = None, material: Material | None = None,
               ladder=FORCE_LADDER_N, max_squeeze_mm: float | None = MAX_SQUEEZE_MM, label: str = "") -> GraspTask:
    """The batch task of one response curve: the force ladder on one mesh."""
    return GraspTask(cavity, gripper, group, tuple(("force", float(f)) for f in ladder), settings,
                     material or Material(E=E0_MPA), max_squeeze_mm=max_squeeze_mm,
                     label=label or f"curve {cavity} {gripper} {group}")


def curve_from_outcome(outcome) -> ResponseCurve:
    """A ``ResponseCurve`` from a ``sim.batch.TaskOutcome`` of ``curve_task`` (failed rungs
    are listed in ``failed`` and left out of the curve; rungs after a failure are kept,
    since each restarts from a fresh mesh)."""
    t = outcome.task
    rows, failed = [], []
    for (kind, value), rec in zip(t.loads, outcome.records):
        if rec is None:
            failed.append((value, outcome.error or "failed"))
            continue
        rows.append((rec.force_n, rec.depth_plus_mm, rec.depth_minus_mm, rec.squeeze_mm, bool(rec.extrapolated)))
    rows.sort()
    a = np.array(rows, dtype=float).reshape(-1, 5)
    mat = t.material
    return ResponseCurve(str(t.cavity), t.gripper, t.group, float(mat.E), bool(mat.sealed_air), a[:, 0], a[:, 1],
                         a[:, 2], a[:, 3], a[:, 4].astype(bool), failed)


def response_curves(requests, settings: MeshSettings | None = None, material: Material | None = None,
                    ladder=FORCE_LADDER_N, cache=True, workers: int | None = None, scheduler=None,
                    progress=None, max_squeeze_mm: float | None = MAX_SQUEEZE_MM) -> list[ResponseCurve]:
    """Curves for ``requests`` = [(cavity, gripper, group), ...], solved in parallel
    (``sim.batch.run_batch``: cached per rung, local processes or Dask)."""
    tasks = [curve_task(c, g, q, settings, material, ladder, max_squeeze_mm) for c, g, q in requests]
    res = run_batch(tasks, cache=cache, scheduler=scheduler, workers=workers, progress=progress)
    return [curve_from_outcome(o) for o in res.outcomes]


def response_curve(cavity, gripper, group, **kw) -> ResponseCurve:
    """One curve (see ``response_curves``), in this process by default."""
    kw.setdefault("workers", 1)
    return response_curves([(cavity, gripper, group)], **kw)[0]


@dataclass
class AirResponse:
    """Sealed-air responses of one grasp at several E: the air's share does not scale with E
    (p0 is absolute), so the depth at (F, E) is interpolated linearly in log E between the
    curves that bracket E, each read at its own E; outside their range the nearest two are
    continued linearly in log E and the result is flagged as extrapolated."""

    curves: list  # ResponseCurve with sealed_air, at distinct E

    def __post_init__(self):
        self.curves = sorted(self.curves, key=lambda c: c.e_mpa)
        if len(self.curves) < 2:
            raise ValueError("an AirResponse needs curves at two or more E")

    def depths_at(self, force_n, e_mpa: float):
        es = np.log([c.e_mpa for c in self.curves])
        x = math.log(e_mpa)
        k = int(np.clip(np.searchsorted(es, x) - 1, 0, len(es) - 2))
        a, b = self.curves[k], self.curves[k + 1]
        t = (x - es[k]) / (es[k + 1] - es[k])
        pa, ma, fa = a.depths_at(force_n)
        pb, mb, fb = b.depths_at(force_n)
        outside = x < es[0] - 1e-12 or x > es[-1] + 1e-12
        return (1 - t) * pa + t * pb, (1 - t) * ma + t * mb, fa | fb | outside


class FemResponseSimulator:
    """FEM readings for stage 3 (``labcore.stages.physics_correction.ResponseSimulator``): the
    response curve of each grasp of a cavity (the cube's symmetries shared, cached per rung),
    read at (F, E). ``ladder``: the rungs (N at E0) around F·E0/E."""

    def __init__(self, settings: MeshSettings | None = None, ladder=(2.0, 3.0, 4.5, 6.0), cache=True,
                 workers: int | None = None, scheduler=None, progress=None):
        self.settings, self.ladder, self.cache = settings, tuple(ladder), cache
        self.workers, self.scheduler, self.progress = workers, scheduler, progress
        self.curves_solved = 0

    def depths(self, cavity, gripper: str, groups, force_n: float, e_mpa: float) -> dict:
        plan = plan_baseline([Hypothesis("c", cavity.family, cavity)], [parse_group(g) for g in groups])
        curves = response_curves([(c, gripper, g.name) for c, g in plan.solves], self.settings, None, self.ladder,
                                 self.cache, self.workers, self.scheduler, self.progress)
        self.curves_solved += len(curves)
        out = {}
        for e in plan.entries:
            dp, dm, fl = curves[e.solve].depths_at(force_n, e_mpa)
            if e.swapped:
                dp, dm = dm, dp
            out[e.group] = (float(dp), float(dm), bool(np.any(fl)))
        return out
