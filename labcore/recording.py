"""Rerun recordings (.rrd) of what each step does: cube, measured depths, fits, meshes.

Entity layout (one subtree per sample and gripper):
    world/cube                     the silicone cube (translucent), static
    world/{sample}/{gripper}/...   jaws and depths, estimated cavity mesh, corrected mesh
    plots/{sample}/{gripper}/...   energy per iteration, BIC per family, force ratios
    log                            text log of the run
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import rerun as rr

from .geometry import SIDE, Cavity, NoCavity, solid_mesh
from .locations import Gripper

APP_ID = "cavitylab"
CUBE_COLOR = [180, 200, 230, 60]
CAVITY_COLOR = [230, 90, 60, 255]
CORRECTED_COLOR = [60, 170, 90, 150]  # translucent: the estimate shows through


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
JAW_COLOR = [90, 90, 200, 200]


def _jaw_boxes(gripper: Gripper, locations, squeeze_mm: dict | None = None) -> rr.Boxes3D:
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
                      colors=[JAW_COLOR] * len(centers), fill_mode="solid")


def log_selection(rec: rr.RecordingStream, selection, gripper: Gripper) -> None:
    """Stage 1: the best margin per set size (bars over the number of grasps), the chosen
    grasps' jaws on the cube and the ranked sets as text."""
    from .locations import parse_group

    search = selection.primary
    sizes = sorted(k for k, m in search.best_margin_by_size.items() if m is not None)
    rec.log("plots/selection/margin", rr.BarChart([float(search.best_margin_by_size[k]) for k in sizes],
                                                  abscissa=[float(k) for k in sizes]), static=True)
    if search.selected:
        locs = [loc for g in search.selected for loc in parse_group(g).locations()]
        rec.log("world/selection/jaws", _jaw_boxes(gripper, locs), static=True)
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

