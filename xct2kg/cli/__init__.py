"""The ``xct2kg`` command line.

Each sub-command lives in its own module of this package and exposes
``add_parser(subparsers)``, which registers an :mod:`argparse` parser whose defaults carry
``run=callable(args) -> int``. This package is the one place of :mod:`xct2kg` allowed to
import :mod:`synthetic`. Heavy imports happen inside ``run`` so ``xct2kg --help`` is instant.

User mistakes raise :class:`xct2kg.errors.InputError`; :func:`main` prints them as one line
``xct2kg: error: ...`` on stderr and returns 2. Outputs are written atomically by the
commands, so an error never leaves a half-written file.
"""

from __future__ import annotations

import argparse
import importlib
import shlex
import sys

from .. import __version__
from ..errors import InputError

__all__ = ["main", "build_parser"]

# (module of this package) -- one line per sub-command module, in --help order.
COMMAND_MODULES = [
    "demo",
    "detect",
    "analyse",
    "render",
    "stats",
    "synth",
]


class _Parser(argparse.ArgumentParser):
    """argparse with the project's error contract: one line on stderr, exit code 2."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every registered sub-command."""
    parser = _Parser(prog="xct2kg", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"xct2kg {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``xct2kg`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command_line = shlex.join(["xct2kg", *(sys.argv[1:] if argv is None else argv)])
    if getattr(args, "run", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.run(args) or 0)
    except InputError as exc:
        print(f"xct2kg {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"xct2kg {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
