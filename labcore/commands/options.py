"""Options shared by several commands, and their checks (bad values raise ``InputError``)."""

from __future__ import annotations

import argparse
import importlib.util
import math
from typing import TYPE_CHECKING

from ..core.cavities import FAMILIES, PAPER_FAMILIES
from ..core.errors import InputError
from ..stages.estimation import EstimationSettings
from ..core.locations import E_DEFAULT, Gripper, LocationError, LocationGroup, as_gripper, as_group

if TYPE_CHECKING:
    from sim.cache import GraspCache
    from sim.fem import Material
    from sim.mesh import MeshSettings

FEM_MODULES = ("gmsh", "felupe")
#: bounds on what a user can ask for (cost grows as the square of the footprint: 200 took
#: 55 s and 1.6 GB for one sample, 9 is 81 points per jaw, 9x the default's work)
MAX_FOOTPRINT = 9
MAX_WORKERS = 64


def add_estimation_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", nargs="?", help="measurement table (CSV or Parquet); default: the built-in G20 example")
    p.add_argument("--samples", help="sample table (sample,mass_g[,cavity]); default with the example: the reference cubes")
    p.add_argument("--baseline-sample", help="use this measured homogeneous sample as the baseline depth (calibration)")
    p.add_argument("--no-mass", action="store_true", help="ignore sample masses (depth ratios only, as in the paper)")
    p.add_argument("--footprint", type=int, default=EstimationSettings.footprint,
                   help=f"n×n points per jaw footprint in the influence model, 1 to {MAX_FOOTPRINT} "
                        "(1 = jaw centre only, as in the paper)")
    add_families_argument(p)
    p.add_argument("--out", help="write results JSON here")
    p.add_argument("--record", help="write a Rerun recording (.rrd) here")


def add_families_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--families", default=",".join(PAPER_FAMILIES),
                   help=f"cavity families to consider, comma-separated (default: the paper's "
                        f"{','.join(PAPER_FAMILIES)}; known: {','.join(FAMILIES)})")


def name_list(text: str, option: str) -> list[str]:
    """A comma-separated option (``--on M_full,M_sphere``) as its names, stripped. An empty
    list or an empty item (``--on ,``, ``--on a,,b``, ``--gripper ""``) is bad input: read
    leniently it would mean "every sample" or drop a name the user meant."""
    items = [t.strip() for t in text.split(",")]
    if not any(items):
        raise InputError(f"{option} {text!r}: no name given (a comma-separated list, e.g. {option} a,b)")
    if not all(items):
        raise InputError(f"{option} {text!r}: an empty name in the list (a comma-separated list, e.g. {option} a,b)")
    return items


def families_arg(text: str, option: str = "--families") -> tuple[str, ...]:
    names = tuple(dict.fromkeys(n.lower() for n in name_list(text, option)))
    unknown = [n for n in names if n not in FAMILIES]
    if unknown or not names:
        raise InputError(f"--families: unknown family {', '.join(map(repr, unknown)) or '(none given)'} "
                         f"(known: {', '.join(FAMILIES)})")
    return names


def settings_from_args(args) -> EstimationSettings:
    if not 1 <= args.footprint <= MAX_FOOTPRINT:
        raise InputError(f"--footprint must be between 1 and {MAX_FOOTPRINT}, got {args.footprint}")
    return EstimationSettings(footprint=args.footprint, use_mass=not args.no_mass, families=families_arg(args.families))


def add_fem_arguments(p: argparse.ArgumentParser, parallel: bool = False) -> None:
    g = p.add_argument_group("FEM")
    g.add_argument("--mesh-scale", type=float, default=1.0,
                   help="multiply every element size (default 1; 2 is coarse and fast)")
    g.add_argument("--E", dest="young", type=float, default=None,
                   help=f"Young's modulus in MPa (default {E_DEFAULT:g}, the FEM's nominal)")
    g.add_argument("--sealed-air", action="store_true", help="ideal gas sealed in the cavity (p·V = p0·V0)")
    g.add_argument("--no-cache", action="store_true", help="do not read or write the grasp cache")
    g.add_argument("--cache-dir", help="grasp cache folder (default $CAVITYLAB_CACHE or ~/.cache/cavitylab/grasps)")
    if parallel:
        g.add_argument("--workers", type=int, default=None,
                       help=f"local worker processes, 1 to {MAX_WORKERS} (default: all cores)")
        g.add_argument("--scheduler", help="Dask scheduler address (e.g. tcp://host:8786) instead of local processes")


def missing_fem_modules() -> list[str]:
    """The FEM engine's packages that are not installed (sim imports them only when solving)."""
    return [m for m in FEM_MODULES if importlib.util.find_spec(m) is None]


def fem_config(args) -> tuple[MeshSettings, Material, GraspCache]:
    """(MeshSettings, Material, GraspCache) from the shared options; InputError on bad values."""
    from sim.cache import GraspCache  # lazy: the FEM's imports, for the commands that solve
    from sim.fem import Material  # lazy: as above
    from sim.mesh import MeshSettings  # lazy: as above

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
    if getattr(args, "workers", None) is not None and not 1 <= args.workers <= MAX_WORKERS:
        raise InputError(f"--workers must be between 1 and {MAX_WORKERS}, got {args.workers}")
    return settings, material, cache


def gripper_arg(name: str) -> Gripper:
    try:
        return as_gripper(name)
    except LocationError as exc:
        raise InputError(str(exc)) from None


def group_arg(name: str) -> LocationGroup:
    """``--location``: a group name (X:center) or a single location (+X:center → its group)."""
    try:
        return as_group(name)
    except LocationError as exc:
        raise InputError(f"--location: {exc}") from None
