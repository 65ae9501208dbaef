"""Public API: one parallel-jaw grasp of the cube, depth- or force-controlled.

    squeeze(cavity, gripper, group, squeeze_mm)   -> GraspResult   (impose the squeeze)
    squeeze_to_force(cavity, gripper, group, F)   -> GraspResult   (find the squeeze for F)

``GraspModel`` keeps the mesh and the solution so that several loads on the same grasp
(an F(d) curve, F at h_flat and then h at F_MAX) mesh once and restart from the last state.

Depth split (method.md §3): the squeeze s is imposed symmetrically (+A jaw by −s/2, −A jaw
by +s/2; equivalent to one jaw held up to a rigid translation). In the cube's own frame,
which follows the body's volume-weighted mean translation t along A,
depth₊ = s/2 + t and depth₋ = s/2 − t.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from labcore.core.cavities import SIDE
from labcore.core.locations import as_gripper, as_group

from .fem import ConvergenceError, Material, Problem, SolverSettings, Unstable, preload_solver_modules
from .mesh import (JawLayout, MeshSettings, TetMesh, boundary_faces, build_mesh, classify_faces,
                   mirror_full)

log = logging.getLogger(__name__)

FORCE_RTOL = 1e-3  # relative tolerance on the jaw force of a force-controlled load
#: The deepest total squeeze a grasp may reach (mm): the jaws stop 1 mm short of meeting.
MAX_TOTAL_SQUEEZE_MM = SIDE - 1.0


def _cells_near(cells, faces, max_cells=600):
    """Cells touching the given faces (subsampled evenly to at most ``max_cells``)."""
    touch = np.flatnonzero(np.isin(cells[:, :4], faces[:, :3]).any(axis=1))
    step = max(1, len(touch) // max_cells)
    return touch[::step]


def jaw_layout(gripper, group) -> JawLayout:
    """Jaw geometry of a labcore ``Gripper`` and ``LocationGroup`` (or their names)."""
    gripper, group = as_gripper(gripper), as_group(group)
    centers = tuple(tuple(float(v) for v in group.jaw_center(gripper, s)) for s in (+1, -1))
    return JawLayout(axis=int(group.axis), side=float(gripper.jaw_mm), centers=centers)


@dataclass
class GraspResult:
    """One solved grasp. Meshes are of the FULL cube (sub-models mirrored back)."""

    force_n: float  # axial reaction on one jaw (N)
    depth_plus_mm: float  # indentation of the +A jaw in the cube's frame
    depth_minus_mm: float  # indentation of the −A jaw
    squeeze_mm: float  # depth_plus + depth_minus
    axis: int
    gripper: str
    group: str
    cavity: str
    model: str  # 'full' | 'half' | 'quarter' | 'octant' (what was solved)
    elements: int  # of the solved (sub-)model
    nodes: int
    newton_iterations: int  # total, over all increments and secant steps
    mesh_settings: dict
    material: dict
    points: np.ndarray  # (n, 3) deformed node positions, full cube
    undeformed_points: np.ndarray  # (n, 3)
    cells: np.ndarray  # (m, 10) quadratic tets (felupe QuadraticTetra order)
    surface: np.ndarray  # (k, 3) boundary triangles (corner nodes), outward
    von_mises: np.ndarray  # (m,) per-element von Mises of the Cauchy stress (MPa)
    cavity_volume_mm3: float = math.nan  # deformed, whole cavity
    gauge_pressure_mpa: float = 0.0  # of the sealed air (0 when not sealed)
    timings: dict = field(default_factory=dict)
    linear_solver: str = ""

    @property
    def tets(self) -> np.ndarray:
        """(m, 4) corner-node tets."""
        return self.cells[:, :4]

    @property
    def displacement(self) -> np.ndarray:
        return self.points - self.undeformed_points

    def summary(self) -> dict:
        keys = ("force_n", "depth_plus_mm", "depth_minus_mm", "squeeze_mm", "model", "elements",
                "nodes", "newton_iterations", "group", "gripper", "cavity")
        return {k: getattr(self, k) for k in keys}


class GraspModel:
    """A meshed grasp that can be loaded repeatedly (each load restarts from the last)."""

    def __init__(self, cavity, gripper, group, settings: MeshSettings | None = None,
                 material: Material | None = None, solver: SolverSettings | None = None,
                 stick: bool = True, mesh: TetMesh | None = None):
        """``mesh`` (optional) replaces meshing, e.g. ``sim.mesh.unfold`` of a sub-model;
        ``stick=False`` makes the jaws frictionless (verification only)."""
        self.cavity = cavity
        self.gripper, self.group = as_gripper(gripper), as_group(group)
        self.settings = settings or MeshSettings()
        self.material = material or Material()
        self.jaws = jaw_layout(self.gripper, self.group)
        t0 = time.perf_counter()
        if mesh is None:
            preload_solver_modules()  # felupe & co. import while gmsh meshes
        self.mesh: TetMesh = mesh if mesh is not None else build_mesh(cavity, self.jaws, self.settings)
        self.mesh_s = time.perf_counter() - t0
        self.problem = Problem(self.mesh, self.jaws.axis, self.material, solver or SolverSettings(),
                               stick=stick)
        self.solve_s = 0.0

    # -- loads --------------------------------------------------------------------
    def squeeze(self, squeeze_mm: float) -> GraspResult:
        """Impose a total squeeze (mm, sum of both depths) and return the result."""
        if not (math.isfinite(squeeze_mm) and 0 <= squeeze_mm < 50):
            raise ValueError(f"squeeze must be in [0, 50) mm, got {squeeze_mm!r}")
        t0 = time.perf_counter()
        self.problem.solve(squeeze_mm)
        self.solve_s += time.perf_counter() - t0
        return self.result()

    def squeeze_to_force(self, force_n: float, rtol: float = FORCE_RTOL, max_steps: int = 20,
                         max_squeeze_mm: float | None = None) -> GraspResult:
        """Find the squeeze where the jaw force equals ``force_n`` (N): ``solve_to_force``."""
        t0 = time.perf_counter()
        try:
            return solve_to_force(self, force_n, rtol, max_steps, max_squeeze_mm)
        finally:
            self.solve_s += time.perf_counter() - t0

    # -- output -------------------------------------------------------------------
    def result(self) -> GraspResult:
        p, m = self.problem, self.mesh
        squeeze_mm = p.squeeze
        shift_mm = p.mean_translation()  # the body's rigid shift along the squeeze axis
        u = p.u.copy()
        vm = p.von_mises()
        pts, cells, uu, vm_full = mirror_full(m.points, m.cells, m.sym_axes, u, cellwise=(vm,))
        faces = boundary_faces(cells)
        surf = faces[:, :3]
        V, pg = p.cavity_state()
        res = GraspResult(
            force_n=p.jaw_force(),
            depth_plus_mm=squeeze_mm / 2 + shift_mm,
            depth_minus_mm=squeeze_mm / 2 - shift_mm,
            squeeze_mm=squeeze_mm,
            axis=self.jaws.axis,
            gripper=self.gripper.name,
            group=self.group.name,
            cavity=str(self.cavity),
            model=m.model,
            elements=m.n_elements,
            nodes=m.n_nodes,
            newton_iterations=p.stats.newton_iterations,
            mesh_settings=self.settings.to_dict(),
            material=self.material.to_dict(),
            points=pts + uu,
            undeformed_points=pts,
            cells=cells,
            surface=surf,
            von_mises=vm_full,
            cavity_volume_mm3=V,
            gauge_pressure_mpa=pg,
            timings={"mesh_s": self.mesh_s, "solve_s": self.solve_s,
                     "assembly_s": p.stats.assembly_s, "linear_s": p.stats.linear_s},
            linear_solver=p.stats.linear_solver,
        )
        if self.cavity.family != "none":
            kind = classify_faces(pts, faces, ())
            cav = faces[kind == "cavity"]
            probe = _cells_near(cells, cav)
            lo, hi = np.asarray(self.cavity.bounds())
            check_no_interpenetration(res, cav, probe, float(np.min(hi - lo)))
        return res


def _winding_numbers(points, tris, x):
    """Generalised winding number of the closed triangle surface at points x (van
    Oosterom–Strackee solid angles), in chunks to bound memory."""
    out = np.empty(len(x))
    v = points[tris]  # (t, 3, 3)
    for i in range(0, len(x), 256):
        d = v[None] - x[i:i + 256, None, None]  # (p, t, 3, 3)
        a, b, c = d[:, :, 0], d[:, :, 1], d[:, :, 2]
        la, lb, lc = (np.linalg.norm(q, axis=-1) for q in (a, b, c))
        num = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ptk,ptk->pt", a, b) * lc
               + np.einsum("ptk,ptk->pt", b, c) * la + np.einsum("ptk,ptk->pt", c, a) * lb)
        out[i:i + 256] = 2 * np.arctan2(num, den).sum(axis=1) / (4 * np.pi)
    return out


def check_no_interpenetration(res: "GraspResult", cavity_faces: np.ndarray, probe_cells: np.ndarray,
                              min_gap_mm: float):
    """Self-contact of the cavity walls is not modelled: refuse a result where solid
    material has entered the deformed cavity (the FE would happily let walls pass through
    each other). Skipped while no cavity node has moved a quarter of the cavity's smallest
    size (two walls cannot meet then)."""
    if len(cavity_faces) == 0:
        return
    nodes = np.unique(cavity_faces)
    if np.linalg.norm(res.displacement[nodes], axis=1).max() < 0.25 * min_gap_mm:
        return
    x = res.points[res.cells[probe_cells, :4]].mean(axis=1)
    w = np.abs(_winding_numbers(res.points, cavity_faces[:, :3], x))
    if np.any(w > 0.5):
        raise ConvergenceError(
            f"squeeze {res.squeeze_mm:.4g} mm: the cavity walls interpenetrate "
            f"({int((w > 0.5).sum())} solid cells inside the deformed cavity); self-contact "
            "is not modelled, so there is no valid result for this load"
        )


class ForceNotReached(ConvergenceError):
    """The target force lies beyond the squeeze the search may reach: the squeeze limit
    ``limit_mm`` or, with ``unstable_mm``, the end of the stable range (the last converged
    squeeze is ``limit_mm``, the solve failed on an indefinite tangent at ``unstable_mm``:
    a wall buckles). ``points`` are the solved (squeeze, force)."""

    def __init__(self, force_n: float, limit_mm: float, points, unstable_mm: float | None = None):
        self.force_n, self.limit_mm, self.unstable_mm = force_n, limit_mm, unstable_mm
        self.points = sorted(points)
        where = (f"the {limit_mm:g} mm squeeze limit" if unstable_mm is None else
                 f"the stable range (converged to {limit_mm:.4g} mm, unstable at {unstable_mm:.4g} mm: "
                 "a buckling wall?)")
        super().__init__(f"{force_n:g} N not reached within {where} "
                         f"({self.points[-1][1]:.4g} N at {self.points[-1][0]:.4g} mm)")

    def extrapolated_squeeze(self) -> float:
        """Secant through the two deepest solved states, continued to the target force."""
        (s0, f0), (s1, f1) = self.points[-2:]
        if not f1 > f0:
            return math.inf
        return s1 + (self.force_n - f1) * (s1 - s0) / (f1 - f0)


def solve_to_force(model, force_n: float, rtol: float = FORCE_RTOL, max_steps: int = 20,
                   max_squeeze_mm: float | None = None):
    """Drive ``model`` (a ``sim.grasp.GraspModel``) to the squeeze where the jaw force is
    ``force_n``; returns its ``GraspResult``.

    Safeguarded secant on F(s) (nearly linear and increasing): it starts from the model's
    current state (or a small probe at rest), keeps the bracket [s_lo, s_hi] around the
    target, and falls back to regula falsi whenever the secant leaves the bracket. Unlike
    a plain secant it also works when the current state is *above* the target force, and
    it does not give up on a non-monotonic step while a bracket exists. Intermediate solves
    go through ``model.problem.solve``; only the final state becomes a ``GraspResult``
    (with the engine's checks, e.g. the self-contact guard).

    ``max_squeeze_mm``: the search never goes beyond this squeeze; if the force is still
    below the target there, ``ForceNotReached`` is raised (the model is left at the limit).

    Instability: a trial squeeze that fails as ``Unstable`` (Newton on indefinite tangents,
    a thin wall buckling) is not bisected by the solver; the search bisects between the
    deepest converged squeeze and the failed one instead. A failure on a step shorter than
    ``max(0.25 mm, 10 %)`` of the squeeze ends the search: ``ForceNotReached`` with
    ``unstable_mm`` set. Following a
    buckled wall through its collapse costs minutes per grasp (measured: 15 min for the
    40 mm cube cavity at X:edge:+Y, still short of the force at 14 mm) and the model has no
    self-contact to end the collapse; callers that can use a bound extrapolate instead.

    (Longer than our ~60 lines: the secant search, its bracket and the bisection toward the
    end of the stable range share the converged points and the bracket; it reads as one
    search.)
    """
    cap = min(max_squeeze_mm, MAX_TOTAL_SQUEEZE_MM) if max_squeeze_mm is not None else MAX_TOTAL_SQUEEZE_MM
    if not (force_n > 0 and math.isfinite(force_n)):
        raise ValueError(f"target force must be positive, got {force_n!r}")
    p = model.problem
    pts = [(0.0, 0.0)]
    if p.squeeze > 0:
        pts.append((float(p.squeeze), float(p.jaw_force())))
    else:
        probe = 0.2  # mm: linear range, 1–2 Newton iterations
        p.solve(probe)
        pts.append((probe, float(p.jaw_force())))
    t0 = time.perf_counter()
    unstable = None  # the smallest squeeze whose solve failed as Unstable (from afar)

    def near(s):  # resolution of the end of the stable range
        return max(0.25, 0.1 * s)

    for _ in range(max_steps):
        s1, f1 = pts[-1]
        if abs(f1 - force_n) <= rtol * force_n:
            return model.result()
        below = [q for q in pts if q[1] < force_n]
        above = [q for q in pts if q[1] >= force_n]
        lo = max(below, key=lambda q: q[0])
        hi = min(above, key=lambda q: q[0]) if above else None
        # secant through the two points nearest the target force
        a, b = sorted(pts, key=lambda q: abs(q[1] - force_n))[:2]
        s_new = math.nan
        if b[1] != a[1]:
            s_new = a[0] + (force_n - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
        if hi is not None:
            inside = lo[0] < s_new < hi[0]
            if not inside:  # regula falsi on the bracket
                s_new = lo[0] + (force_n - lo[1]) * (hi[0] - lo[0]) / (hi[1] - lo[1])
        else:
            top = max(q[0] for q in pts)
            if not (s_new > top):
                s_new = 2.0 * top
            s_new = min(s_new, 2.0 * top + 2.0)  # do not leap far beyond what was solved
            if unstable is not None and s_new >= unstable:
                # approach the failed squeeze from close by: a long step can fail where a
                # short one converges, so only a failure from nearby ends the search
                s_new = unstable if unstable - top <= near(top) else 0.5 * (top + unstable)
            if s_new > cap:
                if top >= cap - 1e-9 or max_squeeze_mm is None:
                    if max_squeeze_mm is None:
                        raise ConvergenceError(f"{force_n} N needs a squeeze beyond the cube ({s_new:.3g} mm)")
                    raise ForceNotReached(force_n, cap, pts)
                s_new = cap
        if not (0 < s_new < MAX_TOTAL_SQUEEZE_MM):
            raise ConvergenceError(f"{force_n} N needs a squeeze beyond the cube ({s_new:.3g} mm)")
        t1 = time.perf_counter()
        top = max(q[0] for q in pts)
        try:
            p.solve(s_new, bisect_unstable=False)  # intermediate: no result() (mirroring, checks)
        except Unstable as e:
            if hi is not None:
                raise  # inside a bracket: no way around it
            log.info("force search: %s", e)
            if p.squeeze > top + 1e-9:  # increments that did converge
                pts.append((float(p.squeeze), float(p.jaw_force())))
            if s_new - top <= near(top):
                raise ForceNotReached(force_n, float(p.squeeze), pts, unstable_mm=s_new) from e
            unstable = s_new
            continue
        pts.append((s_new, float(p.jaw_force())))
        if unstable is not None and s_new >= unstable:
            unstable = None  # reached after all: it was the step, not the structure
        log.debug("force secant: %.4g mm -> %.4g N (target %.4g N, %.1f s)", s_new, pts[-1][1], force_n,
                  time.perf_counter() - t1)
    raise ConvergenceError(f"force {force_n} N not matched within {rtol:.0e} in {max_steps} steps "
                           f"(last {pts[-1][1]:.4g} N at {pts[-1][0]:.4g} mm, {time.perf_counter() - t0:.0f} s)")


def squeeze(cavity, gripper, group, squeeze_mm: float, settings: MeshSettings | None = None,
            material: Material | None = None, solver: SolverSettings | None = None) -> GraspResult:
    """Depth-controlled grasp: impose ``squeeze_mm`` (both jaws together), return the force."""
    return GraspModel(cavity, gripper, group, settings, material, solver).squeeze(squeeze_mm)


def squeeze_to_force(cavity, gripper, group, force_n: float, settings: MeshSettings | None = None,
                     material: Material | None = None, solver: SolverSettings | None = None,
                     rtol: float = FORCE_RTOL) -> GraspResult:
    """Force-controlled grasp: the squeeze at which the jaw force equals ``force_n``."""
    return GraspModel(cavity, gripper, group, settings, material, solver).squeeze_to_force(force_n, rtol)
