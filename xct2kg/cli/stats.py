"""``xct2kg stats``: packing table in, cells.csv + summary.json + figures out."""


def add_parser(subparsers):
    parser = subparsers.add_parser("stats", help="Voronoi volumes and kGamma statistics of a packing")
    parser.set_defaults(run=lambda args: 2)
    return parser
