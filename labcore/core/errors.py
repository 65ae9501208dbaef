"""The error a front end reports as bad input (exit code 2): its message names the file,
row and column, or the argument, that is wrong. Failures while computing are anything else."""


class InputError(ValueError):
    """Bad input from the user (a table, an argument, a name); the message says which."""
