"""Stage 1's baseline table (method.md §4) from FEM, with the cube's symmetries exploited.

Hypotheses (``baseline_hypotheses``): the reference cavity of each family with its
placement variants — ``none``, ``sphere``, ``cube`` once each; the 40 × 30 × 40 cuboid with
its short axis along X, Y or Z; the pyramid (base 40 × 40, height 40, base centre 20 mm from
the origin) with its apex along ±X, ±Y, ±Z — 12 hypotheses × 27 location groups × 2 jaws.

Per (hypothesis, group), one grasp gives both jaws (method.md §3), meshed once and loaded
twice: ``F_B`` = jaw force at the total squeeze 2·h_flat (the analytic h_flat per jaw), then
``h_B`` = each jaw's depth at F_MAX (force-controlled).

Symmetry. The cube and the set of 27 groups are invariant under the 48 signed axis
permutations T (rotations and mirrors of the cube). A grasp of cavity C at group g has the
same force as the grasp of T(C) at T(g), and the same jaw depths, swapped when T flips the
squeeze axis. Planning walks the (hypothesis, group) pairs in order and solves a pair only
if no T maps it onto a pair already planned. This covers at once the mirror symmetries of
one cavity (X:edge:+Y vs X:edge:-Y of the sphere), the rotations between placement variants
(cuboid short axis X vs Y vs Z; the six pyramid orientations) and the rotations between
squeeze axes: the 324 grasps of the table take 27 solves. The mapping is exact in the
continuum; on a mesh, a rotated cavity would be meshed differently, so the mapped entries
agree with direct solves only within the discretisation error.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from labcore.core.cavities import PAPER_FAMILIES, Cavity, Cuboid, Ellipsoid, Pyramid
from labcore.core.reference import ELLIPSOID_HYPOTHESIS, REFERENCE_CUBES
from labcore.core.locations import GROUPS, LocationGroup, as_gripper

from .batch import GraspTask, Progress, run_batch
from .fem import Material

AXES = "XYZ"
#: [choice] the force-controlled search for h_B stops at this total squeeze (12.5 mm per jaw,
#: half the cube's half-side, about twice the deepest measured depth). A hypothesis that is
#: still below F_MAX there (the 40 mm cube cavity squeezed off-centre: its 5 mm walls
#: buckle, the tangent turns indefinite and the solve crawls) gets its h_B extrapolated
#: along the secant and flagged; the depth term of E is insensitive there
#: (((h_flat − h_B)/h_B)² changes by ~0.01 per mm at h_B ≈ 13 mm).
MAX_SQUEEZE_MM = 25.0


# -- signed axis permutations ------------------------------------------------------------------
@dataclass(frozen=True)
class Transform:
    """x' = T x with x'[perm[i]] = signs[i] · x[i] (a rotation or mirror of the cube)."""

    perm: tuple[int, int, int] = (0, 1, 2)
    signs: tuple[int, int, int] = (1, 1, 1)

    @property
    def is_identity(self) -> bool:
        return self.perm == (0, 1, 2) and self.signs == (1, 1, 1)

    def matrix(self) -> np.ndarray:
        m = np.zeros((3, 3))
        for i in range(3):
            m[self.perm[i], i] = self.signs[i]
        return m

    def point(self, p) -> tuple[float, float, float]:
        q = [0.0, 0.0, 0.0]
        for i in range(3):
            q[self.perm[i]] = self.signs[i] * float(p[i]) + 0.0  # +0.0: no negative zeros
        return tuple(q)

    def half_lengths(self, h) -> tuple[float, float, float]:
        q = [0.0, 0.0, 0.0]
        for i in range(3):
            q[self.perm[i]] = float(h[i])
        return tuple(q)

    def group(self, g: LocationGroup) -> tuple[LocationGroup, bool]:
        """The mapped group and whether its jaws are swapped (the +A jaw lands on face −A')."""
        d = None
        if g.direction is not None:
            a, s = g.direction
            d = (self.perm[a], s * self.signs[a])
        return LocationGroup(self.perm[g.axis], g.kind, d), self.signs[g.axis] < 0

    def cavity(self, c: Cavity) -> Cavity:
        return c.permuted(self.perm, self.signs)

    def name(self) -> str:
        return ",".join(f"{'+' if self.signs[i] > 0 else '-'}{AXES[self.perm[i]]}" for i in range(3))


def cube_symmetries() -> list[Transform]:
    """The 48 signed permutations, the identity first."""
    out = [Transform((0, 1, 2), (1, 1, 1))]
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            t = Transform(tuple(perm), tuple(signs))
            if not t.is_identity:
                out.append(t)
    return out


def geometry_key(c: Cavity, digits: int = 9) -> tuple:
    """Hashable description of the cavity *shape* (family-independent: a cube equals the
    cuboid of the same box), rounded so that transformed copies compare equal."""
    return c.shape_key(digits)


# -- hypotheses -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Hypothesis:
    name: str
    family: str
    cavity: Cavity


def baseline_hypotheses(families=PAPER_FAMILIES) -> list[Hypothesis]:
    """The reference cavities of ``families`` with their placement variants (12 hypotheses for
    the paper's five); the reference placement of each family comes first, so it is the one
    that gets solved."""
    unknown = sorted(set(families) - set(_HYPOTHESES))
    if unknown:
        raise ValueError(f"no stage-1 hypotheses for {', '.join(map(repr, unknown))} "
                         f"(known: {', '.join(_HYPOTHESES)})")
    return [h for f in families for h in _HYPOTHESES[f]()]


def _none() -> list[Hypothesis]:
    return [Hypothesis("none", "none", REFERENCE_CUBES["M_full"].cavity)]


def _sphere() -> list[Hypothesis]:
    return [Hypothesis("sphere", "sphere", REFERENCE_CUBES["M_sphere"].cavity)]


def _cube() -> list[Hypothesis]:
    return [Hypothesis("cube", "cube", REFERENCE_CUBES["M_cube"].cavity)]


def _cuboid() -> list[Hypothesis]:
    cub: Cuboid = REFERENCE_CUBES["M_cuboid"].cavity  # 40 x 30 x 40: short axis Y
    out = []
    for a in (1, 0, 2):
        h = [cub.ax] * 3
        h[a] = cub.ay
        out.append(Hypothesis(f"cuboid:short={AXES[a]}", "cuboid", Cuboid(*h)))
    return out


def _pyramid() -> list[Hypothesis]:
    pyr: Pyramid = REFERENCE_CUBES["M_pyramid"].cavity  # apex +Y, base centre at y = -20
    out = []
    for axis, sign in [(1, 1), (1, -1), (0, 1), (0, -1), (2, 1), (2, -1)]:
        o = ("+" if sign > 0 else "-") + AXES[axis]
        out.append(Hypothesis(f"pyramid:apex={o}", "pyramid",
                              Pyramid(c=-sign * abs(pyr.c), b1=pyr.b1, b2=pyr.b2, h=pyr.h, axis=axis, sign=sign)))
    return out


def _ellipsoid() -> list[Hypothesis]:
    """The six assignments of the three semi-axes to X, Y, Z (the symmetry plan solves the
    grasps of one and maps the others)."""
    e = ELLIPSOID_HYPOTHESIS
    out = []
    for perm in itertools.permutations(range(3)):
        c = Ellipsoid(*(e.half_lengths[list(perm)]))
        out.append(Hypothesis(str(c), "ellipsoid", c))
    return out


_HYPOTHESES = {"none": _none, "sphere": _sphere, "cube": _cube, "cuboid": _cuboid, "pyramid": _pyramid,
               "ellipsoid": _ellipsoid}


# -- planning ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Entry:
    hypothesis: str
    family: str
    group: str
    solve: int  # index into BaselinePlan.solves
    swapped: bool  # jaws swapped relative to the solved grasp
    transform: str  # the map from this grasp to the solved one


@dataclass
class BaselinePlan:
    solves: list[tuple[Cavity, LocationGroup]]  # unique grasps to solve
    entries: list[Entry]  # one per (hypothesis, group)

    @property
    def n_unique(self) -> int:
        return len(self.solves)


def plan_baseline(hypotheses=None, groups=None, use_symmetry: bool = True) -> BaselinePlan:
    """Which grasps to solve, and how each (hypothesis, group) maps onto one of them."""
    hypotheses = baseline_hypotheses() if hypotheses is None else list(hypotheses)
    groups = list(GROUPS) if groups is None else list(groups)
    transforms = cube_symmetries() if use_symmetry else [Transform()]
    solves: list[tuple[Cavity, LocationGroup]] = []
    index: dict[tuple, int] = {}
    entries = []
    for hyp in hypotheses:
        for g in groups:
            found = None
            for t in transforms:
                g2, swapped = t.group(g)
                k = (geometry_key(t.cavity(hyp.cavity)), g2.name)
                if k in index:
                    found = Entry(hyp.name, hyp.family, g.name, index[k], swapped, t.name())
                    break
            if found is None:
                index[(geometry_key(hyp.cavity), g.name)] = len(solves)
                found = Entry(hyp.name, hyp.family, g.name, len(solves), False, Transform().name())
                solves.append((hyp.cavity, g))
            entries.append(found)
    return BaselinePlan(solves, entries)


# -- the table ----------------------------------------------------------------------------------------
@dataclass
class BaselineResult:
    table: pd.DataFrame  # hypothesis, family, location, force_n, depth_mm (+ group, solve, swapped, …)
    plan: BaselinePlan
    h_flat_mm: float
    f_max_n: float
    seconds: float
    solved: int  # unique grasps actually solved now (the rest came from the cache)
    cached: int
    backend: str
    solves: list[dict] = field(default_factory=list)  # per unique grasp: F_B, depths, timings
    max_squeeze_mm: float | None = MAX_SQUEEZE_MM

    @property
    def n_unique(self) -> int:
        return self.plan.n_unique

    def summary(self) -> dict:
        return {"unique_solves": self.n_unique, "entries": len(self.plan.entries), "rows": len(self.table),
                "solved_now": self.solved, "from_cache": self.cached, "seconds": self.seconds,
                "backend": self.backend, "h_flat_mm": self.h_flat_mm, "f_max_n": self.f_max_n,
                "max_squeeze_mm": self.max_squeeze_mm,
                "extrapolated_solves": sum(1 for s in self.solves if s.get("h_B_extrapolated"))}


def baseline_tasks(plan: BaselinePlan, gripper, h_flat_mm: float, f_max_n: float, settings=None, material=None,
                   solver=None, max_squeeze_mm: float | None = MAX_SQUEEZE_MM):
    loads = (("squeeze", 2.0 * h_flat_mm), ("force", f_max_n))
    return [GraspTask(c, gripper.name, g.name, loads, settings, material, solver, label=f"{c} {g.name}",
                      max_squeeze_mm=max_squeeze_mm)
            for c, g in plan.solves]


def build_baseline_table(gripper="G20", settings=None, material=None, solver=None, *, cache=True,
                         scheduler=None, workers: int | None = None, progress: Progress | None = None, use_symmetry: bool = True,
                         hypotheses=None, groups=None, runner=None,
                         max_squeeze_mm: float | None = MAX_SQUEEZE_MM) -> BaselineResult:
    """Solve the unique grasps (batched, cached) and expand them to the full table.

    ``runner(tasks) -> BatchResult`` replaces the batch runner (tests use an analytic fake).
    Raises ``RuntimeError`` listing the grasps that failed (the table must be complete).
    """
    g = as_gripper(gripper)
    material = material or Material()
    h_flat = g.h_flat(material.E, material.nu)
    plan = plan_baseline(hypotheses, groups, use_symmetry)
    tasks = baseline_tasks(plan, g, h_flat, g.f_max_n, settings, material, solver, max_squeeze_mm)
    t0 = time.perf_counter()
    if runner is None:
        res = run_batch(tasks, cache=cache, scheduler=scheduler, workers=workers, progress=progress)
    else:
        res = runner(tasks)
    res.raise_errors()
    rows = []
    for e in plan.entries:
        rec_f, rec_h = res.outcomes[e.solve].records
        for sign in (1, -1):
            jaw_plus = (sign > 0) != e.swapped
            rows.append({
                "hypothesis": e.hypothesis, "family": e.family,
                "location": ("+" if sign > 0 else "-") + e.group,
                "force_n": rec_f.force_n,
                "depth_mm": rec_h.depth_plus_mm if jaw_plus else rec_h.depth_minus_mm,
                "group": e.group, "solve": e.solve, "swapped": e.swapped, "transform": e.transform,
                "depth_extrapolated": bool(getattr(rec_h, "extrapolated", False)),
            })
    table = pd.DataFrame(rows)
    solves = []
    for (c, grp), o in zip(plan.solves, res.outcomes):
        rf, rh = o.records
        solves.append({"cavity": str(c), "group": grp.name, "F_B_n": rf.force_n, "squeeze_B_mm": rf.squeeze_mm,
                       "h_B_plus_mm": rh.depth_plus_mm, "h_B_minus_mm": rh.depth_minus_mm,
                       "model": rf.model, "elements": rf.elements,
                       "h_B_extrapolated": bool(getattr(rh, "extrapolated", False)),
                       "h_B_note": getattr(rh, "note", ""),
                       "newton_iterations": rh.newton_iterations,  # cumulative over both loads
                       "cached": o.cached, "seconds": o.seconds})
    return BaselineResult(table, plan, h_flat, g.f_max_n, time.perf_counter() - t0, res.solved_tasks,
                          res.cached_tasks, res.backend, solves, max_squeeze_mm)
