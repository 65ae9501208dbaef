"""``select``: stage 1, the FEM baseline table and the minimal informative set of grasps."""

from __future__ import annotations

import json
import math

from rich.console import Console
from rich.table import Table

from sim.baseline import MAX_SQUEEZE_MM

from ..core import atomic
from ..workflow import session
from ..core.errors import InputError
from . import COMMANDS
from .console import EXIT_FAILURE, EXIT_OK, progress_reporter, say
from .options import (add_families_argument, add_fem_arguments, families_arg, fem_config, gripper_arg, group_arg,
                      missing_fem_modules, name_list)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("select", help=COMMANDS["select"].help)
    p.add_argument("--gripper", default="G20", help="G20 or G25 (default G20)")
    p.add_argument("--json", action="store_true", help="print the selection as JSON")
    p.add_argument("--no-identifiability", action="store_true",
                   help="report the search without the every-axis rule first (both are always computed)")
    p.add_argument("--top", type=int, default=10, help="how many ranked sets to keep per size")
    p.add_argument("--out", help="write the selection JSON here")
    p.add_argument("--table", help="write the baseline table (CSV) here")
    p.add_argument("--record", help="write a Rerun recording (.rrd) of the selection")
    p.add_argument("--max-squeeze", type=float, default=MAX_SQUEEZE_MM,
                   help="force-controlled h_B: squeeze limit in mm (total), beyond it h_B is extrapolated "
                        f"along the secant and flagged (default {MAX_SQUEEZE_MM:g}; 0: no limit)")
    p.add_argument("--calibration",
                   help="the table on a calibrated measurement model: a file from `calibrate model`, or 'builtin' "
                        "(the shipped G20 calibration of the built-in example's bench); default: the nominal FEM "
                        "(E = 0.25 MPa, no offset). Needs force–squeeze curves, solved the first time")
    p.add_argument("--groups", help="candidate grasps, comma-separated (default: all 27 location groups)")
    add_families_argument(p)
    add_fem_arguments(p, parallel=True)
    p.set_defaults(func=run)


def run(args) -> int:
    gripper = gripper_arg(args.gripper)
    families = families_arg(args.families)
    if not (math.isfinite(args.max_squeeze) and 0 <= args.max_squeeze < 50):
        raise InputError(f"--max-squeeze must be between 0 mm (no limit) and 50 mm (the cube's side), "
                         f"got {args.max_squeeze}")
    session.check_output_path(args.out, "--out")  # before any computing
    session.check_output_path(args.table, "--table")
    settings, material, cache = fem_config(args)
    if not 1 <= args.top <= 1000:
        raise InputError(f"--top must be between 1 and 1000, got {args.top}")
    if missing := missing_fem_modules():
        say(f"error: the FEM engine needs {', '.join(missing)}, which is not installed")
        return EXIT_FAILURE
    calibration = None
    if args.calibration:
        calibration = session.BUILTIN if args.calibration == "builtin" else args.calibration
        if args.young is not None or args.sealed_air:
            raise InputError("--E and --sealed-air do not apply with --calibration: its E, offset and air are used")
    groups = [group_arg(x) for x in name_list(args.groups, "--groups")] if args.groups is not None else None
    if calibration:
        say(f"stage 1 on the calibrated measurement model ({args.calibration})")
    else:
        say(f"stage 1 on the nominal FEM (E = {material.E:g} MPa, no offset δ₀); --calibration FILE|builtin "
            "puts it on a calibrated bench's readings")
    try:
        with progress_reporter(f"stage 1 {gripper.name}") as progress:
            stage1 = session.select_set(gripper, settings, None if calibration else material, cache=cache,
                                        scheduler=args.scheduler, workers=args.workers,
                                        max_squeeze_mm=args.max_squeeze or None,
                                        identifiability=not args.no_identifiability, top=args.top,
                                        families=families, progress=progress, calibration=calibration, groups=groups)
    except RuntimeError as exc:
        say(f"error: {exc}")
        return EXIT_FAILURE
    for note in stage1.notes:
        say(f"note: {note}")
    payload = stage1.to_dict()
    if args.table:
        with atomic.replacing(args.table) as tmp:  # temp file and rename: never half a table
            stage1.baseline.table.to_csv(tmp, index=False)
    session.write_json(args.out, payload)
    if args.record:
        from .. import recording  # lazy: rerun and pandas (~0.5 s), only for --record

        recording.record_selection(args.record, stage1.selection, gripper)
    if args.json:
        print(json.dumps(payload, indent=2, allow_nan=True))
    else:
        _print_selection(stage1.selection, stage1.baseline)
    return EXIT_OK


def _print_selection(sel, base) -> None:
    con = Console()
    _print_baseline(con, sel.params["gripper"], base)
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
    con.print(_margins_table(sel))


def _print_baseline(con: Console, gripper_name: str, base) -> None:
    s = base.summary()
    con.print(f"[bold]Stage 1 — {gripper_name}[/]: {s['rows']} table rows "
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


def _margins_table(sel) -> Table:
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
    return t
