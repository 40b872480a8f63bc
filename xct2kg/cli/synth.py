"""``xct2kg synth {ls,dem}``: generate packings with known truth.

Each generator registers itself from its own module of this package (``synth_<name>.py``
with ``add_parser(subparsers)``), listed in :data:`SYNTH_MODULES`.
"""

from __future__ import annotations

import importlib

SYNTH_MODULES: list[str] = ["synth_ls", "synth_dem"]


def add_parser(subparsers):
    parser = subparsers.add_parser("synth", help="generate packings (LS, DEM) with known truth",
                                   description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="generator", metavar="GENERATOR",
                                parser_class=type(parser))
    for name in SYNTH_MODULES:
        importlib.import_module(f"{__package__}.{name}").add_parser(sub)
    parser.set_defaults(run=lambda args: (parser.print_help(), 2)[1])
    return parser
