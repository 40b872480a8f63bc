"""Anisotropic voxels: resample to cubic voxels for detection, and results in physical units.

The detector's model is a ball in cubic voxels. A stack with voxel edges ``(dz, dy, dx)``
that differ (confocal stacks: a z step 2-4x the pixel size) shows ellipsoids; it is
resampled by linear interpolation onto cubic voxels of the smallest edge ``h`` (sample
``j`` of an axis lies at ``j h``, voxel ``i`` of the stack at ``i d``, both from the centre
of the first voxel), detected there (the interpolation's extra blur along the coarse axes
is what the anisotropic point spread, ``psf="auto"``, is for), and the packing is written
in physical units. Arrays ``(z, y, x)``.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

__all__ = ["parse_voxel_size", "resample_isotropic", "to_physical"]


def parse_voxel_size(text) -> tuple[float, float, float] | None:
    """``"dz,dy,dx"`` (or one number for cubic voxels) -> three positive floats; None
    passes through. Bad text -> :class:`InputError`."""
    if text is None:
        return None
    if isinstance(text, str):
        parts = [p for p in text.replace(" ", "").split(",") if p]
    else:
        parts = list(np.ravel(text))
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise InputError(f"--voxel-size needs numbers dz,dy,dx, got {text!r}") from None
    if len(vals) == 1:
        vals = vals * 3
    if len(vals) != 3 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise InputError(f"--voxel-size needs three positive numbers dz,dy,dx, got {text!r}")
    return tuple(vals)


def resample_isotropic(volume, voxel_size, *, max_voxels: int = 2_000_000_000):
    """Linear resampling onto cubic voxels of edge ``h = min(voxel_size)``.

    Parameters
    ----------
    volume : (nz, ny, nx) array
    voxel_size : (dz, dy, dx)
    max_voxels : int
        Refuse (``InputError``) a resampled volume larger than this.

    Returns
    -------
    out : (mz, my, mx) float32
        ``m = floor((n - 1) d / h) + 1`` samples per axis; a cubic stack is returned as is
        (cast to float32).
    h : float
    """
    vs = np.asarray(voxel_size, np.float64)
    h = float(vs.min())
    vol = np.asarray(volume)
    f = vs / h
    if np.allclose(f, 1.0):
        return vol.astype(np.float32, copy=False), h
    shape = tuple(int(math.floor((n - 1) * fi + 1e-9)) + 1 for n, fi in zip(vol.shape, f))
    if math.prod(shape) > max_voxels:
        raise InputError(f"resampling to cubic voxels gives {'x'.join(map(str, shape))} "
                         f"voxels: too many; crop the stack")
    out = vol.astype(np.float32, copy=False)
    # separable: one axis at a time (linear interpolation per axis = trilinear)
    for ax in range(3):
        if abs(f[ax] - 1.0) < 1e-12:
            continue
        pos = np.arange(shape[ax]) / f[ax]          # in stack voxels of this axis
        i0 = np.clip(np.floor(pos).astype(np.int64), 0, vol.shape[ax] - 1)
        i1 = np.minimum(i0 + 1, vol.shape[ax] - 1)
        w = (pos - i0).astype(np.float32)
        shp = [1, 1, 1]
        shp[ax] = -1
        w = w.reshape(shp)
        out = np.take(out, i0, axis=ax) * (1 - w) + np.take(out, i1, axis=ax) * w
    return np.ascontiguousarray(out, dtype=np.float32), h


def to_physical(packing, h, stack_shape, voxel_size, units):
    """A detected packing in cubic voxels of edge ``h`` -> physical units.

    Positions, radii, diameter and the domain scale by ``h``; a box domain becomes the
    stack's physical extent ``[-d/2, (n - 1/2) d]`` per axis; ``voxel_size`` is recorded.
    """
    from ..packing import Box, Cylinder

    dom = packing.domain
    vs = np.asarray(voxel_size, np.float64)
    if isinstance(dom, Cylinder):
        dom = Cylinder(np.asarray(dom.center) * h, dom.radius * h, dom.z_min * h,
                       dom.z_max * h)
    else:
        nz, ny, nx = stack_shape
        lower = -0.5 * vs[::-1]
        upper = (np.array([nx, ny, nz], float) - 0.5) * vs[::-1]
        pos = np.asarray(packing.positions) * h
        lower = np.minimum(lower, pos.min(axis=0)) if len(pos) else lower
        upper = np.maximum(upper, pos.max(axis=0)) if len(pos) else upper
        dom = Box(lower, upper)
    meta = dict(packing.metadata or {})
    meta["resampled_voxel_edge"] = h
    extras = dict(packing.extras)
    if "centre_error" in extras:
        extras["centre_error"] = np.asarray(extras["centre_error"]) * h
    return packing.replace(extras=extras, positions=np.asarray(packing.positions) * h,
                           radii=np.asarray(packing.radii) * h,
                           diameter=None if packing.diameter is None else packing.diameter * h,
                           domain=dom, units=units, voxel_size=tuple(float(v) for v in vs),
                           metadata=meta)
