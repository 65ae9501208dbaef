"""Batch entry point: ``python -m labcore COMMAND``.

    estimate [DATA] [--out results.json] [--record run.rrd]   stage 2 on measurements
    squeeze / select / correct                                 FEM-backed

Exit codes: 0 success, 2 bad input (message on stderr, naming the file, row and column or
the argument), 1 a failure while computing, 130/143 interrupted by SIGINT/SIGTERM.

The commands are listed in ``labcore.commands.COMMANDS``, each with the module that registers
it (``add_parser(subparsers)``). Only the module of the command that runs is imported: the
others get a one-line stub for the help. So ``python -m labcore --help`` imports no numpy,
pandas, scipy or FEM (``tests/test_cli_startup.py`` guards that), and ``squeeze`` never pays
for the estimation's imports.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
from contextlib import contextmanager

# One BLAS thread for numpy, set before numpy loads (a command imports it later, lazily). The
# heavy linear algebra is CHOLMOD's (its own single-threaded BLAS) and the FEM fans out over
# processes; numpy's dense work is small, so OpenBLAS's second thread only spin-waits beside
# the solver's METIS and import threads: one squeeze of M_pyramid at Y:center took 0.4 s less
# CPU and 1 s less wall with it off at load 4 on 2 cores (issue 21 §7). A user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from . import COMMANDS  # noqa: E402  (after the BLAS setting, which must precede numpy)

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2
#: an interrupted command exits with 128 + the signal's number (130 for Ctrl-C, 143 for SIGTERM), as a shell reports it
EXIT_INTERRUPTED = 128

#: what ``python -m labcore --help`` says first
DESCRIPTION = ("cavitylab: whether a soft cube hides a cavity, of which family and how big, from the depths a "
               "gripper's squeezes reach. Each command has its own --help.")

__all__ = ["COMMANDS", "EXIT_BAD_INPUT", "EXIT_FAILURE", "EXIT_OK", "build_parser", "main"]


def _chosen(argv: list[str]) -> str | None:
    """The command named on the command line (the first word that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(extra=(), only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser: every command of ``COMMANDS`` (its module imported), or with
    ``only`` just that command's module and one-line stubs for the rest; ``extra`` modules
    add their commands too."""
    parser = argparse.ArgumentParser(prog="python -m labcore", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    modules = dict.fromkeys(c.module for name, c in COMMANDS.items() if only is None or name == only)
    for module in [*(importlib.import_module(m) for m in modules), *extra]:
        module.add_parser(sub)
    for name, command in COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=command.help, add_help=False)
    return parser


def _bad_input_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean the input is wrong (exit 2); their messages name what is wrong. Imported
    once a command has run, so the help pays for none of their modules."""
    from ..core.data import DataError  # lazy: pandas; the help must not pay for it
    from ..core.errors import InputError  # lazy: as its neighbours
    from ..core.geometry import CavitySyntaxError  # lazy: numpy
    from ..core.locations import LocationError  # lazy: numpy
    from ..stages.selection import SelectionError  # lazy: pandas, scipy

    return InputError, DataError, CavitySyntaxError, LocationError, SelectionError, FileNotFoundError


def _say(text: str) -> None:
    from .console import say  # lazy: rich, only when there is something to say

    say(text)


class Terminated(KeyboardInterrupt):
    """SIGTERM (what ``timeout`` and ``kill`` send), raised in the main thread like Ctrl-C's
    KeyboardInterrupt, so that the same clean-up runs: FEM worker processes stopped
    (``sim.batch``), the arm stopped (``hardware.probe``), temporary files removed
    (``labcore.core.atomic``). Python's default for SIGTERM ends the process on the spot instead."""


def _raise_terminated(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: a second SIGTERM must not cut the clean-up short
    raise Terminated()


@contextmanager
def _sigterm_as_interrupt():
    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    name = _chosen(argv)
    args = build_parser(only=name if name in COMMANDS else "").parse_args(argv)
    try:
        with _sigterm_as_interrupt():
            return int(args.func(args) or EXIT_OK)
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: workers stopped, no partial output written
        signum = signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT
        _say(f"error: interrupted ({signal.Signals(signum).name}); the workers were stopped and no partial output "
             "was written")
        return EXIT_INTERRUPTED + signum
    except Exception as exc:  # sorted into bad input and failures below; anything else propagates
        if isinstance(exc, _bad_input_errors()):
            _say(f"error: {exc}")
            return EXIT_BAD_INPUT
        if isinstance(exc, (ValueError, RuntimeError, ArithmeticError, OSError)):  # a failure while computing
            _say(f"error: {type(exc).__name__}: {exc}")
            return EXIT_FAILURE
        raise
