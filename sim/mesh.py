"""Meshing of the gripped cube with gmsh (OpenCASCADE kernel).

The solid is the cube (or the part of it kept by a symmetric sub-model) minus the cavity.
The jaw footprints are imprinted on the faces with an OCC ``fragment`` so that the mesh is
conforming to them: the stick boundary condition then covers exactly the jaw area (without
the imprint the force drops 3–8 %, see design/fem.md).

Element size is set by one background field, the minimum of
- a jaw term: ``h_jaw`` on the footprints, growing linearly with the distance from them;
- a wall term: local wall thickness / ``wall_layers`` near the cavity (thin walls bend and
  converge from below, they need about three quadratic elements through the thickness),
  growing linearly with the distance from the cavity surface;
- ``h_bulk`` everywhere.

gmsh makes linear tetrahedra; the mid-edge nodes are added here on straight edges
(gmsh's curved quadratic tets inverted cells on the sphere).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from labcore.core.cavities import HALF_SIDE

HALF = HALF_SIDE  # half of the cube side (mm); the cube is centred at the origin
_TOL = 1e-6 * HALF

# gmsh keeps global state and is not thread-safe: one model at a time in this process.
_GMSH_LOCK = threading.Lock()

# felupe's QuadraticTetra: corner ids 0-3, then mid-edge nodes of these edges.
TET10_EDGES = np.array([(0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3)])
# Faces of a tet (corner ids), each oriented with its normal pointing out of the tet
# for a positively oriented tet.
TET_FACES = np.array([(0, 2, 1), (0, 1, 3), (1, 2, 3), (0, 3, 2)])

MODEL_NAMES = {0: "full", 1: "half", 2: "quarter", 3: "octant"}


class MeshingError(RuntimeError):
    """gmsh could not build or mesh the geometry."""


@dataclass(frozen=True)
class MeshSettings:
    """Element-size control (mm). Hashable and serialisable: a cache keys on it."""

    h_bulk: float = 6.0  # far from jaws and cavity
    h_jaw: float = 1.6  # on the jaw footprints
    h_jaw_edge: float = 0.8  # on the footprint perimeter (stress singularity of a stuck punch)
    jaw_grading: float = 0.3  # size growth (mm per mm) away from the footprints
    wall_layers: float = 3.5  # elements through the local wall thickness near the jaws
    wall_layers_far: float | None = 3.0  # ... beyond wall_near_mm from the jaws (None: same)
    wall_near_mm: float = 15.0  # (the walls under and around the jaws bend the most)
    h_wall_min: float = 0.6  # never finer than this in walls
    h_cavity_max: float = 3.0  # never coarser than this on the cavity surface
    wall_grading: float = 0.3  # size growth (mm per mm) away from the cavity
    cavity_edge_ratio: float = 0.5  # size on sharp cavity edges / wall size (re-entrant corners)
    use_symmetry: bool = True  # half/quarter/octant sub-models where allowed

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "float | None" and v is None:
                continue
            if f.type in ("float", "float | None") and not (v > 0 and math.isfinite(v)):
                raise ValueError(f"MeshSettings.{f.name} must be positive, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MeshSettings":
        return cls(**d)

    @classmethod
    def accurate(cls) -> "MeshSettings":
        """Finer walls, cavity edges and jaws than the defaults, for checks (several times
        the cost). The thin-walled cube cavity converges slowly from below (re-entrant
        cavity edges, order ≈ 1.2): see bench/fem_verify.py."""
        return cls(wall_layers=4.5, wall_layers_far=4.0, h_jaw=1.2, h_jaw_edge=0.6, cavity_edge_ratio=0.35)

    def scaled(self, factor: float) -> "MeshSettings":
        """All sizes multiplied by ``factor`` (gradings and layers kept) — for convergence studies."""
        return replace(
            self,
            h_bulk=self.h_bulk * factor,
            h_jaw=self.h_jaw * factor,
            h_jaw_edge=self.h_jaw_edge * factor,
            h_wall_min=self.h_wall_min * factor,
            h_cavity_max=self.h_cavity_max * factor,
            wall_layers=self.wall_layers / factor,
            wall_layers_far=None if self.wall_layers_far is None else self.wall_layers_far / factor,
        )


@dataclass(frozen=True)
class JawLayout:
    """Where the two jaws touch the cube.

    ``centers[0]`` is the jaw centre on the face +axis, ``centers[1]`` on the face −axis.
    """

    axis: int
    side: float
    centers: tuple[tuple[float, float, float], tuple[float, float, float]]

    def footprint(self, sign: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) corners of the jaw square on face ``sign``·axis (flat along axis)."""
        c = np.asarray(self.centers[0 if sign > 0 else 1], dtype=float)
        lo, hi = c - self.side / 2, c + self.side / 2
        lo[self.axis] = hi[self.axis] = sign * HALF
        return lo, hi


@dataclass
class TetMesh:
    """A quadratic tetrahedral mesh of the (sub-)model plus the data the solver needs."""

    points: np.ndarray  # (n, 3)
    cells: np.ndarray  # (m, 10) felupe QuadraticTetra order
    sym_axes: tuple[int, ...]  # mirror planes coordinate[i] = 0 of the sub-model
    jaw_nodes: dict  # sign (+1/-1) -> node ids stuck to that jaw (only jaws in the model)
    boundary_faces: np.ndarray  # (k, 6) quadratic boundary triangles, outward normals
    face_kind: np.ndarray  # (k,) 'outer' | 'sym' | 'cavity'
    settings: MeshSettings
    wall_mm: float  # thinnest wall between cavity and outer surface (inf if no cavity)
    mesh_seconds: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def model(self) -> str:
        return MODEL_NAMES[len(self.sym_axes)]

    @property
    def cavity_faces(self) -> np.ndarray:
        return self.boundary_faces[self.face_kind == "cavity"]

    @property
    def n_elements(self) -> int:
        return len(self.cells)

    @property
    def n_nodes(self) -> int:
        return len(self.points)


# --------------------------------------------------------------------------------------
# cavity geometry (duck-typed on labcore.core.geometry's cavity classes)


def cavity_bounds(cavity) -> tuple[np.ndarray, np.ndarray] | None:
    """Axis-aligned bounding box (lo, hi) of the cavity, None for no cavity."""
    if cavity.family == "none":
        return None
    lo, hi = np.asarray(cavity.bounds(), float)
    return lo, hi


def cavity_feature_mm(cavity) -> float:
    """Largest element size the cavity's shape allows on its surface (mm)."""
    return float(cavity.feature_mm())


def wall_thickness(cavity) -> float:
    """Thinnest wall between the cavity's bounding box and the cube faces (mm)."""
    b = cavity_bounds(cavity)
    if b is None:
        return math.inf
    lo, hi = b
    return float(min((HALF - hi).min(), (lo + HALF).min()))


def _occ_sphere(occ, cavity) -> int:
    return occ.addSphere(*map(float, cavity.center), float(cavity.r))


def _occ_box(occ, cavity) -> int:
    lo, hi = cavity_bounds(cavity)
    return occ.addBox(*lo, *(hi - lo))


def _occ_ellipsoid(occ, cavity) -> int:
    """A unit sphere at the centre, dilated by the semi-axes."""
    cx, cy, cz = map(float, cavity.center)
    tag = occ.addSphere(cx, cy, cz, 1.0)
    occ.dilate([(3, tag)], cx, cy, cz, *map(float, cavity.half_lengths))
    return tag


def _occ_pyramid(occ, cavity) -> int:
    v = np.asarray(cavity.vertices(), float)  # 4 base corners (in order) then apex
    base = v[:4]
    # order the base corners around their centroid so the base loop is not crossed
    cen = base.mean(0)
    ax = int(np.argmin(np.ptp(base, axis=0)))
    u, w = [i for i in range(3) if i != ax]
    order = np.argsort(np.arctan2(base[:, w] - cen[w], base[:, u] - cen[u]))
    pts = [occ.addPoint(*p) for p in base[order]] + [occ.addPoint(*v[4])]
    b = [occ.addLine(pts[i], pts[(i + 1) % 4]) for i in range(4)]
    s = [occ.addLine(pts[i], pts[4]) for i in range(4)]
    faces = [occ.addPlaneSurface([occ.addCurveLoop(b)])]
    for i in range(4):
        loop = occ.addCurveLoop([b[i], s[(i + 1) % 4], s[i]])
        faces.append(occ.addPlaneSurface([loop]))
    return occ.addVolume([occ.addSurfaceLoop(faces)])


#: The OCC solid of each cavity family (the one per-family entry the mesher needs).
_OCC_SOLIDS = {"sphere": _occ_sphere, "cube": _occ_box, "cuboid": _occ_box, "pyramid": _occ_pyramid,
               "ellipsoid": _occ_ellipsoid}


def _add_cavity(occ, cavity) -> int | None:
    """Add the cavity as an OCC volume; returns its tag (None for no cavity)."""
    if cavity.family == "none":
        return None
    build = _OCC_SOLIDS.get(cavity.family)
    if build is None:
        raise ValueError(f"no OCC solid for the cavity family {cavity.family!r}")
    return build(occ, cavity)


# --------------------------------------------------------------------------------------
# symmetry


def symmetry_axes(cavity, jaws: JawLayout) -> tuple[int, ...]:
    """Axes i whose mirror plane coordinate[i] = 0 maps cavity and both jaws onto themselves."""
    c_plus, c_minus = (np.asarray(c, float) for c in jaws.centers)
    axes = []
    for i in range(3):
        if not cavity.is_symmetric(i):
            continue
        if i == jaws.axis:
            # the mirror swaps the jaws: they must face each other exactly
            others = [j for j in range(3) if j != i]
            ok = np.allclose(c_plus[others], c_minus[others], atol=_TOL)
        else:
            ok = abs(c_plus[i]) < _TOL and abs(c_minus[i]) < _TOL
        if ok:
            axes.append(i)
    return tuple(axes)


# --------------------------------------------------------------------------------------
# gmsh


class _Gmsh:
    """Context manager: a fresh, quiet gmsh session, always finalized (no state leak)."""

    def __enter__(self):
        import gmsh

        _GMSH_LOCK.acquire()
        try:
            if gmsh.isInitialized():
                gmsh.finalize()
            # interruptible=False: no SIGINT handler, so it also works off the main thread
            gmsh.initialize(readConfigFiles=False, interruptible=False)
            _ignore_sigpipe_again()
            gmsh.option.setNumber("General.Terminal", 0)
            gmsh.option.setNumber("General.Verbosity", 0)
            gmsh.option.setNumber("General.NumThreads", 1)  # deterministic meshes
        except BaseException:
            _GMSH_LOCK.release()
            raise
        return gmsh

    def __exit__(self, *exc):
        import gmsh

        try:
            if gmsh.isInitialized():
                gmsh.finalize()
        finally:
            _GMSH_LOCK.release()
        return False


def _ignore_sigpipe_again() -> None:
    """gmsh's C++ initialisation sets SIGPIPE back to its default action (terminate the
    process), while Python, which ignores it at start-up so that a write to a closed pipe
    raises BrokenPipeError, still reports it as ignored: after one in-process mesh, a write to a
    pipe whose reader had gone killed the whole process silently (a pytest run died with 141
    in test_outputs_interrupts). Put the disposition back. Through libc, because Python's
    ``signal.signal`` works only on the main thread and meshing may run off it (ctypes: the
    standard library has no thread-safe way to set a disposition)."""
    import ctypes  # lazy: only a mesh needs it
    import signal

    if signal.getsignal(signal.SIGPIPE) != signal.SIG_IGN:
        return  # the program chose another disposition: not ours to change
    libc = ctypes.CDLL(None)
    libc.signal.restype = ctypes.c_void_p
    libc.signal.argtypes = (ctypes.c_int, ctypes.c_void_p)
    libc.signal(int(signal.SIGPIPE), ctypes.c_void_p(1))  # 1 = SIG_IGN in <signal.h>


def _sub_box(sym_axes) -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(3, -HALF)
    lo[list(sym_axes)] = 0.0
    return lo, np.full(3, HALF)


def _add_square(occ, lo, hi, axis) -> int:
    """A planar rectangle lo..hi, flat along ``axis`` (lo[axis] == hi[axis])."""
    u, w = [i for i in range(3) if i != axis]
    corners = []
    for a, b in ((lo[u], lo[w]), (hi[u], lo[w]), (hi[u], hi[w]), (lo[u], hi[w])):
        p = np.empty(3)
        p[axis], p[u], p[w] = lo[axis], a, b
        corners.append(occ.addPoint(*p))
    lines = [occ.addLine(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    return occ.addPlaneSurface([occ.addCurveLoop(lines)])


def _model_footprints(jaws: JawLayout, box_lo, box_hi) -> dict:
    """Footprints (lo, hi) of the jaws inside the sub-model box, keyed by face sign."""
    out = {}
    for sign in (+1, -1):
        lo, hi = jaws.footprint(sign)
        if sign * HALF < box_lo[jaws.axis] - _TOL:
            continue  # this jaw lies in the mirrored half
        if np.any(lo < -HALF - _TOL) or np.any(hi > HALF + _TOL):
            raise ValueError(f"jaw footprint {lo}..{hi} leaves the cube face")
        lo, hi = np.maximum(lo, box_lo), np.minimum(hi, box_hi)
        out[sign] = (lo, hi)
    return out


def _classify_surface(bb, sym_axes) -> str:
    lo, hi = np.asarray(bb[:3]), np.asarray(bb[3:])
    for i in range(3):
        if hi[i] - lo[i] < 1e-4:
            c = 0.5 * (lo[i] + hi[i])
            if abs(abs(c) - HALF) < 1e-4:
                return "outer"
            if i in sym_axes and abs(c) < 1e-4:
                return "sym"
    return "cavity"


def _physical_curves(gmsh, surface_tags, sym_axes) -> list[int]:
    """Boundary curves of the surfaces, except those lying in a mirror plane (cuts, not edges)."""
    if not surface_tags:
        return []
    curves = gmsh.model.getBoundary([(2, t) for t in surface_tags], combined=False, oriented=False)
    out = set()
    for _, c in curves:
        bb = np.asarray(gmsh.model.getBoundingBox(1, abs(c)))
        lo, hi = bb[:3], bb[3:]
        if any(abs(lo[i]) < 1e-4 and abs(hi[i]) < 1e-4 for i in sym_axes):
            continue
        out.add(abs(c))
    return sorted(out)


def _size_fields(gmsh, s: MeshSettings, footprint_tags, cavity_tags, foot_curves, cav_curves,
                 feature_mm):
    """Install the background size field described in the module docstring."""
    mf = gmsh.model.mesh.field
    terms = []
    if foot_curves and s.h_jaw_edge < s.h_jaw:
        d = mf.add("Distance")
        mf.setNumbers(d, "CurvesList", foot_curves)
        mf.setNumber(d, "Sampling", 100)
        t = mf.add("MathEval")
        mf.setString(t, "F", f"{s.h_jaw_edge} + {s.jaw_grading} * F{d}")
        terms.append(t)
    d_jaw = None
    if footprint_tags:
        d_jaw = mf.add("Distance")
        mf.setNumbers(d_jaw, "SurfacesList", footprint_tags)
        mf.setNumber(d_jaw, "Sampling", 40)
        t = mf.add("MathEval")
        mf.setString(t, "F", f"{s.h_jaw} + {s.jaw_grading} * F{d_jaw}")
        terms.append(t)
    if cavity_tags:
        d = mf.add("Distance")
        mf.setNumbers(d, "SurfacesList", cavity_tags)
        mf.setNumber(d, "Sampling", 60)
        # local wall thickness ~ distance to the cavity + distance to the nearest cube face
        d_out = f"({HALF} - Max(Max(Abs(x), Abs(y)), Abs(z)))"
        h_cav = min(s.h_cavity_max, max(s.h_wall_min, feature_mm))
        layers = f"{s.wall_layers}"
        far = s.wall_layers if s.wall_layers_far is None else s.wall_layers_far
        if d_jaw is not None and far != s.wall_layers:
            near = f"Max(0, 1 - F{d_jaw} / {s.wall_near_mm})"  # 1 at the jaw, 0 beyond
            # (gmsh's expression parser aborts the process on "+ -": keep numbers in parentheses)
            layers = f"({far} + ({s.wall_layers - far}) * {near})"
        wall = f"Max((F{d} + {d_out}) / {layers}, {s.h_wall_min})"
        t = mf.add("MathEval")
        mf.setString(t, "F", f"Min({wall}, {h_cav} + {s.wall_grading} * F{d})")
        terms.append(t)
        if cav_curves and s.cavity_edge_ratio < 1.0:
            # sharp cavity edges are re-entrant corners of the solid (singular stresses)
            e = mf.add("Distance")
            mf.setNumbers(e, "CurvesList", cav_curves)
            mf.setNumber(e, "Sampling", 100)
            te = mf.add("MathEval")
            mf.setString(te, "F", f"Min({s.cavity_edge_ratio} * {wall}, {h_cav}) + {s.wall_grading} * F{e}")
            terms.append(te)
    c = mf.add("MathEval")
    mf.setString(c, "F", f"{s.h_bulk}")
    terms.append(c)
    m = mf.add("Min")
    mf.setNumbers(m, "FieldsList", terms)
    mf.setAsBackgroundMesh(m)
    gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 0)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.MeshSizeMax", s.h_bulk)
    gmsh.option.setNumber("Mesh.Algorithm", 6)  # Frontal-Delaunay surfaces
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay volumes
    gmsh.option.setNumber("Mesh.Optimize", 1)
    # gmsh integrates 1/size along each curve to place its nodes, by default to a relative
    # 1e-9: with our background field that took 0.35 of the 0.6 s CPU of a 1.3 mm grasp's
    # mesh (M_cube octant). 1e-4 takes 0.02 s and gives meshes of the same sizes and quality
    # (min dihedral 10.8-13.3° against 11.6-12.7° on four cubes), only another realisation:
    # the forces of 23 reference grasps moved by 0.15 % rms, 0.34 % at most, about the
    # default mesh's own spread between X, Y and Z of one symmetric grasp (M_cube 0.3 %).
    gmsh.option.setNumber("Mesh.LcIntegrationPrecision", 1e-4)


def _gmsh_tets(gmsh) -> tuple[np.ndarray, np.ndarray]:
    """Linear tets (corner node ids, 0-based compact) and the used node coordinates."""
    tags, coords, _ = gmsh.model.mesh.getNodes()
    coords = coords.reshape(-1, 3)
    _, conn = gmsh.model.mesh.getElementsByType(4)
    if len(conn) == 0:
        raise MeshingError("gmsh produced no tetrahedra")
    lookup = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lookup[tags.astype(np.int64)] = np.arange(len(tags))
    tets = lookup[conn.astype(np.int64).reshape(-1, 4)]
    used, tets = np.unique(tets, return_inverse=True)
    return coords[used], tets.reshape(-1, 4)


def mesh_linear(cavity, jaws: JawLayout, settings: MeshSettings, sym_axes=()):
    """Mesh the (sub-)model with linear tets; returns (points, tets, info dict)."""
    box_lo, box_hi = _sub_box(sym_axes)
    feet = _model_footprints(jaws, box_lo, box_hi)
    wall = wall_thickness(cavity)
    if wall < 0.5:
        raise ValueError(f"cavity {cavity!r} leaves a wall of {wall:.3g} mm (< 0.5 mm)")
    with _Gmsh() as gmsh:
        gmsh.model.add("cube")
        occ = gmsh.model.occ
        vols = [(3, occ.addBox(*box_lo, *(box_hi - box_lo)))]
        tool = _add_cavity(occ, cavity)
        if tool is not None:
            vols, _ = occ.cut(vols, [(3, tool)])
        squares = [(2, _add_square(occ, lo, hi, jaws.axis)) for lo, hi in feet.values()]
        out, _ = occ.fragment(vols, squares)
        occ.synchronize()
        vols = gmsh.model.getEntities(3)
        if len(vols) != 1:
            raise MeshingError(f"expected one solid after the boolean ops, got {len(vols)}")
        surfaces = [t for _, t in gmsh.model.getBoundary(vols, oriented=False)]
        kinds = {t: _classify_surface(gmsh.model.getBoundingBox(2, t), sym_axes) for t in surfaces}
        foot_tags = []
        for lo, hi in feet.values():
            ents = gmsh.model.getEntitiesInBoundingBox(*(lo - 1e-3), *(hi + 1e-3), dim=2)
            foot_tags += [t for _, t in ents if kinds.get(t) == "outer"]
        if len(feet) and not foot_tags:
            raise MeshingError("jaw footprint surfaces not found after fragment")
        cav_tags = [t for t, k in kinds.items() if k == "cavity"]
        foot_curves = _physical_curves(gmsh, foot_tags, sym_axes)
        # a smooth cavity (sphere, ellipsoid) has no sharp edges: its OCC seam and cut
        # circles are not corners
        cav_curves = [] if cavity.SMOOTH else _physical_curves(gmsh, cav_tags, sym_axes)
        _size_fields(gmsh, settings, foot_tags, cav_tags, foot_curves, cav_curves,
                     cavity_feature_mm(cavity))
        try:
            gmsh.model.mesh.generate(3)
        except Exception as e:  # gmsh raises a bare Exception with its last error
            raise MeshingError(f"gmsh failed to mesh {cavity!r}: {e}") from e
        points, tets = _gmsh_tets(gmsh)
    info = {"n_cavity_surfaces": len(cav_tags), "n_footprint_surfaces": len(foot_tags)}
    return points, tets, info


# --------------------------------------------------------------------------------------
# post-processing of the linear mesh


def orient_positive(points, tets) -> np.ndarray:
    """Swap two corners of negatively oriented tets; refuse degenerate ones."""
    p = points[tets]
    vol = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    tets = tets.copy()
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    if np.any(np.abs(vol) < 1e-12):
        raise MeshingError("degenerate (zero-volume) tetrahedra in the mesh")
    return tets


def _row_keys(rows: np.ndarray, n: int) -> np.ndarray:
    """One int64 per row of node ids in [0, n), ordered as the rows are lexicographically:
    ``np.unique`` on these is the same as ``np.unique(rows, axis=0)`` (same order, inverse,
    first indices and counts) and several times faster (axis=0 sorts a structured view)."""
    rows = np.asarray(rows, dtype=np.int64)
    if n ** rows.shape[1] >= 2 ** 63:
        raise OverflowError(f"{n} nodes: rows of {rows.shape[1]} ids do not fit one int64 key")
    key = rows[:, 0].copy()
    for j in range(1, rows.shape[1]):
        key *= n
        key += rows[:, j]
    return key


def add_midpoints(points, tets) -> tuple[np.ndarray, np.ndarray]:
    """Quadratic tets with straight-sided mid-edge nodes, felupe QuadraticTetra order."""
    edges = np.sort(tets[:, TET10_EDGES].reshape(-1, 2), axis=1)
    _, first, inv = np.unique(_row_keys(edges, len(points)), return_index=True, return_inverse=True)
    uniq = edges[first]
    mids = 0.5 * (points[uniq[:, 0]] + points[uniq[:, 1]])
    cells = np.hstack([tets, len(points) + inv.reshape(-1, 6)])
    return np.vstack([points, mids]), cells


def boundary_faces(cells) -> np.ndarray:
    """Boundary triangles of a tet10 mesh as (k, 6) [3 corners, 3 mid-edge nodes], outward."""
    tri = cells[:, TET_FACES].reshape(-1, 3)
    key = _row_keys(np.sort(tri, axis=1), int(cells.max()) + 1)
    _, idx, counts = np.unique(key, return_index=True, return_counts=True)
    once = idx[counts == 1]
    cell_of, local = np.divmod(once, 4)
    tri = tri[once]
    # mid-edge node of each triangle edge (a,b),(b,c),(c,a): look it up in its cell
    out = np.empty((len(tri), 6), dtype=cells.dtype)
    out[:, :3] = tri
    edge_local = np.zeros((4, 4), dtype=np.int64)  # corners (i, j) -> local id of their mid-edge node
    for k, (i, j) in enumerate(TET10_EDGES.tolist()):
        edge_local[i, j] = edge_local[j, i] = 4 + k
    faces_local = TET_FACES[local]
    for j, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        out[:, 3 + j] = cells[cell_of, edge_local[faces_local[:, a], faces_local[:, b]]]
    return out


def classify_faces(points, faces, sym_axes) -> np.ndarray:
    """Label boundary triangles: 'outer' (cube face), 'sym' (mirror plane) or 'cavity'."""
    p = points[faces[:, :3]]  # (k, 3 corners, 3)
    kind = np.full(len(faces), "cavity", dtype=object)
    for i in range(3):
        on_face = np.all(np.abs(np.abs(p[:, :, i]) - HALF) < _TOL * 10, axis=1)
        kind[on_face] = "outer"
        if i in sym_axes:
            kind[np.all(np.abs(p[:, :, i]) < _TOL * 10, axis=1)] = "sym"
    return kind.astype(str)


def jaw_node_sets(points, jaws: JawLayout, sym_axes) -> dict:
    """Node ids lying on each jaw footprint (closed square) that is inside the model."""
    box_lo, box_hi = _sub_box(sym_axes)
    out = {}
    for sign, (lo, hi) in _model_footprints(jaws, box_lo, box_hi).items():
        inside = np.all((points >= lo - 1e-6) & (points <= hi + 1e-6), axis=1)
        out[sign] = np.flatnonzero(inside)
        if len(out[sign]) < 3:
            raise MeshingError(f"jaw {sign:+d} footprint holds only {len(out[sign])} nodes")
    return out


def build_mesh(cavity, jaws: JawLayout, settings: MeshSettings | None = None) -> TetMesh:
    """Mesh the smallest symmetric sub-model allowed by cavity and jaws (or the full cube)."""
    settings = settings or MeshSettings()
    sym = symmetry_axes(cavity, jaws) if settings.use_symmetry else ()
    t0 = time.perf_counter()
    pts, tets, info = mesh_linear(cavity, jaws, settings, sym)
    tets = orient_positive(pts, tets)
    points, cells = add_midpoints(pts, tets)
    faces = boundary_faces(cells)
    kind = classify_faces(points, faces, sym)
    mesh = TetMesh(
        points=points,
        cells=cells,
        sym_axes=sym,
        jaw_nodes=jaw_node_sets(points, jaws, sym),
        boundary_faces=faces,
        face_kind=kind,
        settings=settings,
        wall_mm=wall_thickness(cavity),
        mesh_seconds=time.perf_counter() - t0,
        info=info,
    )
    if cavity.family != "none" and not np.any(kind == "cavity"):
        raise MeshingError("no cavity surface in the mesh: is the cavity inside the cube?")
    return mesh


# --------------------------------------------------------------------------------------
# mirroring a sub-model back to the full cube


def mirror_full(points, cells, sym_axes, *nodal, cellwise=()):
    """Reflect a sub-model across its mirror planes to the whole cube.

    ``nodal`` are (n, 3) vector fields (their mirrored component flips sign) — e.g. the
    displacement; ``cellwise`` are per-cell arrays copied to the mirror cells.
    Nodes on a mirror plane are merged. Returns (points, cells, nodal..., cellwise...).
    """
    nodal = [np.asarray(v, float) for v in nodal]
    cellwise = [np.asarray(v) for v in cellwise]
    for i in sym_axes:
        n = len(points)
        on_plane = np.abs(points[:, i]) < _TOL * 10
        # new ids for the mirror copies; nodes on the plane map to themselves
        new_id = np.where(on_plane, np.arange(n), 0)
        new_id[~on_plane] = n + np.arange(int((~on_plane).sum()))
        mp = points[~on_plane].copy()
        mp[:, i] *= -1
        points = np.vstack([points, mp])
        for k, v in enumerate(nodal):
            mv = v[~on_plane].copy()
            mv[:, i] *= -1
            nodal[k] = np.vstack([v, mv])
        mcells = new_id[cells]
        # a reflection flips the orientation: swap corners 1,2 and their edge nodes
        # (edges (0,1)<->(0,2)=(2,0), (1,3)<->(2,3), (1,2) stays)
        mcells = mcells[:, [0, 2, 1, 3, 6, 5, 4, 7, 9, 8]]
        cells = np.vstack([cells, mcells])
        cellwise = [np.concatenate([c, c]) for c in cellwise]
    return (points, cells, *nodal, *cellwise)


def unfold(mesh: TetMesh, jaws: JawLayout) -> TetMesh:
    """The full-cube model obtained by mirroring a sub-model mesh (same discretisation):
    solving it checks the mirror-plane boundary conditions to round-off."""
    points, cells = mirror_full(mesh.points, mesh.cells, mesh.sym_axes)
    faces = boundary_faces(cells)
    return TetMesh(
        points=points,
        cells=cells,
        sym_axes=(),
        jaw_nodes=jaw_node_sets(points, jaws, ()),
        boundary_faces=faces,
        face_kind=classify_faces(points, faces, ()),
        settings=mesh.settings,
        wall_mm=mesh.wall_mm,
        info={**mesh.info, "unfolded_from": mesh.model},
    )
