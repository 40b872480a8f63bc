"""One label per grain from the centres: marker watershed of the grain phase (scikit-image).

Not needed for the centres; off the default path of :func:`~xct2kg.detect.detect`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["watershed_labels"]


def watershed_labels(norm, centres, diameter, *, threshold: float = 0.5):
    """One label per grain: marker watershed (scikit-image) of the grain phase.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume.
    centres : (N, 3) array
        Grain centres z, y, x (voxels); centres outside the volume are marked at the nearest
        voxel.
    diameter : float
        Voxels (sets nothing but the marker size).
    threshold : float
        Grain phase is ``norm > threshold``.

    Returns
    -------
    labels : (nz, ny, nx) int32
        0 for void, ``i + 1`` for the grain of ``centres[i]``.
    """
    from scipy.ndimage import distance_transform_edt
    from skimage.segmentation import watershed

    mask = norm > threshold
    markers = np.zeros(norm.shape, np.int32)
    # grains centred outside the volume get a marker at the nearest voxel, so their visible
    # caps keep their own label instead of flooding into a neighbour
    idx = np.clip(np.rint(np.asarray(centres)).astype(np.int64), 0, np.array(norm.shape) - 1)
    markers[tuple(idx.T)] = np.arange(1, len(idx) + 1, dtype=np.int32)
    mask[tuple(idx.T)] = True
    edt = distance_transform_edt(mask).astype(np.float32)
    return watershed(-edt, markers, mask=mask).astype(np.int32)
