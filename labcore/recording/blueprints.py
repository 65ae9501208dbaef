"""Rerun blueprints: how each kind of recording opens in the viewer.

Without a blueprint the viewer lays out one small panel per entity group (an estimate opened on
a flat grey face and empty panels). Each recording kind gets one function here that says what
matters: a large 3D view framed on the cube beside the plots of that kind, BIC per family as a
bar chart, and the time series on the timeline the blueprint opens on (``iteration`` for a fit,
``correction_step`` for stage 3, ``repetition`` for probing). One-shot results (bars, meshes,
jaws) are logged static by :mod:`labcore.recording`, so they show on every timeline. A
recording with several samples gets one tab per sample, so one sample is shown at a time.

The entity paths are those written by :mod:`labcore.recording`.
"""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from ..core.geometry import HALF_SIDE

# The eye sits up and to the side of the cube, far enough to see all of it and the jaws.
_EYE = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=[3.4 * HALF_SIDE, -2.9 * HALF_SIDE, 2.2 * HALF_SIDE],
                         look_target=[0.0, 0.0, 0.0], eye_up=[0.0, 0.0, 1.0])
_BACKGROUND = [250, 250, 252]

# The translucent cube mesh hides what is inside it in the viewer (it renders as one flat face);
# the views show its outline instead.
_CUBE = ["+ /world/cube/outline"]


def cube_view(contents: list[str], name: str = "cube") -> rrb.Spatial3DView:
    """A 3D view framed on the cube, showing the cube's outline and ``contents``."""
    return rrb.Spatial3DView(origin="/world", contents=_CUBE + contents, name=name, eye_controls=_EYE,
                             background=_BACKGROUND, line_grid=rrb.LineGrid3D(visible=False))


def bic_view(root: str, families) -> rrb.BarChartView:
    """BIC per family as bars, in the order given (named in the view's title)."""
    return rrb.BarChartView(origin=f"/plots/{root}/bic", contents="$origin",
                            name="BIC (lower is better), bars: " + " · ".join(families))


def _series(origin: str, name: str) -> rrb.TimeSeriesView:
    """A time series view; it plots against the timeline the blueprint's time panel shows."""
    return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=rrb.Corner2D.RightTop)


def _time_panel(timeline: str) -> rrb.TimePanel:
    return rrb.TimePanel(timeline=timeline, state="collapsed", play_state="paused")


def _ratio_view(root: str) -> rrb.BarChartView:
    return rrb.BarChartView(origin=f"/plots/{root}/ratio", contents="$origin",
                            name="depth ratio per jaw (measured / homogeneous), location order")


def _sample_panel(root: str, families, with_correction: bool) -> rrb.Horizontal:
    world = [f"+ /world/{root}/**"]
    if with_correction:  # the corrected cavity and the force ratios follow correction_step
        plots = [_series(f"/plots/{root}/force_ratio", "FEM / measured force per grasp, per correction step"),
                 bic_view(root, families), _ratio_view(root)]
    else:
        plots = [bic_view(root, families), _series(f"/plots/{root}/energy", "fit energy per iteration (each family)"),
                 _ratio_view(root)]
    left = rrb.Vertical(cube_view(world, name=root),
                        rrb.TextDocumentView(origin=f"/plots/{root}/summary", name="result"), row_shares=[4, 1])
    return rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[3, 2], name=root)


def _per_sample(roots, families, with_correction: bool) -> rrb.Blueprint:
    panels = [_sample_panel(r, families, with_correction) for r in roots]
    body = panels[0] if len(panels) == 1 else rrb.Tabs(*panels, name="samples")
    return rrb.Blueprint(body, _time_panel("correction_step" if with_correction else "iteration"), collapse_panels=True)


def estimate_blueprint(roots: list[str], families) -> rrb.Blueprint:
    """``estimate``: per sample (``sample/gripper``), the jaws and the fitted cavity in the cube,
    BIC per family, the energy of each fit per iteration and the depth ratios (one tab per
    sample; opens on the ``iteration`` timeline)."""
    return _per_sample(roots, families, with_correction=False)


def correct_blueprint(roots: list[str], families) -> rrb.Blueprint:
    """``correct``: per sample, the estimate (static) and the corrected cavity in the cube, the
    FEM/measured force ratio per grasp, BIC per family and the depth ratios (opens on the
    ``correction_step`` timeline, which the corrected cavity follows)."""
    return _per_sample(roots, families, with_correction=True)


def _physics_panel(root: str, families, with_correction: bool) -> rrb.Horizontal:
    """One sample of the physics model: the cube with the jaws and cavities, the summary (the
    intervals, the measured and fitted depth per jaw), and the family probabilities, BIC, the
    measured and the fitted depths (and the FEM misfit per step after a correction)."""
    plots = [rrb.BarChartView(origin=f"/plots/{root}/probability", contents="$origin",
                              name="family probability (BIC weights), bars: " + " · ".join(families)),
             bic_view(root, families),
             rrb.BarChartView(origin=f"/plots/{root}/depth_mm", contents="$origin", name="measured depth per jaw (mm)"),
             rrb.BarChartView(origin=f"/plots/{root}/depth_fitted_mm", contents="$origin",
                              name="fitted depth per jaw (mm), same order")]
    if with_correction:
        plots.insert(0, _series(f"/plots/{root}/fem_misfit", "FEM misfit (RMS relative) per Gauss–Newton step"))
    left = rrb.Vertical(cube_view([f"+ /world/{root}/**"], name=root),
                        rrb.TextDocumentView(origin=f"/plots/{root}/summary", name="result"), row_shares=[3, 2])
    return rrb.Horizontal(left, rrb.Vertical(*plots), column_shares=[3, 2], name=root)


def _physics_per_sample(roots, families, with_correction: bool) -> rrb.Blueprint:
    panels = [_physics_panel(r, families, with_correction) for r in roots]
    body = panels[0] if len(panels) == 1 else rrb.Tabs(*panels, name="samples")
    return rrb.Blueprint(body, _time_panel("correction_step"), collapse_panels=True)


def physics_estimate_blueprint(roots: list[str], families) -> rrb.Blueprint:
    """``estimate --model physics``: per sample, the fitted cavity in the cube, family
    probabilities, BIC, measured and fitted depths (one tab per sample)."""
    return _physics_per_sample(roots, families, with_correction=False)


def physics_correct_blueprint(roots: list[str], families) -> rrb.Blueprint:
    """``correct --model physics``: as the estimate, with the corrected cavity and the FEM
    misfit per Gauss–Newton step (opens on the ``correction_step`` timeline)."""
    return _physics_per_sample(roots, families, with_correction=True)


def squeeze_blueprint() -> rrb.Blueprint:
    """``squeeze``: the deformed cube coloured by von Mises stress, large, and the numbers of the
    grasp (force, depths, mesh) as text beside it."""
    return rrb.Blueprint(
        rrb.Horizontal(cube_view(["+ /world/grasp/**"], name="deformed cube (von Mises)"),
                       rrb.Vertical(rrb.TextDocumentView(origin="/world/grasp/summary", name="grasp"),
                                    rrb.TextDocumentView(origin="/world/grasp/deformed/legend", name="stress scale")),
                       column_shares=[3, 1]),
        collapse_panels=True)


def select_blueprint() -> rrb.Blueprint:
    """``select``: the chosen grasps on the cube, the margin against set size and the ranked sets."""
    return rrb.Blueprint(
        rrb.Horizontal(cube_view(["+ /world/selection/**"], name="chosen grasps"),
                       rrb.Vertical(rrb.BarChartView(origin="/plots/selection/margin", contents="$origin",
                                                     name="best margin against set size (grasps)"),
                                    rrb.TextDocumentView(origin="/selection/ranked", name="ranked sets")),
                       column_shares=[3, 2]),
        collapse_panels=True)


def probe_blueprint() -> rrb.Blueprint:
    """``probe``: the jaws on the cube as they squeeze, and depth and force per repetition."""
    return rrb.Blueprint(
        rrb.Horizontal(cube_view(["+ /world/probe/**"], name="probing"),
                       rrb.Vertical(_series("/plots/probe/depth_mm", "depth per jaw (mm), per repetition"),
                                    _series("/plots/probe/force_n", "jaw force (N), per repetition")),
                       column_shares=[3, 2]),
        _time_panel("repetition"), collapse_panels=True)


def bench_probe_blueprint() -> rrb.Blueprint:
    """The probe routine on the bench (``hardware.probe_record``, metres in the arm's base
    frame): the arm, the jaws, the true and tracked cube and the deformed FEM cube in one large
    3D view; beside it depth and force per jaw and the stop current per grasp, and the routine's
    log. Opens on ``sim_time`` (the arm's motion; the plots carry the ``repetition`` and
    ``grasp`` timelines as well)."""
    plots = rrb.Vertical(_series("/plots/depth_mm", "depth per jaw (mm)"),
                         _series("/plots/force_n", "jaw force from the current (N)"),
                         _series("/plots/current_ma", "stop current per grasp (mA)"),
                         rrb.TextLogView(origin="/log", name="probe routine"))
    bench = rrb.Spatial3DView(origin="/world", name="bench: arm, jaws, cube", background=_BACKGROUND)
    return rrb.Blueprint(rrb.Horizontal(bench, plots, column_shares=[3, 2]), _time_panel("sim_time"),
                         collapse_panels=True)


def session_blueprint(families) -> rrb.Blueprint:
    """A guided session: one large 3D view of the cube (chosen grasps, probing jaws, estimate,
    corrected cavity, the hidden one once revealed), and one tab per step: probing depths, the
    deformed cube coloured by stress, selection margins, BIC, depth ratios, correction force
    ratios, and the bench of the probe routine (under ``/bench``: the arm moving, the jaws, the
    tracked cube, on the ``sim_time`` timeline). Opens on the ``repetition`` timeline (probing, the part that runs live); the other
    steps' results are static."""
    deformed = rrb.Spatial3DView(origin="/world", contents=_CUBE + ["+ /world/session/deformed/**"],
                                 name="correction: deformed cube (von Mises)", eye_controls=_EYE,
                                 background=_BACKGROUND, line_grid=rrb.LineGrid3D(visible=False))
    bench = rrb.Spatial3DView(origin="/bench/world", name="probing: the bench (arm, jaws, tracked cube; metres)",
                              background=_BACKGROUND)
    plots = rrb.Tabs(
        _series("/plots/probe/depth_mm", "probing: depth per jaw (mm), per repetition"),
        bench,
        deformed,
        rrb.BarChartView(origin="/plots/selection/margin", contents="$origin", name="selection: margin per set size"),
        bic_view("session", families),
        _ratio_view("session"),
        rrb.BarChartView(origin="/plots/session/force_ratio_final", contents="$origin",
                         name="correction: FEM / measured force per grasp (last step)"),
        _series("/plots/session/fem_misfit", "correction (physics): FEM misfit per Gauss–Newton step"),
        name="steps")
    main = cube_view(["+ /world/**", "- /world/cube", "- /world/session/corrected", "- /world/session/deformed/**"],
                     name="session")
    return rrb.Blueprint(
        rrb.Horizontal(main, rrb.Vertical(plots, rrb.Tabs(
            rrb.TextDocumentView(origin="/plots/session/summary", name="estimate"),
            rrb.TextDocumentView(origin="/plots/session/correction", name="correction: before/after, kept")),
            row_shares=[3, 1]), column_shares=[3, 2]),
        _time_panel("repetition"), collapse_panels=True)


def send(rec: rr.RecordingStream, blueprint: rrb.Blueprint) -> None:
    """Attach ``blueprint`` to the recording (the viewer opens with it)."""
    rec.send_blueprint(blueprint)
