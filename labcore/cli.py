"""Batch entry point: ``python -m labcore COMMAND``.

    estimate [DATA] [--out results.json] [--record run.rrd]   stage 2 on measurements
    squeeze / select / correct                                 FEM-backed
    app session|review                                         start a marimo app of apps/ (labcore.commands.app)

Exit codes: 0 success, 2 bad input (message on stderr, naming the file, row and column or
the argument), 1 a failure while computing.

The commands live in ``labcore.commands``, one module per command group, each with an
``add_parser(subparsers)``; ``COMMAND_MODULES`` lists them in help order.
"""

from __future__ import annotations

import argparse

from hardware import commands as bench  # the CLI is a front end: it may drive the bench

from . import session
from .commands import app, correct, estimate, select, squeeze, surrogate
from .commands.console import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK, err_console, print_results, say
from .commands.options import add_estimation_arguments, settings_from_args
from .data import DataError
from .errors import InputError
from .geometry import CavitySyntaxError
from .locations import LocationError
from .selection import SelectionError
# the workflow that lived here before the session layer, still importable from labcore.cli
# for code written against it; new code: labcore.session
from .session import SampleEstimate, baseline_for, estimate_record, load_inputs, result_record, write_json

__all__ = ["COMMAND_MODULES", "EXIT_BAD_INPUT", "EXIT_FAILURE", "EXIT_OK", "InputError", "build_parser", "main",
           "err_console", "SampleEstimate", "add_estimation_arguments", "baseline_for", "estimate_all",
           "estimate_record", "load_inputs", "print_results", "result_record", "settings_from_args", "write_json"]

COMMAND_MODULES = [estimate, squeeze, select, correct, surrogate, bench, app]

#: Errors that mean the input is wrong (exit 2); their messages name what is wrong.
BAD_INPUT = (InputError, DataError, CavitySyntaxError, LocationError, SelectionError, FileNotFoundError)


def build_parser(extra=()) -> argparse.ArgumentParser:
    """The argument parser with every command of ``COMMAND_MODULES`` and ``extra`` modules."""
    parser = argparse.ArgumentParser(prog="python -m labcore", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for module in [*COMMAND_MODULES, *extra]:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or EXIT_OK)
    except BAD_INPUT as exc:
        say(f"error: {exc}")
        return EXIT_BAD_INPUT
    except (ValueError, RuntimeError, ArithmeticError, OSError) as exc:  # a failure while computing
        say(f"error: {type(exc).__name__}: {exc}")
        return EXIT_FAILURE


def estimate_all(df, samples, settings, baseline_sample=None, use_progress: bool = True):
    """The old name of ``labcore.session.estimate_samples`` (no progress display)."""
    return session.estimate_samples(df, samples, settings, baseline_sample, model="influence")
