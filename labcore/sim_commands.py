"""FEM-backed commands of ``python -m labcore`` (registered by ``labcore.cli``).

    squeeze CAVITY --gripper G20 --location X:center (--depth MM | --force N)   one grasp
    select  --gripper G20                                                       stage 1
    correct [DATA]                                                              stages 2 + 3

``--depth`` is the depth per jaw (the squeeze is twice it). Every grasp goes through the
on-disk cache of ``sim.cache`` unless ``--no-cache``; ``--mesh-scale F`` multiplies all
element sizes (2 = coarse and fast, for trials); ``--sealed-air`` adds the ideal gas sealed
in the cavity; ``--E`` sets Young's modulus (MPa).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
import time

import numpy as np

# Import the FEM engine here, so that labcore.cli can fall back to a clear "unavailable"
# message when it is missing (gmsh and felupe are imported lazily by sim itself).
from sim.baseline import MAX_SQUEEZE_MM
from sim.cache import GraspCache
from sim.fem import ConvergenceError, Material
from sim.mesh import MeshSettings

for _mod in ("gmsh", "felupe"):
    if importlib.util.find_spec(_mod) is None:
        raise ImportError(f"the FEM engine needs {_mod!r}, which is not installed")

from .cli import (EXIT_FAILURE, EXIT_OK, InputError, add_estimation_arguments, err_console, estimate_all,
                  load_inputs, print_results, result_record, settings_from_args, write_json)
from . import physics_command
from .geometry import HALF_SIDE, NoCavity, parse_cavity
from .locations import GRIPPERS, LocationError, parse_gripper, parse_group, parse_location



# -- shared options -------------------------------------------------------------------------
def _add_fem_arguments(p: argparse.ArgumentParser, parallel: bool = False) -> None:
    g = p.add_argument_group("FEM")
    g.add_argument("--mesh-scale", type=float, default=1.0,
                   help="multiply every element size (default 1; 2 is coarse and fast)")
    g.add_argument("--E", dest="young", type=float, default=None, help="Young's modulus in MPa (default 0.25)")
    g.add_argument("--sealed-air", action="store_true", help="ideal gas sealed in the cavity (p·V = p0·V0)")
    g.add_argument("--no-cache", action="store_true", help="do not read or write the grasp cache")
    g.add_argument("--cache-dir", help="grasp cache folder (default $CAVITYLAB_CACHE or ~/.cache/cavitylab/grasps)")
    if parallel:
        g.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores)")
        g.add_argument("--scheduler", help="Dask scheduler address (e.g. tcp://host:8786) instead of local processes")


def _fem_config(args):
    """(MeshSettings, Material, GraspCache) from the shared options; InputError on bad values."""
    scale = args.mesh_scale
    if not (math.isfinite(scale) and 0.25 <= scale <= 8):
        raise InputError(f"--mesh-scale must be between 0.25 and 8, got {scale}")
    settings = MeshSettings().scaled(scale)
    kw = {}
    if args.young is not None:
        if not (math.isfinite(args.young) and args.young > 0):
            raise InputError(f"--E must be a positive modulus in MPa, got {args.young}")
        kw["E"] = args.young
    material = Material(sealed_air=bool(args.sealed_air), **kw)
    cache = GraspCache(args.cache_dir, enabled=not args.no_cache)
    if getattr(args, "workers", None) is not None and args.workers < 1:
        raise InputError(f"--workers must be ≥ 1, got {args.workers}")
    return settings, material, cache


def _gripper(name: str):
    try:
        return parse_gripper(name)
    except LocationError as exc:
        raise InputError(str(exc)) from None


def _group(name: str):
    """A group name (X:center) or a single location (+X:center → its group)."""
    text = name.strip()
    try:
        if text[:1] in "+-":
            return parse_location(text).group
        return parse_group(text)
    except (LocationError, IndexError) as exc:
        raise InputError(f"--location: {exc}") from None


# -- squeeze ----------------------------------------------------------------------------------
def cmd_squeeze(args) -> int:
    from sim.simulator import FemSimulator

    try:
        cavity = parse_cavity(args.cavity)
    except ValueError as exc:
        raise InputError(f"CAVITY: {exc}") from None
    if not cavity.is_feasible(w_min=0.5):
        raise InputError(f"CAVITY {cavity} does not fit in the 50 mm cube (walls under 0.5 mm)")
    gripper, group = _gripper(args.gripper), _group(args.location)
    if (args.depth is None) == (args.force is None):
        raise InputError("give exactly one of --depth MM (per jaw) or --force N"
                         + (" (not both)" if args.depth is not None else ""))
    if args.depth is not None:
        if not (math.isfinite(args.depth) and 0 < args.depth < HALF_SIDE):
            raise InputError(f"--depth is the depth per jaw in mm and must be in (0, {HALF_SIDE:g}), got {args.depth}")
        kind, value = "squeeze", 2.0 * args.depth
    else:
        if not (math.isfinite(args.force) and args.force > 0):
            raise InputError(f"--force must be a positive jaw force in N, got {args.force}")
        kind, value = "force", float(args.force)
    settings, material, cache = _fem_config(args)
    sim = FemSimulator(settings, material, cache=cache)
    t0 = time.perf_counter()
    try:
        with err_console.status(f"solving {group.name} on {cavity} …", spinner="dots"):
            rec = sim.grasp(cavity, gripper, group, kind, value, with_fields=bool(args.record))
    except ConvergenceError as exc:
        err_console.print(f"error: the FEM solve failed: {exc}", markup=False, highlight=False)
        return EXIT_FAILURE
    seconds = time.perf_counter() - t0
    out = {
        "cavity": str(cavity), "gripper": gripper.name, "group": group.name,
        "load": {"kind": kind, "value": value, "unit": "mm (total squeeze)" if kind == "squeeze" else "N"},
        "force_n": rec.force_n, "depth_plus_mm": rec.depth_plus_mm, "depth_minus_mm": rec.depth_minus_mm,
        "squeeze_mm": rec.squeeze_mm, "model": rec.model, "elements": rec.elements, "nodes": rec.nodes,
        "newton_iterations": rec.newton_iterations, "seconds": seconds, "solve_seconds": rec.seconds,
        "cached": rec.cached, "cavity_volume_mm3": rec.cavity_volume_mm3,
        "gauge_pressure_mpa": rec.gauge_pressure_mpa, "linear_solver": rec.linear_solver,
        "material": material.to_dict(), "mesh_settings": settings.to_dict(), "cache_key": rec.key,
        # force loads past the stable range: depths extrapolated along the secant (a bound)
        "extrapolated": bool(rec.extrapolated), "note": rec.note,
    }
    if rec.extrapolated:
        err_console.print(f"warning: {rec.note}", markup=False, highlight=False)
    if args.record:
        record_grasp(args.record, rec, cavity, gripper, group)
        out["record"] = args.record
    if args.json:
        print(json.dumps(out, indent=2, allow_nan=True))
    else:
        _print_squeeze(out)
    return EXIT_OK


def _print_squeeze(o: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{o['cavity']} — {o['gripper']} {o['group']}", show_header=False)
    t.add_column("", style="bold")
    t.add_column("")
    ax = o["group"][0]
    t.add_row("jaw force", f"{o['force_n']:.3f} N")
    t.add_row(f"depth +{ax} / -{ax}", f"{o['depth_plus_mm']:.3f} / {o['depth_minus_mm']:.3f} mm")
    t.add_row("squeeze", f"{o['squeeze_mm']:.3f} mm")
    t.add_row("mesh", f"{o['model']} model, {o['elements']} quadratic tets, {o['nodes']} nodes")
    t.add_row("Newton iterations", str(o["newton_iterations"]))
    if o["gauge_pressure_mpa"]:
        t.add_row("sealed air", f"{o['gauge_pressure_mpa'] * 1000:.2f} kPa gauge")
    src = "cache" if o["cached"] else "solved"
    t.add_row("time", f"{o['seconds']:.2f} s ({src}; solve took {o['solve_seconds']:.2f} s)")
    Console().print(t)


# -- the grasp recording -------------------------------------------------------------------------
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


def record_grasp(path: str, rec, cavity, gripper, group) -> None:
    """Write a Rerun recording of one solved grasp (``rec`` with its fields)."""
    import rerun as rr

    from . import recording

    f = rec.fields
    pts, cells, surf, vm = f["points"], f["cells"], f["surface"], f["von_mises"]
    used, tri = np.unique(surf, return_inverse=True)
    tri = tri.reshape(-1, 3)
    vm_nodes = nodal_average(cells, vm, len(pts))[used]
    vmax = float(np.percentile(vm_nodes, 99)) if len(vm_nodes) else 1.0
    rr_rec = recording.open_recording(path)
    try:
        root = "world/grasp"
        rr_rec.log("world/cube/outline", rr.Boxes3D(half_sizes=[[HALF_SIDE] * 3], colors=[[150, 150, 150]]), static=True)
        mesh = rr.Mesh3D(vertex_positions=pts[used].astype(np.float32), triangle_indices=tri.astype(np.uint32),
                         vertex_colors=colormap(vm_nodes, 0.0, vmax))
        rr_rec.log(f"{root}/deformed", mesh)
        rr_rec.log(f"{root}/deformed/legend", rr.TextDocument(
            f"von Mises stress (Cauchy), per node: 0 (purple) … {vmax * 1000:.1f} kPa (yellow, 99th percentile); "
            f"max {float(vm.max()) * 1000:.1f} kPa"))
        if not isinstance(cavity, NoCavity):
            recording.log_cavity(rr_rec, f"{root}/cavity_undeformed", cavity)
        a = group.axis
        centers, half_sizes, origins, vectors, labels = [], [], [], [], []
        for sign, depth in ((1, rec.depth_plus_mm), (-1, rec.depth_minus_mm)):
            c = np.asarray(group.jaw_center(gripper, sign), float)
            face = c.copy()
            face[a] = sign * (HALF_SIDE - rec.squeeze_mm / 2)  # FEM frame: each jaw moved by s/2
            box = face.copy()
            box[a] += sign * 2.5  # 5 mm thick jaw, outside the face
            hs = np.full(3, gripper.jaw_mm / 2)
            hs[a] = 2.5
            centers.append(box)
            half_sizes.append(hs)
            inward = np.zeros(3)
            inward[a] = -sign
            length = 2.0 * rec.force_n  # 2 mm per N
            origins.append(face - inward * (5.0 + length))
            vectors.append(inward * length)
            labels.append(f"{'+' if sign > 0 else '-'}{'XYZ'[a]}: F = {rec.force_n:.2f} N, depth = {depth:.3f} mm")
        rr_rec.log(f"{root}/jaws", rr.Boxes3D(centers=centers, half_sizes=half_sizes,
                                              colors=[[90, 90, 200, 160]] * 2, fill_mode="solid"))
        rr_rec.log(f"{root}/forces", rr.Arrows3D(origins=origins, vectors=vectors, labels=labels,
                                                 colors=[[220, 60, 40]] * 2))
        rr_rec.log("plots/grasp/force_n", rr.Scalars(rec.force_n))
        rr_rec.log("plots/grasp/depth_plus_mm", rr.Scalars(rec.depth_plus_mm))
        rr_rec.log("plots/grasp/depth_minus_mm", rr.Scalars(rec.depth_minus_mm))
        recording.log_text(rr_rec, f"{cavity} {gripper.name} {group.name}: F = {rec.force_n:.3f} N, depths "
                           f"+{rec.depth_plus_mm:.3f} / -{rec.depth_minus_mm:.3f} mm, {rec.elements} elements "
                           f"({rec.model} model), {rec.newton_iterations} Newton iterations")
    finally:
        recording.close_recording(rr_rec)


# -- select -------------------------------------------------------------------------------------
def cmd_select(args) -> int:
    from labcore.selection import select_minimal_set

    from sim.baseline import build_baseline_table

    gripper = _gripper(args.gripper)
    if not (math.isfinite(args.max_squeeze) and args.max_squeeze >= 0):
        raise InputError(f"--max-squeeze must be ≥ 0 mm (0: no limit), got {args.max_squeeze}")
    settings, material, cache = _fem_config(args)
    if args.top < 1:
        raise InputError(f"--top must be ≥ 1, got {args.top}")
    try:
        base = build_baseline_table(gripper, settings, material, cache=cache, scheduler=args.scheduler,
                                    workers=args.workers, progress=True,
                                    max_squeeze_mm=args.max_squeeze or None)
    except RuntimeError as exc:
        err_console.print(f"error: {exc}", markup=False, highlight=False)
        return EXIT_FAILURE
    sel = select_minimal_set(base.table, gripper, identifiability=not args.no_identifiability,
                             h_flat_mm=base.h_flat_mm, top=args.top)
    payload = sel.to_dict()
    payload["baseline"] = base.summary()
    payload["baseline"]["solves"] = base.solves
    if args.table:
        from pathlib import Path

        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        base.table.to_csv(args.table, index=False)
    write_json(args.out, payload)
    if args.json:
        print(json.dumps(payload, indent=2, allow_nan=True))
    else:
        _print_selection(sel, base)
    return EXIT_OK


def _print_selection(sel, base) -> None:
    from rich.console import Console
    from rich.table import Table

    con = Console()
    s = base.summary()
    con.print(f"[bold]Stage 1 — {sel.params['gripper']}[/]: {s['rows']} table rows "
              f"({len(base.table['hypothesis'].unique())} hypotheses × {len(base.table['location'].unique())} locations) "
              f"from {s['unique_solves']} unique grasps ({s['solved_now']} solved now, {s['from_cache']} from the cache) "
              f"in {s['seconds']:.1f} s [{s['backend']}]; h_flat = {s['h_flat_mm']:.3f} mm, F_MAX = {s['f_max_n']} N")
    if s["extrapolated_solves"]:
        ex = [d for d in base.solves if d.get("h_B_extrapolated")]
        limit = "" if s["max_squeeze_mm"] is None else f" or the {s['max_squeeze_mm']:g} mm squeeze limit"
        con.print(f"note: F_MAX lies beyond the stable range{limit} for {len(ex)} grasp(s); "
                  "their h_B is extrapolated along the secant:", markup=False, highlight=False)
        for d in ex:
            con.print(f"  {d['cavity']} {d['group']}: {d.get('h_B_note', '')}", markup=False, highlight=False)
    prim = sel.primary
    rule = "with" if sel.identifiability else "without"
    mark = "" if prim.reached_threshold else f"  ({prim.note})"
    con.print(f"selected ({rule} the identifiability rule): [bold]{', '.join(prim.selected or [])}[/] "
              f"— margin {prim.margin:.2f}{mark}")
    t = Table(title=f"top sets of size {prim.size} ({rule} identifiability)")
    t.add_column("rank")
    t.add_column("groups")
    t.add_column("margin", justify="right")
    for k, r in enumerate(prim.ranked, 1):
        t.add_row(str(k), ", ".join(r.groups), f"{r.margin:.2f}")
    con.print(t)
    t = Table(title="best margin per set size (γ = 3)")
    t.add_column("size (groups)")
    t.add_column("with identifiability", justify="right")
    t.add_column("best set (with)")
    t.add_column("without", justify="right")
    t.add_column("best set (without)")
    w, wo = sel.with_identifiability, sel.without_identifiability
    for k in sorted(set(w.best_margin_by_size) | set(wo.best_margin_by_size)):
        if k > 8:
            break
        mw, mo = w.best_margin_by_size.get(k), wo.best_margin_by_size.get(k)
        t.add_row(str(k), "–" if mw is None else f"{mw:.2f}", ", ".join(w.best_set_by_size.get(k) or []) or "–",
                  "–" if mo is None else f"{mo:.2f}", ", ".join(wo.best_set_by_size.get(k) or []) or "–")
    con.print(t)


# -- correct --------------------------------------------------------------------------------------
def _replay_requests(cavity, obs, gripper):
    """The grasps ``labcore.correction.replay`` will ask for (to solve them in parallel first);
    none when a grasp lacks a jaw (``replay`` then says so)."""
    from .correction import replay_loads

    try:
        loads = replay_loads(obs)
    except ValueError:
        return []
    return [req for group, squeeze, base in loads
            for req in ((cavity, gripper, group, "squeeze", squeeze), (NoCavity(), gripper, group, "squeeze", base))]


def _step_record(step) -> dict:
    return {
        "cavity_before": str(step.cavity_before), "cavity_after": str(step.cavity_after),
        "dimensions_after_mm": step.cavity_after.dimensions_mm(),
        "scales": step.scales, "eta": step.eta, "pinned_axes": step.pinned, "redistributed": step.redistributed,
        "force_ratios": {r.group: r.ratio for r in step.replays},
        "replays": [{"group": r.group, "squeeze_mm": r.squeeze_mm, "force_n": r.force_n,
                     "baseline_squeeze_mm": r.baseline_squeeze_mm, "reference_force_n": r.reference_force_n,
                     "ratio": r.ratio} for r in step.replays],
        "irls_weights": step.weights,
    }


def cmd_correct(args) -> int:
    if args.model == "physics":
        return physics_command.run_correct(args)
    from sim.simulator import FemSimulator

    from .correction import correct

    if args.iterations < 1:
        raise InputError(f"--iterations must be ≥ 1, got {args.iterations}")
    settings, material, cache = _fem_config(args)
    df, samples = load_inputs(args.data, args.samples)
    if args.baseline_sample and args.baseline_sample not in set(df["sample"]):
        raise InputError(f"--baseline-sample {args.baseline_sample!r} is not a sample of the data")
    est_settings = settings_from_args(args)
    estimates = estimate_all(df, samples, est_settings, args.baseline_sample)
    sim = FemSimulator(settings, material, cache=cache, workers=args.workers, scheduler=args.scheduler)
    # step 1 of every sample at once, in parallel (the later steps are prefetched step by step)
    first = [r for e in estimates if e.result.best.family != "none"
             for r in _replay_requests(e.result.best.cavity, e.result.observations, GRIPPERS[e.gripper])]
    sim.prefetch(first, progress=True, description="stage 3 replays")
    records, corrections, failed = [], [], []
    t_all = time.perf_counter()
    for e in estimates:
        gripper = GRIPPERS[e.gripper]
        best = e.result.best
        t0 = time.perf_counter()

        def prefetch_next(step, more, gripper=gripper, e=e):
            err_console.print(f"  {e.sample}/{e.gripper} step: scales "
                              + ", ".join(f"{k}={v:.3f}" for k, v in step.scales.items())
                              + f" → {step.cavity_after}", markup=False, highlight=False)
            if more:  # the next step's replays, in parallel
                sim.prefetch(_replay_requests(step.cavity_after, e.result.observations, gripper))

        err_console.print(f"correcting {e.sample}/{e.gripper}: {best.cavity}", markup=False, highlight=False)
        try:
            res = correct(best.cavity, e.result.observations, gripper, sim, iterations=args.iterations,
                          progress=prefetch_next if args.iterations > 1 else None)
            error = None
        except (ConvergenceError, RuntimeError, ValueError) as exc:
            res, error = None, f"{type(exc).__name__}: {exc}"
            failed.append(f"{e.sample}/{e.gripper}")
            err_console.print(f"  correction failed: {error}", markup=False, highlight=False)
        corrections.append(res)
        cav = res.cavity if res is not None else best.cavity
        detail = {
            "estimate": str(best.cavity), "estimate_dimensions_mm": best.cavity.dimensions_mm(),
            "iterations": len(res.steps) if res else 0,
            "steps": [_step_record(s) for s in res.steps] if res else [],
            "error": error, "seconds": time.perf_counter() - t0,
        }
        if res is not None and res.steps:
            last = res.steps[-1]
            detail.update(scales=last.scales, force_ratios={r.group: r.ratio for r in last.replays},
                          pinned_axes=last.pinned)
        extra = {"stage": 3, "correction": detail, "mass_g": e.mass_g}
        if e.truth is not None:
            from .metrics import compare

            extra["truth"] = str(e.truth)
            extra["metrics"] = compare(cav, e.truth)
            extra["metrics_stage2"] = compare(best.cavity, e.truth)
        records.append(result_record(e.sample, e.gripper, cav, best, extra))
    print_results(records, "Stage 3 — corrected cavities (FEM)")
    _print_corrections(records)
    payload = {"command": "correct", "settings": est_settings.to_dict(), "iterations": args.iterations,
               "fem": {"mesh_settings": settings.to_dict(), "material": material.to_dict(), **sim.stats()},
               "seconds": time.perf_counter() - t_all, "results": records}
    write_json(args.out, payload)
    if args.record:
        _record_corrections(args.record, estimates, corrections)
    if failed:
        err_console.print(f"error: the correction failed for {', '.join(failed)} (see above)",
                          markup=False, highlight=False)
        return EXIT_FAILURE
    return EXIT_OK


def _print_corrections(records) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title="correction details (last step)")
    for c in ("sample", "steps", "stage 2 estimate", "scales X/Y/Z", "force ratios", "pinned"):
        t.add_column(c)
    for r in records:
        c = r["correction"]
        sc = c.get("scales", {})
        ratios = c.get("force_ratios", {})
        t.add_row(r["sample"], str(c["iterations"]), c["estimate"],
                  " / ".join(f"{sc[a]:.3f}" if a in sc else "–" for a in "XYZ"),
                  ", ".join(f"{g}: {v:.3f}" for g, v in ratios.items()) or ("–" if not c["error"] else c["error"][:40]),
                  ",".join(c.get("pinned_axes", [])) or "–")
    Console().print(t)


def _record_corrections(path, estimates, corrections) -> None:
    from . import recording

    rec = recording.open_recording(path)
    try:
        recording.log_cube(rec)
        for e, res in zip(estimates, corrections):
            root = f"{e.sample}/{e.gripper}"
            recording.log_measurements(rec, root, e.result.observations, GRIPPERS[e.gripper])
            recording.log_estimation(rec, root, e.result)
            if res is not None:
                recording.log_correction(rec, root, res)
                recording.log_text(rec, f"{root}: corrected to {res.cavity} in {len(res.steps)} step(s)")
            if e.truth is not None:
                recording.log_cavity(rec, f"world/{root}/truth", e.truth, [120, 120, 120, 120])
    finally:
        recording.close_recording(rec)


# -- registration ---------------------------------------------------------------------------------
def register(sub) -> None:
    p = sub.add_parser("squeeze", help="one FEM grasp: force at a depth or depths at a force",
                       description="One parallel-jaw grasp of the cube in FEM.")
    p.add_argument("cavity", help="cavity in the cavity syntax (e.g. sphere:r=20) or a reference cube (M_sphere)")
    p.add_argument("--gripper", default="G20", help="G20 or G25 (default G20)")
    p.add_argument("--location", default="X:center",
                   help="location group (X:center, Y:edge:-X) or one of its locations (+X:center)")
    p.add_argument("--depth", type=float, help="depth per jaw in mm (the squeeze is twice it)")
    p.add_argument("--force", type=float, help="jaw force in N (force-controlled grasp)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--record", help="write a Rerun recording (.rrd) of the deformed cube")
    _add_fem_arguments(p)
    p.set_defaults(func=cmd_squeeze)

    p = sub.add_parser("select", help="stage 1: the minimal informative set of grasps (FEM baseline table)")
    p.add_argument("--gripper", default="G20", help="G20 or G25 (default G20)")
    p.add_argument("--json", action="store_true", help="print the selection as JSON")
    p.add_argument("--no-identifiability", action="store_true",
                   help="report the search without the every-axis rule first (both are always computed)")
    p.add_argument("--top", type=int, default=10, help="how many ranked sets to keep per size")
    p.add_argument("--out", help="write the selection JSON here")
    p.add_argument("--table", help="write the baseline table (CSV) here")
    p.add_argument("--max-squeeze", type=float, default=MAX_SQUEEZE_MM,
                   help="force-controlled h_B: squeeze limit in mm (total), beyond it h_B is extrapolated "
                        f"along the secant and flagged (default {MAX_SQUEEZE_MM:g}; 0: no limit)")
    _add_fem_arguments(p, parallel=True)
    p.set_defaults(func=cmd_select)

    p = sub.add_parser("correct", help="stages 2 + 3: estimate, then correct with FEM in the loop")
    add_estimation_arguments(p)
    p.add_argument("--iterations", type=int, default=1, help="correction steps (1 = the paper's single pass)")
    _add_fem_arguments(p, parallel=True)
    physics_command.add_arguments(p, physics_command.DEFAULT_CORRECT_MODEL)
    p.set_defaults(func=cmd_correct)


if __name__ == "__main__":  # pragma: no cover
    from .cli import main

    sys.exit(main(["squeeze", *sys.argv[1:]]))
