"""The subcommands of ``python -m labcore``, one module per command group.

Each module exposes ``add_parser(subparsers)``, which adds its subcommand(s) to the
``argparse`` sub-parsers and sets ``func`` (the function that runs it: ``args -> exit code``).
``COMMANDS`` below lists every command in help order with the module that registers it; a
new command is a new module plus one entry there (or ``labcore.commands.cli.build_parser(extra=[module])``).
The CLI imports a command's module only when that command runs (``labcore.commands.cli``), so this
package's ``__init__`` stays free of imports: ``python -m labcore --help`` loads nothing heavy.
Commands raise ``labcore.core.errors.InputError`` for bad input (exit 2) and return
``EXIT_FAILURE`` (1) when a computation fails.
"""

from typing import NamedTuple


class Command(NamedTuple):
    module: str  #: the module whose ``add_parser`` registers the command
    help: str  #: its line in ``python -m labcore --help``


COMMANDS: dict[str, Command] = {
    "estimate": Command("labcore.commands.estimate", "stage 2: cavity family and size from measured depths"),
    "next": Command("labcore.commands.next", "the next grasp: location groups ranked by expected information gain"),
    "squeeze": Command("labcore.commands.squeeze", "one FEM grasp: force at a depth or depths at a force"),
    "select": Command("labcore.commands.select",
                      "stage 1: the minimal informative set of grasps (FEM baseline table)"),
    "correct": Command("labcore.commands.correct", "stages 2 + 3: estimate, then correct with FEM in the loop"),
    "surrogate": Command("labcore.commands.surrogate", "build or check the FEM surrogate table of the physics model"),
    "probe": Command("hardware.commands",
                     "squeeze the cube at the locations, N times each, on the twin or the bench"),
    "calibrate": Command("hardware.commands", "calibrate the gripper (gap, force), the hand-eye pose, the camera, "
                                              "or the physics model's measurement model"),
    "app": Command("labcore.commands.app",
                   "start a marimo app (session or review) on 127.0.0.1 with an access token"),
}
