"""``python -m labcore surrogate build|check``: the FEM surrogate tables of the physics model.

    surrogate build --gripper G20 [--groups X:center,Y:center,Z:center] [--families sphere,cuboid,pyramid]
                    [--out surrogate_G20.json] [--workers N] [--scheduler ADDR]
    surrogate check [--gripper G20 | --table FILE]   # engine digest of a table vs the installed engine

``build`` solves (or reads from the grasp cache) one response curve per unique grasp of the
grid (``sim.surrogate_build``) and writes the table; pass the file to
``estimate --surrogate FILE``. The built-in tables (G20, G25, centred pairs) live in
``labcore/data/surrogate/``; a table built by another FEM engine still loads, with a
warning naming this command.
"""

from __future__ import annotations

from rich.console import Console

from sim.cache import engine_digest
from sim.mesh import MeshSettings
from sim.surrogate_build import LEVELS_MM, build_table, write_table

from ..errors import InputError
from ..locations import CENTER_GROUPS, parse_group
from ..surrogate import SurrogateTable, builtin_table
from .console import progress_reporter, say

out_console = Console()
CENTRED = ",".join(g.name for g in CENTER_GROUPS)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("surrogate", help="build or check the FEM surrogate table of the physics model")
    sub = p.add_subparsers(dest="what", required=True)
    b = sub.add_parser("build", help="build a surrogate table (FEM response curves on a grid, cached)")
    b.add_argument("--gripper", required=True, help="G20 or G25")
    b.add_argument("--groups", default=CENTRED, help=f"comma-separated location groups (default {CENTRED})")
    b.add_argument("--families", default=",".join(LEVELS_MM), help="comma-separated families "
                                                                  f"(default {','.join(LEVELS_MM)})")
    b.add_argument("--out", help="table file (default surrogate_GRIPPER.json)")
    b.add_argument("--workers", type=int, default=None, help="local FEM processes (default: all cores)")
    b.add_argument("--scheduler", help="Dask scheduler address (instead of local processes)")
    b.add_argument("--mesh-scale", type=float, default=1.0)
    b.add_argument("--cache-only", action="store_true", help="solve nothing: assemble what the grasp cache holds "
                                                             "(missing nodes are filled from neighbours and flagged)")
    b.set_defaults(func=run_build)
    c = sub.add_parser("check", help="compare a table's FEM engine digest with the installed engine")
    c.add_argument("--gripper", default="G20")
    c.add_argument("--table", help="a table file (default: the built-in table of --gripper)")
    c.set_defaults(func=run_check)


def run_build(args) -> int:
    groups = [parse_group(g.strip()).name for g in args.groups.split(",") if g.strip()]
    families = [f.strip() for f in args.families.split(",") if f.strip()]
    unknown = [f for f in families if f not in LEVELS_MM]
    if unknown:
        raise InputError(f"--families: no surrogate grid for {', '.join(unknown)} (have {', '.join(LEVELS_MM)})")
    if "pyramid" in families and any(not g.endswith(":center") for g in groups):
        raise InputError("the pyramid grid is laid out for the centred grasps only: drop pyramid from --families "
                         "for other groups")
    with progress_reporter(f"surrogate {args.gripper}") as progress:
        table = build_table(args.gripper, groups, tuple(families), settings=MeshSettings().scaled(args.mesh_scale),
                            workers=args.workers, scheduler=args.scheduler, progress=progress,
                            cache_only=args.cache_only)
    out = args.out or f"surrogate_{args.gripper}.json"
    write_table(table, out)
    b = table["build"]
    out_console.print(f"wrote {out}: {b['unique_grasps']} unique grasps for {b['grid_grasps']} grid grasps "
                      f"({b['solved']} solved, {b['from_cache']} from the cache) in {b['seconds']:.0f} s "
                      f"[{b['backend']}]", markup=False)
    for f in b["failed"]:
        say(f"warning: {f['grasp']}: {f['error']} (nodes filled from their neighbours, flagged)")
    return 0


def run_check(args) -> int:
    table = SurrogateTable.load(args.table) if args.table else builtin_table(args.gripper)
    msg = table.engine_mismatch(engine_digest())
    if msg:
        say(f"warning: {msg}")
        return 1
    out_console.print(f"{table.source}: built by the installed FEM engine ({table.engine})", markup=False)
    return 0
