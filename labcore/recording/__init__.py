"""Rerun recordings (.rrd) of what each step does: cube, measured depths, fits, meshes, and
one FEM grasp with its deformed mesh. Every piece of Rerun code of cavitylab lives here.

Entity layout (one subtree per sample and gripper):
    world/cube                     the silicone cube (translucent), static
    world/{sample}/{gripper}/...   jaws and depths, estimated cavity mesh, corrected mesh, truth
    plots/{sample}/{gripper}/...   energy per iteration, BIC per family, force ratios
    world/grasp/...                one FEM grasp: deformed mesh (von Mises), jaws, forces
    log                            text log of the run

Whole runs: ``record_estimates`` (stage 2), ``record_corrections`` (stages 2 + 3), their
physics-model forms ``record_physics_estimates`` / ``record_physics_corrections`` (family
probabilities, fitted against measured depths, FEM misfit per Gauss–Newton step),
``record_grasp`` (one grasp solved with its fields), ``record_selection`` (stage 1). Each
sends its blueprint (``labcore.recording.blueprints``); one-shot results are logged static so they show
whichever timeline the viewer is on.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import rerun as rr

from ..core import atomic
from . import blueprints
from ..core.geometry import HALF_SIDE, SIDE, Cavity, NoCavity, solid_mesh
from ..core.locations import GRIPPERS, Gripper, LocationGroup, parse_group

APP_ID = "cavitylab"
CUBE_COLOR = [180, 200, 230, 60]
CAVITY_COLOR = [230, 90, 60, 255]
CORRECTED_COLOR = [60, 170, 90, 150]  # translucent: the estimate shows through
TRUTH_COLOR = [120, 120, 120, 70]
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


@contextmanager
def recording_file(path: str | Path, recording_id: str | None = None) -> Iterator[rr.RecordingStream]:
    """A one-shot recording (a command's ``--record``): the stream writes a temporary file
    beside ``path``, renamed over it once the block has logged everything and the footer is
    written (``labcore.core.atomic``); an error or an interrupt leaves no partial ``.rrd``. Live
    recordings (a session's, a probe run's) use ``open_recording``: they keep what was logged."""
    with atomic.replacing(path) as tmp:
        rec = rr.RecordingStream(APP_ID, recording_id=recording_id or str(uuid.uuid4()))
        rec.save(str(tmp))
        try:
            yield rec
        finally:
            close_recording(rec)


def _mesh3d(vertices, faces, color, normals=None) -> rr.Mesh3D:
    vertices = np.asarray(vertices, dtype=np.float32)
    return rr.Mesh3D(
        vertex_positions=vertices,
        triangle_indices=np.asarray(faces, dtype=np.uint32),
        vertex_normals=None if normals is None else np.asarray(normals, dtype=np.float32),  # shaded, not flat
        vertex_colors=np.tile(np.asarray(color, dtype=np.uint8), (len(vertices), 1)),
    )


def log_text(rec: rr.RecordingStream, text: str, level: str = "INFO", entity: str = "log",
             static: bool = False) -> None:
    """A log line. ``static`` lines (one per entity, e.g. ``log/{root}``) show on every
    timeline; the others only on log_time/log_tick."""
    rec.log(entity, rr.TextLog(text, level=getattr(rr.TextLogLevel, level)), static=static)


def log_cube(rec: rr.RecordingStream) -> None:
    """The undeformed cube, static (logged once)."""
    m = solid_mesh(NoCavity())
    rec.log("world/cube", _mesh3d(m.vertices, m.faces, CUBE_COLOR), static=True)
    rec.log("world/cube/outline", rr.Boxes3D(half_sizes=[[SIDE / 2] * 3], colors=[[110, 110, 110]],
                                             fill_mode="majorwireframe"), static=True)


def log_cavity(rec: rr.RecordingStream, entity: str, cavity: Cavity, color=CAVITY_COLOR, static: bool = False) -> None:
    """A cavity surface mesh (an empty cavity clears the entity). ``static``: shown on every
    timeline (a one-shot result); otherwise on the timeline set by the caller."""
    if isinstance(cavity, NoCavity):
        rec.log(entity, rr.Clear(recursive=False), static=static)
        return
    m = cavity.surface_mesh()
    rec.log(entity, _mesh3d(m.vertices, m.faces, color, m.vertex_normals), static=static)
    rec.log(f"{entity}/label", rr.TextDocument(str(cavity)), static=static)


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
    # static: one-shot results show on every timeline (data without the viewer's active timeline
    # would not show at all)
    rec.log(f"world/{root}/jaws", rr.Arrows3D(origins=origins, vectors=vectors, labels=labels,
                                              colors=[[40, 40, 40]] * len(obs)), static=True)
    rec.log(f"plots/{root}/depth_mm", rr.BarChart([o.depth_mm for o in obs]), static=True)
    rec.log(f"plots/{root}/ratio", rr.BarChart([o.ratio for o in obs]), static=True)


def log_estimation(rec: rr.RecordingStream, root: str, result) -> None:
    """Energy per iteration of every family fit, BIC per family, and the chosen cavity."""
    for family, fit in result.fits.items():
        for i, e in enumerate(fit.energy_history):
            rec.set_time("iteration", sequence=i)
            rec.log(f"plots/{root}/energy/{family}", rr.Scalars(e))
    rec.reset_time()
    families = list(result.fits)
    rec.log(f"plots/{root}/bic", rr.BarChart([result.fits[f].bic for f in families]), static=True)
    rec.log(f"plots/{root}/bic/families", rr.TextDocument(", ".join(families)), static=True)
    best = result.best
    log_cavity(rec, f"world/{root}/estimate", best.cavity, static=True)
    log_text(rec, f"{root}: {best.family} {best.cavity} (BIC {best.bic:.2f})")
    rows = "\n".join(f"| {f} | {fit.bic:.2f} | {fit.bic - best.bic:+.2f} | `{fit.cavity}` |"
                     for f, fit in sorted(result.fits.items(), key=lambda kv: kv[1].bic))
    rec.log(f"plots/{root}/summary", rr.TextDocument(
        f"**{root}: {best.family}** `{best.cavity}`\n\n| family | BIC | ΔBIC | fit |\n|---|---|---|---|\n{rows}",
        media_type=rr.MediaType.MARKDOWN), static=True)


def log_correction(rec: rr.RecordingStream, root: str, result) -> None:
    """Force ratio per grasp and the cavity after every correction step."""
    for group in {r.group for step in result.steps for r in step.replays}:  # dots: one step is one point
        rec.log(f"plots/{root}/force_ratio/{group}", rr.SeriesPoints(marker_sizes=6.0), static=True)
    for k, step in enumerate(result.steps):
        rec.set_time("correction_step", sequence=k + 1)
        for r in step.replays:
            rec.log(f"plots/{root}/force_ratio/{r.group}", rr.Scalars(r.ratio))
        log_cavity(rec, f"world/{root}/corrected", step.cavity_after, CORRECTED_COLOR)
    rec.reset_time()


# -- stage 1, probing and the deformed cube (used by `select --record`, the probe routine and
#    the session app) --------------------------------------------------------------------------
SELECTED_COLOR = [240, 170, 40, 110]  # the chosen grasps' jaws, translucent under the probing jaws


def _jaw_boxes(gripper: Gripper, locations, squeeze_mm: dict | None = None, color=JAW_COLOR) -> rr.Boxes3D:
    """One 5 mm thick box per jaw, outside its face (moved in by its depth when given)."""
    centers, half_sizes, labels = [], [], []
    for loc in locations:
        c = np.asarray(loc.point(gripper), float)
        depth = (squeeze_mm or {}).get(loc.name, 0.0)
        c[loc.axis] = loc.sign * (SIDE / 2 - depth + 2.5)
        hs = np.full(3, gripper.jaw_mm / 2)
        hs[loc.axis] = 2.5
        centers.append(c)
        half_sizes.append(hs)
        labels.append(loc.name)
    return rr.Boxes3D(centers=centers, half_sizes=half_sizes, labels=labels,
                      colors=[color] * len(centers), fill_mode="solid")


def log_selection(rec: rr.RecordingStream, selection, gripper: Gripper) -> None:
    """Stage 1: the best margin per set size (bars over the number of grasps), the chosen
    grasps' jaws on the cube and the ranked sets as text."""
    search = selection.primary
    sizes = sorted(k for k, m in search.best_margin_by_size.items() if m is not None)
    rec.log("plots/selection/margin", rr.BarChart([float(search.best_margin_by_size[k]) for k in sizes],
                                                  abscissa=[float(k) for k in sizes]), static=True)
    if search.selected:
        locs = [loc for g in search.selected for loc in parse_group(g).locations()]
        rec.log("world/selection/jaws", _jaw_boxes(gripper, locs, color=SELECTED_COLOR), static=True)
    lines = [f"{gripper.name}: chosen {', '.join(search.selected or ['none'])} (margin "
             f"{search.margin if search.margin is not None else float('nan'):.2f}, γ = {selection.params['gamma']})", ""]
    lines += [f"{i + 1}. {', '.join(r.groups)}: margin {r.margin:.2f}" for i, r in enumerate(search.ranked)]
    rec.log("selection/ranked", rr.TextDocument("\n\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
    log_text(rec, lines[0])


def log_probe_reading(rec: rr.RecordingStream, gripper: Gripper, location, repetition: int, depth_mm: float,
                      force_n: float | None) -> None:
    """One jaw reading of the probe routine, on the ``repetition`` timeline."""
    rec.set_time("repetition", sequence=int(repetition))
    rec.log(f"plots/probe/depth_mm/{location.name}", rr.Scalars(float(depth_mm)))
    if force_n is not None:
        rec.log(f"plots/probe/force_n/{location.name}", rr.Scalars(float(force_n)))
    rec.log("world/probe/jaws", _jaw_boxes(gripper, [location, location.opposite()], {location.name: depth_mm}))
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
        log_cavity(rec, f"world/{root}/truth", e.truth, TRUTH_COLOR, static=True)


def _record_each(path: str | Path, blueprint, items, estimate_of, log_one) -> None:
    """One recording of stage 2 (or 2 and 3) on every item: the blueprint over the items'
    samples and families, the cube, then ``log_one(rec, item)`` for each."""
    with recording_file(path) as rec:
        ests = [estimate_of(i) for i in items]
        blueprints.send(rec, blueprint([f"{e.sample}/{e.gripper}" for e in ests],
                                       list(ests[0].result.fits) if ests else []))
        log_cube(rec)
        for item in items:
            log_one(rec, item)


def record_estimates(path: str | Path, estimates) -> None:
    """A recording of stage 2 on every ``labcore.workflow.session.SampleEstimate``."""
    _record_each(path, blueprints.estimate_blueprint, estimates, lambda e: e, _log_sample)


def _log_sample_correction(rec: rr.RecordingStream, c) -> None:
    """A ``SampleCorrection``: stage 2, the steps, then the result kept and why."""
    _log_sample(rec, c.estimate, c.result)
    root = f"{c.estimate.sample}/{c.estimate.gripper}"
    if c.error:
        log_text(rec, f"{root}: the correction failed ({c.error}): kept the estimate", level="WARN")
    elif (outcome := c.outcome()) is not None:
        level, text = outcome
        log_text(rec, f"{root}: {text} ({c.cavity})", level=level)


def record_corrections(path: str | Path, corrections) -> None:
    """A recording of stages 2 and 3 on every ``labcore.workflow.session.SampleCorrection``."""
    _record_each(path, blueprints.correct_blueprint, corrections, lambda c: c.estimate, _log_sample_correction)


# -- the physics model (issue 11) -----------------------------------------------------------------
def log_physics_estimation(rec: rr.RecordingStream, root: str, result, reason: str = "") -> None:
    """Stage 2 through the calibrated FEM surrogate: family probabilities and BIC per family,
    the fitted against the measured depth of every jaw, the chosen cavity, and a summary with
    the 95 % intervals and the measurement model."""
    families = list(result.fits)
    probs = result.probabilities()
    rec.log(f"plots/{root}/probability", rr.BarChart([probs.get(f, 0.0) for f in families]), static=True)
    rec.log(f"plots/{root}/bic", rr.BarChart([result.fits[f].bic for f in families]), static=True)
    rec.log(f"plots/{root}/bic/families", rr.TextDocument(", ".join(families)), static=True)
    best = result.best
    obs = result.observations
    rec.log(f"plots/{root}/depth_fitted_mm",
            rr.BarChart([best.predicted_mm.get(o.location.name, float("nan")) for o in obs]), static=True)
    log_cavity(rec, f"world/{root}/estimate", best.cavity, static=True)
    named = f"{result.family} (closest {best.family})" if result.unexplained is not None else best.family
    log_text(rec, f"{root}: {named} {best.cavity} (p = {probs.get(best.family, 0.0):.2f}, BIC {best.bic:.2f})")
    rec.log(f"plots/{root}/summary", rr.TextDocument(_physics_summary(root, result, reason),
                                                     media_type=rr.MediaType.MARKDOWN), static=True)


def physics_family_markdown(result) -> str:
    """The families of a physics result as a markdown table, lowest BIC first: probability,
    BIC and fit; a degenerate fit (never named, its family keeps its BIC weight) marked *."""
    probs = result.probabilities()
    fits = sorted(result.fits.items(), key=lambda kv: kv[1].bic)
    rows = "\n".join(f"| {f}{' *' if fit.degenerate else ''} | {probs.get(f, 0.0):.3f} | {fit.bic:.2f} | `{fit.cavity}` |"
                     for f, fit in fits)
    note = ("\n\n\\* only the family's smallest sizes fit (a degenerate fit, never named)"
            if any(fit.degenerate for _, fit in fits) else "")
    return f"| family | p | BIC | fit |\n|---|---|---|---|\n{rows}{note}"


def _physics_summary(root: str, result, reason: str) -> str:
    best, m = result.best, result.model
    intervals = ", ".join(f"{k} [{lo:.1f}, {hi:.1f}]" for k, (lo, hi) in best.interval95.items()) or "–"
    jaws = "\n".join(f"| {o.location.name} | {o.depth_mm:.3f} | {best.predicted_mm.get(o.location.name, float('nan')):.3f} |"
                      for o in result.observations)
    named = f"{result.family} (closest {best.family})" if result.unexplained is not None else best.family
    return (f"**{root}: {named}** `{best.cavity}` (physics model{': ' + reason if reason else ''})\n\n"
            f"95 % intervals (half-lengths, mm): {intervals}\n\n"
            f"measurement model: E = {m.e_mpa:.3f} MPa, δ₀ = {m.offset_mm:.3f} mm"
            f"{'' if m.calibrated else ' (not calibrated)'}\n\n"
            f"{physics_family_markdown(result)}\n\n"
            f"| jaw | measured (mm) | fitted (mm) |\n|---|---|---|\n{jaws}")


def log_physics_correction(rec: rr.RecordingStream, root: str, correction) -> None:
    """Stage 3 on the calibrated FEM: the FEM misfit (RMS relative) per Gauss–Newton step, the
    cavity after each accepted step, and the fit before/after with the one kept."""
    rec.log(f"plots/{root}/fem_misfit", rr.SeriesPoints(marker_sizes=6.0), static=True)
    rec.set_time("correction_step", sequence=0)
    rec.log(f"plots/{root}/fem_misfit", rr.Scalars(correction.rms_before))
    for k, step in enumerate(correction.steps):
        rec.set_time("correction_step", sequence=k + 1)
        rec.log(f"plots/{root}/fem_misfit", rr.Scalars(step.rms_rel))
    rec.reset_time()
    log_cavity(rec, f"world/{root}/corrected", correction.cavity, CORRECTED_COLOR, static=True)
    log_text(rec, f"{root}: FEM misfit {100 * correction.rms_before:.1f} % → {100 * correction.rms_after:.1f} %, "
             f"kept the {correction.kept} ({correction.cavity})"
             + "".join(f"; {w}" for w in correction.warnings), level="WARN" if correction.warnings else "INFO")


def _log_physics_sample(rec: rr.RecordingStream, e, correction=None) -> None:
    root = f"{e.sample}/{e.gripper}"
    log_measurements(rec, root, e.result.observations, GRIPPERS[e.gripper])
    log_physics_estimation(rec, root, e.result, e.model_reason)
    for note in e.notes:
        log_text(rec, f"{root}: {note}", level="WARN")
    if correction is not None:
        log_physics_correction(rec, root, correction)
    if e.truth is not None:
        log_cavity(rec, f"world/{root}/truth", e.truth, TRUTH_COLOR, static=True)


def record_physics_estimates(path: str | Path, estimates) -> None:
    """A recording of stage 2 with the physics model (``labcore.models.physics_session.PhysicsEstimate``)."""
    _record_each(path, blueprints.physics_estimate_blueprint, estimates, lambda e: e, _log_physics_sample)


def record_physics_corrections(path: str | Path, corrections) -> None:
    """A recording of stages 2 and 3 with the physics model (``PhysicsSampleCorrection``)."""
    _record_each(path, blueprints.physics_correct_blueprint, corrections, lambda c: c.estimate, lambda rec, c: _log_physics_sample(rec, c.estimate, c.result))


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
                                          vertex_colors=colormap(vm_nodes, 0.0, vmax)), static=True)
    rec.log(f"{root}/deformed/legend", rr.TextDocument(
        f"von Mises stress (Cauchy), per node: 0 (purple) … {vmax * 1000:.1f} kPa (yellow, 99th percentile); "
        f"max {float(vm.max()) * 1000:.1f} kPa"), static=True)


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
                                       fill_mode="solid"), static=True)
    rec.log(f"{root}/forces", rr.Arrows3D(origins=origins, vectors=vectors, labels=labels, colors=[FORCE_COLOR] * 2),
            static=True)


def record_grasp(path: str | Path, grasp, cavity: Cavity, gripper: Gripper, group: LocationGroup) -> None:
    """A recording of one solved grasp (``grasp``: a ``sim.GraspRecord`` with its fields)."""
    with recording_file(path) as rec:
        blueprints.send(rec, blueprints.squeeze_blueprint())
        log_grasp(rec, grasp, cavity, gripper, group)


def log_grasp(rec: rr.RecordingStream, grasp, cavity: Cavity, gripper: Gripper, group: LocationGroup,
              root: str = "world/grasp") -> None:
    """One solved grasp under ``root``: the deformed cube coloured by von Mises stress, the jaws,
    the forces and a summary; all static (one solved state, shown on every timeline)."""
    rec.log("world/cube/outline", rr.Boxes3D(half_sizes=[[HALF_SIDE] * 3], colors=[[150, 150, 150]],
                                             fill_mode="majorwireframe"), static=True)
    _log_deformed(rec, root, grasp.fields)
    if not isinstance(cavity, NoCavity):
        log_cavity(rec, f"{root}/cavity_undeformed", cavity, static=True)
    _log_jaws(rec, root, grasp, gripper, group)
    log_text(rec, f"{cavity} {gripper.name} {group.name}: F = {grasp.force_n:.3f} N, depths "
             f"+{grasp.depth_plus_mm:.3f} / -{grasp.depth_minus_mm:.3f} mm, {grasp.elements} elements "
             f"({grasp.model} model), {grasp.newton_iterations} Newton iterations")
    rec.log(f"{root}/summary", rr.TextDocument(
        f"**{cavity}**, {gripper.name} {group.name}\n\n- jaw force {grasp.force_n:.3f} N\n"
        f"- depths +{grasp.depth_plus_mm:.3f} / −{grasp.depth_minus_mm:.3f} mm (squeeze {grasp.squeeze_mm:.3f} mm)\n"
        f"- {grasp.elements} quadratic tets ({grasp.model} model), {grasp.newton_iterations} Newton iterations"
        + (f"\n- **extrapolated**: {grasp.note}" if getattr(grasp, "extrapolated", False) else ""),
        media_type=rr.MediaType.MARKDOWN), static=True)


def record_selection(path: str | Path, selection, gripper: Gripper) -> None:
    """A recording of stage 1: the chosen grasps on the cube, the margins, the ranked sets."""
    with recording_file(path) as rec:
        blueprints.send(rec, blueprints.select_blueprint())
        log_cube(rec)
        log_selection(rec, selection, gripper)
