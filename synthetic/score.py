"""Score detected grain centres against the synthetic truth of a rendered volume.

One matching rule serves the demo, the detection tests and the detection benchmark.
"""

from __future__ import annotations

import numpy as np

__all__ = ["score_detection"]


def score_detection(centres_zyx, truth_zyx, shape, diameter) -> dict:
    """Match detections to true centres and measure the errors by distance to the faces.

    Parameters
    ----------
    centres_zyx : (M, 3) array
        Detected centres inside the volume, voxels, columns z, y, x.
    truth_zyx : (N, 3) array
        True centres of every rendered sphere (periodic images included), voxels.
    shape : (nz, ny, nx)
        Volume shape; voxel ``i`` covers ``[i - 0.5, i + 0.5)``.
    diameter : float
        Bead diameter in voxels.

    Returns
    -------
    dict
        ``n_needed`` (true centres at least d/2 inside), ``n_found`` (of those, a detection
        within d/4), ``false_pos`` (detections with no true centre within d/4),
        ``n_detected``, and for the bands ``inner`` (>= d from the faces) and ``band``
        (0.5 d - d): ``rms_<band>`` (3-D RMS error of the matched centres in units of d,
        ``nan`` for an empty band) and ``n_<band>``.
    """
    from scipy.spatial import cKDTree

    c = np.asarray(centres_zyx, dtype=np.float64)
    truth = np.asarray(truth_zyx, dtype=np.float64)
    shape = np.asarray(shape, dtype=np.float64)
    d = float(diameter)
    dist_t = np.minimum(truth + 0.5, shape - 0.5 - truth).min(axis=1)
    need = dist_t >= 0.5 * d
    dd, ii = cKDTree(c).query(truth)
    found = dd < 0.25 * d
    fp, _ = cKDTree(truth).query(c)
    err = c[ii] - truth
    out = {"n_needed": int(need.sum()), "n_found": int((found & need).sum()),
           "false_pos": int((fp > 0.25 * d).sum()), "n_detected": int(len(c))}
    for name, lo, hi in (("inner", 1.0, np.inf), ("band", 0.5, 1.0)):
        m = found & (dist_t >= lo * d) & (dist_t < hi * d)
        out[f"rms_{name}"] = (float(np.sqrt((err[m] ** 2).sum(axis=1).mean()) / d)
                              if m.any() else float("nan"))
        out[f"n_{name}"] = int(m.sum())
    return out
