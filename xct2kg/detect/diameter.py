"""Bead diameter: first estimates from the image autocorrelation and from the distance
transform, and the contact peak of g(r) as a cross-check of the fitted one. Lengths are
voxels.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

__all__ = ["estimate_diameter", "contact_peak", "autocorrelation_diameter", "ACF_PEAK_OVER_D"]


def estimate_diameter(norm, outside=None) -> float:
    """Rough bead diameter (voxels) from the distance transform of the grain phase.

    The median of the distance-transform maxima of ``norm > 0.5`` (one per grain, at least
    a radius apart) plus half a voxel, times two. Good to a few per cent; :func:`detect`
    then fits the radius. Voxels ``outside`` the field of view (bool mask) count as void.
    """
    from scipy.ndimage import distance_transform_edt, maximum_filter

    mask = norm > 0.5
    if outside is not None:
        mask &= ~outside
    if mask.mean() < 1e-3:
        raise InputError("no grains found: almost no voxel is above the mid grey level")
    edt = distance_transform_edt(mask).astype(np.float32)
    mx = maximum_filter(edt, size=5)
    peaks = edt[(edt == mx) & (edt >= 1.5)]
    if peaks.size == 0:
        raise InputError("no grains found by the distance transform")
    # the grain maxima are the largest values; small saddle maxima sit in necks
    top = np.sort(peaks)[::-1]
    r0 = float(np.median(top[: max(1, top.size // 4)]))
    # iterate once with a separation matched to the first guess
    mx = maximum_filter(edt, size=max(3, 2 * int(0.6 * r0) + 1))
    peaks = edt[(edt == mx) & (edt >= 0.6 * r0)]
    r = float(np.median(peaks)) + 0.5
    return 2.0 * r


def contact_peak(centres, diameter, *, window=0.2) -> float:
    """Position of the contact peak of the pair-distance distribution g(r), voxels.

    Pair distances within ``(1 +- window) * diameter`` are histogrammed in bins of
    ``diameter / 500``, smoothed over 3 bins, and the mode is refined by a parabola. For
    packings of touching beads this is the bead diameter (a cross-check of the fit).
    """
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial import cKDTree

    c = np.asarray(centres, dtype=np.float64)
    if len(c) < 2:
        return float("nan")
    d = float(diameter)
    pairs = cKDTree(c).query_pairs((1 + window) * d, output_type="ndarray")
    if not len(pairs):
        return float("nan")
    r = np.linalg.norm(c[pairs[:, 0]] - c[pairs[:, 1]], axis=1)
    r = r[r > (1 - window) * d]
    if r.size < 3:
        return float("nan")
    w = d / 500.0
    edges = np.arange((1 - window) * d, (1 + window) * d + w, w)
    h, _ = np.histogram(r, bins=edges)
    sm = gaussian_filter1d(h.astype(np.float64), 3.0)
    i = int(np.argmax(sm))
    off = 0.0
    if 0 < i < len(sm) - 1:
        den = sm[i - 1] - 2 * sm[i] + sm[i + 1]
        if den < 0:
            off = float(np.clip(0.5 * (sm[i - 1] - sm[i + 1]) / den, -0.5, 0.5))
    return float(edges[i] + (0.5 + off) * w)


#: First maximum of the radial autocorrelation over the bead diameter, measured on renders
#: of dense packings: 1.07-1.13 (LS packing, d = 4-20 voxels), 1.17 (a CT scan of a DEM
#: pour); the middle is taken, and the fit refines the diameter from there.
ACF_PEAK_OVER_D = 1.11


def _acf_profile(vol, outside, step, sl):
    """Radially averaged autocorrelation (0.5-voxel bins, sampled-grid units) of the
    mean-free volume inside the field of view, normalised to 1 at lag 0."""
    import scipy.fft as sfft

    v = np.asarray(vol[sl][::step, ::step, ::step], dtype=np.float32)
    w = np.ones(v.shape, np.float32) if outside is None else \
        (~outside[sl][::step, ::step, ::step]).astype(np.float32)
    if w.sum() < 64:
        return None, None
    v = (v - float((v * w).sum() / w.sum())) * w
    # zero padding to >= 2n makes the correlation linear; fast FFT lengths (2n of a scan
    # is often a multiple of a large prime, e.g. 2 x 228 = 24 x 19: several times slower)
    from .. import fft

    shape = list(fft.fast_shape([2 * n for n in v.shape]))
    ax = (0, 1, 2)
    nt = fft.default_threads()
    c = sfft.irfftn(np.abs(sfft.rfftn(v, shape, axes=ax, workers=nt)) ** 2, shape, axes=ax,
                    workers=nt)
    cw = sfft.irfftn(np.abs(sfft.rfftn(w, shape, axes=ax, workers=nt)) ** 2, shape, axes=ax,
                     workers=nt)
    lag = [np.minimum(np.arange(s), s - np.arange(s)).astype(np.float32) for s in shape]
    r = np.sqrt(lag[0][:, None, None] ** 2 + lag[1][None, :, None] ** 2
                + lag[2][None, None, :] ** 2)
    sel = (r < 0.9 * min(v.shape)) & (cw > 0.15 * cw.max())
    b = np.rint(r[sel] * 2).astype(np.int64)
    prof = np.bincount(b, c[sel]) / np.maximum(np.bincount(b, cw[sel]), 1e-12)
    if prof.size < 6 or not prof[0] > 0:
        return None, None
    return np.arange(prof.size) / 2.0, prof / prof[0]


def _first_peak(r, p):
    """Lag of the first local maximum after the first local minimum (parabolic), or NaN."""
    from scipy.ndimage import gaussian_filter1d

    ps = gaussian_filter1d(p[1:], 1.0)
    rr = r[1:]
    i = 1
    while i < ps.size - 1 and not (ps[i] < ps[i - 1] and ps[i] <= ps[i + 1]):
        i += 1
    while i < ps.size - 1 and not (ps[i] > ps[i - 1] and ps[i] >= ps[i + 1]):
        i += 1
    if i >= ps.size - 1:
        return float("nan")
    den = ps[i - 1] - 2 * ps[i] + ps[i + 1]
    off = 0.5 * (ps[i - 1] - ps[i + 1]) / den if den < 0 else 0.0
    return float(rr[i] + np.clip(off, -0.5, 0.5) * (rr[1] - rr[0]))


def autocorrelation_diameter(norm, outside=None, *, side: int = 128) -> float:
    """Bead diameter (voxels) from the first neighbour peak of the image autocorrelation.

    The radially averaged autocorrelation of the mean-free image falls from lag 0 over
    about a diameter and peaks again at the nearest-neighbour distance, ``ACF_PEAK_OVER_D``
    diameters in a dense packing. Noise only adds to lag 0 and slowly varying levels only
    to long lags, so the estimate holds on noisy, cupped scans. The whole volume is sampled
    with a stride that leaves about ``side`` voxels along its shortest axis; where that
    gives a diameter under 16 voxels, a central ``side``^3 crop is used at full resolution.
    Returns NaN when no peak is found (no packing of similar beads).
    """
    step = max(1, int(math.ceil(min(norm.shape) / side)))
    full = (slice(None),) * 3
    r, p = _acf_profile(norm, outside, step, full)
    d = float("nan") if r is None else step * _first_peak(r, p) / ACF_PEAK_OVER_D
    if step > 1 and not d >= 16.0:
        sl = tuple(slice(max(0, (n - side) // 2), max(0, (n - side) // 2) + min(n, side))
                   for n in norm.shape)
        r, p = _acf_profile(norm, outside, 1, sl)
        d = float("nan") if r is None else _first_peak(r, p) / ACF_PEAK_OVER_D
    return d
