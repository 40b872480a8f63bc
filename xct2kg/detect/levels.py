"""Input validation, grey levels, and the mask of what the sphere model cannot explain.

:func:`validate_volume` refuses volumes and diameters detection cannot use;
:func:`normalise` maps the volume to void 0, grain 1 from the two main peaks of its histogram
(a third, smaller phase such as a container wall is ignored); :func:`unmodelled_mask` marks
the voxels a fitted model leaves unexplained (a wall, a floor, debris). Arrays ``(z, y, x)``,
lengths in voxels.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from .model import render_model

__all__ = ["validate_volume", "normalise", "unmodelled_mask"]


def validate_volume(volume, diameter=None) -> None:
    """Raise :class:`InputError` for volumes and diameters detection cannot use.

    Checks: 3-D, at least 8 voxels along every axis, a real numeric dtype, every voxel
    finite, not constant; ``3 <= diameter <= min(shape) / 3`` voxels. The value checks read
    the whole volume once, ``_SCAN_BYTES`` at a time (a memmap is not loaded whole);
    integer volumes skip the finiteness scan, and a strided sample with contrast ends the
    constancy check early. Near-constant volumes (contrast in fewer than 0.2 % of the
    voxels) are refused by :func:`normalise`.
    """
    vol = volume
    if vol.ndim != 3:
        raise InputError(f"need a 3-D volume, got {vol.ndim}-D with shape {vol.shape}")
    if min(vol.shape) < 8:
        raise InputError(f"volume {vol.shape} is too small (need at least 8 voxels per axis)")
    if vol.dtype.kind not in "iufb":
        raise InputError(f"volume dtype {vol.dtype} is not numeric")
    if diameter is not None and diameter != "auto":
        try:
            d = float(diameter)
        except (TypeError, ValueError):
            raise InputError(f"diameter {diameter!r} is not a number of voxels") from None
        if not np.isfinite(d) or d < 3.0:
            raise InputError(f"diameter {diameter} voxels is below 3: too few voxels per bead")
        if d > min(vol.shape) / 3.0:
            raise InputError(f"diameter {d:g} voxels exceeds a third of the smallest volume "
                             f"dimension {min(vol.shape)}")
    _check_values(vol)


_SCAN_BYTES = 64 << 20


def _check_values(vol) -> None:
    """Every voxel finite (float dtypes) and the volume not constant, slab by slab."""
    nz = vol.shape[0]
    plane = max(1, int(np.prod(vol.shape[1:])) * vol.dtype.itemsize)
    step = max(1, _SCAN_BYTES // plane)
    floating = vol.dtype.kind == "f"
    probe = np.asarray(vol[::max(1, nz // 8), ::4, ::4])
    contrast = probe.size > 0 and probe.min() != probe.max() and (
        not floating or bool(np.isfinite(probe).all()))
    if contrast and not floating:
        return
    lo = hi = None
    for z0 in range(0, nz, step):
        blk = np.asarray(vol[z0:z0 + step])
        if floating and not np.isfinite(blk).all():
            bad = np.argwhere(~np.isfinite(blk))[0]
            raise InputError(f"the volume contains NaN or infinite values (first at z, y, x = "
                             f"{z0 + bad[0]}, {bad[1]}, {bad[2]})")
        if not contrast:
            bmin, bmax = blk.min(), blk.max()
            lo = bmin if lo is None else min(lo, bmin)
            hi = bmax if hi is None else max(hi, bmax)
    if not contrast and lo == hi:
        raise InputError(f"the volume is constant (every voxel is {lo}): no contrast between "
                         f"grains and void")


def normalise(volume, *, levels=None, sample: int = 2_000_000):
    """Map the volume to void 0, grain 1 from the two main peaks of its histogram.

    Parameters
    ----------
    volume : (nz, ny, nx) array, any integer or float dtype
    levels : (void, grain), optional
        Known grey levels; skip the histogram.
    sample : int
        Number of voxels (strided) used for the histogram.

    Returns
    -------
    norm : (nz, ny, nx) float32
        ``(volume - void) / (grain - void)``.
    void, grain : float
        The grey levels found, in the volume's units.

    Raises
    ------
    InputError
        Constant or non-finite image (every voxel is checked, with or without ``levels``),
        non-finite levels, or no two-phase histogram.
    """
    from scipy.ndimage import gaussian_filter1d

    vol = np.asarray(volume)
    if levels is None:
        step = max(1, int((vol.size / sample) ** (1 / 3)))
        sub = np.asarray(vol[::step, ::step, ::step], dtype=np.float64).ravel()
        if not np.all(np.isfinite(sub)):
            raise InputError("the volume contains NaN or infinite values")
        lo, hi = np.percentile(sub, [0.1, 99.9])
        if not hi > lo:
            raise InputError("the volume is constant (no contrast between grains and void)")
        from skimage.filters import threshold_otsu

        nb = 256
        hist, edges = np.histogram(sub, bins=nb, range=(lo, hi))
        if np.count_nonzero(hist) < 2:  # e.g. a handful of voxels: nothing for Otsu to split
            raise InputError("no two-phase histogram: cannot tell grains from void")
        centres_h = 0.5 * (edges[1:] + edges[:-1])
        sm = gaussian_filter1d(hist.astype(np.float64), 1.5)
        # Otsu splits void from grain; each level is the mode of its side (a third, smaller
        # phase such as a container wall does not move the modes)
        t = threshold_otsu(hist=(hist, centres_h))
        below = centres_h < t
        if below.sum() < 2 or (~below).sum() < 2:
            raise InputError("no two-phase histogram: cannot tell grains from void")
        out = []
        for n_side, side in enumerate((below, ~below)):
            idx = np.flatnonzero(side)
            i = int(idx[np.argmax(sm[idx])])
            if n_side == 0 and i == idx[-1]:
                # no void peak (small, blurred pores): the 1st percentile, refined later by
                # the fit of the grey levels
                out.append(float(np.percentile(sub, 1.0)))
                continue
            off = 0.0
            if 0 < i < nb - 1:  # parabolic refinement of the mode
                y0, y1, y2 = sm[i - 1], sm[i], sm[i + 1]
                den = y0 - 2 * y1 + y2
                if den < 0:
                    off = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
            out.append(centres_h[i] + off * (edges[1] - edges[0]))
        void, grain = (float(v) for v in out)
        if not grain > void:
            raise InputError("no two-phase histogram: cannot tell grains from void")
    else:
        void, grain = (float(v) for v in levels)
        if not (np.isfinite(void) and np.isfinite(grain)):
            raise InputError(f"grey levels must be finite, got void {void}, grain {grain}")
        if grain == void:
            raise InputError("grain and void levels are equal")
    norm = np.empty(vol.shape, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # non-finite results raise below
        np.subtract(vol, void, out=norm, casting="unsafe")
        norm *= np.float32(1.0 / (grain - void))
    if vol.dtype.kind not in "iub" and not np.isfinite(norm).all():
        # the whole volume, also when the levels are given (the chunked path) or the
        # sample missed the bad voxels; float64 values beyond float32's range land here too
        raise InputError("the volume contains NaN or infinite values (or values beyond "
                         "float32's range)")
    return norm, void, grain


def unmodelled_mask(norm, fit, *, level: float = 0.12, smooth: float = 1.5, grow: int = 2,
                    min_fraction: float = 0.02):
    """Voxels the sphere model cannot explain (a container wall or floor, debris).

    The residual of the fit, in units of the contrast, smoothed by a Gaussian of ``smooth``
    voxels (noise drops ~20x), above ``level`` in magnitude, dilated by ``grow`` voxels.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume (:func:`normalise`).
    fit : :class:`~xct2kg.detect.fit.Fit`
        The fit whose model is subtracted.

    Returns
    -------
    unmodelled : (nz, ny, nx) bool
        True for a voxel the model leaves unexplained; all False when under
        ``min_fraction`` of the voxels are bad. Below 2 % the bad voxels are the caps of
        grains cut by the faces too thin to detect: masking them lowers the RMS centre error
        near the faces (e.g. 0.0013 -> 0.0009 d at d = 20) but, being chosen from the
        residual, biases the radii by +0.1 to +0.4 %, so it is not done by default.
    """
    from scipy.ndimage import binary_dilation, gaussian_filter

    nz = norm.shape[0]
    cen = fit.centres[fit.alive]
    rad = fit.radii[fit.alive]
    halo = int(math.ceil(4 * smooth)) + 1
    step = max(16, int(4e6 // max(1, norm.shape[1] * norm.shape[2])))  # ~16 MB slabs
    bad = np.zeros(norm.shape, bool)
    inv = np.float32(1.0 / (fit.grain - fit.void))
    for z0 in range(0, nz, step):          # slab by slab: no full-volume temporaries
        z1 = min(nz, z0 + step)
        a0, a1 = max(0, z0 - halo), min(nz, z1 + halo)
        near = (cen[:, 0] > a0 - rad - 6 * fit.s) & (cen[:, 0] < a1 + rad + 6 * fit.s)
        shifted = cen[near] - np.array([a0, 0.0, 0.0])
        r = render_model((a1 - a0,) + norm.shape[1:], shifted, rad[near], fit.s,
                         levels=(fit.void, fit.grain))
        np.subtract(norm[a0:a1], r, out=r)
        r *= inv
        gaussian_filter(r, smooth, output=r, mode="nearest")
        bad[z0:z1] = np.abs(r[z0 - a0:z1 - a0]) > level
        del r
    if bad.mean() < min_fraction:
        bad[...] = False
        return bad
    return binary_dilation(bad, iterations=grow)

