"""Numba kernels: the vertices of single Voronoi / Laguerre cells, by plane clipping.

Used by :mod:`xct2kg.voronoi` for bounded samples, where only the cells' vertex extents are
needed (does a cell reach the domain boundary, how low and high does it go) and voro++'s
vertex output -- Python lists of lists -- costs more than the whole tessellation.

Cell ``i`` starts as the walled box and is cut, neighbour after neighbour in order of
distance, by the bisector (Voronoi) or radical (Laguerre) plane, exactly the half-spaces
voro++ cuts with; it stops once no further neighbour can cut (the next plane lies beyond the
farthest vertex). The polyhedron is kept as a list of face polygons (Sutherland-Hodgman per
face; the new face is the cut points ordered by angle). A cell whose neighbour list runs out
before the stop criterion holds, or which overflows the fixed buffers, is reported as
undecided (``count = -1``); the caller gives it more neighbours.

Coordinates are relative to the cell's own centre for precision; outputs are absolute.
"""

from __future__ import annotations

import numpy as np
from numba import njit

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
def _clip(nx, ny, nz, cc, fv, fc, nf, gv, gc, cut, eps):
    """Cut the polyhedron (fv, fc, nf) by ``n . u <= cc`` into (gv, gc); returns nf' or -1."""
    ng = 0
    ncut = 0
    for f in range(nf):
        k = fc[f]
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
                gv[ng, m, 0] = ax_
                gv[ng, m, 1] = ay_
                gv[ng, m, 2] = az_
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
                gv[ng, m, 0] = px
                gv[ng, m, 1] = py
                gv[ng, m, 2] = pz
                m += 1
                cut[ncut, 0] = px
                cut[ncut, 1] = py
                cut[ncut, 2] = pz
                ncut += 1
        if m >= 3:
            if ng >= F_MAX:
                return -1
            gc[ng] = m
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
        ang = cut[:, 3]
        for q in range(ncut):
            dx = cut[q, 0] - mx
            dy = cut[q, 1] - my
            dz = cut[q, 2] - mz
            ang[q] = np.arctan2(dx * e2x + dy * e2y + dz * e2z, dx * e1x + dy * e1y + dz * e1z)
        order = np.argsort(ang[:ncut])
        if ng >= F_MAX:
            return -1
        m = 0
        for q in range(ncut):
            p = order[q]
            if m > 0:
                ddx = cut[p, 0] - gv[ng, m - 1, 0]
                ddy = cut[p, 1] - gv[ng, m - 1, 1]
                ddz = cut[p, 2] - gv[ng, m - 1, 2]
                if ddx * ddx + ddy * ddy + ddz * ddz <= eps * eps:
                    continue            # the same point, cut from two faces
            if m >= V_MAX:
                return -1
            gv[ng, m, 0] = cut[p, 0]
            gv[ng, m, 1] = cut[p, 1]
            gv[ng, m, 2] = cut[p, 2]
            m += 1
        if m >= 2:
            ddx = gv[ng, 0, 0] - gv[ng, m - 1, 0]
            ddy = gv[ng, 0, 1] - gv[ng, m - 1, 1]
            ddz = gv[ng, 0, 2] - gv[ng, m - 1, 2]
            if ddx * ddx + ddy * ddy + ddz * ddz <= eps * eps:
                m -= 1
        if m >= 3:
            gc[ng] = m
            ng += 1
    return ng


@njit(cache=True, error_model="numpy")
def _farthest2(fv, fc, nf):
    """Squared distance of the cell's farthest vertex from its centre (vertices relative)."""
    R2 = 0.0
    for f in range(nf):
        for e in range(fc[f]):
            d2 = fv[f, e, 0] ** 2 + fv[f, e, 1] ** 2 + fv[f, e, 2] ** 2
            if d2 > R2:
                R2 = d2
    return R2


@njit(cache=True, error_model="numpy")
def cell_extents(points, radii, cells, cdist, nbr, lo, hi, eps, dist_kind, dpar, tol, exact):
    """Smallest boundary distance and z range of the vertices of the listed cells.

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
        0: box ``dpar = (x0, y0, z0, x1, y1, z1)``; 1: cylinder ``dpar = (cx, cy, R, z0, z1)``.
    tol : float
        A cell *reaches* the boundary when a vertex lies at distance ``<= tol`` or beyond.
    exact : bool
        Build every cell completely. If False, stop as soon as the answer to "does the cell
        reach the boundary" is certain: no vertex of the partly cut cell (a superset of the
        cell) is within ``tol`` (no; checked after each cut with the ball of the farthest
        vertex, ``cdist - R > tol``, and at the end vertex by vertex), or one such vertex is
        certainly in the cell (yes: no point beyond the last neighbour can be nearer to it
        in power distance).

    Returns
    -------
    mind, zlo, zhi : (m,) float64
        Of the cell's vertices (``mind``: distance to the domain boundary, negative outside).
        For cells settled early only ``mind <= tol`` is meaningful.
    status : (m,) int64
        1 built completely, 2 settled early, -1 undecided (more neighbours needed or a
        buffer overflowed).
    """
    m = cells.shape[0]
    k = nbr.shape[1]
    lag = radii.shape[0] > 0
    mind = np.full(m, np.inf)
    zlo = np.full(m, np.inf)
    zhi = np.full(m, -np.inf)
    status = np.zeros(m, np.int64)
    fv = np.empty((F_MAX, V_MAX, 3))
    gv = np.empty((F_MAX, V_MAX, 3))
    fc = np.empty(F_MAX, np.int64)
    gc = np.empty(F_MAX, np.int64)
    cut = np.empty((C_MAX, 4))        # x, y, z, angle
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
        nf = _box_faces(rlo, rhi, fv, fc)
        R2 = _farthest2(fv, fc, nf)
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
            ng = _clip(dx / dn, dy / dn, dz / dn, cc / dn, fv, fc, nf, gv, gc, cut, eps)
            if ng < 0:
                ok = False
                break
            fv, gv = gv, fv
            fc, gc = gc, fc
            nf = ng
            R2 = _farthest2(fv, fc, nf)
            if nf == 0:
                break
            if not exact and cdist[c] - np.sqrt(R2) > tol:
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
        if exact and not complete:
            status[c] = -1
            continue
        # all later neighbours lie at least dk from the centre
        dk = 0.0
        if not complete:
            j = nbr[c, k - 1]
            dk = np.sqrt((points[j, 0] - xi) ** 2 + (points[j, 1] - yi) ** 2
                         + (points[j, 2] - zi) ** 2)
        md = np.inf
        z0 = np.inf
        z1 = -np.inf
        witness = False
        for f in range(nf):
            for e in range(fc[f]):
                x = fv[f, e, 0] + xi
                y = fv[f, e, 1] + yi
                z = fv[f, e, 2] + zi
                if dist_kind == 0:
                    dv = min(x - dpar[0], y - dpar[1], z - dpar[2], dpar[3] - x, dpar[4] - y,
                             dpar[5] - z)
                else:
                    dv = min(dpar[2] - np.hypot(x - dpar[0], y - dpar[1]), z - dpar[3],
                             dpar[4] - z)
                if dv < md:
                    md = dv
                if z < z0:
                    z0 = z
                if z > z1:
                    z1 = z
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
        zlo[c] = z0
        zhi[c] = z1
    return mind, zlo, zhi, status
