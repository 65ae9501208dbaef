"""``squeeze``: one FEM grasp, depth- or force-controlled."""

from __future__ import annotations

import json
import math
import time

from rich.console import Console
from rich.table import Table

from sim.fem import ConvergenceError
from sim.simulator import FemSimulator

from ..core.outputs import check_output_path
from ..core.errors import InputError
from ..core.geometry import HALF_SIDE, parse_cavity
from . import COMMANDS
from .console import EXIT_FAILURE, EXIT_OK, err_console, say
from .options import add_fem_arguments, fem_config, gripper_arg, group_arg, missing_fem_modules


#: a jaw force bound: the 50 mm cube is squeezed to a few mm at 50 N (F_MAX is 7.5 N)
MAX_FORCE_N = 50.0

def add_parser(subparsers) -> None:
    p = subparsers.add_parser("squeeze", help=COMMANDS["squeeze"].help,
                              description="One parallel-jaw grasp of the cube in FEM.")
    p.add_argument("cavity", help="cavity in the cavity syntax (e.g. sphere:r=20) or a reference cube (M_sphere)")
    p.add_argument("--gripper", default="G20", help="G20 or G25 (default G20)")
    p.add_argument("--location", default="X:center",
                   help="location group (X:center, Y:edge:-X) or one of its locations (+X:center)")
    p.add_argument("--depth", type=float, help="depth per jaw in mm (the squeeze is twice it)")
    p.add_argument("--force", type=float, help="jaw force in N (force-controlled grasp)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--record", help="write a Rerun recording (.rrd) of the deformed cube")
    add_fem_arguments(p)
    p.set_defaults(func=run)


def _load(args) -> tuple[str, float]:
    """('squeeze', total mm) or ('force', N) from --depth / --force."""
    if (args.depth is None) == (args.force is None):
        raise InputError("give exactly one of --depth MM (per jaw) or --force N"
                         + (" (not both)" if args.depth is not None else ""))
    if args.depth is not None:
        if not (math.isfinite(args.depth) and 0 < args.depth < HALF_SIDE):
            raise InputError(f"--depth is the depth per jaw in mm and must be in (0, {HALF_SIDE:g}), got {args.depth}")
        return "squeeze", 2.0 * args.depth
    if not (math.isfinite(args.force) and 0 < args.force <= MAX_FORCE_N):
        raise InputError(f"--force must be a jaw force in (0, {MAX_FORCE_N:g}] N, got {args.force}")
    return "force", float(args.force)


def _cavity(text: str):
    try:
        cavity = parse_cavity(text)
    except ValueError as exc:
        raise InputError(f"CAVITY: {exc}") from None
    if not cavity.is_feasible(w_min=0.5):
        raise InputError(f"CAVITY {cavity} does not fit in the 50 mm cube (walls under 0.5 mm)")
    return cavity


def _summary(rec, cavity, gripper, group, kind, value, material, settings, seconds) -> dict:
    return {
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


def run(args) -> int:
    cavity = _cavity(args.cavity)
    gripper, group = gripper_arg(args.gripper), group_arg(args.location)
    kind, value = _load(args)
    settings, material, cache = fem_config(args)
    check_output_path(args.record, "--record")  # before the solve
    if missing := missing_fem_modules():
        say(f"error: the FEM engine needs {', '.join(missing)}, which is not installed")
        return EXIT_FAILURE
    sim = FemSimulator(settings, material, cache=cache)
    t0 = time.perf_counter()
    try:
        with err_console.status(f"solving {group.name} on {cavity} …", spinner="dots"):
            rec = sim.grasp(cavity, gripper, group, kind, value, with_fields=bool(args.record))
    except ConvergenceError as exc:
        say(f"error: the FEM solve failed: {exc}")
        return EXIT_FAILURE
    out = _summary(rec, cavity, gripper, group, kind, value, material, settings, time.perf_counter() - t0)
    if rec.extrapolated:
        say(f"warning: {rec.note}")
    if args.record:
        from .. import recording  # lazy: rerun (~0.5 s), only for --record

        recording.record_grasp(args.record, rec, cavity, gripper, group)
        out["record"] = args.record
    if args.json:
        print(json.dumps(out, indent=2, allow_nan=True))
    else:
        _print_squeeze(out)
    return EXIT_OK


def _print_squeeze(o: dict) -> None:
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
