"""Rerun recordings (.rrd) of what each step does: cube, measured depths, fits, meshes, and
one FEM grasp with its deformed mesh. Every piece of Rerun code of cavitylab lives here.

Entity layout (one subtree per sample and gripper):
    world/cube                     the silicone cube (translucent), static
    world/{sample}/{gripper}/...   jaws and depths, estimated cavity mesh, corrected mesh, truth
    plots/{sample}/{gripper}/...   energy per iteration, BIC per family, force ratios
    world/grasp/...                one FEM grasp: deformed mesh (von Mises), jaws, forces
    log                            text log of the run

Whole runs: ``record_estimates`` (stage 2), ``record_corrections`` (stages 2 + 3),
``record_grasp`` (one grasp solved with its fields).
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import rerun as rr

from .geometry import HALF_SIDE, SIDE, Cavity, NoCavity, solid_mesh
from .locations import GRIPPERS, Gripper, LocationGroup

APP_ID = "cavitylab"
CUBE_COLOR = [180, 200, 230, 60]
CAVITY_COLOR = [230, 90, 60, 255]
CORRECTED_COLOR = [60, 170, 90, 255]
TRUTH_COLOR = [120, 120, 120, 120]
JAW_COLOR = [90, 90, 200, 160]
FORCE_COLOR = [220, 60, 40]
JAW_THICKNESS_MM = 5.0  # drawn outside the face
FORCE_ARROW_MM_PER_N = 2.0


def open_recording(path: str | Path, recording_id: str | None = None) -> rr.RecordingStream:
    """A recording stream that writes to ``path`` (folders made as needed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id or str(uuid.uuid4()))
    rec.save(str(path))
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush and write the footer, so readers can index the file."""
    rec.flush(timeout_sec=30.0)
    rec.disconnect()


def _mesh3d(vertices, faces, color) -> rr.Mesh3D:
    vertices = np.asarray(vertices, dtype=np.float32)
    return rr.Mesh3D(
        vertex_positions=vertices,
        triangle_indices=np.asarray(faces, dtype=np.uint32),
        vertex_colors=np.tile(np.asarray(color, dtype=np.uint8), (len(vertices), 1)),
    )


def log_text(rec: rr.RecordingStream, text: str, level: str = "INFO") -> None:
    rec.log("log", rr.TextLog(text, level=getattr(rr.TextLogLevel, level)))


def log_cube(rec: rr.RecordingStream) -> None:
    """The undeformed cube, static (logged once)."""
    m = solid_mesh(NoCavity())
    rec.log("world/cube", _mesh3d(m.vertices, m.faces, CUBE_COLOR), static=True)
    rec.log("world/cube/outline", rr.Boxes3D(half_sizes=[[SIDE / 2] * 3]), static=True)


def log_cavity(rec: rr.RecordingStream, entity: str, cavity: Cavity, color=CAVITY_COLOR) -> None:
    """A cavity surface mesh (an empty cavity clears the entity)."""
    if isinstance(cavity, NoCavity):
        rec.log(entity, rr.Clear(recursive=False))
        return
    m = cavity.surface_mesh()
    rec.log(entity, _mesh3d(m.vertices, m.faces, color))
    rec.log(f"{entity}/label", rr.TextDocument(str(cavity)))


def log_measurements(rec: rr.RecordingStream, root: str, obs, gripper: Gripper) -> None:
    """Each jaw as an arrow into its face, as long as the measured depth, labelled with the
    depth and ratio; and the depths as a bar chart in location order."""
    origins, vectors, labels = [], [], []
    for o in obs:
        p = o.location.point(gripper)
        inward = np.zeros(3)
        inward[o.location.axis] = -o.location.sign
        origins.append(p - inward * 8.0)
        vectors.append(inward * (8.0 + o.depth_mm))
        labels.append(f"{o.location.name}: {o.depth_mm:.2f} mm (ρ={o.ratio:.2f})")
    rec.log(f"world/{root}/jaws", rr.Arrows3D(origins=origins, vectors=vectors, labels=labels,
                                              colors=[[40, 40, 40]] * len(obs)))
    rec.log(f"plots/{root}/depth_mm", rr.BarChart([o.depth_mm for o in obs]))
    rec.log(f"plots/{root}/ratio", rr.BarChart([o.ratio for o in obs]))


def log_estimation(rec: rr.RecordingStream, root: str, result) -> None:
    """Energy per iteration of every family fit, BIC per family, and the chosen cavity."""
    for family, fit in result.fits.items():
        for i, e in enumerate(fit.energy_history):
            rec.set_time("iteration", sequence=i)
            rec.log(f"plots/{root}/energy/{family}", rr.Scalars(e))
    rec.reset_time()
    families = list(result.fits)
    rec.log(f"plots/{root}/bic", rr.BarChart([result.fits[f].bic for f in families]))
    rec.log(f"plots/{root}/bic/families", rr.TextDocument(", ".join(families)))
    best = result.best
    log_cavity(rec, f"world/{root}/estimate", best.cavity)
    log_text(rec, f"{root}: {best.family} {best.cavity} (BIC {best.bic:.2f})")


def log_correction(rec: rr.RecordingStream, root: str, result) -> None:
    """Force ratio per grasp and the cavity after every correction step."""
    for k, step in enumerate(result.steps):
        rec.set_time("correction_step", sequence=k + 1)
        for r in step.replays:
            rec.log(f"plots/{root}/force_ratio/{r.group}", rr.Scalars(r.ratio))
        log_cavity(rec, f"world/{root}/corrected", step.cavity_after, CORRECTED_COLOR)
    rec.reset_time()


# -- whole runs ---------------------------------------------------------------------------------
def _log_sample(rec: rr.RecordingStream, e, correction=None) -> None:
    """One (sample, gripper): measured jaws, the stage-2 fits, the correction, the truth."""
    root = f"{e.sample}/{e.gripper}"
    log_measurements(rec, root, e.result.observations, GRIPPERS[e.gripper])
    log_estimation(rec, root, e.result)
    if correction is not None:
        log_correction(rec, root, correction)
        log_text(rec, f"{root}: corrected to {correction.cavity} in {len(correction.steps)} step(s)")
    if e.truth is not None:
        log_cavity(rec, f"world/{root}/truth", e.truth, TRUTH_COLOR)


def record_estimates(path: str | Path, estimates) -> None:
    """A recording of stage 2 on every ``labcore.session.SampleEstimate``."""
    rec = open_recording(path)
    try:
        log_cube(rec)
        for e in estimates:
            _log_sample(rec, e)
    finally:
        close_recording(rec)


def record_corrections(path: str | Path, corrections) -> None:
    """A recording of stages 2 and 3 on every ``labcore.session.SampleCorrection``."""
    rec = open_recording(path)
    try:
        log_cube(rec)
        for c in corrections:
            _log_sample(rec, c.estimate, c.result)
    finally:
        close_recording(rec)


# -- one FEM grasp ------------------------------------------------------------------------------
_VIRIDIS = np.array([[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
                     [31, 158, 137], [53, 183, 121], [109, 205, 89], [180, 222, 44], [253, 231, 37]], float)


def colormap(values, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Viridis-like RGB (uint8) for ``values`` scaled to [vmin, vmax]."""
    v = np.asarray(values, float)
    lo = float(np.nanmin(v)) if vmin is None else vmin
    hi = float(np.nanmax(v)) if vmax is None else vmax
    t = np.clip((v - lo) / (hi - lo), 0, 1) if hi > lo else np.zeros_like(v)
    x = t * (len(_VIRIDIS) - 1)
    i = np.minimum(x.astype(int), len(_VIRIDIS) - 2)
    f = (x - i)[:, None]
    return ((1 - f) * _VIRIDIS[i] + f * _VIRIDIS[i + 1]).round().astype(np.uint8)


def nodal_average(cells: np.ndarray, values: np.ndarray, n_nodes: int) -> np.ndarray:
    """Per-element values averaged onto the corner nodes of the elements."""
    corners = cells[:, :4]
    acc = np.zeros(n_nodes)
    cnt = np.zeros(n_nodes)
    np.add.at(acc, corners.ravel(), np.repeat(values, 4))
    np.add.at(cnt, corners.ravel(), 1.0)
    return np.divide(acc, cnt, out=np.zeros(n_nodes), where=cnt > 0)


def _log_deformed(rec: rr.RecordingStream, root: str, fields: dict) -> None:
    """The deformed surface coloured by the nodal von Mises stress, with its legend."""
    pts, cells, surf, vm = fields["points"], fields["cells"], fields["surface"], fields["von_mises"]
    used, tri = np.unique(surf, return_inverse=True)
    tri = tri.reshape(-1, 3)
    vm_nodes = nodal_average(cells, vm, len(pts))[used]
    vmax = float(np.percentile(vm_nodes, 99)) if len(vm_nodes) else 1.0
    rec.log(f"{root}/deformed", rr.Mesh3D(vertex_positions=pts[used].astype(np.float32),
                                          triangle_indices=tri.astype(np.uint32),
                                          vertex_colors=colormap(vm_nodes, 0.0, vmax)))
    rec.log(f"{root}/deformed/legend", rr.TextDocument(
        f"von Mises stress (Cauchy), per node: 0 (purple) … {vmax * 1000:.1f} kPa (yellow, 99th percentile); "
        f"max {float(vm.max()) * 1000:.1f} kPa"))


def _log_jaws(rec: rr.RecordingStream, root: str, grasp, gripper: Gripper, group: LocationGroup) -> None:
    """The two jaws where the squeeze moved them, and the jaw forces as arrows."""
    a = group.axis
    centers, half_sizes, origins, vectors, labels = [], [], [], [], []
    for sign, depth in ((1, grasp.depth_plus_mm), (-1, grasp.depth_minus_mm)):
        face = np.asarray(group.jaw_center(gripper, sign), float)
        face[a] = sign * (HALF_SIDE - grasp.squeeze_mm / 2)  # FEM frame: each jaw moved by s/2
        box = face.copy()
        box[a] += sign * JAW_THICKNESS_MM / 2
        hs = np.full(3, gripper.jaw_mm / 2)
        hs[a] = JAW_THICKNESS_MM / 2
        centers.append(box)
        half_sizes.append(hs)
        inward = np.zeros(3)
        inward[a] = -sign
        length = FORCE_ARROW_MM_PER_N * grasp.force_n
        origins.append(face - inward * (JAW_THICKNESS_MM + length))
        vectors.append(inward * length)
        labels.append(f"{'+' if sign > 0 else '-'}{'XYZ'[a]}: F = {grasp.force_n:.2f} N, depth = {depth:.3f} mm")
    rec.log(f"{root}/jaws", rr.Boxes3D(centers=centers, half_sizes=half_sizes, colors=[JAW_COLOR] * 2,
                                       fill_mode="solid"))
    rec.log(f"{root}/forces", rr.Arrows3D(origins=origins, vectors=vectors, labels=labels, colors=[FORCE_COLOR] * 2))


def record_grasp(path: str | Path, grasp, cavity: Cavity, gripper: Gripper, group: LocationGroup) -> None:
    """A recording of one solved grasp (``grasp``: a ``sim.GraspRecord`` with its fields)."""
    rec = open_recording(path)
    try:
        root = "world/grasp"
        rec.log("world/cube/outline", rr.Boxes3D(half_sizes=[[HALF_SIDE] * 3], colors=[[150, 150, 150]]), static=True)
        _log_deformed(rec, root, grasp.fields)
        if not isinstance(cavity, NoCavity):
            log_cavity(rec, f"{root}/cavity_undeformed", cavity)
        _log_jaws(rec, root, grasp, gripper, group)
        rec.log("plots/grasp/force_n", rr.Scalars(grasp.force_n))
        rec.log("plots/grasp/depth_plus_mm", rr.Scalars(grasp.depth_plus_mm))
        rec.log("plots/grasp/depth_minus_mm", rr.Scalars(grasp.depth_minus_mm))
        log_text(rec, f"{cavity} {gripper.name} {group.name}: F = {grasp.force_n:.3f} N, depths "
                 f"+{grasp.depth_plus_mm:.3f} / -{grasp.depth_minus_mm:.3f} mm, {grasp.elements} elements "
                 f"({grasp.model} model), {grasp.newton_iterations} Newton iterations")
    finally:
        close_recording(rec)
