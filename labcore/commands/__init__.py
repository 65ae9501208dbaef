"""The subcommands of ``python -m labcore``, one module per command group.

Each module exposes ``add_parser(subparsers)``, which adds its subcommand(s) to the
``argparse`` sub-parsers and sets ``func`` (the function that runs it: ``args -> exit code``).
``labcore.cli.COMMAND_MODULES`` lists the modules in help order; a new command group is a new
module here plus one entry there (or ``labcore.cli.build_parser(extra=[module])``).
Commands raise ``labcore.errors.InputError`` for bad input (exit 2) and return
``EXIT_FAILURE`` (1) when a computation fails.
"""
