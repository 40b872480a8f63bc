"""Close pairs of points by a cell list (numba): the duplicate-centre check and the Laguerre
"centre outside its own cell" test, without building a k-d tree.

Points are bucketed into a grid of cells at least ``r`` wide (a counting sort, O(n), into a
sorted copy so that the neighbour loops read memory in order); a pair closer than ``r`` then
lies in the same or adjacent cells. At 117,661 random points in a cylinder (CPU time, loaded
2-core machine): duplicates at r = 1e-6 d 24 ms against 65 ms for a k-d tree build plus
``query_pairs``; the Laguerre pairs (r = 0.45 d) 30 ms against ~50 ms for ``query_pairs`` on
an existing tree plus the numpy test.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["min_distance_within", "centre_outside_cell"]


@njit(cache=True, error_model="numpy")
def _extent(points):
    lo = np.zeros(3)
    hi = np.zeros(3)
    if points.shape[0]:
        for a in range(3):
            lo[a] = points[0, a]
            hi[a] = points[0, a]
        for i in range(points.shape[0]):
            for a in range(3):
                v = points[i, a]
                if v < lo[a]:
                    lo[a] = v
                elif v > hi[a]:
                    hi[a] = v
    return lo, hi - lo


def _grid(points, r, lengths=None):
    """Origin, cell sides and cell counts of a grid of cells at least ``r`` wide.

    ``lengths``: periodic box (points wrapped into it); else the points' bounding box. At
    most about ``2 n + 8`` cells.
    """
    n = points.shape[0]
    if lengths is None:
        lo, ext = _extent(points)
    else:
        lo = np.zeros(3)
        ext = np.asarray(lengths, dtype=np.float64)
    vol = float(ext[0] * ext[1] * ext[2])
    # a hair wider than r: a pair at distance r cannot straddle two cells by round-off
    side = max(float(r) * (1.0 + 1e-6), (vol / max(n, 1)) ** (1.0 / 3.0), 1e-300)
    while True:
        dims = np.maximum(1, np.floor(ext / side)).astype(np.int64)
        if int(np.prod(dims)) <= 2 * n + 8:
            break
        side *= 1.26
    c = np.where(ext > 0, ext / dims, 1.0)
    return np.ascontiguousarray(lo, np.float64), np.ascontiguousarray(c, np.float64), dims


@njit(cache=True, error_model="numpy")
def _bucket(points, lo, c, dims):
    """Counting sort of the points into the grid, z cells fastest.

    Returns ``(cell, start, order, sp)``: per sorted point its cell (3 ints), each cell's
    first sorted index, the sorting permutation and the sorted points (a copy, so that the
    neighbour loops read memory in order).
    """
    n = points.shape[0]
    key = np.empty(n, np.int64)
    nb = dims[0] * dims[1] * dims[2]
    start = np.zeros(nb + 1, np.int64)
    for i in range(n):
        b = 0
        for a in range(3):
            q = int((points[i, a] - lo[a]) / c[a])
            if q < 0:
                q = 0
            if q >= dims[a]:
                q = dims[a] - 1
            b = b * dims[a] + q
        key[i] = b
        start[b + 1] += 1
    for b in range(nb):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    sp = np.empty((n, 3))
    cell = np.empty((n, 3), np.int64)
    for q in range(n):
        i = order[q]
        sp[q, 0] = points[i, 0]
        sp[q, 1] = points[i, 1]
        sp[q, 2] = points[i, 2]
        b = key[i]
        cell[q, 2] = b % dims[2]
        cell[q, 1] = (b // dims[2]) % dims[1]
        cell[q, 0] = b // (dims[1] * dims[2])
    return cell, start, order, sp


@njit(cache=True, error_model="numpy")
def _z_runs(cz, nz, periodic):
    """The z cells cz - 1 .. cz + 1 as at most two runs ``(a0, a1, b0, b1)`` (inclusive;
    an empty second run has ``b0 > b1``)."""
    if nz < 3:
        return 0, nz - 1, 1, 0
    if not periodic or (cz > 0 and cz < nz - 1):
        return max(cz - 1, 0), min(cz + 1, nz - 1), 1, 0
    if cz == 0:
        return 0, 1, nz - 1, nz - 1
    return nz - 2, nz - 1, 0, 0


@njit(cache=True, error_model="numpy")
def _min_distance_within(points, r, lo, c, dims, lengths, periodic):
    cell, start, order, sp = _bucket(points, lo, c, dims)
    n = points.shape[0]
    best = np.inf
    r2 = r * r
    for i in range(n):
        a0, a1, b0, b1 = _z_runs(cell[i, 2], dims[2], periodic)
        for ox in range(-1, 2):
            bx = cell[i, 0] + ox
            if periodic:
                bx %= dims[0]
            elif bx < 0 or bx >= dims[0]:
                continue
            for oy in range(-1, 2):
                by = cell[i, 1] + oy
                if periodic:
                    by %= dims[1]
                elif by < 0 or by >= dims[1]:
                    continue
                col = (bx * dims[1] + by) * dims[2]
                for run in range(2):
                    if run == 0:
                        j0, j1 = start[col + a0], start[col + a1 + 1]
                    elif b0 <= b1:
                        j0, j1 = start[col + b0], start[col + b1 + 1]
                    else:
                        break
                    for j in range(max(j0, i + 1), j1):
                        dx = sp[i, 0] - sp[j, 0]
                        dy = sp[i, 1] - sp[j, 1]
                        dz = sp[i, 2] - sp[j, 2]
                        if periodic:
                            dx -= lengths[0] * np.rint(dx / lengths[0])
                            dy -= lengths[1] * np.rint(dy / lengths[1])
                            dz -= lengths[2] * np.rint(dz / lengths[2])
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 <= r2 and d2 < best:
                            best = d2
    return np.sqrt(best)


def min_distance_within(points, r, lengths=None) -> float:
    """Smallest distance between two of ``points`` that are at most ``r`` apart, else inf.

    Parameters
    ----------
    points : (n, 3) float64
        In the periodic box ``[0, L)`` per axis when ``lengths`` is given (minimum-image
        distances), else anywhere.
    r : float
        Search radius, in the points' unit.
    lengths : (3,) float, optional
        Periodic box lengths.
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    lo, c, dims = _grid(pts, r, lengths)
    per = lengths is not None
    L = np.asarray(lengths if per else (1.0, 1.0, 1.0), dtype=np.float64)
    return float(_min_distance_within(pts, float(r), lo, c, dims, L, per))


@njit(cache=True, error_model="numpy")
def _centre_outside_cell(points, radii, lo, c, dims):
    cell, start, order, sp = _bucket(points, lo, c, dims)
    n = points.shape[0]
    out = np.zeros(n, np.bool_)
    for i in range(n):
        ri2 = radii[order[i]] * radii[order[i]]
        for ox in range(-1, 2):
            bx = cell[i, 0] + ox
            if bx < 0 or bx >= dims[0]:
                continue
            for oy in range(-1, 2):
                by = cell[i, 1] + oy
                if by < 0 or by >= dims[1]:
                    continue
                # the three z cells of this column are contiguous
                b0 = (bx * dims[1] + by) * dims[2]
                z0 = max(cell[i, 2] - 1, 0)
                z1 = min(cell[i, 2] + 1, dims[2] - 1)
                for j in range(start[b0 + z0], start[b0 + z1 + 1]):
                    if j == i:
                        continue
                    d2 = ((sp[i, 0] - sp[j, 0]) ** 2 + (sp[i, 1] - sp[j, 1]) ** 2
                          + (sp[i, 2] - sp[j, 2]) ** 2)
                    rj = radii[order[j]]
                    if d2 < rj * rj - ri2:
                        out[order[i]] = True
    return out


def centre_outside_cell(points, radii) -> np.ndarray:
    """Points whose Laguerre cell may miss its own centre: ``|x_i - x_j|^2 < r_j^2 - r_i^2``
    for some ``j`` (bounded, non-periodic points).

    Returns
    -------
    (n,) bool
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    rr = np.ascontiguousarray(radii, dtype=np.float64)
    if pts.shape[0] < 2:
        return np.zeros(pts.shape[0], bool)
    # |x_i - x_j|^2 < r_j^2 - r_i^2 needs |x_i - x_j| < sqrt(rmax^2 - rmin^2)
    reach = float(np.sqrt(max(float(rr.max()) ** 2 - float(rr.min()) ** 2, 0.0)))
    if reach == 0.0:
        return np.zeros(pts.shape[0], bool)
    lo, c, dims = _grid(pts, reach)
    return _centre_outside_cell(pts, rr, lo, c, dims)
