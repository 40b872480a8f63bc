"""``xct2kg detect``: XCT stack in; grain centres (packing table, voxel units) out."""

from __future__ import annotations

from pathlib import Path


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
    p.add_argument("--resume", action="store_true",
                   help="with --chunk-slices: reuse the slabs a killed run finished (kept in "
                        "OUT.slabs/ until the table is written)")
    p.add_argument("--labels", metavar="LABELS.tif",
                   help="also write a watershed label stack (uint32; label = table row + 1, "
                        "0 = void or a grain centred outside the volume)")
    p.set_defaults(run=run)
    return p


def parse_diameter(text):
    from ..errors import InputError

    if str(text).lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise InputError(f"--diameter must be a number of voxels or 'auto', got {text!r}") from None


def parse_crop(text, shape):
    """``"z0:z1,y0:y1,x0:x1"`` -> tuple of slices, validated against ``shape``."""
    from ..errors import InputError

    if text is None:
        return None
    parts = text.split(",")
    if len(parts) != 3:
        raise InputError(f"--crop needs three ranges Z0:Z1,Y0:Y1,X0:X1, got {text!r}")
    out = []
    for part, n, ax in zip(parts, shape, "zyx"):
        try:
            lo, hi = (int(v) if v.strip() else None for v in part.split(":"))
        except ValueError:
            raise InputError(f"--crop range {part!r} for {ax} is not START:STOP") from None
        sl = slice(lo, hi)
        a, b, _ = sl.indices(n)
        if b - a < 8:
            raise InputError(f"--crop range {part!r} leaves {max(b - a, 0)} voxels along {ax} "
                             f"(stack has {n}; need at least 8)")
        out.append(slice(a, b))
    return tuple(out)


def load_volume(path):
    """Open a TIFF stack (file or folder of slices) lazily.

    Returns
    -------
    data : (nz, ny, nx) array-like (memmap where possible)
    voxel_size : (dz, dy, dx) or None
    meta : dict
    """
    import numpy as np

    from ..errors import InputError

    path = Path(path)
    if path.is_dir():
        import tifffile

        files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".tif", ".tiff"))
        if not files:
            raise InputError(f"{path}: folder holds no .tif/.tiff slices")
        try:
            seq = tifffile.TiffSequence([str(f) for f in files], pattern=None)
            data = seq.asarray()
        except Exception as exc:  # noqa: BLE001 - any reader failure is bad input
            raise InputError(f"{path}: cannot read the TIFF slices ({exc})") from None
        data = np.squeeze(data)
        if data.ndim != 3:
            raise InputError(f"{path}: slices do not form a 3-D stack (shape {data.shape})")
        return data, None, {"source": {"kind": "tiff_folder", "path": str(path)}}
    from ..stack import read_stack

    try:
        st = read_stack(path)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - e.g. a truncated TIFF fails inside tifffile
        raise InputError(f"{path}: cannot read the TIFF stack (truncated or corrupt file?): "
                         f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    data = st.data
    if data.ndim == 3 and data.shape[0] == 1:
        raise InputError(f"{path}: a 2-D image ({data.shape[1]} x {data.shape[2]}), "
                         "need a 3-D stack")
    return data, st.voxel_size, dict(st.metadata)


def read_array(data, crop):
    """Read (the crop of) a lazily opened stack into memory; truncation -> InputError."""
    import numpy as np

    from ..errors import InputError

    try:
        arr = np.asarray(data[crop] if crop is not None else data[...])
    except Exception as exc:  # noqa: BLE001 - truncated or corrupt data
        raise InputError(f"cannot read the stack's voxels (truncated or corrupt file?): "
                         f"{exc}") from None
    return arr


def slab_cache(args):
    """``OUT.slabs/``: the per-slab cache of ``detect --chunk-slices`` (None for analyse)."""
    out = getattr(args, "out", None)
    if out is None or getattr(args, "command", None) != "detect":
        return None
    out = Path(out)
    return out.with_name(out.name + ".slabs")


def run_detection(args):
    """Shared by ``detect`` and ``analyse``: returns (Detection, Packing, volume array)."""
    import sys

    import numpy as np

    from ..detect import detect
    from ..errors import InputError

    diameter = parse_diameter(args.diameter)
    data, voxel_size, meta = load_volume(args.stack)
    if data.ndim != 3:
        raise InputError(f"{args.stack}: need a 3-D stack, got shape {data.shape}")
    crop = parse_crop(args.crop, data.shape)
    chunk = getattr(args, "chunk_slices", None)
    if chunk is not None and chunk < 1:
        raise InputError(f"--chunk-slices must be >= 1, got {chunk}")
    backend = None if args.fft == "auto" else args.fft
    if chunk:
        from ..detect import detect_chunked

        arr = data[tuple(crop)] if crop else data  # stays a lazy memmap view
        if not args.quiet:
            print(f"detect: {args.stack} {'x'.join(map(str, arr.shape))} {arr.dtype}, "
                  f"slabs of {chunk} slices ({args.scheduler})", file=sys.stderr)
        source = arr
        if args.scheduler == "processes" and not crop and Path(args.stack).is_file():
            source = str(args.stack)  # workers memory-map the file themselves
        det = detect_chunked(source, diameter, chunk_slices=chunk, scheduler=args.scheduler,
                             blur=1.0 if args.blur is None else args.blur,
                             fit_radius=args.fit_radius, threshold=args.threshold,
                             backend=backend, progress=not args.quiet,
                             cache=slab_cache(args), resume=getattr(args, "resume", False))
    else:
        arr = read_array(data, crop)
        if not args.quiet:
            print(f"detect: {args.stack} {'x'.join(map(str, arr.shape))} {arr.dtype}",
                  file=sys.stderr)
        det = detect(arr, diameter, blur=args.blur, fit_radius=args.fit_radius,
                     threshold=args.threshold, backend=backend, progress=not args.quiet)
    offset = np.array([s.start for s in crop], float) if crop else np.zeros(3)
    pk = det.to_packing(voxel_size=voxel_size, metadata={
        "source": {"kind": "xct2kg.detect", "stack": str(getattr(args, "stack_label", None)
                                                          or args.stack),
                   "crop_zyx": [[s.start, s.stop] for s in crop] if crop else None,
                   "diameter_argument": args.diameter},
        "detection": {k: v for k, v in det.info.items() if not isinstance(v, np.ndarray)}
        | {"diameter": det.diameter, "diameter_std": det.diameter_std, "blur": det.blur,
           "void_level": det.void_level, "grain_level": det.grain_level,
           "noise": det.noise, "n_outside_fitted": int((~det.inside).sum())},
        "stack_units": meta.get("units")})
    if crop:
        from ..packing import Box

        shift = offset[::-1]  # x, y, z
        pk = pk.replace(positions=pk.positions + shift,
                        domain=Box(np.asarray(pk.domain.lower) + shift,
                                   np.asarray(pk.domain.upper) + shift))
    return det, pk, arr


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
    return json.dumps(keys, allow_nan=False)


def run(args) -> int:
    from ..errors import InputError
    from ..packing import write_packing

    try:
        det, pk, arr = run_detection(args)
    except InputError:
        cache = slab_cache(args)  # bad input fails the same way again: no slabs to keep
        if cache is not None and cache.exists() and not args.resume:
            import shutil

            shutil.rmtree(cache, ignore_errors=True)
        raise
    if args.labels:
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
    cache = slab_cache(args)
    if cache is not None and cache.exists():  # the table is written: the slabs have served
        import shutil

        shutil.rmtree(cache, ignore_errors=True)
    print(summary_line(det))
    print(f"wrote {args.out} and its .json sidecar ({pk.n} grains, voxel units)")
    return 0
