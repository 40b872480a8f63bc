"""Lazy reading of TIFF image stacks (``STACK.tif``) with their voxel size and metadata.

A stack written by ``xct2kg render`` has ``STACK.json`` beside it (format
``xct2kg.stack/1``: shape, dtype, voxel size, grey levels, affine map, imaging parameters,
seed) and ``STACK.truth.csv`` + ``.json``. Other TIFF stacks (ImageJ hyperstacks, plain
multi-page TIFF) are read too; the voxel size then comes from the ImageJ ``spacing`` and the
resolution tags.

Arrays are ``(z, y, x)``; voxel ``i`` covers ``[i - 0.5, i + 0.5)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .errors import InputError
from .io import read_json

__all__ = ["Stack", "read_stack", "stack_sidecar_path", "truth_path"]


class Stack(NamedTuple):
    """A lazily read image stack.

    Attributes
    ----------
    data : (nz, ny, nx) array
        A read-only ``numpy.memmap`` for uncompressed contiguous stacks (no data read until
        indexed), else the array read into memory.
    voxel_size : (dz, dy, dx) tuple of float or None
        In ``metadata["units"]`` (physical units of the source packing for rendered stacks).
    metadata : dict
        The ``STACK.json`` sidecar when present, else what the TIFF tags say (``units``,
        ``source``).
    """

    data: Any
    voxel_size: tuple[float, float, float] | None
    metadata: dict


def _stem(path: str | Path) -> str:
    """``STACK.tif`` / ``STACK.tiff`` -> ``STACK``; any other name is its own stem."""
    path = Path(path)
    return str(path.with_suffix("") if path.suffix.lower() in (".tif", ".tiff") else path)


def stack_sidecar_path(path: str | Path) -> Path:
    """``STACK.tif`` -> ``STACK.json`` (the one rule for a stack's file names)."""
    return Path(_stem(path) + ".json")


def truth_path(path: str | Path) -> Path:
    """``STACK.tif`` -> ``STACK.truth.csv`` (read it with :func:`xct2kg.packing.read_packing`;
    its sidecar is ``STACK.truth.json``)."""
    return Path(_stem(path) + ".truth.csv")


def _tag_voxel_size(tif) -> tuple[tuple[float, float, float] | None, str | None]:
    page = tif.pages[0]
    ij = tif.imagej_metadata or {}
    dx = dy = None
    try:
        xr = page.tags["XResolution"].value
        yr = page.tags["YResolution"].value
        dx = xr[1] / xr[0] if xr[0] else None
        dy = yr[1] / yr[0] if yr[0] else None
    except KeyError:
        pass
    shaped = {}
    if not ij and getattr(tif, "shaped_metadata", None):
        shaped = tif.shaped_metadata[0] or {}
    dz = ij.get("spacing", shaped.get("spacing"))
    unit = ij.get("unit", shaped.get("unit"))
    if dx is None or dy is None:
        return None, unit
    if dz is None:
        dz = dx
    return (float(dz), float(dy), float(dx)), unit


def _declared_pages(tif) -> int | None:
    """Number of z slices the file's ImageJ or shaped metadata says it holds, if any."""
    try:
        if tif.is_imagej and tif.imagej_metadata and "images" in tif.imagej_metadata:
            return int(tif.imagej_metadata["images"])
        if tif.is_shaped and tif.shaped_metadata:
            shp = tif.shaped_metadata[0].get("shape")
            if shp and len(shp) >= 3:
                return int(np.prod(shp[:-2]))
    except Exception:  # metadata we cannot interpret: do not guess
        return None
    return None


def read_stack(path: str | Path, sidecar: str | Path | None = None) -> Stack:
    """Open a TIFF stack lazily.

    Parameters
    ----------
    path : path-like
        ``STACK.tif``.
    sidecar : path-like, optional
        Metadata JSON (default ``STACK.json`` beside it, used when present).

    Returns
    -------
    Stack
        ``(data, voxel_size, metadata)``; ``data`` is a read-only memmap when the file
        allows it.

    Raises
    ------
    InputError
        Missing file, not a TIFF, not a 3-D single-channel stack, sidecar shape mismatch.
    """
    import tifffile

    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    import logging

    # tifffile logs (not raises) what it cannot parse; we turn that into one clear error,
    # so its messages are held back while the header is read.
    log = logging.getLogger("tifffile")
    level = log.level
    log.setLevel(logging.CRITICAL + 1)
    try:
        try:
            tif = tifffile.TiffFile(path)
        except (tifffile.TiffFileError, ValueError, OSError) as exc:
            raise InputError(f"{path}: not a readable TIFF ({exc})") from None
        with tif:
            series = tif.series[0]
            shape = tuple(series.shape)
            tag_vs, unit = _tag_voxel_size(tif)
            declared = _declared_pages(tif)
            n_pages = len(tif.pages)
    finally:
        log.setLevel(level)
    if declared is not None and n_pages < declared:
        raise InputError(f"{path}: truncated TIFF ({n_pages} of {declared} slices readable)")
    try:
        data = tifffile.memmap(path, mode="r")
    except (ValueError, OSError):
        try:
            data = tifffile.imread(path)
        except (tifffile.TiffFileError, ValueError, OSError, IndexError) as exc:
            raise InputError(f"{path}: truncated or unreadable TIFF data "
                             f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
                             ) from None
    data = np.squeeze(data) if data.ndim > 3 else data
    if data.ndim == 2:
        data = data[None]
    if data.ndim != 3:
        raise InputError(f"{path}: expected a 3-D (z, y, x) stack, got shape {shape}")
    side = Path(sidecar) if sidecar is not None else stack_sidecar_path(path)
    if side.exists():
        meta = read_json(side)
        if tuple(meta.get("shape_zyx", data.shape)) != tuple(data.shape):
            raise InputError(f"{side}: shape {meta.get('shape_zyx')} does not match the "
                             f"stack's {list(data.shape)}")
        vs = meta.get("voxel_size")
        voxel_size = tuple(float(v) for v in vs) if vs is not None else tag_vs
    else:
        meta = {"units": unit, "source": {"kind": "tiff", "path": str(path)}}
        voxel_size = tag_vs
    return Stack(data, voxel_size, meta)
