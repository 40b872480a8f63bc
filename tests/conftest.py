"""Shared fixtures and paths for the test suite."""

from pathlib import Path

import numpy as np

import xct2kg

DATA = Path(xct2kg.__file__).parent / "data"
REFERENCE_XYZD = DATA / "baranau_ls_N10000.xyzd"


def periodic_volumes_by_qhull(pos, L, pad=3.0):
    """Independent periodic Voronoi volumes: scipy/qhull on the points plus their images."""
    from scipy.spatial import ConvexHull, Voronoi

    n = len(pos)
    shifts = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1)
                       for k in (-1, 0, 1)]) * L
    allp = (pos[None] + shifts[:, None]).reshape(-1, 3)
    keep = np.flatnonzero(np.all((allp > -pad) & (allp < L + pad), axis=1))
    vor = Voronoi(allp[keep])
    where = {g: i for i, g in enumerate(keep)}
    centre = int(np.flatnonzero((shifts == 0).all(axis=1))[0]) * n
    out = np.empty(n)
    for i in range(n):
        region = vor.regions[vor.point_region[where[centre + i]]]
        out[i] = ConvexHull(vor.vertices[region]).volume
    return out
