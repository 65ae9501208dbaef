"""``python -m labcore surrogate build|check``: the FEM surrogate tables of the physics model.

    surrogate build --gripper G20 [--groups X:center,Y:center,Z:center] [--families sphere,cuboid,pyramid]
                    [--out surrogate_G20.json] [--workers N] [--scheduler ADDR]
    surrogate check [--gripper G20 | --table FILE] [--fem N [--restamp --out FILE]]
    surrogate extend [--gripper G20 | --table FILE] --family F --add PARAM=MM[,MM…][;PARAM=…] --out FILE

``build`` solves (or reads from the grasp cache) one response curve per unique grasp of the
grid (``sim.surrogate_build``) and writes the table; pass the file to
``estimate --surrogate FILE``. The built-in tables (G20, G25, centred pairs) live in
``labcore/data/surrogate/``; a table built by another FEM engine still loads, with a
warning naming this command.

Every table carries a content hash over its values (``labcore.core.surrogate_file``), which
``build``, ``extend`` and ``check --restamp`` write; a file whose hash is missing or does not
match, or whose depths fail the sanity checks (finite, positive, increasing in force, grid
axes increasing, shapes), is refused wherever it is read (exit 2, naming what is wrong).
``check`` says so for one table and whether it was built by the installed engine; with
``--fem N`` it also re-solves N grid nodes; ``--restamp`` stamps a table that has no hash
yet (one from before the hashes) once those solves agree with it.

``check --fem N`` re-solves N grid nodes of the table with the installed engine (the table's
own mesh settings, ladder and symmetry plan) and compares every rung. When the engine's
sources changed without changing its numbers (a refactor), every rung agrees within
``--tolerance`` and ``--restamp`` writes the table with the installed engine's digest,
recording in it which check it passed (points, errors, date, the previous digest): no
40-minute rebuild for a change that moves no number, and no silent re-stamp for one that does.
"""

from __future__ import annotations

import datetime
import math
from pathlib import Path

from rich.console import Console

from sim.cache import engine_digest
from sim.mesh import MeshSettings
from sim.surrogate_build import LEVELS_MM, build_table, check_points, check_table, extend_table, write_table

from ..core.errors import InputError
from ..core.locations import CENTER_GROUPS, parse_group
from ..stages.surrogate import SurrogateFileError, SurrogateTable, shipped_tables
from . import COMMANDS
from .console import progress_reporter, say
from .options import name_list

out_console = Console()
CENTRED = ",".join(g.name for g in CENTER_GROUPS)
#: [choice] a re-stamp needs every rung within 0.5 %: five times the force search's 1e-3
#: tolerance, a tenth of the surrogate's own 2 % error goal
CHECK_TOLERANCE = 0.005


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("surrogate", help=COMMANDS["surrogate"].help)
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
    c = sub.add_parser("check", help="verify a table's content hash and sanity, compare its FEM engine digest with "
                                     "the installed engine; re-solve grid nodes to re-stamp it")
    c.add_argument("--gripper", default="G20")
    c.add_argument("--table", help="a table file (default: every table shipped for --gripper, each on its own)")
    c.add_argument("--fem", type=int, default=0, metavar="N",
                   help="re-solve N grid nodes with the installed engine and compare (FEM: about a minute each)")
    c.add_argument("--tolerance", type=float, default=CHECK_TOLERANCE,
                   help=f"largest relative depth difference that passes (default {CHECK_TOLERANCE:g})")
    c.add_argument("--restamp", action="store_true", help="with --fem: when every node passes, write the table "
                                                          "with the installed engine's digest, the check and its "
                                                          "content hash (stamps a table from before the hashes)")
    c.add_argument("--out", help="with --restamp: the table file to write (default: --table)")
    c.add_argument("--workers", type=int, default=None, help="local FEM processes (default: all cores)")
    c.add_argument("--no-cache", action="store_true", help="with --fem: solve afresh even when the grasp cache "
                                                           "holds the nodes (it is keyed by the installed engine)")
    c.set_defaults(func=run_check)
    x = sub.add_parser("extend", help="add grid levels to a table: solve only the new nodes (the stored ones are "
                                      "kept); the validation block is dropped until re-measured")
    x.add_argument("--gripper", default="G20")
    x.add_argument("--table", help="a table file (default: the centred table shipped for --gripper)")
    x.add_argument("--family", required=True)
    x.add_argument("--add", required=True, metavar="PARAM=MM,...",
                   help="levels to add, e.g. 't_apex=15' or 'ax=5;ay=5;az=5' (the cuboid's axes alike)")
    x.add_argument("--out", required=True, help="the extended table file")
    x.add_argument("--workers", type=int, default=None, help="local FEM processes (default: all cores)")
    x.set_defaults(func=run_extend)


def run_build(args) -> int:
    groups = [parse_group(g).name for g in name_list(args.groups, "--groups")]
    families = name_list(args.families, "--families")
    unknown = [f for f in families if f not in LEVELS_MM]
    if unknown:
        raise InputError(f"--families: no surrogate grid for {', '.join(unknown)} (have {', '.join(LEVELS_MM)})")
    out = args.out or f"surrogate_{args.gripper}.json"
    check_out(out)
    with progress_reporter(f"surrogate {args.gripper}") as progress:
        table = build_table(args.gripper, groups, tuple(families), settings=MeshSettings().scaled(args.mesh_scale),
                            workers=args.workers, scheduler=args.scheduler, progress=progress,
                            cache_only=args.cache_only)
    write_table(table, out)
    b = table["build"]
    out_console.print(f"wrote {out}: {b['unique_grasps']} unique grasps for {b['grid_grasps']} grid grasps "
                      f"({b['solved']} solved, {b['from_cache']} from the cache) in {b['seconds']:.0f} s "
                      f"[{b['backend']}]", markup=False)
    warn_failed(b["failed"])
    code = read_back(out)
    if b.get("interrupted"):
        say(f"interrupted: {out} holds the groups finished ({', '.join(table['groups'])}); not yet "
            f"{', '.join(b['groups_left'])}. Run the same command again: the grasp cache keeps every solved grasp, "
            "so only the rest is solved")
        return 130
    return code


def read_back(out: str) -> int:
    """Exit code of a build or extension: 1 when the table written fails the checks on read
    (kept on disk, the FEM work is not lost, but nothing will read it until it is fixed)."""
    try:
        table = SurrogateTable.load(out)
    except SurrogateFileError as exc:
        say(f"warning: the table written fails the checks on read, so nothing will use it: {exc}")
        return 1
    out_console.print(f"{out}: content hash {table.content_hash}", markup=False)
    return 0


def warn_failed(failed: list[dict]) -> None:
    """A warning per grasp the FEM could not solve (build or extend): the table fills it."""
    for f in failed:
        say(f"warning: {f['grasp']}: {f['error']} (nodes filled from their neighbours, flagged)")


def run_check(args) -> int:
    if args.restamp and not args.fem:
        raise InputError("--restamp needs --fem N: a table is re-stamped only after fresh solves agree with it")
    if args.restamp and not (args.out or args.table):
        raise InputError("--restamp: give --out FILE (or --table FILE to rewrite that file)")
    if not (0 < args.tolerance < 1):
        raise InputError(f"--tolerance must be between 0 and 1, got {args.tolerance}")
    if args.fem < 0:
        raise InputError(f"--fem must be a number of nodes ≥ 0, got {args.fem}")
    if args.restamp:
        check_out(args.out or args.table)
    # a table without a content hash is read only to be stamped (after the FEM agrees with it)
    tables = ([SurrogateTable.load(args.table, hashes="if-present" if args.restamp else "require")] if args.table
              else shipped_tables(args.gripper))
    if args.restamp and len(tables) > 1:
        raise InputError(f"--restamp: {args.gripper} ships {len(tables)} tables; name one with --table FILE")
    return max(check_one(t, args) for t in tables)


def check_one(table: SurrogateTable, args) -> int:
    """``surrogate check`` of one table: its hash and sanity (read), its engine, and with
    ``--fem N`` N nodes re-solved (``--restamp``: stamped when they agree)."""
    say_sane(table)
    current = engine_digest()
    msg = table.engine_mismatch(current)
    if not args.fem:
        out_console.print("0 nodes re-solved with the FEM (`--fem N` re-solves N of them, about a minute each)",
                          markup=False)
        if msg:
            say(f"warning: {msg}")
            return 1
        out_console.print(f"{table.source}: built by the installed FEM engine ({table.engine})", markup=False)
        return 0
    with progress_reporter("surrogate check") as progress:
        points = check_table(table.data, check_points(table.data, args.fem), workers=args.workers, progress=progress,
                             cache=not args.no_cache)
    worst = max((p["max_rel_error"] for p in points), default=math.nan)
    for p in points:
        how = "from the cache" if p["from_cache"] else f"solved, {p['seconds']:.0f} s"
        out_console.print(f"{p['family']} node {p['node']} {p['group']} ({p['cavity']}): largest difference "
                          f"{100 * p['max_rel_error']:.3f} % ({how})" + (f" — {p['error']}" if p["error"] else ""),
                          markup=False)
    passed = bool(math.isfinite(worst) and worst <= args.tolerance)
    out_console.print(f"{len(points)} nodes re-solved with the FEM ({sum(p['from_cache'] for p in points)} read from "
                      f"the cache); {'passed' if passed else 'FAILED'}: largest difference {100 * worst:.3f} % "
                      f"(tolerance {100 * args.tolerance:g} %)", markup=False)
    if not passed:
        say(f"the installed engine does not reproduce {table.source}: rebuild it (`surrogate build`)")
        return 1
    if args.restamp:
        data = dict(table.data)
        check = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 "from_engine": table.engine, "to_engine": current, "tolerance": args.tolerance,
                 "max_rel_error": worst, "command": f"surrogate check --fem {args.fem}"
                 + (" --no-cache" if args.no_cache else ""), "points": points,
                 "content_sha256_before": table.content_hash if table.hashed else None}
        data["engine"], data["engine_checks"] = current, [*data.get("engine_checks", []), check]
        out = args.out or args.table
        write_table(data, out)
        stamped = SurrogateTable.load(out)  # what was written reads back, hash and all
        out_console.print(f"wrote {out}: engine {table.engine} → {current}, content hash "
                          f"{stamped.content_hash[:16]}…" + ("" if table.hashed else " (stamped: it had none)"),
                          markup=False)
    return 0


def say_sane(table: SurrogateTable) -> None:
    """What the checks on read found (they refuse a table that fails them)."""
    nodes = sum(math.prod(len(lv) for lv in f["levels"]) for f in table.families.values())
    hashed = (f"content hash {table.content_hash[:16]}… matches" if table.hashed else
              "no content hash (stamped below if the FEM agrees with it)")
    out_console.print(f"{table.source}: {hashed}; depths finite, positive and increasing in force at all {nodes} "
                      f"nodes × {len(table.groups)} groups × 2 jaws × {len(table.ladder)} rungs; grid axes increasing",
                      markup=False)


def check_out(path) -> None:
    """An output table's folder must exist before any FEM work (the file is written by
    temporary file and rename when the work is done)."""
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise InputError(f"--out {path}: the folder {parent} does not exist")
    if Path(path).is_dir():
        raise InputError(f"--out {path}: is a folder, not a table file")


def parse_levels(text: str) -> dict[str, list[float]]:
    """'ax=5;ay=5,7' → {'ax': [5.0], 'ay': [5.0, 7.0]} (bad input names the part)."""
    out = {}
    for part in filter(None, (p.strip() for p in text.split(";"))):
        name, eq, vals = part.partition("=")
        try:
            out[name.strip()] = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError:
            raise InputError(f"--add: {part!r} is not PARAM=MM[,MM…]") from None
        if not eq or not out[name.strip()]:
            raise InputError(f"--add: {part!r} is not PARAM=MM[,MM…]")
    return out


def run_extend(args) -> int:
    table = SurrogateTable.load(args.table) if args.table else shipped_tables(args.gripper, ("center",))[0]
    if args.family not in table.families:
        raise InputError(f"--family: {table.source} has no {args.family} grid (it has {', '.join(table.families)})")
    add = parse_levels(args.add)
    check_out(args.out)
    with progress_reporter(f"surrogate extend {args.family}") as progress:
        try:
            data = extend_table(table.data, args.family, add, workers=args.workers, progress=progress)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    write_table(data, args.out)
    e = data["build"]["extensions"][-1]
    out_console.print(f"wrote {args.out}: {args.family} levels {data['families'][args.family]['levels']}; "
                      f"{e['unique_grasps']} new unique grasps ({e['solved']} solved, {e['from_cache']} from the "
                      f"cache), {e['cpu_seconds']:.0f} s of solver time", markup=False)
    warn_failed(e["failed"])
    return read_back(args.out)
