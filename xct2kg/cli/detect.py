"""``xct2kg detect``: XCT stack in; grain centres (packing table, voxel units) out."""

from __future__ import annotations

import sys
from pathlib import Path


def _scheduler(value):
    """argparse type of --scheduler: a local dask scheduler name or a scheduler address."""
    import argparse

    if value in ("threads", "processes", "synchronous") or "://" in value:
        return value
    raise argparse.ArgumentTypeError(
        f"{value!r}: use threads, processes, synchronous or a scheduler address tcp://HOST:PORT")


def _chunk_slices(value):
    """argparse type of --chunk-slices: a number of slices or ``auto``."""
    import argparse

    if value.strip().lower() == "auto":
        return "auto"
    try:
        return int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r}: use a number of slices or auto") from None


def add_common(p):
    """Arguments shared by ``detect`` and ``analyse``."""
    p.add_argument("stack", help="multi-page TIFF stack, a folder of 2-D TIFF slices (sorted "
                   "by name), an HDF5 dataset FILE.h5[:/exchange/data] or a Zarr array "
                   "FILE.zarr[:path] (OME-Zarr: level 0); HDF5/Zarr are read by z slab")
    p.add_argument("--diameter", required=True, metavar="D|auto",
                   help="bead diameter in voxels, or 'auto' to estimate and fit it")
    p.add_argument("--blur", type=float, default=None,
                   help="starting PSF sigma in voxels (fitted; default 1)")
    p.add_argument("--fit-radius", action="store_true", help="fit one radius per grain")
    p.add_argument("--psf", choices=("gaussian", "auto", "anisotropic", "learned"),
                   default="gaussian",
                   help="point spread of the model: isotropic Gaussian (default); auto = "
                        "measure the z/in-plane blur ratio and refit if it is not 1; "
                        "anisotropic = always; learned = the edge profile learned from the "
                        "data (FBP overshoot)")
    p.add_argument("--beam-hardening", choices=("off", "auto", "on"), default="off",
                   help="CT scans: correct beam-hardening streaks and cupping from the fitted "
                        "grains (slice-wise FBP of parallel or rebinned fan rays assumed); "
                        "auto = only where the fit's residual shows them")
    p.add_argument("--rings", choices=("auto", "on", "off"), default="auto",
                   help="CT scans: measure the ring artefacts on the fit's residual (half "
                        "rings about the centre of the reconstruction circle, one per "
                        "detector row) and take them out; auto = on scans with a field of "
                        "view, where they are found (default)")
    p.add_argument("--fbp-filter", choices=("ramp", "shepp-logan", "hann"), default=None,
                   help="the scan's reconstruction filter, for --beam-hardening (default: "
                        "the stack's metadata where our scanner wrote it, else ramp)")
    p.add_argument("--voxel-size", metavar="DZ,DY,DX",
                   help="voxel edges in mm (or --voxel-units): anisotropic voxels are "
                        "resampled to cubic ones of the smallest edge (--diameter in those "
                        "voxels) and the table is written in physical units")
    p.add_argument("--voxel-units", choices=("mm", "m"), default=None,
                   help="units of --voxel-size (default: the stack's, else mm)")
    p.add_argument("--no-container", action="store_true",
                   help="do not look for a tube (axis, radius, floor, free surface); by "
                        "default a tube found in view becomes the table's cylinder domain")
    p.add_argument("--crop", metavar="Z0:Z1,Y0:Y1,X0:X1",
                   help="detect in this sub-volume only (voxel index ranges, Python style)")
    p.add_argument("--threshold", type=float, help="correlation threshold (default adaptive)")
    p.add_argument("--fft", choices=("auto", "scipy", "pyfftw"), default="auto",
                   help="FFT backend (default: the faster on this machine, measured once)")
    p.add_argument("--chunk-slices", type=_chunk_slices, metavar="N|auto",
                   help="out-of-core: detect in z slabs of N slices (plus halos) scheduled by "
                        "dask, for stacks larger than memory (default: whole volume); auto: "
                        "the slabs, tiles and tasks at once with the least work (voxels read, "
                        "halos twice) within --memory-gib")
    p.add_argument("--tile", type=int, metavar="N",
                   help="with --chunk-slices: also cut each slab into N x N voxel tiles in y "
                        "and x (plus halos); default whole slabs unless one would need more "
                        "than --memory-gib")
    p.add_argument("--memory-gib", type=float, default=4.0, metavar="GIB",
                   help="with --chunk-slices: memory the detection tasks may use together "
                        "(default 4): sets the default tile and how many run at once")
    p.add_argument("--scheduler", type=_scheduler, default="threads", metavar="SCHEDULER",
                   help="dask scheduler for --chunk-slices: threads (default), processes, "
                   "synchronous, or a dask.distributed scheduler address (tcp://host:8786)")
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
    p.add_argument("--resume", action="store_true",
                   help="with --chunk-slices: reuse the slabs a killed run finished (kept in "
                        "OUT.slabs/ until the table is written)")
    p.add_argument("--labels", metavar="LABELS.tif",
                   help="also write a watershed label stack (uint32; label = table row + 1, "
                        "0 = void or a grain centred outside the volume)")
    p.set_defaults(run=run)
    return p


def slab_cache(args):
    """``OUT.slabs/``: the per-slab cache of ``detect --chunk-slices``."""
    out = Path(args.out)
    return out.with_name(out.name + ".slabs")


def summary_line(det) -> str:
    import json
    import math

    def num(v, nd):  # strict JSON on stdout: a non-finite figure (no g(r) peak) is null
        v = float(v)
        return round(v, nd) if math.isfinite(v) else None

    keys = {"n_grains": int(det.inside.sum()), "diameter": num(det.diameter, 5),
            "diameter_std": num(det.diameter_std, 5), "blur": num(det.blur, 4),
            "diameter_gr": num(det.info.get("diameter_gr", float("nan")), 4),
            "seconds": num(det.info["seconds"], 2)}
    q = det.info.get("quality")
    if q:
        keys["quality"] = {k: (num(v, 4) if isinstance(v, float) else v) for k, v in q.items()
                           if k in ("converged", "iterations", "fallbacks",
                                    "poor_fit_fraction", "residual_over_noise")}
    return json.dumps(keys, allow_nan=False)


def run(args) -> int:
    import shutil

    from ..analyse import detect_stack, read_volume
    from ..errors import InputError
    from ..packing import write_packing

    cache = slab_cache(args) if args.chunk_slices else None
    try:
        vol = read_volume(args.stack, args.crop, lazy=bool(args.chunk_slices))
        det, pk = detect_stack(vol, args.diameter, blur=args.blur, fit_radius=args.fit_radius,
                               psf=args.psf, container=not args.no_container,
                               beam_hardening=args.beam_hardening, fbp_filter=args.fbp_filter,
                               rings=args.rings, voxel_size=args.voxel_size, units=args.voxel_units,
                               threshold=args.threshold,
                               backend=None if args.fft == "auto" else args.fft,
                               chunk_slices=args.chunk_slices, scheduler=args.scheduler,
                               tile=args.tile, memory_gib=args.memory_gib,
                               progress=not args.quiet, cache=cache, resume=args.resume)
    except InputError:
        # bad input fails the same way again: no slabs worth keeping (a kept cache is the
        # user's when resuming)
        if cache is not None and cache.exists() and not args.resume:
            shutil.rmtree(cache, ignore_errors=True)
        raise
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
    if cache is not None and cache.exists():  # the table is written: the slabs have served
        shutil.rmtree(cache, ignore_errors=True)
    print(summary_line(det))
    for w in det.info.get("quality", {}).get("warnings", []):
        print(f"xct2kg detect: warning: {w}", file=sys.stderr)
    print(f"wrote {args.out} and its .json sidecar ({pk.n} grains, {pk.units} units)")
    return 0
