"""The whole chain in one call: stack -> detection -> Voronoi cells -> kGamma summary.

What ``xct2kg detect`` and ``xct2kg analyse`` do, as library functions:

- :func:`read_volume` opens a TIFF stack (a multi-page file or a folder of 2-D slices) and
  reads it, or a crop of it, into memory (or keeps it memory-mapped with ``lazy=True``);
- :func:`detect_stack` finds the grain centres and returns them as a
  :class:`~xct2kg.packing.Packing` in voxel coordinates of the whole stack;
- :func:`analyse` does both, tessellates, computes the statistics and returns a frozen
  :class:`Analysis`; with ``out=DIR`` it also writes the files of ``xct2kg analyse``.

Example
-------
>>> import xct2kg
>>> result = xct2kg.analyse("stack.tif", diameter="auto")       # doctest: +SKIP
>>> result.summary["k"], result.summary["phi"]                   # doctest: +SKIP

Lengths of the detection are voxels; the packing's positions are x, y, z in voxels of the
stack (a crop is shifted back to stack coordinates).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .stack import Stack

__all__ = ["Analysis", "analyse", "detect_stack", "read_volume", "parse_crop"]


@dataclass(frozen=True, eq=False)
class Analysis:
    """Result of :func:`analyse`.

    Attributes
    ----------
    detection : :class:`~xct2kg.detect.Detection`
        The detected grains (voxel units, centres z, y, x of the analysed volume).
    packing : :class:`~xct2kg.packing.Packing`
        Grains with centres inside the volume, x, y, z in voxels of the stack.
    cells : :class:`~xct2kg.voronoi.CellVolumes`
        One cell per row of ``packing``, with the flags of the cells left out.
    summary : dict
        The ``summary.json`` record (DESIGN.md section 5): ``k``, ``k_ci95``, ``phi``, ...
    """

    detection: object
    packing: object
    cells: object
    summary: dict


def parse_crop(crop, shape):
    """A crop as a tuple of three slices, validated against ``shape``.

    Parameters
    ----------
    crop : str, sequence of three slices or ``(start, stop)`` pairs, or None
        ``"z0:z1,y0:y1,x0:x1"`` (Python slice syntax, ends may be left out).
    shape : (nz, ny, nx)

    Returns
    -------
    tuple of three slices with explicit bounds, or None

    Raises
    ------
    InputError
        Not three ranges, or a range leaving fewer than 8 voxels.
    """
    if crop is None:
        return None
    if isinstance(crop, str):
        parts = crop.split(",")
        if len(parts) != 3:
            raise InputError(f"--crop needs three ranges Z0:Z1,Y0:Y1,X0:X1, got {crop!r}")
        ranges = []
        for part, ax in zip(parts, "zyx"):
            try:
                lo, hi = (int(v) if v.strip() else None for v in part.split(":"))
            except ValueError:
                raise InputError(f"--crop range {part!r} for {ax} is not START:STOP") from None
            ranges.append(slice(lo, hi))
    else:
        ranges = [r if isinstance(r, slice) else slice(*r) for r in crop]
        if len(ranges) != 3:
            raise InputError(f"crop needs three ranges (z, y, x), got {crop!r}")
    out = []
    for sl, n, ax in zip(ranges, shape, "zyx"):
        a, b, _ = sl.indices(n)
        if b - a < 8:
            raise InputError(f"--crop range {sl.start}:{sl.stop} leaves {max(b - a, 0)} voxels "
                             f"along {ax} (stack has {n}; need at least 8)")
        out.append(slice(a, b))
    return tuple(out)


def _open_stack(path) -> Stack:
    """Any volume :func:`xct2kg.stack.open_volume` reads, opened lazily; bad -> InputError."""
    from .stack import open_volume

    try:
        st = open_volume(path)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - e.g. a truncated TIFF fails inside tifffile
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{path}: cannot read the volume (truncated or corrupt file?): "
                         f"{msg}") from None
    data = st.data
    if data.ndim == 3 and data.shape[0] == 1:
        raise InputError(f"{path}: a 2-D image ({data.shape[1]} x {data.shape[2]}), "
                         "need a 3-D stack")
    if data.ndim != 3:
        raise InputError(f"{path}: need a 3-D stack, got shape {data.shape}")
    return Stack(data, st.voxel_size, dict(st.metadata))


def read_volume(path, crop=None, *, lazy: bool = False) -> Stack:
    """Read a volume, or a crop of it.

    Parameters
    ----------
    path : path-like
        A multi-page TIFF file, a folder of 2-D TIFF slices (sorted by name), an HDF5
        dataset ``FILE.h5[:/exchange/data]`` or a Zarr array ``FILE.zarr[:path]`` (OME-Zarr:
        level 0); see :func:`xct2kg.stack.open_volume`.
    crop : str or three slices, optional
        Sub-volume, see :func:`parse_crop` (``"z0:z1,y0:y1,x0:x1"``).
    lazy : bool
        Keep the data memory-mapped (TIFF) or as a lazy HDF5/Zarr view where the file allows
        it (nothing read until indexed).

    Returns
    -------
    Stack
        ``data`` (nz, ny, nx) -- an in-memory array unless ``lazy`` --, ``voxel_size``
        (dz, dy, dx) or None, and ``metadata`` with ``path`` and ``crop_zyx``
        (``[[z0, z1], [y0, y1], [x0, x1]]`` or None) added.

    Raises
    ------
    InputError
        Missing, unreadable, truncated or not 3-D; a bad crop.
    """
    st = _open_stack(path)
    sl = parse_crop(crop, st.data.shape)
    data = st.data[sl] if sl is not None else st.data
    if not lazy:
        try:
            data = np.asarray(data[...])
        except Exception as exc:  # noqa: BLE001 - truncated or corrupt data
            raise InputError(f"cannot read the stack's voxels (truncated or corrupt file?): "
                             f"{exc}") from None
    meta = dict(st.metadata, path=str(path),
                crop_zyx=[[s.start, s.stop] for s in sl] if sl is not None else None)
    return Stack(data, st.voxel_size, meta)


def detect_stack(volume, diameter, *, crop=None, blur: float | None = None,
                 fit_radius: bool = False, threshold: float | None = None, backend=None,
                 chunk_slices: int | None = None, scheduler="threads", label=None,
                 container: bool = True, psf: str = "gaussian", voxel_size=None,
                 units: str | None = None, progress: bool = False, cache=None,
                 resume: bool = False, tile: int | None = None, memory_gib: float = 4.0,
                 beam_hardening: str = "off", fbp_filter: str | None = None,
                 rings: str = "auto"):
    """Detect the grains of a stack; centres as a packing in voxels of the whole stack.

    Parameters
    ----------
    volume : path-like, :class:`~xct2kg.stack.Stack` (from :func:`read_volume`) or array
        A path is read with :func:`read_volume` (memory-mapped when ``chunk_slices``).
    diameter : float or "auto"
        Bead diameter, voxels (see :func:`xct2kg.detect.detect`).
    crop : str or three slices, optional
        Only with a path: detect in this sub-volume (:func:`parse_crop`).
    blur, fit_radius, threshold, backend :
        See :func:`xct2kg.detect.detect` (``backend`` None is "auto": note its one-off
        first-call measurement).
    chunk_slices : int or "auto", optional
        Out-of-core: z slabs of this many slices with halos, scheduled by dask
        (:func:`xct2kg.detect.detect_chunked`; ``"auto"``: the slabs and tiles chosen by
        :func:`xct2kg.detect.chunked.plan_tasks`); default the whole volume at once.
    scheduler : str or dask.distributed.Client
        For ``chunk_slices``.
    label : str, optional
        Name of the stack recorded in the packing's metadata (default the path).
    psf : str
        Point spread of the model (see :func:`xct2kg.detect.detect`; whole-volume only).
    beam_hardening : {"off", "auto", "on"}
        Beam-hardening correction of a CT scan (see :func:`xct2kg.detect.detect`;
        whole-volume only).
    fbp_filter : {"ramp", "shepp-logan", "hann"}, optional
        The scan's reconstruction filter; default the stack metadata's
        ``imaging.filter`` where our scanner wrote one, else ``ramp``.
    rings : {"auto", "on", "off"}
        Ring-artefact correction of a CT scan (see :func:`xct2kg.detect.detect`; in slabs
        with ``chunk_slices``: each slab measures its own slices' rings).
    voxel_size : "dz,dy,dx" or (dz, dy, dx), optional
        Voxel edges in physical units: the stack is resampled to cubic voxels of the
        smallest edge for detection (:mod:`xct2kg.detect.voxels`; ``diameter`` is then in
        those voxels), and the packing is written in physical units ``units`` (default the
        stack's, else "mm") with ``voxel_size`` in its sidecar. Whole-volume only.
    units : str, optional
        With ``voxel_size``: the units of its numbers ("mm" or "m").
    container : bool
        Look for a tube, its floor and the free surface of the pile
        (:func:`xct2kg.detect.container.find_container`); where one is found wholly in view
        the packing's domain is that ``cylinder`` (so ``stats`` keeps the interior) and
        ``metadata["container"]`` describes it.
    progress : bool
        Progress messages on stderr.
    cache, resume :
        For ``chunk_slices``: the per-slab cache folder and whether to reuse its finished
        slabs (:func:`xct2kg.detect.detect_chunked`).
    tile, memory_gib :
        For ``chunk_slices``: y-x tiles of each slab, and the memory (GiB) the detection
        tasks may use together (:func:`xct2kg.detect.detect_chunked`'s ``tile`` and
        ``memory_limit``).

    Returns
    -------
    detection : :class:`~xct2kg.detect.Detection`
        Voxel units, centres z, y, x of the (cropped) volume.
    packing : :class:`~xct2kg.packing.Packing`
        Grains centred inside the volume, x, y, z in voxels of the whole stack; the detection
        figures in ``metadata["detection"]``; the domain the volume's box, or the tube.

    Raises
    ------
    InputError
        Unreadable stack, bad crop or diameter, ``chunk_slices < 1``, no grains.
    """
    from .detect import detect, detect_chunked
    from .packing import Box

    diameter_argument = str(diameter)
    if isinstance(diameter, str):
        if diameter.lower() != "auto":
            try:
                diameter = float(diameter)
            except ValueError:
                raise InputError(f"--diameter must be a number of voxels or 'auto', got "
                                 f"{diameter!r}") from None
        else:
            diameter = "auto"
    if isinstance(chunk_slices, str):
        if chunk_slices.strip().lower() != "auto":
            raise InputError(f"--chunk-slices must be a number of slices or 'auto', got "
                             f"{chunk_slices!r}")
        chunk_slices = "auto"
    elif chunk_slices is not None and chunk_slices < 1:
        raise InputError(f"--chunk-slices must be >= 1, got {chunk_slices}")
    if tile is not None and tile < 1:
        raise InputError(f"--tile must be >= 1, got {tile}")
    if memory_gib is not None and not (np.isfinite(memory_gib) and memory_gib > 0):
        raise InputError(f"--memory-gib must be > 0, got {memory_gib}")
    if isinstance(volume, (str, Path)):
        volume = read_volume(volume, crop, lazy=bool(chunk_slices))
    elif crop is not None:
        raise InputError("crop needs a stack path; crop an array yourself")
    st = volume if isinstance(volume, Stack) else Stack(volume, None, {})
    meta = st.metadata
    arr = st.data
    name = label or meta.get("path") or "array"
    if progress:
        mode = "" if not chunk_slices else (
            f", slabs of {chunk_slices} slices ({scheduler})" if chunk_slices != "auto"
            else f", slabs and tiles planned to the memory ({scheduler})")
        print(f"detect: {name} {'x'.join(map(str, arr.shape))} {arr.dtype}{mode}",
              file=sys.stderr)
    vsize = None
    if voxel_size is not None:
        from .detect.voxels import parse_voxel_size, resample_isotropic

        vsize = parse_voxel_size(voxel_size)
        if chunk_slices:
            raise InputError("--voxel-size works on the whole volume; drop --chunk-slices")
        units = units or (meta.get("units") if meta.get("units") in ("mm", "m") else "mm")
        if units not in ("mm", "m"):
            raise InputError(f"voxel-size units must be mm or m, got {units!r}")
        stack_shape = tuple(arr.shape)
        arr, h_iso = resample_isotropic(arr, vsize)
        if progress:
            print(f"detect: resampled to cubic voxels of {h_iso:g} {units}: "
                  f"{'x'.join(map(str, arr.shape))}", file=sys.stderr)
    if beam_hardening != "off":
        if chunk_slices:
            raise InputError("--beam-hardening works on the whole volume; drop "
                             "--chunk-slices")
        if fbp_filter is None:
            fbp_filter = (meta.get("imaging") or {}).get("filter") or "ramp"
    if chunk_slices:
        source = arr
        if scheduler not in ("threads", "synchronous") and meta.get("path") \
                and Path(meta["path"]).is_file() and meta.get("crop_zyx") is None:
            source = str(meta["path"])  # process/cluster workers memory-map the file
        det = detect_chunked(source, diameter, chunk_slices=chunk_slices, scheduler=scheduler,
                             blur=1.0 if blur is None else blur, fit_radius=fit_radius,
                             threshold=threshold, backend=backend, progress=progress,
                             cache=cache, resume=resume, tile=tile, rings=rings,
                             memory_limit=None if memory_gib is None else memory_gib * 2**30)
    else:
        det = detect(np.asarray(arr), diameter, blur=blur, fit_radius=fit_radius, psf=psf,
                     threshold=threshold, backend=backend, progress=progress,
                     beam_hardening=beam_hardening, fbp_filter=fbp_filter or "ramp",
                     rings=rings)
    crop_zyx = meta.get("crop_zyx")
    pk = det.to_packing(voxel_size=None if vsize else st.voxel_size, metadata={
        "source": {"kind": "xct2kg.detect", "stack": str(name), "crop_zyx": crop_zyx,
                   "diameter_argument": diameter_argument},
        "detection": {k: v for k, v in det.info.items() if not isinstance(v, np.ndarray)}
        | {"diameter": det.diameter, "diameter_std": det.diameter_std, "blur": det.blur,
           "void_level": det.void_level, "grain_level": det.grain_level,
           "noise": det.noise, "n_outside_fitted": int((~det.inside).sum())},
        "stack_units": meta.get("units")})
    cyl = _find_tube(arr, det, progress) if container else None
    if cyl is not None:
        # the domain is where the centres can lie (a packing's rule, as the DEM writes it):
        # a bead radius inside the tube's inner surface and above the floor's top, widened
        # to hold every centre (beads above the free surface); the tube as measured stays
        # in metadata["container"]
        from dataclasses import replace

        xyz = np.asarray(pk.positions)
        rho = np.hypot(xyz[:, 0] - cyl.center_yx[1], xyz[:, 1] - cyl.center_yx[0])
        eps = 1e-6 * max(arr.shape)
        r_b = 0.5 * float(det.diameter)
        z_in = cyl.z_min + r_b if cyl.floor_found else cyl.z_min
        dom = replace(cyl, radius=max(cyl.radius - r_b, float(rho.max()) + eps),
                      z_min=min(z_in, float(xyz[:, 2].min()) - eps),
                      z_max=max(cyl.z_max, float(xyz[:, 2].max()) + eps))
        pk = pk.replace(domain=dom.to_cylinder(),
                        metadata=dict(pk.metadata, container=cyl.to_dict()))
    if vsize is not None:
        from .detect.voxels import to_physical

        pk = to_physical(pk, h_iso, stack_shape, vsize, units)
    if crop_zyx:
        from .packing import Cylinder

        shift = np.array([lo for lo, _ in crop_zyx], float)[::-1]  # x, y, z
        if vsize is not None:
            shift = shift * np.asarray(vsize)[::-1]
        dom = pk.domain
        dom = Cylinder(np.asarray(dom.center) + shift[:2], dom.radius, dom.z_min + shift[2],
                       dom.z_max + shift[2]) if cyl is not None else \
            Box(np.asarray(dom.lower) + shift, np.asarray(dom.upper) + shift)
        pk = pk.replace(positions=pk.positions + shift, domain=dom)
    return det, pk


def _find_tube(arr, det, progress):
    """The container (:func:`~xct2kg.detect.container.find_container`) where it lies wholly
    within the volume's x-y faces, clipped in z to the volume; else None."""
    from .detect.container import find_container

    nz, ny, nx = arr.shape
    c = find_container(arr, det.centres[det.inside], det.diameter,
                       (det.void_level, det.grain_level))
    if c is None:
        return None
    cy, cx = c.center_yx
    if min(cy + 0.5, cx + 0.5, ny - 0.5 - cy, nx - 0.5 - cx) < c.radius:
        return None
    from dataclasses import replace

    c = replace(c, z_min=max(c.z_min, -0.5), z_max=min(c.z_max, nz - 0.5))
    if progress:
        print(f"detect: tube axis (y, x) ({cy:.2f}, {cx:.2f}), inner radius {c.radius:.2f}, "
              f"z {c.z_min:.1f} - {c.z_max:.1f} voxels", file=sys.stderr)
    return c


def analyse(volume, diameter, *, crop=None, blur: float | None = None,
            fit_radius: bool = False, threshold: float | None = None, backend=None,
            chunk_slices: int | None = None, scheduler="threads", margin: float | None = None,
            laguerre: bool = False, n_boot: int = 1000, seed: int = 0, out=None,
            label=None, psf: str = "gaussian", container: bool = True, voxel_size=None,
            units: str | None = None, progress: bool = False, tile: int | None = None,
            memory_gib: float = 4.0, beam_hardening: str = "off",
            fbp_filter: str | None = None, rings: str = "auto") -> Analysis:
    """Detect, tessellate and summarise: the chain of ``xct2kg analyse`` in one call.

    Parameters
    ----------
    volume : path-like, :class:`~xct2kg.stack.Stack` or (nz, ny, nx) array
    diameter : float or "auto"
        Bead diameter, voxels.
    crop, blur, fit_radius, threshold, backend, chunk_slices, scheduler, label, psf, container,
    voxel_size, units, tile, memory_gib, beam_hardening, fbp_filter, rings :
        See :func:`detect_stack`.
    margin : float, optional
        Leave out cells within this many diameters of the domain's boundary (the volume
        faces, or the tube, floor and free surface where ``container`` finds them); default
        chosen from the data (:func:`xct2kg.sample.select_sample`).
    laguerre : bool
        Radical tessellation from the per-grain radii (with ``fit_radius``), used only
        where their errors resolve the spread (estimated true CV above
        :data:`~xct2kg.detect.radii.RESOLVED_RATIO` times the median relative radius error);
        ``summary["radii"]`` says whether they were used and why.
    n_boot, seed : int
        Bootstrap resamples of ``k_ci95`` and their seed.
    out : path-like, optional
        Also write ``out/centres.csv`` (+ .json), ``cells.csv``, ``summary.json``,
        ``volume_pdf.png``, ``collapse.png`` and ``slices.png``, atomically (nothing appears
        there on an error).
    progress : bool
        Progress messages on stderr.

    Returns
    -------
    Analysis

    Raises
    ------
    InputError
        Bad input (see :func:`detect_stack`), ``n_boot < 1``, fewer than 2 grains found.
    """
    from .io import atomic_dir
    from .packing import write_packing
    from .report import compute_stats, plot_slices, write_stats_files

    if n_boot < 1:
        raise InputError(f"--bootstrap must be >= 1, got {n_boot}")
    if isinstance(volume, (str, Path)):
        volume = read_volume(volume, crop, lazy=bool(chunk_slices))
        crop = None
    det, pk = detect_stack(volume, diameter, crop=crop, blur=blur, fit_radius=fit_radius,
                           threshold=threshold, backend=backend, chunk_slices=chunk_slices,
                           scheduler=scheduler, label=label, psf=psf, container=container,
                           voxel_size=voxel_size, units=units, progress=progress,
                           tile=tile, memory_gib=memory_gib, beam_hardening=beam_hardening,
                           fbp_filter=fbp_filter, rings=rings)
    if int(pk.n) < 2:
        raise InputError(f"only {pk.n} grain(s) found inside the volume: no statistics")
    from .detect.radii import laguerre_decision

    radii = laguerre_decision(det.info.get("radii"), laguerre)
    stats = compute_stats(pk, diameter=pk.diameter or det.diameter, laguerre=radii["used"],
                          margin=margin, n_boot=n_boot, seed=seed, progress=progress)
    cells, summary = stats.cells, stats.summary
    summary["radii"] = radii  # the same dict as stats.summary: written with it
    if out is not None:
        data = volume.data if isinstance(volume, Stack) else volume
        with atomic_dir(out) as tmp:
            tmp = Path(tmp)
            write_packing(pk, tmp / "centres.csv")
            plot_slices(data, det, tmp / "slices.png")
            write_stats_files(pk, stats, tmp)
    return Analysis(detection=det, packing=pk, cells=cells, summary=summary)
