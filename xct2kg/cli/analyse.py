"""``xct2kg analyse``: XCT stack in; centres, Voronoi cells, kGamma statistics and figures out."""

from __future__ import annotations

import sys

from .detect import add_common


def add_parser(subparsers):
    p = subparsers.add_parser(
        "analyse", help="detect grain centres and compute the Voronoi/kGamma statistics",
        description="detect + stats in one go: DIR/centres.csv (+ .json) as written by "
                    "'xct2kg detect', DIR/cells.csv (rows in the order of centres.csv), "
                    "DIR/summary.json, DIR/volume_pdf.png, DIR/collapse.png and "
                    "DIR/slices.png (a few slices with the detected grains drawn). Written "
                    "atomically: on an error nothing appears in DIR.")
    add_common(p)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--margin", type=float, default=None,
                   help="leave out cells within this many diameters of the volume faces "
                        "(default: chosen from the data, as in xct2kg stats)")
    p.add_argument("--laguerre", action="store_true",
                   help="radical tessellation from the fitted radii (with --fit-radius)")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples (1000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (0)")
    p.set_defaults(run=run)
    return p


def run(args) -> int:
    import json

    from ..analyse import analyse
    from .detect import summary_line

    res = analyse(args.stack, args.diameter, crop=args.crop, blur=args.blur,
                  fit_radius=args.fit_radius, threshold=args.threshold,
                  backend=None if args.fft == "auto" else args.fft,
                  chunk_slices=args.chunk_slices, scheduler=args.scheduler,
                  tile=args.tile, memory_gib=args.memory_gib,
                  margin=args.margin, laguerre=args.laguerre, n_boot=args.bootstrap,
                  seed=args.seed, out=args.out, psf=args.psf,
                  beam_hardening=args.beam_hardening, fbp_filter=args.fbp_filter,
                  rings=args.rings, container=not args.no_container, voxel_size=args.voxel_size,
                  units=args.voxel_units, progress=not args.quiet)
    from ..html_report import write_report
    write_report(args.out, command=getattr(args, "command_line", None))
    det, summary = res.detection, res.summary
    print(summary_line(det))
    for w in det.info.get("quality", {}).get("warnings", []):
        print(f"xct2kg analyse: warning: {w}", file=sys.stderr)
    keys = ("n_cells", "n_used", "diameter", "phi", "k", "k_ci95", "k_mle", "dk_dlnd")
    line = {k: summary.get(k) for k in keys}
    # the diameter's own uncertainty, propagated to k through dk/dln(d)
    if summary.get("dk_dlnd") is not None and det.diameter > 0:
        line["diameter_std"] = det.diameter_std
        line["k_std_from_diameter"] = abs(summary["dk_dlnd"]) * det.diameter_std / det.diameter
    print(json.dumps(line))
    print(f"wrote {args.out}/centres.csv, cells.csv, summary.json, volume_pdf.png, "
          "collapse.png, slices.png, report.html")
    return 0
