"""``xct2kg stats``: packing table in; ``cells.csv``, ``summary.json`` and figures out."""

from __future__ import annotations

import sys
from pathlib import Path

EXAMPLE = "baranau_ls_N10000.xyzd"


def add_parser(subparsers):
    p = subparsers.add_parser(
        "stats", help="Voronoi volumes and kGamma statistics of a packing",
        description="Tessellate a packing and write DIR/cells.csv, DIR/summary.json, "
                    "DIR/volume_pdf.png and DIR/collapse.png.")
    p.add_argument("packing", nargs="?", help="packing file: .csv (+ .json sidecar), .xyzd, "
                   "a LAMMPS text dump, or a bead table from another tool (.csv/.tsv/.txt: "
                   "trackpy, Avizo/Amira, Dragonfly, Fiji 3D Objects Counter, spam; "
                   "delimiter sniffed)")
    p.add_argument("--example", action="store_true",
                   help="use the embedded reference packing (Baranau LS, N = 10000)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--diameter", type=float, help="bead diameter in packing units "
                   "(default: the sidecar's, else 2 x the mean of the radius column; the "
                   "minimum pair distance only for equal radii and when it agrees with the "
                   "contact peak of g(r))")
    p.add_argument("--laguerre", action="store_true",
                   help="radical (Laguerre) tessellation from per-bead radii")
    p.add_argument("--margin", type=float, default=None,
                   help="bounded samples: leave out cells within this many diameters of "
                        "the wall, floor or free surface (default: chosen from the data, "
                        "the smallest margin beyond which k and the local packing fraction "
                        "are flat within noise; see summary.json sample_selection)")
    p.add_argument("--domain", metavar="box|cylinder|periodic:L",
                   help="sample domain: a box or upright cylinder fitted to the centres, or a "
                        "periodic box of side L (or LX,LY,LZ); default the sidecar's, else a "
                        "box inferred from the centres (flagged in the summary)")
    p.add_argument("--units", help="tables without a sidecar: length unit of the "
                   "coordinates (voxel/px, mm, um, m, d; default the header's, else voxel)")
    p.add_argument("--voxel-size", metavar="SIZE",
                   help="tables in voxels: voxel size, e.g. 12um or 0.012mm, or DX,DY,DZ; "
                        "coordinates are converted to physical units")
    p.add_argument("--columns", metavar="x=COL,y=COL,z=COL[,radius=COL]",
                   help="map the table's columns (radius=, diameter= or volume= for the "
                        "size); overrides --table-format")
    p.add_argument("--table-format", metavar="NAME",
                   help="column layout of the table: trackpy, avizo, dragonfly, fiji, spam or "
                        "xct2kg (plain x, y, z[, radius]); default detected from the header")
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
    from ..report import write_stats
    from ..tables import open_packing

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
    packing = open_packing(path, box=tuple(args.box) if args.box else None,
                           columns=args.columns, table_format=args.table_format,
                           units=args.units, voxel_size=args.voxel_size, domain=args.domain)
    summary = write_stats(packing, args.out, diameter=args.diameter, laguerre=args.laguerre,
                          margin=args.margin, vtu=args.vtu, n_boot=args.bootstrap,
                          seed=args.seed, progress=not args.quiet)
    from ..html_report import write_report
    write_report(args.out, command=getattr(args, "command_line", None))
    for w in summary.get("warnings", []):
        print(f"xct2kg stats: warning: {w}", file=sys.stderr)
    keys = ("n_cells", "n_used", "diameter", "diameter_source", "radius_cv", "phi",
            "phi_bead_volumes", "k", "k_ci95", "k_mle", "ks_statistic", "dk_dlnd", "margin_d")
    print(json.dumps(jsonable({k: summary.get(k) for k in keys})))
    sel = summary.get("sample_selection") or {}
    if sel.get("reason"):
        print(f"sample: {sel['reason']}")
    figs = "volume_pdf.png, collapse.png"
    if "scan" in sel:
        figs += ", sample_profiles.png, margin_scan.png"
    print(f"wrote {args.out}/cells.csv, summary.json, {figs}, report.html")
    return 0
