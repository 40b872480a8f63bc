"""The stack writer of :mod:`synthetic.render`: ``STACK.tif`` + truth table + ``STACK.json``.

:func:`write_stack_files` is the one writer of every rendered stack (the render and the
scanner mode); each file is written atomically. The public names are re-exported by
:mod:`synthetic.render`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xct2kg.io import atomic_path, write_json
from xct2kg.packing import write_packing

from ._phantom import RenderPlan, truth_packing

STACK_FORMAT = "xct2kg.stack/1"
IMAGEJ_MAX_BYTES = (4 << 30) - (64 << 20)  # larger stacks are written as BigTIFF


def stack_paths(path) -> dict:
    """The files of a stack ``STACK.tif``: tif, truth csv/json, metadata json (the names
    :mod:`xct2kg.stack` reads)."""
    from xct2kg.packing import sidecar_path
    from xct2kg.stack import stack_sidecar_path, truth_path

    path = Path(path)
    return {"tif": path, "truth_csv": truth_path(path),
            "truth_json": sidecar_path(truth_path(path)), "json": stack_sidecar_path(path)}


def write_stack_files(plan: RenderPlan, paths: dict, meta: dict, blocks,
                      display_range: tuple[float, float]) -> None:
    """Write rendered blocks as ``STACK.tif``, then the truth table and ``STACK.json``.

    The one writer of every rendered stack (:func:`write_stack` and the scanner mode,
    :func:`synthetic.scanner.write_ct_stack`); each file is written atomically.

    Parameters
    ----------
    plan : RenderPlan
        Geometry (shape, voxel size, truth).
    paths : dict
        :func:`stack_paths` of the output.
    meta : dict
        ``STACK.json`` content; must hold ``dtype`` and ``units``. ``meta["tiff"]`` is set
        here (``"imagej"`` or ``"bigtiff"``).
    blocks : iterable of ``(k, ny, nx)`` arrays
        Consecutive slabs of the volume, in z order, of ``meta["dtype"]``.
    display_range : (min, max)
        ImageJ display range (grey units).
    """
    import tifffile

    nz, ny, nx = plan.shape
    s = plan.voxel_size
    units = meta["units"]
    dtype = np.dtype(meta["dtype"])

    def pages():
        for block in blocks:
            for k in range(block.shape[0]):
                yield block[k:k + 1]

    ij_unit = {"voxel": "pixel"}.get(units, units)
    imagej = nz * ny * nx * dtype.itemsize <= IMAGEJ_MAX_BYTES
    meta["tiff"] = "imagej" if imagej else "bigtiff"
    with atomic_path(paths["tif"]) as tmp:
        if imagej:
            with tifffile.TiffWriter(tmp, imagej=True) as tw:
                tw.write(pages(), shape=(nz, ny, nx), dtype=dtype,
                         resolution=(1.0 / s, 1.0 / s),
                         metadata={"spacing": s, "unit": ij_unit, "axes": "ZYX",
                                   "min": float(display_range[0]),
                                   "max": float(display_range[1])})
        else:  # past ImageJ's 4 GiB: BigTIFF, voxel size in the tags and the description
            with tifffile.TiffWriter(tmp, bigtiff=True) as tw:
                tw.write(pages(), shape=(nz, ny, nx), dtype=dtype,
                         resolution=(1.0 / s, 1.0 / s), contiguous=True,
                         metadata={"axes": "ZYX", "spacing": s, "unit": units})
    write_packing(truth_packing(plan), paths["truth_csv"])
    write_json(paths["json"], meta)
