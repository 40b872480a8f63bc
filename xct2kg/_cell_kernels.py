"""Numba kernels: the vertices of single Voronoi / Laguerre cells, by plane clipping.

Used by :mod:`xct2kg.voronoi` for bounded samples, where of the cells' vertices only one
answer is needed (does the cell reach the domain boundary, or a z slab's artificial wall)
and voro++'s vertex output -- Python lists of lists -- costs more than the whole
tessellation.

Cell ``i`` starts as the walled box and is cut, neighbour after neighbour in order of
distance, by the bisector (Voronoi) or radical (Laguerre) plane, exactly the half-spaces
voro++ cuts with; it stops once no further neighbour can cut (the next plane lies beyond the
farthest vertex). The polyhedron is kept as a list of face polygons (Sutherland-Hodgman per
face; the new face is the cut points ordered by angle). A cell whose neighbour list runs out
before the stop criterion holds, or which overflows the fixed buffers, is reported as
undecided (``status = -1``); the caller gives it more neighbours.

Coordinates are relative to the cell's own centre for precision; outputs are absolute.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._close_pairs import _bucket, _centre_outside_cell

F_MAX = 128       # faces per cell
V_MAX = 64        # vertices per face
C_MAX = 256       # cut points per plane


@njit(cache=True, error_model="numpy")
def _box_faces(lo, hi, fv, fc):
    # 6 faces of the box lo..hi (relative coordinates), each a quad
    nf = 0
    for ax in range(3):
        b = (ax + 1) % 3
        c = (ax + 2) % 3
        for side in range(2):
            v = lo[ax] if side == 0 else hi[ax]
            corners = ((lo[b], lo[c]), (hi[b], lo[c]), (hi[b], hi[c]), (lo[b], hi[c]))
            for k in range(4):
                fv[nf, k, ax] = v
                fv[nf, k, b] = corners[k][0]
                fv[nf, k, c] = corners[k][1]
            fc[nf] = 4
            nf += 1
    return nf


@njit(cache=True, error_model="numpy")
def _clip(nx, ny, nz, cc, fv, fc, fr2, nf, poly, cut, order, eps):
    """Cut the polyhedron (fv, fc, nf) by ``n . u <= cc`` in place; returns nf' or -1.

    Faces wholly inside the half-space stay where they are (moved down over dropped faces);
    cut faces are rebuilt through ``poly``; the new face goes last. ``fr2`` holds each
    face's largest squared vertex distance from the centre, kept up to date.
    """
    ng = 0
    ncut = 0
    for f in range(nf):
        k = fc[f]
        inside = True
        for e in range(k):
            if nx * fv[f, e, 0] + ny * fv[f, e, 1] + nz * fv[f, e, 2] - cc >= -eps:
                inside = False
                break
        if inside:  # untouched: no vertex on or beyond the plane
            if ng != f:
                for e in range(k):
                    fv[ng, e, 0] = fv[f, e, 0]
                    fv[ng, e, 1] = fv[f, e, 1]
                    fv[ng, e, 2] = fv[f, e, 2]
                fc[ng] = k
                fr2[ng] = fr2[f]
            ng += 1
            continue
        m = 0
        for e in range(k):
            ax_ = fv[f, e, 0]
            ay_ = fv[f, e, 1]
            az_ = fv[f, e, 2]
            e2 = e + 1 if e + 1 < k else 0
            bx_ = fv[f, e2, 0]
            by_ = fv[f, e2, 1]
            bz_ = fv[f, e2, 2]
            sa = nx * ax_ + ny * ay_ + nz * az_ - cc
            sb = nx * bx_ + ny * by_ + nz * bz_ - cc
            if sa <= eps:
                if m >= V_MAX:
                    return -1
                poly[m, 0] = ax_
                poly[m, 1] = ay_
                poly[m, 2] = az_
                m += 1
                if sa >= -eps:
                    if ncut >= C_MAX:
                        return -1
                    cut[ncut, 0] = ax_
                    cut[ncut, 1] = ay_
                    cut[ncut, 2] = az_
                    ncut += 1
            if (sa < -eps and sb > eps) or (sa > eps and sb < -eps):
                s = sa / (sa - sb)
                px = ax_ + (bx_ - ax_) * s
                py = ay_ + (by_ - ay_) * s
                pz = az_ + (bz_ - az_) * s
                if m >= V_MAX or ncut >= C_MAX:
                    return -1
                poly[m, 0] = px
                poly[m, 1] = py
                poly[m, 2] = pz
                m += 1
                cut[ncut, 0] = px
                cut[ncut, 1] = py
                cut[ncut, 2] = pz
                ncut += 1
        if m >= 3:
            r2 = 0.0
            for e in range(m):
                fv[ng, e, 0] = poly[e, 0]
                fv[ng, e, 1] = poly[e, 1]
                fv[ng, e, 2] = poly[e, 2]
                d2 = poly[e, 0] ** 2 + poly[e, 1] ** 2 + poly[e, 2] ** 2
                if d2 > r2:
                    r2 = d2
            fc[ng] = m
            fr2[ng] = r2
            ng += 1
    if ncut >= 3:
        # the new face: cut points ordered by angle about their centroid in the plane
        mx = 0.0
        my = 0.0
        mz = 0.0
        for q in range(ncut):
            mx += cut[q, 0]
            my += cut[q, 1]
            mz += cut[q, 2]
        mx /= ncut
        my /= ncut
        mz /= ncut
        # basis e1, e2 of the plane
        if abs(nx) < 0.9:
            tx, ty, tz = 1.0, 0.0, 0.0
        else:
            tx, ty, tz = 0.0, 1.0, 0.0
        e1x = ny * tz - nz * ty
        e1y = nz * tx - nx * tz
        e1z = nx * ty - ny * tx
        e2x = ny * e1z - nz * e1y
        e2y = nz * e1x - nx * e1z
        e2z = nx * e1y - ny * e1x
        for q in range(ncut):
            dx = cut[q, 0] - mx
            dy = cut[q, 1] - my
            dz = cut[q, 2] - mz
            cut[q, 3] = np.arctan2(dx * e2x + dy * e2y + dz * e2z,
                                   dx * e1x + dy * e1y + dz * e1z)
        # stable insertion sort of the angles (what np.argsort gives for distinct angles,
        # without its allocation)
        for q in range(ncut):
            order[q] = q
        for q in range(1, ncut):
            o = order[q]
            a = cut[o, 3]
            r = q - 1
            while r >= 0 and cut[order[r], 3] > a:
                order[r + 1] = order[r]
                r -= 1
            order[r + 1] = o
        if ng >= F_MAX:
            return -1
        m = 0
        for q in range(ncut):
            p = order[q]
            if m > 0:
                ddx = cut[p, 0] - fv[ng, m - 1, 0]
                ddy = cut[p, 1] - fv[ng, m - 1, 1]
                ddz = cut[p, 2] - fv[ng, m - 1, 2]
                if ddx * ddx + ddy * ddy + ddz * ddz <= eps * eps:
                    continue            # the same point, cut from two faces
            if m >= V_MAX:
                return -1
            fv[ng, m, 0] = cut[p, 0]
            fv[ng, m, 1] = cut[p, 1]
            fv[ng, m, 2] = cut[p, 2]
            m += 1
        if m >= 2:
            ddx = fv[ng, 0, 0] - fv[ng, m - 1, 0]
            ddy = fv[ng, 0, 1] - fv[ng, m - 1, 1]
            ddz = fv[ng, 0, 2] - fv[ng, m - 1, 2]
            if ddx * ddx + ddy * ddy + ddz * ddz <= eps * eps:
                m -= 1
        if m >= 3:
            r2 = 0.0
            for e in range(m):
                d2 = fv[ng, e, 0] ** 2 + fv[ng, e, 1] ** 2 + fv[ng, e, 2] ** 2
                if d2 > r2:
                    r2 = d2
            fc[ng] = m
            fr2[ng] = r2
            ng += 1
    return ng


@njit(cache=True, error_model="numpy")
def _farthest2(fr2, nf):
    """Squared distance of the cell's farthest vertex from its centre (per-face maxima)."""
    R2 = 0.0
    for f in range(nf):
        if fr2[f] > R2:
            R2 = fr2[f]
    return R2


@njit(cache=True, error_model="numpy")
def _face_r2(fv, fc, fr2, nf):
    for f in range(nf):
        r2 = 0.0
        for e in range(fc[f]):
            d2 = fv[f, e, 0] ** 2 + fv[f, e, 1] ** 2 + fv[f, e, 2] ** 2
            if d2 > r2:
                r2 = d2
        fr2[f] = r2


@njit(cache=True, inline="always", error_model="numpy")
def _may_hold(points, radii, lag, seeds, i, xi, yi, zi, ux, uy, uz, pi_, slack):
    """Whether cell ``i`` may hold a point within ``slack / 2`` of ``u``, as far as the
    seeds listed in ``seeds`` tell (``-1`` entries and ``i`` itself skipped).

    ``pi_`` is ``i``'s power distance at ``u``. The point may lie in the cell only if for
    every listed ``j``, ``pi_i(u) - pi_j(u) <= slack |x_i - x_j|`` (``pi_i - pi_j`` is affine
    with gradient ``2 |x_i - x_j|``); with ``slack = 0``: no listed seed is nearer to ``u``
    in power distance.
    """
    for t in range(seeds.shape[0]):
        j = seeds[t]
        if j == i or j < 0:
            continue
        pj = (ux - points[j, 0]) ** 2 + (uy - points[j, 1]) ** 2 + (uz - points[j, 2]) ** 2
        if lag:
            pj -= radii[j] * radii[j]
        if slack == 0.0:
            if pj < pi_:
                return False
        else:
            dij = np.sqrt((points[j, 0] - xi) ** 2 + (points[j, 1] - yi) ** 2
                          + (points[j, 2] - zi) ** 2)
            if pi_ - pj > slack * dij:
                return False
    return True


@njit(cache=True, inline="always", error_model="numpy")
def _boundary_distance(x, y, z, dist_kind, dpar):
    """Signed distance of (x, y, z) to the domain's boundary (negative outside)."""
    if dist_kind == 0:
        return min(x - dpar[0], y - dpar[1], z - dpar[2], dpar[3] - x, dpar[4] - y,
                   dpar[5] - z)
    return min(dpar[2] - np.hypot(x - dpar[0], y - dpar[1]), z - dpar[3], dpar[4] - z)


@njit(cache=True, error_model="numpy")
def _nearest_boundary_point(x, y, z, dist_kind, dpar):
    """The point of the domain's boundary nearest to (x, y, z) (inside the domain)."""
    if dist_kind == 0:
        best = x - dpar[0]
        ux, uy, uz = dpar[0], y, z
        for ax in range(3):
            v = x if ax == 0 else (y if ax == 1 else z)
            for side in range(2):
                dv = v - dpar[ax] if side == 0 else dpar[ax + 3] - v
                if dv < best:
                    best = dv
                    w = dpar[ax] if side == 0 else dpar[ax + 3]
                    ux = w if ax == 0 else x
                    uy = w if ax == 1 else y
                    uz = w if ax == 2 else z
        return ux, uy, uz
    rho = np.hypot(x - dpar[0], y - dpar[1])
    dw = dpar[2] - rho
    d0 = z - dpar[3]
    d1 = dpar[4] - z
    if d0 <= dw and d0 <= d1:
        return x, y, dpar[3]
    if d1 <= dw:
        return x, y, dpar[4]
    if rho > 0.0:
        return dpar[0] + (x - dpar[0]) * dpar[2] / rho, dpar[1] + (y - dpar[1]) * dpar[2] / rho, z
    return dpar[0] + dpar[2], y, z


@njit(cache=True, error_model="numpy")
def cell_reach(points, radii, cells, cdist, nbr, lo, hi, eps, dist_kind, dpar, tol):
    """Whether the listed cells reach the domain boundary: each is cut only until the
    answer is certain.

    Parameters
    ----------
    points : (n, 3) float64
    radii : (n,) float64
        Laguerre radii, or an empty array for Voronoi cells.
    cells : (m,) int64
        Which cells to compute.
    cdist : (m,) float64
        Distance of their centres to the domain boundary (for the early "no" below).
    nbr : (m, k) int64
        Their neighbours in order of distance (``-1`` padding, the point itself excluded).
    lo, hi : (3,) float64
        The walled box.
    eps : float
        Absolute tolerance of the plane tests (relative coordinates).
    dist_kind : int
        0: box ``dpar = (x0, y0, z0, x1, y1, z1)`` (sides may be infinite); 1: cylinder
        ``dpar = (cx, cy, R, z0, z1)``.
    tol : float
        A cell *reaches* the boundary when a vertex lies at distance ``<= tol`` or beyond.
        The cell is settled as soon as that is certain: no vertex of the partly cut cell (a
        superset of the cell) is within ``tol`` (no; checked after each cut with the ball of
        the farthest vertex, ``cdist - R > tol``, and at the end vertex by vertex), or a
        point on or beyond the boundary is certainly in the cell (yes: the boundary point
        nearest to the centre, tested before the cell is built, or a vertex within ``tol``;
        no point beyond the last neighbour can be nearer to it in power distance).

    Returns
    -------
    mind : (m,) float64
        The smallest boundary distance (negative outside) of the vertices of the cell, or
        of the superset it was settled with: only ``mind <= tol`` is meaningful.
    status : (m,) int64
        1 built completely, 2 settled early, -1 undecided (more neighbours needed or a
        buffer overflowed).
    """
    m = cells.shape[0]
    k = nbr.shape[1]
    lag = radii.shape[0] > 0
    mind = np.full(m, np.inf)
    status = np.zeros(m, np.int64)
    fv = np.empty((F_MAX, V_MAX, 3))
    fc = np.empty(F_MAX, np.int64)
    fr2 = np.empty(F_MAX)             # per face: largest squared vertex distance
    poly = np.empty((V_MAX, 3))
    cut = np.empty((C_MAX, 4))        # x, y, z, angle
    order = np.empty(C_MAX, np.int64)
    rlo = np.empty(3)
    rhi = np.empty(3)
    rmax2 = 0.0
    if lag:
        for q in range(radii.shape[0]):
            if radii[q] * radii[q] > rmax2:
                rmax2 = radii[q] * radii[q]
    for c in range(m):
        i = cells[c]
        xi = points[i, 0]
        yi = points[i, 1]
        zi = points[i, 2]
        ri2 = radii[i] * radii[i] if lag else 0.0
        rlo[0] = lo[0] - xi
        rlo[1] = lo[1] - yi
        rlo[2] = lo[2] - zi
        rhi[0] = hi[0] - xi
        rhi[1] = hi[1] - yi
        rhi[2] = hi[2] - zi
        # certain "yes" without building the cell: the boundary point nearest to the
        # centre is in the cell (no listed seed nearer to it in power distance, and no
        # later one can be). A convex cell holding a point of the convex domain's
        # boundary has a vertex on or beyond it.
        ux, uy, uz = _nearest_boundary_point(xi, yi, zi, dist_kind, dpar)
        pi_ = (ux - xi) ** 2 + (uy - yi) ** 2 + (uz - zi) ** 2 - ri2
        hit = _may_hold(points, radii, lag, nbr[c], i, xi, yi, zi, ux, uy, uz, pi_, 0.0)
        if hit and nbr[c, k - 1] >= 0:
            j = nbr[c, k - 1]
            dk = np.sqrt((points[j, 0] - xi) ** 2 + (points[j, 1] - yi) ** 2
                         + (points[j, 2] - zi) ** 2)
            du = max(cdist[c], 0.0)
            hit = dk > du and (dk - du) ** 2 - rmax2 > pi_
        if hit:
            status[c] = 2
            mind[c] = min(cdist[c], 0.0)
            continue
        nf = _box_faces(rlo, rhi, fv, fc)
        _face_r2(fv, fc, fr2, nf)
        R2 = _farthest2(fr2, nf)
        done = False
        ok = True
        settled = False
        for q in range(k):
            j = nbr[c, q]
            if j < 0:
                break
            dx = points[j, 0] - xi
            dy = points[j, 1] - yi
            dz = points[j, 2] - zi
            dd = dx * dx + dy * dy + dz * dz
            dn = np.sqrt(dd)
            # the plane of every later neighbour lies at least this far from the centre
            if lag:
                reach = (dd - (rmax2 - ri2)) / (2.0 * dn)
            else:
                reach = 0.5 * dn
            if reach > 0.0 and reach * reach > R2:
                done = True
                break
            rj2 = radii[j] * radii[j] if lag else 0.0
            cc = 0.5 * (dd + ri2 - rj2)
            # this plane: n . u <= cc with n = (dx, dy, dz); skip if it misses the cell
            if cc > 0.0 and cc * cc > R2 * dd:
                continue
            ng = _clip(dx / dn, dy / dn, dz / dn, cc / dn, fv, fc, fr2, nf, poly, cut, order,
                       eps)
            if ng < 0:
                ok = False
                break
            nf = ng
            R2 = _farthest2(fr2, nf)
            if nf == 0:
                break
            if cdist[c] - np.sqrt(R2) > tol:
                settled = True       # every vertex of a superset of the cell is inside
                break
        if not ok:
            status[c] = -1
            continue
        if settled:
            status[c] = 2
            mind[c] = cdist[c] - np.sqrt(R2)
            continue
        complete = done or nbr[c, k - 1] < 0
        # all later neighbours lie at least dk from the centre
        dk = 0.0
        if not complete:
            j = nbr[c, k - 1]
            dk = np.sqrt((points[j, 0] - xi) ** 2 + (points[j, 1] - yi) ** 2
                         + (points[j, 2] - zi) ** 2)
        md = np.inf
        witness = False
        for f in range(nf):
            for e in range(fc[f]):
                x = fv[f, e, 0] + xi
                y = fv[f, e, 1] + yi
                z = fv[f, e, 2] + zi
                dv = _boundary_distance(x, y, z, dist_kind, dpar)
                if dv < md:
                    md = dv
                if not complete and dv <= tol and not witness:
                    # is this vertex certainly in the cell? any later seed j has
                    # |u - x_j| >= dk - |u|, so power >= (dk - |u|)^2 - rmax^2
                    du = np.sqrt(fv[f, e, 0] ** 2 + fv[f, e, 1] ** 2 + fv[f, e, 2] ** 2)
                    if dk > du and (dk - du) ** 2 - rmax2 > du * du - ri2:
                        witness = True
        if complete:
            status[c] = 1
        elif md > tol or witness:
            status[c] = 2                # settled: no (a superset stays inside) or yes
            if witness:
                md = min(md, tol)
        else:
            status[c] = -1
            continue
        mind[c] = md
    return mind, status


@njit(cache=True, error_model="numpy")
def may_reach(points, radii, cand, samples, snn, hs, rho):
    """Which candidate cells can hold a point within ``rho`` of a boundary sample.

    A cell ``i`` holding a point ``u`` with ``|u - u_s| <= rho`` for a sample ``u_s``
    satisfies ``pi_i(u) <= pi_j(u)`` for every seed ``j`` (``pi`` the power distance,
    ``|u - x|^2 - r^2``; ``r = 0`` for Voronoi cells); ``pi_i - pi_j`` is affine in ``u``
    (gradient ``2 |x_i - x_j|``), so ``u_s`` lies within ``rho`` of each half-space
    ``pi_i <= pi_j``: ``pi_i(u_s) - pi_j(u_s) <= 2 rho |x_i - x_j|`` for every listed
    ``j = snn[s, t]`` other than ``i`` (if ``i`` is the nearest, ``snn[s, 0]``, the sample
    is in the cell). Only samples with
    ``|x_i - u_s| <= hs[s] + 2 rho`` can pass (``hs`` bounds the empty-ball reach at the
    sample, see :func:`boundary_reach`); they are found through a bucket grid of side
    ``max(hs) + 2 rho``.

    Parameters
    ----------
    points : (n, 3) float64
    radii : (n,) float64
        Laguerre radii, or an empty array for Voronoi cells.
    cand : (m,) int64
        The cells to test.
    samples : (s, 3) float64
        Boundary samples; ``snn`` (s, k) int64 some of their nearest seeds, the (power-)
        nearest first; ``hs`` (s,) float64.
    rho : float
        Every point the caller cares about lies within ``rho`` of a sample.

    Returns
    -------
    (m,) bool
        False where the cell certainly holds no such point.
    """
    m = cand.shape[0]
    ns = samples.shape[0]
    out = np.zeros(m, np.bool_)
    if ns == 0 or m == 0:
        return out
    lag = radii.shape[0] > 0
    W = 0.0
    for s in range(ns):
        if hs[s] > W:
            W = hs[s]
    W += 2.0 * rho
    lo = np.empty(3)
    dims = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = samples[0, a]
        hi = samples[0, a]
        for s in range(ns):
            if samples[s, a] < lo[a]:
                lo[a] = samples[s, a]
            if samples[s, a] > hi:
                hi = samples[s, a]
        dims[a] = int((hi - lo[a]) / W) + 1
    # the samples counting-sorted into the bucket grid (the cell list of _close_pairs)
    _, start, order, _ = _bucket(samples, lo, np.full(3, W), dims)
    cl = np.empty(3, np.int64)
    for c in range(m):
        i = cand[c]
        xi = points[i, 0]
        yi = points[i, 1]
        zi = points[i, 2]
        ri2 = radii[i] * radii[i] if lag else 0.0
        for a in range(3):
            q = int(np.floor((points[i, a] - lo[a]) / W))
            cl[a] = q
        found = False
        for oz in range(-1, 2):
            bz = cl[2] + oz
            if bz < 0 or bz >= dims[2] or found:
                continue
            for oy in range(-1, 2):
                by = cl[1] + oy
                if by < 0 or by >= dims[1] or found:
                    continue
                for ox in range(-1, 2):
                    bx = cl[0] + ox
                    if bx < 0 or bx >= dims[0]:
                        continue
                    b = (bx * dims[1] + by) * dims[2] + bz
                    for q in range(start[b], start[b + 1]):
                        s = order[q]
                        ux = samples[s, 0]
                        uy = samples[s, 1]
                        uz = samples[s, 2]
                        di2 = (ux - xi) ** 2 + (uy - yi) ** 2 + (uz - zi) ** 2
                        lim = hs[s] + 2.0 * rho
                        if di2 > lim * lim:
                            continue
                        if snn[s, 0] == i:
                            found = True
                            break
                        if _may_hold(points, radii, lag, snn[s], i, xi, yi, zi, ux, uy, uz,
                                     di2 - ri2, 2.0 * rho):
                            found = True
                            break
                    if found:
                        break
        out[c] = found
    return out


@njit(cache=True, error_model="numpy")
def _knn_one(sp, order, start, glo, gside, gdims, qx, qy, qz, k, bj, bd2):
    """The ``k`` nearest points to ``(qx, qy, qz)`` by a bucket-grid ring search.

    ``sp``, ``order``, ``start``: the points bucketed by :func:`xct2kg._close_pairs._bucket`
    into the grid ``glo, gside, gdims``. Fills ``bj[:k]`` (point indices) and ``bd2[:k]``
    (squared distances, ``dx*dx + dy*dy + dz*dz`` as :class:`scipy.spatial.cKDTree` sums
    them) in ascending order of ``(d2, index)``; returns how many were found (``< k`` only
    when there are fewer points). Rings of grid cells are searched outwards until no
    unsearched cell can hold a point nearer than the ``k``-th.
    """
    cx = int(np.floor((qx - glo[0]) / gside[0]))
    cy = int(np.floor((qy - glo[1]) / gside[1]))
    cz = int(np.floor((qz - glo[2]) / gside[2]))
    cx = min(max(cx, 0), gdims[0] - 1)
    cy = min(max(cy, 0), gdims[1] - 1)
    cz = min(max(cz, 0), gdims[2] - 1)
    cnt = 0
    r = 0
    while True:
        for ix in range(cx - r, cx + r + 1):
            if ix < 0 or ix >= gdims[0]:
                continue
            ex = ix == cx - r or ix == cx + r
            for iy in range(cy - r, cy + r + 1):
                if iy < 0 or iy >= gdims[1]:
                    continue
                exy = ex or iy == cy - r or iy == cy + r
                step = 1 if exy else 2 * r
                if step == 0:
                    step = 1
                col = (ix * gdims[1] + iy) * gdims[2]
                for iz in range(cz - r, cz + r + 1, step):
                    if iz < 0 or iz >= gdims[2]:
                        continue
                    b = col + iz
                    for p in range(start[b], start[b + 1]):
                        dx = qx - sp[p, 0]
                        dy = qy - sp[p, 1]
                        dz = qz - sp[p, 2]
                        d2 = dx * dx + dy * dy + dz * dz
                        j = order[p]
                        if cnt == k and (d2 > bd2[k - 1] or (d2 == bd2[k - 1]
                                                            and j > bj[k - 1])):
                            continue
                        q = cnt if cnt < k else k - 1
                        while q > 0 and (bd2[q - 1] > d2 or (bd2[q - 1] == d2
                                                             and bj[q - 1] > j)):
                            bd2[q] = bd2[q - 1]
                            bj[q] = bj[q - 1]
                            q -= 1
                        bd2[q] = d2
                        bj[q] = j
                        if cnt < k:
                            cnt += 1
        # every point of an unsearched cell lies at least D from the query
        D = np.inf
        for a in range(3):
            qa = qx if a == 0 else (qy if a == 1 else qz)
            ca = cx if a == 0 else (cy if a == 1 else cz)
            if ca - r - 1 >= 0:
                D = min(D, qa - (glo[a] + (ca - r) * gside[a]))
            if ca + r + 1 <= gdims[a] - 1:
                D = min(D, glo[a] + (ca + r + 1) * gside[a] - qa)
        if D == np.inf:
            break
        D -= 1e-9 * min(gside[0], gside[1], gside[2])   # round-off of the bucketing
        if cnt == k and D > 0.0 and bd2[k - 1] < D * D:
            break
        r += 1
    return cnt


@njit(cache=True, error_model="numpy")
def knn(points, queries, k, glo, gside, gdims):
    """``k`` nearest ``points`` of each query: ``(index, squared distance)`` arrays.

    The same neighbours, in the same order, as ``cKDTree(points).query(queries, k)`` for
    distinct distances (ties: by index); missing ones (fewer than ``k`` points) are ``-1``
    with distance ``inf``. ``glo, gside, gdims``: a grid from
    :func:`xct2kg._close_pairs._grid` over ``points``.
    """
    _, start, order, sp = _bucket(points, glo, gside, gdims)
    return _knn_sorted(sp, order, start, glo, gside, gdims, queries, k)


@njit(cache=True, error_model="numpy")
def _knn_sorted(sp, order, start, glo, gside, gdims, queries, k):
    m = queries.shape[0]
    nj = np.full((m, k), -1, np.int64)
    nd2 = np.full((m, k), np.inf)
    bj = np.empty(k, np.int64)
    bd2 = np.empty(k)
    for i in range(m):
        cnt = _knn_one(sp, order, start, glo, gside, gdims, queries[i, 0], queries[i, 1],
                       queries[i, 2], k, bj, bd2)
        for t in range(cnt):
            nj[i, t] = bj[t]
            nd2[i, t] = bd2[t]
    return nj, nd2


@njit(cache=True, nogil=True, error_model="numpy")
def boundary_reach(points, radii, cdist, samples, kq, rho, slack, far_tol, glo, gside, gdims,
                   olo, oc, odims, lo, hi, eps, dist_kind, dpar, tol, k0):
    """Whether each cell reaches the domain boundary: the whole bounded-sample reach pass
    of :mod:`xct2kg.voronoi` in one call that holds no GIL (it runs on a thread while voro++
    computes the volumes). The one implementation: the serial path asks it of the domain's
    boundary, each z slab of the parallel path of the boundary within the slab and of its
    artificial walls.

    The steps: the ``kq`` nearest centres of the boundary ``samples`` (:func:`knn`; every
    boundary point within ``rho`` of a sample), the power-nearest of them first. That one
    holds the sample (it is the nearest of all where no later centre can beat it: power
    ``>= dist_kq^2 - rmax^2``), a point of the boundary, so a convex cell in a convex domain
    has a vertex on or beyond it: certain "yes". A cell that reaches the boundary and holds
    its own centre contains a boundary point ``u``, so ``cdist_i <= |u - x_i| <= H(u)`` with
    ``H(u) = min_j sqrt(|u - x_j|^2 - r_j^2 + rmax^2)`` (``r = 0`` for Voronoi cells: the
    distance to the nearest centre). ``H`` is 1-Lipschitz, so its largest value over the
    samples plus ``rho`` bounds it on the whole boundary; any ``j`` (here the sample's
    power-nearest listed centre) bounds ``H`` from above. The cells farther than
    ``max H + rho + far_tol`` from the boundary (``cdist``, their centre distances; ``inf``
    for a cell whose answer is not needed) are settled "no", and so are those that
    :func:`may_reach` rules out sample by sample with ``slack`` (a point of the cell within
    ``tol`` of the boundary lies within ``rho + tol`` of a sample). A Laguerre cell may miss
    its own centre (``|x_i - x_j|^2 < r_j^2 - r_i^2`` for some ``j``, found on the grid
    ``olo, oc, odims``; ``odims[0] == 0``: none can): such cells are never ruled out. The
    rest are built by :func:`cell_reach` from their ``k0`` nearest neighbours, then
    ``2 k0``, ... until settled. At 117,661 random points in a cylinder, of the 26,154
    cells within the global bound (11,814 of which reach the boundary) 5,432 are left to
    build (Laguerre: 6,469 of 27,957).

    Returns
    -------
    mind : (n,) float64
        As ``cell_reach`` returns it for built cells, ``0`` for certain "yes" cells and
        ``cdist`` for cells ruled out: ``mind <= tol`` exactly where the cell reaches the
        boundary.
    built : (n,) int64
        Per cell: 0 settled without building, else the neighbour count of the last build
        (negative: still undecided with every other point as a neighbour).
    """
    n = points.shape[0]
    lag = radii.shape[0] > 0
    _, start, order, sp = _bucket(points, glo, gside, gdims)
    # the boundary samples' nearest centres (the power-nearest first)
    nn, d2 = _knn_sorted(sp, order, start, glo, gside, gdims, samples, kq)
    ns = samples.shape[0]
    H = np.empty(ns)
    sure = np.zeros(n, np.bool_)
    if not lag:
        for s in range(ns):
            H[s] = np.sqrt(d2[s, 0])
            sure[nn[s, 0]] = True
    else:
        r2max = 0.0
        for q in range(n):
            if radii[q] ** 2 > r2max:
                r2max = radii[q] ** 2
        for s in range(ns):
            b = 0
            pmin = np.inf
            for t in range(kq):
                dist = np.sqrt(d2[s, t])
                pw = dist ** 2 - radii[nn[s, t]] ** 2
                if t == 0 or pw < pmin:
                    pmin = pw
                    b = t
            first = nn[s, b]
            nn[s, b] = nn[s, 0]
            nn[s, 0] = first
            H[s] = np.sqrt(pmin + r2max)
            dl = np.sqrt(d2[s, kq - 1])
            if pmin < dl ** 2 - r2max or kq == n:
                sure[first] = True
    F = -np.inf
    for s in range(ns):
        if H[s] > F:
            F = H[s]
    F += rho
    far = np.empty(n, np.bool_)
    ncand = 0
    for i in range(n):
        far[i] = cdist[i] > F + far_tol
        if not far[i]:
            ncand += 1
    if ncand:
        cand = np.empty(ncand, np.int64)
        q = 0
        for i in range(n):
            if not far[i]:
                cand[q] = i
                q += 1
        near = may_reach(points, radii, cand, samples, nn, H, slack)
        for q in range(ncand):
            if not near[q]:
                far[cand[q]] = True
    if lag and odims[0] > 0:
        outside = _centre_outside_cell(points, radii, olo, oc, odims)
        for i in range(n):
            if outside[i]:
                far[i] = False
    mind = np.full(n, np.inf)
    built = np.zeros(n, np.int64)
    nb = 0
    for i in range(n):
        if far[i]:
            mind[i] = cdist[i]
        elif sure[i]:
            mind[i] = 0.0
        else:
            nb += 1
    todo = np.empty(nb, np.int64)
    q = 0
    for i in range(n):
        if not (far[i] or sure[i]):
            todo[q] = i
            q += 1
    k = k0
    while todo.shape[0]:
        kk = min(k + 1, n)
        nbq, _ = _knn_sorted(sp, order, start, glo, gside, gdims, points[todo], kk)
        extra = 1 if kk >= n else 0   # every other point is a neighbour: mark it exhaustive
        nbr = np.full((todo.shape[0], kk - 1 + extra), -1, np.int64)
        nbr[:, :kk - 1] = nbq[:, 1:]
        md, status = cell_reach(points, radii, todo, cdist[todo], nbr, lo, hi, eps, dist_kind,
                                dpar, tol)
        left = 0
        for c in range(todo.shape[0]):
            built[todo[c]] = kk - 1
            if status[c] > 0:
                mind[todo[c]] = md[c]
            else:
                left += 1
        rest = np.empty(left, np.int64)
        q = 0
        for c in range(todo.shape[0]):
            if status[c] <= 0:
                rest[q] = todo[c]
                q += 1
        todo = rest
        if kk >= n:
            for c in range(todo.shape[0]):
                built[todo[c]] = -1
            break
        k *= 2
    return mind, built
