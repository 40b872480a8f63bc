"""``xct2kg detect``: XCT stack in; grain centres (packing table, voxel units) out."""

from __future__ import annotations


def add_common(p):
    """Arguments shared by ``detect`` and ``analyse``."""
    p.add_argument("stack", help="multi-page TIFF stack, or a folder of 2-D TIFF slices "
                   "(sorted by name)")
    p.add_argument("--diameter", required=True, metavar="D|auto",
                   help="bead diameter in voxels, or 'auto' to estimate and fit it")
    p.add_argument("--blur", type=float, default=None,
                   help="starting PSF sigma in voxels (fitted; default 1)")
    p.add_argument("--fit-radius", action="store_true", help="fit one radius per grain")
    p.add_argument("--crop", metavar="Z0:Z1,Y0:Y1,X0:X1",
                   help="detect in this sub-volume only (voxel index ranges, Python style)")
    p.add_argument("--threshold", type=float, help="correlation threshold (default adaptive)")
    p.add_argument("--fft", choices=("auto", "scipy", "pyfftw"), default="auto",
                   help="FFT backend (default: the faster on this machine, measured once)")
    p.add_argument("--chunk-slices", type=int, metavar="N",
                   help="out-of-core: detect in z slabs of N slices (plus halos) scheduled by "
                        "dask, for stacks larger than memory (default: whole volume)")
    p.add_argument("--scheduler", choices=("threads", "processes", "synchronous"),
                   default="threads", help="dask scheduler for --chunk-slices (threads)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")


def add_parser(subparsers):
    p = subparsers.add_parser(
        "detect", help="grain centres from an XCT stack",
        description="Find bead centres in a tomogram: grey-level normalisation, FFT sphere "
                    "template correlation, peaks, and a global least-squares fit of blurred "
                    "partial-volume spheres. Writes a packing table (x, y, z, radius in "
                    "voxels of the stack, extras score, flag, residual) and its JSON sidecar.")
    add_common(p)
    p.add_argument("--out", required=True, help="output table C.csv (+ C.json)")
    p.add_argument("--labels", metavar="LABELS.tif",
                   help="also write a watershed label stack (uint32; label = table row + 1, "
                        "0 = void or a grain centred outside the volume)")
    p.set_defaults(run=run)
    return p


def summary_line(det) -> str:
    import json

    keys = {"n_grains": int(det.inside.sum()), "diameter": round(det.diameter, 5),
            "diameter_std": round(det.diameter_std, 5), "blur": round(det.blur, 4),
            "diameter_gr": round(det.info.get("diameter_gr", float("nan")), 4),
            "seconds": round(det.info["seconds"], 2)}
    q = det.info.get("quality")
    if q:
        keys["quality"] = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in q.items()
                           if k in ("converged", "iterations", "fallbacks",
                                    "poor_fit_fraction", "residual_over_noise")}
    from ..io import jsonable

    return json.dumps(jsonable(keys))


def run(args) -> int:
    from ..analyse import detect_stack, read_volume
    from ..packing import write_packing

    vol = read_volume(args.stack, args.crop, lazy=bool(args.chunk_slices))
    det, pk = detect_stack(vol, args.diameter, blur=args.blur, fit_radius=args.fit_radius,
                           threshold=args.threshold,
                           backend=None if args.fft == "auto" else args.fft,
                           chunk_slices=args.chunk_slices, scheduler=args.scheduler,
                           progress=not args.quiet)
    if args.labels:
        arr = vol.data
        import numpy as np
        import tifffile

        from ..detect import normalise, watershed_labels
        from ..io import atomic_path

        norm, _, _ = normalise(arr, levels=(det.void_level, det.grain_level))
        lab = watershed_labels(norm, det.centres, det.diameter)
        del norm
        remap = np.zeros(len(det.centres) + 1, np.uint32)
        remap[1:][det.inside] = np.arange(1, int(det.inside.sum()) + 1, dtype=np.uint32)
        with atomic_path(args.labels) as tmp:
            tifffile.imwrite(tmp, remap[lab], imagej=False, photometric="minisblack")
    write_packing(pk, args.out)
    print(summary_line(det))
    print(f"wrote {args.out} and its .json sidecar ({pk.n} grains, voxel units)")
    return 0
