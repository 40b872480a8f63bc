"""``xct2kg stats``: packing table in; ``cells.csv``, ``summary.json`` and figures out."""

from __future__ import annotations

from pathlib import Path

EXAMPLE = "baranau_ls_N10000.xyzd"


def add_parser(subparsers):
    p = subparsers.add_parser(
        "stats", help="Voronoi volumes and kGamma statistics of a packing",
        description="Tessellate a packing and write DIR/cells.csv, DIR/summary.json, "
                    "DIR/volume_pdf.png, DIR/collapse.png and DIR/report.html (one page).")
    p.add_argument("packing", nargs="?", help="packing file: .csv (+ .json sidecar), .xyzd, "
                   "or a LAMMPS text dump")
    p.add_argument("--example", action="store_true",
                   help="use the embedded reference packing (Baranau LS, N = 10000)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--diameter", type=float, help="bead diameter in packing units "
                   "(default: the sidecar's, else the minimum pair distance)")
    p.add_argument("--laguerre", action="store_true",
                   help="radical (Laguerre) tessellation from per-bead radii")
    p.add_argument("--margin", type=float, default=2.0,
                   help="bounded samples: leave out cells within this many diameters of "
                        "the boundary (default 2)")
    p.add_argument("--box", type=float, nargs=3, metavar=("LX", "LY", "LZ"),
                   help=".xyzd only: periodic box lengths (default: read the .nfo)")
    p.add_argument("--vtu", help="also write the beads as a VTU point cloud to this file")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples (1000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (0)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import json

    from ..errors import InputError
    from ..io import jsonable
    from ..packing import load_packing
    from ..report import write_stats

    if args.example == bool(args.packing):
        raise InputError("give exactly one of a packing file or --example")
    if args.diameter is not None and not args.diameter > 0:
        raise InputError(f"--diameter must be positive, got {args.diameter}")
    if args.bootstrap < 1:
        raise InputError(f"--bootstrap must be >= 1, got {args.bootstrap}")
    if args.example:
        path = Path(__file__).resolve().parents[1] / "data" / EXAMPLE
    else:
        path = Path(args.packing)
    packing = load_packing(path, box=tuple(args.box) if args.box else None)
    summary = write_stats(packing, args.out, diameter=args.diameter, laguerre=args.laguerre,
                          margin=args.margin, vtu=args.vtu, n_boot=args.bootstrap,
                          seed=args.seed, progress=not args.quiet)
    from ..html_report import write_report
    write_report(args.out, command=getattr(args, "command_line", None))
    keys = ("n_cells", "n_used", "diameter", "diameter_source", "phi", "k", "k_ci95",
            "k_mle", "ks_statistic", "dk_dlnd")
    print(json.dumps(jsonable({k: summary.get(k) for k in keys})))
    print(f"wrote {args.out}/cells.csv, summary.json, volume_pdf.png, collapse.png, "
          "report.html")
    return 0
