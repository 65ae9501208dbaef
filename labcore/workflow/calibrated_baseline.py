"""Stage 1's baseline table on the calibrated measurement model (issue 11 item 1).

The nominal table (``sim.baseline.build_baseline_table``) holds, per hypothesis and jaw, F_B =
the FEM force at the total squeeze 2·h_flat and h_B = the FEM depth at F_MAX, both at
E = 0.25 MPa with no offset. On the calibrated model a jaw reads

    reading(F) = depth_FEM(F; E) + δ₀ + c·F,   depth_FEM(F; E) = depth_FEM(F·E0/E; E0)

(F ∝ E at a fixed squeeze, ``sim.response``), so the homogeneous cube reads h_ref =
reading_none(F_MAX) at a face centre, h_B is the reading of the hypothesis at F_MAX, and F_B
is the force at which the hypothesis' two jaws read 2·h_ref together, the same definitions as
the nominal table's with the bench's readings in place of the FEM's. Both need each grasp's
force–squeeze curve at E0 (a ladder of forces on one mesh, cached per rung), not the two
points per grasp the shipped ``labcore/data/stage1_G20.csv`` holds (F at one squeeze, depth
at 7.5 N): depths at F_MAX·E0/E ≈ 3 N and forces at another squeeze are not in it, so a
calibrated selection needs these curves freshly solved (the first time; then the cache).
Sealed air breaks F ∝ E and is refused here.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
from scipy.optimize import brentq

from sim.baseline import MAX_SQUEEZE_MM, BaselineResult, baseline_hypotheses, plan_baseline
from sim.batch import Progress, run_batch
from sim.response import E0_MPA, FORCE_LADDER_N, curve_from_outcome, curve_task

from ..core.cavities import PAPER_FAMILIES
from ..core.geometry import NoCavity
from ..core.locations import GROUPS, as_gripper, parse_group
from ..stages.measurement_model import MeasurementModel

#: the homogeneous cube's reference grasp (its reading is h_ref, the calibrated h_flat)
REFERENCE_GROUP = "X:center"


def ladder_for(model: MeasurementModel, f_max_n: float) -> tuple[float, ...]:
    """The rungs (N at E0) a calibrated table needs: up to half again past F_MAX·E0/E, where
    the readings at F_MAX lie, and one rung beyond."""
    q = f_max_n * E0_MPA / model.e_mpa
    inside = [f for f in FORCE_LADDER_N if f <= 1.5 * q]
    beyond = [f for f in FORCE_LADDER_N if f > 1.5 * q][:1]
    return tuple(inside + beyond) if len(inside) + len(beyond) >= 2 else FORCE_LADDER_N[:2]


def _readings(curve, force_n, model: MeasurementModel):
    """(reading₊, reading₋, extrapolated) of a curve at jaw force ``force_n`` on the model."""
    dp, dm, flag = curve.depths_at(force_n, model.e_mpa)
    return (float(model.measured_depth(dp, force_n)), float(model.measured_depth(dm, force_n)), bool(np.any(flag)))


def force_at_readings(curve, target_sum_mm: float, model: MeasurementModel, f_max_n: float) -> tuple[float, bool]:
    """The jaw force at which the two jaws read ``target_sum_mm`` together (F_B), and whether it
    lies beyond the curve's solved rungs (then read along its secant, flagged)."""
    def excess(f):
        rp, rm, _ = _readings(curve, f, model)
        return rp + rm - target_sum_mm

    lo, hi = 1e-6, 4.0 * f_max_n
    while excess(hi) < 0 and hi < 1e3:  # a very stiff hypothesis: widen (secant continuation)
        hi *= 2.0
    if excess(lo) > 0:  # even no force reads deeper than the target (δ₀ ≥ h_ref): no root
        return 0.0, True
    f = float(brentq(excess, lo, hi, xtol=1e-9))
    return f, f * E0_MPA / model.e_mpa > curve.max_force_n


def calibrated_baseline_table(gripper, model: MeasurementModel, settings=None, *, families=PAPER_FAMILIES,
                              groups=None, cache=True, scheduler=None, workers: int | None = None,
                              progress: Progress | None = None, ladder=None,
                              max_squeeze_mm: float | None = MAX_SQUEEZE_MM) -> BaselineResult:
    """The stage-1 table (``labcore.stages.selection`` columns) on the calibrated ``model``: one
    response curve per unique grasp (the cube's symmetries shared, cached per rung), read as
    the module says. ``h_flat_mm`` of the result is h_ref. Raises ``RuntimeError`` naming the
    grasps that failed, ``ValueError`` for a sealed-air model."""
    if model.sealed_air:
        raise ValueError("a sealed-air measurement model does not scale with E: its stage-1 table needs curves "
                         "at the calibrated E (not implemented); use a calibration without air")
    g = as_gripper(gripper)
    groups = list(GROUPS) if groups is None else [parse_group(x) if isinstance(x, str) else x for x in groups]
    plan = plan_baseline(baseline_hypotheses(families), groups)
    ladder = ladder or ladder_for(model, g.f_max_n)
    requests = list(plan.solves)
    # the reference grasp once: the same job twice in one batch trips the cache's claim
    # bookkeeping (sim.cache.Claim.release with a nested claim released last)
    ref = next((i for i, (c, grp) in enumerate(requests) if c.family == "none" and grp.name == REFERENCE_GROUP), None)
    if ref is None:
        ref = len(requests)
        requests.append((NoCavity(), parse_group(REFERENCE_GROUP)))
    tasks = [curve_task(c, g.name, grp.name, settings, None, ladder, max_squeeze_mm) for c, grp in requests]
    t0 = time.perf_counter()
    res = run_batch(tasks, cache=cache, scheduler=scheduler, workers=workers, progress=progress)
    res.raise_errors()
    curves = [curve_from_outcome(o) for o in res.outcomes]
    ref_p, ref_m, _ = _readings(curves[ref], g.f_max_n, model)
    h_ref = 0.5 * (ref_p + ref_m)
    per_solve = []
    for curve in curves[:len(plan.solves)]:
        rp, rm, flag_h = _readings(curve, g.f_max_n, model)
        f_b, flag_f = force_at_readings(curve, 2.0 * h_ref, model, g.f_max_n)
        per_solve.append((rp, rm, f_b, flag_h, flag_f))
    rows = []
    for e in plan.entries:
        rp, rm, f_b, flag_h, _ = per_solve[e.solve]
        for sign in (1, -1):
            jaw_plus = (sign > 0) != e.swapped
            rows.append({"hypothesis": e.hypothesis, "family": e.family, "location": ("+" if sign > 0 else "-") + e.group,
                         "force_n": f_b, "depth_mm": rp if jaw_plus else rm, "group": e.group, "solve": e.solve,
                         "swapped": e.swapped, "transform": e.transform, "depth_extrapolated": flag_h})
    solves = [{"cavity": str(c), "group": grp.name, "F_B_n": s[2], "h_B_plus_mm": s[0], "h_B_minus_mm": s[1],
               "h_B_extrapolated": s[3], "F_B_extrapolated": s[4], "cached": o.cached, "seconds": o.seconds}
              for (c, grp), s, o in zip(plan.solves, per_solve, res.outcomes)]
    return BaselineResult(pd.DataFrame(rows), plan, h_ref, g.f_max_n, time.perf_counter() - t0, res.solved_tasks,
                          res.cached_tasks, res.backend, solves, max_squeeze_mm)
