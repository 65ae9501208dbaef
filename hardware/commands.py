"""The bench commands of ``python -m labcore`` (registered by ``labcore.commands.cli``):

    probe (--sim CAVITY | --bench CONFIG) --gripper G20 --locations X:center,Y:center,Z:center
          --repetitions 10 --out run.csv [--record run.rrd]
    probe (--sim CAVITY | --bench CONFIG) --adaptive [--max-grasps 6] …   the next group chosen after each grasp
    calibrate gripper [--sim | --bench CONFIG] [--gap | --force] [--out-dir calibrations]
    calibrate hand-eye | camera …
    calibrate model [DATA] …     the physics model's measurement model (labcore.commands.calibrate_model)

The parsers live here; what the commands do is in ``hardware.bench_commands``.
"""

from __future__ import annotations

import argparse

from labcore.commands import COMMANDS, calibrate_model
from labcore.commands.console import EXIT_BAD_INPUT, EXIT_FAILURE, say

from .gripper_calibration import DEFAULT_MAX_AGE_DAYS


# -- registration -----------------------------------------------------------------------------
def _add_twin_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("simulated twin")
    g.add_argument("--twin-seed", type=int, default=0, help="which twin gripper (its hidden relations; default 0)")
    g.add_argument("--seed", type=int, default=1, help="seed of the twin's per-reading noise (default 1)")


#: the fixed set of ``probe`` without --locations: stage 1's minimal set, the centred pairs
DEFAULT_LOCATIONS = "X:center,Y:center,Z:center"


def _add_adaptive_arguments(p: argparse.ArgumentParser) -> None:
    # the defaults are None so that a value given without --adaptive is refused, not ignored
    # (hardware.bench_commands.check_adaptive_args; the defaults are labcore.stages.next_grasp's)
    g = p.add_argument_group("adaptive probing (issue 20 item 4: the next group chosen after each grasp)")
    g.add_argument("--adaptive", action="store_true",
                   help="squeeze one group at a time, the one with the largest expected information gain after "
                        "stage 2 (physics) on the readings so far, until the sample is settled or the budget is "
                        "spent; the candidates are the groups of the gripper's surrogate table (not with --locations)")
    g.add_argument("--max-grasps", type=int, default=None,
                   help="adaptive: at most this many grasps, each with its --repetitions (default 6)")
    g.add_argument("--draws", type=int, default=None,
                   help="adaptive: posterior particles of each decision's ranking (default 400, as `next`)")
    g.add_argument("--model-calibration", metavar="FILE", default=None,
                   help="adaptive: the measurement model of the decisions' stage 2, a `calibrate model` file "
                        "(default: the shipped calibration, as `next` uses on a table that cannot calibrate itself)")


def add_parser(sub) -> None:
    p = sub.add_parser("probe", help=COMMANDS["probe"].help,
                       description="The probe routine (hardware.probe) on the simulated twin or the real bench.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--sim", metavar="CAVITY", help="the twin, hiding this cavity (cavity syntax or M_sphere …)")
    src.add_argument("--bench", metavar="CONFIG", help="the real bench described by this TOML file")
    p.add_argument("--gripper", default="G20", help="G20 or G25 (default G20)")
    p.add_argument("--locations", default=None, help=f"location groups, comma-separated (default {DEFAULT_LOCATIONS})")
    p.add_argument("--repetitions", type=int, default=10, help="squeezes per location (default 10)")
    p.add_argument("--out", required=True, help="measurement table to append to (CSV; resumed when it exists)")
    p.add_argument("--record", help="write a Rerun recording (.rrd) of the run")
    p.add_argument("--sample", help="sample name in the table (default: the --sim cavity)")
    p.add_argument("--calibrations", default="calibrations", help="folder of the twin's gripper calibrations")
    p.add_argument("--max-calibration-age", type=float, default=DEFAULT_MAX_AGE_DAYS,
                   help=f"refuse calibrations older than this many days (default {DEFAULT_MAX_AGE_DAYS:g})")
    p.add_argument("--tracking", choices=("twin", "images"), default="twin",
                   help="twin: the cube pose from the tracker stand-in (default) or tracked on rendered RGB-D frames")
    p.add_argument("--no-noise", action="store_true", help="twin: no per-reading noise")
    p.add_argument("--pose-error", help="twin: the tracker's bias DX,DY,DZ in mm (cube frame)")
    p.add_argument("--mesh-scale", type=float, default=1.0,
                   help="twin: multiply the FEM cube's element sizes (default 1; 2 is coarse and fast, for trials)")
    p.add_argument("--cache-dir", help="FEM grasp cache folder (default $CAVITYLAB_CACHE or ~/.cache/cavitylab/grasps)")
    _add_adaptive_arguments(p)
    _add_twin_arguments(p)
    g = p.add_argument_group("the twin's hidden measurement model (bench-like defaults, not tuned)")
    # defaults None: hardware.twin's TWIN_E_MPA and TWIN_OFFSET_MM (not imported here, see run)
    g.add_argument("--twin-young", type=float, default=None,
                   help="the twin cube's modulus E in MPa (default 0.6; 0.25, the FEM's own, with --twin-offset 0 "
                        "is the plain-FEM twin)")
    g.add_argument("--twin-offset", type=float, default=None,
                   help="δ₀: how much deeper each jaw reads at F_MAX because the fingers bend between the encoder "
                        "and the jaw faces, mm (default 1.0)")
    p.set_defaults(func=run)

    c = sub.add_parser("calibrate", help=COMMANDS["calibrate"].help,
                       description="Calibrations: gripper, hand-eye and camera on the simulated twin unless --bench "
                                   "is given; model: the measurement model of `estimate --model physics`, fitted on "
                                   "measured reference samples (FEM).")
    c.add_argument("what", choices=("gripper", "hand-eye", "camera", "model"))
    c.add_argument("--bench", metavar="CONFIG", help="the real bench (interactive: prompts for caliper/load-cell values)")
    c.add_argument("--sim", action="store_true", help="the simulated twin (the default)")
    c.add_argument("--gripper", help="G20 or G25 (default G20; model: comma-separated, default every gripper "
                                     "of the data)")
    which = c.add_mutually_exclusive_group()
    which.add_argument("--gap", dest="gap_only", action="store_true", help="gripper: only the gap calibration")
    which.add_argument("--force", dest="force_only", action="store_true", help="gripper: only the force calibration")
    c.add_argument("--out-dir", default="calibrations", help="where the calibration files go (default calibrations/)")
    _add_twin_arguments(c)
    calibrate_model.add_model_arguments(c)
    c.set_defaults(func=run)


def run(args) -> int:
    """Run ``probe`` or ``calibrate``; faults and bad input end with a clear message. The
    implementation is imported here, not at the top: it pulls in the twin, the FEM engine, the
    tracker and Rerun (over a second), which the CLI's other commands must not pay for."""
    if args.command == "calibrate" and args.what == "model":
        return calibrate_model.run(args)  # the physics code (labcore); its errors are the CLI's
    if args.command == "calibrate":
        misuse = calibrate_model.bench_kind_misuse(args)
        if misuse:
            say(f"error: {misuse}")
            return EXIT_BAD_INPUT
        args.gripper = args.gripper or "G20"
    from . import bench_commands as impl  # lazy: start-up cost of the twin and FEM for every other command

    try:
        return impl.cmd_probe(args) if args.command == "probe" else impl.cmd_calibrate(args)
    except (impl.UsageError, impl.ConfigError) as exc:
        say(f"error: {exc}")
        return EXIT_BAD_INPUT
    except (impl.CalibrationError, impl.DeviceMissing, impl.HardwareError) as exc:
        say(f"error: {exc}")
        return EXIT_FAILURE
