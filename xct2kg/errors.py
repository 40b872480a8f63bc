"""Exceptions shared across xct2kg.

:class:`InputError` marks a *user* mistake (bad file, bad argument, impossible geometry).
The command line turns it into one line on stderr and exit code 2; anything else is a bug
and keeps its traceback.
"""

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input supplied by the user: reported as one line, exit code 2 on the CLI."""
