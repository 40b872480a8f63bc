"""Out-of-core detection: z slabs with halos, scheduled by dask.

A volume too large for memory (a 2048^3 uint16 stack is 16 GiB; the detector needs about
2.6x the float32 volume) is cut into z slabs. Each task reads its slab plus a halo of
``halo`` slices on both sides straight from the (memory-mapped) stack, runs
:func:`xct2kg.detect.detect` on it with the grey levels measured once for the whole volume,
and keeps the grains whose centres fall in its core slices. The halo holds every neighbour of
a core grain and its blur footprint, so each core grain is fitted in the same context as in
the whole volume; what differs is the slab's own fit of the common radius, blur and grey
levels, and where the fit stops (5e-3 voxel step tolerance): measured, centres differ from
the whole-volume fit by 0.006 voxel RMS (0.017 max) where their 3-D error against the
truth is 0.08 voxel RMS (d = 12, blur 1, SNR 10), and the diameter by 2e-4
(``tests/test_chunked.py``).

Scheduling goes through dask: the local threaded scheduler by default (numba kernels release
no GIL here, so ``"processes"`` or a ``dask.distributed.Client`` is what scales across
cores and machines); a file path is sent to the workers, never the array itself.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from .levels import normalise, validate_volume
from .pipeline import FLAG_CUT, FLAG_OUTSIDE, Detection, detect, face_flags

__all__ = ["detect_chunked", "plan_slabs"]


def plan_slabs(nz: int, chunk_slices: int, halo: int,
               min_read: int = 1) -> list[tuple[int, int, int, int]]:
    """Core and read ranges of the z slabs.

    ``min_read`` is the fewest slices a task may read (detection needs at least three
    diameters); short end slabs read further into their neighbour.

    Returns
    -------
    list of (core0, core1, read0, read1)
        Core slices ``[core0, core1)`` own the grains centred in ``[core0 - 0.5, core1 - 0.5)``
        (first and last slabs also own those centred outside the volume); the task reads
        ``[read0, read1)``.
    """
    if chunk_slices < 1:
        raise InputError(f"chunk_slices must be >= 1, got {chunk_slices}")
    out = []
    for c0 in range(0, nz, chunk_slices):
        c1 = min(nz, c0 + chunk_slices)
        r0, r1 = max(0, c0 - halo), min(nz, c1 + halo)
        if r1 - r0 < min_read:
            r0 = max(0, min(r0, r1 - min_read))
            r1 = min(nz, max(r1, r0 + min_read))
        out.append((c0, c1, r0, r1))
    return out


def _open(source):
    if isinstance(source, (str, Path)):
        from ..stack import read_stack

        return read_stack(source).data
    return source


def _detect_slab(source, core0, core1, read0, read1, nz, diameter, kwargs):
    vol = _open(source)
    block = np.asarray(vol[read0:read1])
    det = detect(block, diameter, **kwargs)
    z = det.centres[:, 0] + read0
    lo = -np.inf if core0 == 0 else core0 - 0.5
    hi = np.inf if core1 == nz else core1 - 0.5
    own = (z >= lo) & (z < hi)
    cen = det.centres[own].copy()
    cen[:, 0] += read0
    return {"centres": cen, "radii": det.radii[own], "score": det.score[own],
            "residual": det.residual[own], "flag": det.flag[own],
            "centre_std": det.centre_std[own], "diameter": det.diameter,
            "diameter_std": det.diameter_std, "blur": det.blur, "void": det.void_level,
            "grain": det.grain_level, "noise": det.noise,
            "info": {"slab": [core0, core1], "read": [read0, read1], "n": int(own.sum()),
                     "seconds": det.info.get("seconds")}}


def detect_chunked(source, diameter, *, chunk_slices: int | None = None, halo: int | None = None,
                   scheduler="threads", blur: float = 1.0, fit_radius: bool = False,
                   levels=None, progress: bool = False, **detect_kwargs) -> Detection:
    """Detect grains slab by slab (dask), for volumes larger than memory.

    Parameters
    ----------
    source : path-like or (nz, ny, nx) array
        A TIFF stack path (each task memory-maps it; required for process or distributed
        schedulers) or an array (a numpy memmap is fine).
    diameter : float or "auto"
        Bead diameter in voxels; ``"auto"`` is estimated once on the middle slab.
    chunk_slices : int, optional
        Core slices per slab; default about four diameters.
    halo : int, optional
        Extra slices read on each side; default ``ceil(d + 4 blur + 3)``.
    scheduler : str or dask.distributed.Client
        ``"threads"``, ``"processes"``, ``"synchronous"``, or a Client.
    blur, fit_radius, levels, **detect_kwargs
        Passed to :func:`xct2kg.detect.detect`. ``levels`` default: measured once on a
        strided sample of the whole volume, so every slab uses the same grey scale.
    progress : bool
        dask progress bar (local schedulers).

    Returns
    -------
    Detection
        As :func:`~xct2kg.detect.detect` for the whole volume: centres z, y, x in voxels of
        the full stack; ``diameter``, ``blur``, levels and noise are grain-weighted means over
        the slabs, ``info["slabs"]`` has the per-slab figures.
    """
    import time

    import dask

    t_start = time.perf_counter()
    vol = _open(source)
    nz, ny, nx = vol.shape
    if levels is None:
        step = max(1, nz // 64)
        _, void, grain = normalise(np.asarray(vol[::step]))
        levels = (void, grain)
    if diameter == "auto":
        mid = nz // 2
        probe = np.asarray(vol[max(0, mid - 64):min(nz, mid + 64)])
        diameter = detect(probe, "auto", blur=blur, levels=levels).diameter
    d = float(diameter)
    validate_volume(vol, d)
    if halo is None:
        halo = int(math.ceil(d + 4.0 * blur + 3.0))
    if chunk_slices is None:
        chunk_slices = max(int(round(4 * d)), 1)
    slabs = plan_slabs(nz, chunk_slices, halo, min_read=int(math.ceil(3 * d)) + 1)
    kwargs = dict(detect_kwargs, blur=blur, fit_radius=fit_radius, levels=levels)
    tasks = [dask.delayed(_detect_slab)(source, *s, nz, d, kwargs) for s in slabs]
    client = None if isinstance(scheduler, str) else scheduler
    if client is not None:
        parts = client.gather(client.compute(tasks))
    elif progress:
        from dask.diagnostics import ProgressBar

        with ProgressBar():
            parts = dask.compute(*tasks, scheduler=scheduler)
    else:
        parts = dask.compute(*tasks, scheduler=scheduler)
    parts = [p for p in parts if len(p["radii"])]
    if not parts:
        raise InputError("no grains found in any slab; check the diameter")
    cat = {k: np.concatenate([p[k] for p in parts]) for k in
           ("centres", "radii", "score", "residual", "flag", "centre_std")}
    w = np.array([p["info"]["n"] for p in parts], float)
    mean = {k: float(np.average([p[k] for p in parts], weights=w))
            for k in ("diameter", "blur", "void", "grain", "noise")}
    # face flags refer to the whole volume, not to the slabs
    c, r = cat["centres"], cat["radii"]
    flag = (cat["flag"] & ~(FLAG_CUT | FLAG_OUTSIDE)) | face_flags(c, r, (nz, ny, nx))
    dstd = float(np.sqrt(np.sum((w * np.array([p["diameter_std"] for p in parts])) ** 2))
                 / w.sum())
    return Detection(centres=c, radii=r, score=cat["score"], residual=cat["residual"],
                     flag=flag, centre_std=cat["centre_std"], diameter=mean["diameter"],
                     diameter_std=dstd, blur=mean["blur"], void_level=mean["void"],
                     grain_level=mean["grain"], noise=mean["noise"], shape=(nz, ny, nx),
                     info={"chunked": True, "chunk_slices": chunk_slices, "halo": halo,
                           "seconds": time.perf_counter() - t_start,
                           "slabs": [p["info"] for p in parts],
                           "n_inside": int(np.sum((flag & FLAG_OUTSIDE) == 0))})
