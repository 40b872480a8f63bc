"""Bead diameter: a first estimate from the distance transform, and the contact peak of
g(r) as a cross-check of the fitted one. Lengths are voxels.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["estimate_diameter", "contact_peak"]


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
