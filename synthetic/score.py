"""Score detected grain centres against the synthetic truth of a rendered volume.

One matching rule serves the demo, the detection tests, the accuracy pipelines and the
detection benchmark: a true centre is *found* when a detection lies within ``match * d``
(default a quarter diameter); a detection is a *false positive* when no true centre lies
within ``match * d`` (the complement of the same rule). Errors are reported as the **3-D**
RMS of ``|c - c_true|`` in units of d (keys ``rms3d_*``); the per-coordinate RMS is that
over ``sqrt(3)``.
"""

from __future__ import annotations

import numpy as np

from xct2kg.detect import face_distance

__all__ = ["score_detection", "MATCH"]

#: Matching radius in diameters: a detection within a quarter diameter is the same grain.
MATCH = 0.25


def score_detection(centres, truth, shape, diameter, *, box=None, match: float = MATCH) -> dict:
    """Match detections to true centres and measure the errors by distance to the faces.

    Parameters
    ----------
    centres : (M, 3) array
        Detected centres, voxels, columns z, y, x (inside the volume; or, with ``box``, any
        coordinates of a periodic box, e.g. x, y, z in packing units).
    truth : (N, 3) array
        True centres of every rendered sphere (periodic images included), same columns.
    shape : (nz, ny, nx) or None
        Volume shape; voxel ``i`` covers ``[i - 0.5, i + 0.5)``. Ignored with ``box``.
    diameter : float
        Bead diameter, in the units of the centres.
    box : (3,) array, optional
        Periodic box lengths in the column order of the centres: distances are minimum-image
        and there are no faces (every true centre is needed and in the ``inner`` band).
    match : float
        Matching radius in diameters.

    Returns
    -------
    dict
        ``n_needed`` (true centres at least d/2 inside), ``n_found`` (of those, a detection
        within ``match * d``), ``false_pos`` (detections with no true centre within
        ``match * d``), ``n_detected``; for the bands ``inner`` (>= d from the faces),
        ``band`` (0.5 d - d) and ``all`` (every needed, found centre): ``rms3d_<band>``
        (3-D RMS error of the matched centres in units of d, ``nan`` for an empty band) and
        ``n_<band>``; ``rms_kind`` says so in words.
    """
    from scipy.spatial import cKDTree

    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    d = float(diameter)
    r = match * d
    if box is not None:
        L = np.asarray(box, dtype=np.float64)
        c, t = np.mod(c, L), np.mod(t, L)
        c = np.where(c >= L, c - L, c)  # np.mod can round up to L
        t = np.where(t >= L, t - L, t)
        dist_t = np.full(len(t), np.inf)
        tree_c = cKDTree(c, boxsize=L) if len(c) else None
        tree_t = cKDTree(t, boxsize=L)
    else:
        L = None
        dist_t = face_distance(t, shape)
        tree_c = cKDTree(c) if len(c) else None
        tree_t = cKDTree(t)
    need = dist_t >= 0.5 * d
    if tree_c is not None:
        dd, ii = tree_c.query(t)
        err = c[ii] - t
        if L is not None:
            err -= L * np.round(err / L)
        fp = int((tree_t.query(c)[0] >= r).sum())
    else:
        dd, err, fp = np.full(len(t), np.inf), np.zeros_like(t), 0
    found = dd < r
    out = {"n_needed": int(need.sum()), "n_found": int((found & need).sum()),
           "false_pos": fp, "n_detected": int(len(c)),
           "rms_kind": "3-D RMS of |c - c_true| in units of d (per coordinate: / sqrt 3)"}
    for name, lo, hi in (("inner", 1.0, np.inf), ("band", 0.5, 1.0), ("all", 0.5, np.inf)):
        m = found & (dist_t >= lo * d) & ((dist_t < hi * d) | (hi == np.inf))
        out[f"rms3d_{name}"] = (float(np.sqrt((err[m] ** 2).sum(axis=1).mean()) / d)
                                if m.any() else float("nan"))
        out[f"n_{name}"] = int(m.sum())
    return out
