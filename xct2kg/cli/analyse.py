"""``xct2kg analyse``: XCT stack in; centres, Voronoi cells, kGamma statistics and figures out."""

from __future__ import annotations

from .detect import add_common


def add_parser(subparsers):
    p = subparsers.add_parser(
        "analyse", help="detect grain centres and compute the Voronoi/kGamma statistics",
        description="detect + stats in one go: DIR/centres.csv (+ .json) as written by "
                    "'xct2kg detect', DIR/cells.csv (rows in the order of centres.csv), "
                    "DIR/summary.json, DIR/volume_pdf.png, DIR/collapse.png and "
                    "DIR/slices.png (a few slices with the detected grains drawn) and "
                    "DIR/report.html (all of it on one page). Written "
                    "atomically: on an error nothing appears in DIR.")
    add_common(p)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--margin", type=float, default=2.0,
                   help="leave out cells within this many diameters of the volume faces "
                        "(default 2)")
    p.add_argument("--laguerre", action="store_true",
                   help="radical tessellation from the fitted radii (with --fit-radius)")
    p.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples (1000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (0)")
    p.set_defaults(run=run)
    return p


def plot_slices(volume, det, path, offset=(0, 0, 0), n=3):
    """Draw ``n`` z slices of ``volume`` with the detected grains' sections as circles.

    Parameters
    ----------
    volume : (nz, ny, nx) array (the detected sub-volume)
    det : Detection
    path : output PNG
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle

    from ..detect import FLAG_CUT, FLAG_POOR_FIT

    nz = volume.shape[0]
    zs = [int(round(nz * (i + 1) / (n + 1))) for i in range(n)]
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), squeeze=False)
    for ax, z in zip(axes[0], zs):
        sl = np.asarray(volume[z], dtype=np.float32)
        ax.imshow(sl, cmap="gray", origin="lower", interpolation="nearest")
        dz = det.centres[:, 0] - z
        hit = np.abs(dz) < det.radii
        for (cz, cy, cx), r, f, ddz in zip(det.centres[hit], det.radii[hit], det.flag[hit],
                                         dz[hit]):
            rho = np.sqrt(max(r * r - ddz * ddz, 0.0))
            colour = "red" if f & FLAG_POOR_FIT else ("orange" if f & FLAG_CUT else "lime")
            ax.add_patch(Circle((cx, cy), rho, fill=False, lw=0.8, color=colour))
            if abs(ddz) < 0.5:
                ax.plot(cx, cy, "+", color=colour, ms=4, mew=0.8)
        ax.set_title(f"z = {z + int(offset[0])}")
        ax.set_xlim(-0.5, sl.shape[1] - 0.5)
        ax.set_ylim(-0.5, sl.shape[0] - 0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{int(det.inside.sum())} grains, d = {det.diameter:.3f} voxels "
                 "(green: whole, orange: cut by a face, red: poor fit)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def analyse(args, det, pk, volume, out_dir, progress=True):
    """Write the analyse outputs for a detection into ``out_dir`` atomically; return the
    stats summary."""
    from pathlib import Path

    from ..errors import InputError
    from ..io import atomic_dir
    from ..packing import write_packing
    from ..report import write_stats

    if int(pk.n) < 2:
        raise InputError(f"only {pk.n} grain(s) found inside the volume: no statistics")
    with atomic_dir(out_dir) as tmp:
        tmp = Path(tmp)
        write_packing(pk, tmp / "centres.csv")
        plot_slices(volume, det, tmp / "slices.png")
        summary = write_stats(pk, tmp, diameter=det.diameter, laguerre=args.laguerre,
                              margin=args.margin, n_boot=args.bootstrap, seed=args.seed,
                              progress=progress)
        from ..html_report import write_report
        write_report(tmp, command=getattr(args, "command_line", None))
    return summary


def run(args) -> int:
    import json

    from ..errors import InputError
    from .detect import run_detection, summary_line

    if args.bootstrap < 1:
        raise InputError(f"--bootstrap must be >= 1, got {args.bootstrap}")
    det, pk, volume = run_detection(args)
    summary = analyse(args, det, pk, volume, args.out, progress=not args.quiet)
    print(summary_line(det))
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
