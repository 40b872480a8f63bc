"""Exceptions shared across xct2kg.

:class:`InputError` marks a *user* mistake (bad file, bad argument, impossible geometry).
The command line turns it into one line on stderr and exit code 2; anything else is a bug
and keeps its traceback.
"""

__all__ = ["InputError", "NoGrainsError"]


class InputError(ValueError):
    """Bad input supplied by the user: reported as one line, exit code 2 on the CLI."""


class NoGrainsError(InputError):
    """Detection found no grain in a volume (a user error for a whole stack; an empty slab
    for chunked detection, which carries on)."""
