"""Numba kernels of the renderer: exact sphere/voxel and disc/pixel partial volumes.

Everything here works in **voxel units** on ``(z, y, x)`` arrays: voxel ``i`` covers
``[i - 0.5, i + 0.5)`` and its centre is at ``i``.

Method (exact, no sampling)
---------------------------
For the unit ball, let ``V(X, Y, Z) = vol(ball ∩ [0, X] x [0, Y] x [0, Z])`` (signed: odd in
each argument). The volume of the ball inside any axis-aligned box is the 8-corner
inclusion-exclusion sum of ``V`` at the box's corners. ``V`` has a closed form, derived by
integrating over ``z`` the exact area of a disc of radius ``rho(z) = sqrt(1 - z^2)`` inside
the quadrant ``[0, X] x [0, Y]``:

- while the corner ``(X, Y)`` is inside the disc (``z < z1 = sqrt(1 - X^2 - Y^2)``) the area
  is ``X Y``;
- above, it is a quarter disc minus the two half-segments cut off by ``x = X`` (while
  ``rho > X``) and ``y = Y`` (while ``rho > Y``), whose ``z``-primitives are
  :func:`_seg_primitive` (asin / atan terms) and :func:`_quarter_primitive`.

Per bead the primitives are tabulated on the bead's corner lattice (a table per axis pair),
so each corner costs a few additions; voxels whose farthest corner is inside the sphere are
set to 1 directly, voxels wholly outside are skipped, only the boundary shell uses ``V``.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

__all__ = ["ball_corner_volume", "add_spheres", "sphere_box_fraction", "disc_pixel_area",
           "add_cylinder_shell"]

_PI = math.pi


@njit(cache=True)
def _quarter_primitive(z):
    """z-primitive of the quarter-disc area pi (1 - z^2) / 4 (unit ball)."""
    return 0.25 * _PI * (z - z * z * z / 3.0)


@njit(cache=True)
def _seg_primitive(a, z):
    """z-primitive, from 0, of ``g_a(z) = a q / 2 - rho^2 acos(a / rho) / 2``.

    ``g_a`` is minus half the area of the unit-ball slice's disc segment beyond the line
    ``x = a``; ``rho = sqrt(1 - z^2)``, ``q = sqrt(rho^2 - a^2)``. Valid for ``0 < a <= 1``
    and ``0 <= z <= sqrt(1 - a^2)``.
    """
    if z <= 0.0 or a <= 0.0:
        return 0.0
    c2 = 1.0 - a * a
    if c2 <= 0.0:
        return 0.0
    q2 = c2 - z * z
    if q2 <= 1e-12:
        # at (or within 1e-6 of) the tangency z = sqrt(1 - a^2): closed form of the full
        # integral; the remainder is O(q^5). Avoids the ill-conditioned sqrt of a rounded 0.
        return _seg_full(a)
    return _seg_primitive_q(a, z, math.sqrt(q2))


@njit(cache=True)
def _seg_primitive_q(a, z, q):
    """:func:`_seg_primitive` with ``q = sqrt(1 - a^2 - z^2)`` given (``0 < a``, ``0 < z``)."""
    if q <= 1e-6:
        return _seg_full(a)
    c2 = 1.0 - a * a
    at = math.atan2(a, q)       # asin(a / rho), well conditioned
    au = math.atan2(z, q)       # asin(z / c)
    v = z - z * z * z / 3.0
    # I1 = primitive of (1 - z^2) asin(a / rho)
    i1 = v * at - (a / 3.0) * (0.5 * (c2 * au - z * q) - 2.0 * au) \
        - (2.0 / 3.0) * math.atan2(a * z, q)
    return 0.25 * a * (z * q + c2 * au) - 0.5 * (0.5 * _PI * v - i1)


@njit(cache=True)
def _seg_full(a):
    """``_seg_primitive(a, sqrt(1 - a^2))`` in closed form: -pi (1 - a)^2 (a + 2) / 12."""
    return -_PI * (1.0 - a) * (1.0 - a) * (a + 2.0) / 12.0


@njit(cache=True)
def _v_unit(x, y, z):
    """Unit-ball volume inside ``[0, x] x [0, y] x [0, z]`` for ``x, y, z`` in [0, 1]."""
    if x <= 0.0 or y <= 0.0 or z <= 0.0:
        return 0.0
    s = 1.0 - x * x - y * y
    z1 = math.sqrt(s) if s > 0.0 else 0.0
    if z <= z1:
        return x * y * z
    v = x * y * z1 + _quarter_primitive(z) - _quarter_primitive(z1)
    zx = math.sqrt(max(1.0 - x * x, 0.0))
    v += _seg_primitive(x, min(z, zx)) - _seg_primitive(x, z1)
    zy = math.sqrt(max(1.0 - y * y, 0.0))
    v += _seg_primitive(y, min(z, zy)) - _seg_primitive(y, z1)
    return v


@njit(cache=True)
def _clamp_signed(u):
    if u > 1.0:
        return 1.0, 1.0
    if u < -1.0:
        return 1.0, -1.0
    if u < 0.0:
        return -u, -1.0
    return u, 1.0


@njit(cache=True)
def ball_corner_volume(x, y, z):
    """Signed volume of the unit ball inside ``[0, x] x [0, y] x [0, z]`` (any signs).

    Parameters
    ----------
    x, y, z : float
        Corner coordinates in units of the ball radius, centre at the origin.

    Returns
    -------
    float
        ``sign(x) sign(y) sign(z) * vol(ball ∩ box)``; the volume of the ball inside an
        axis-aligned box is the inclusion-exclusion sum of this function at its 8 corners.
    """
    ax, sx = _clamp_signed(x)
    ay, sy = _clamp_signed(y)
    az, sz = _clamp_signed(z)
    return sx * sy * sz * _v_unit(ax, ay, az)


@njit(cache=True)
def sphere_box_fraction(centres, radii, lo, hi):
    """Exact fraction of each sphere's volume inside the box ``[lo, hi]`` (any units).

    Parameters
    ----------
    centres : (N, 3) float64
        Centres, columns in the same axis order as ``lo`` and ``hi``.
    radii : (N,) float64
    lo, hi : (3,) float64
        Box corners.

    Returns
    -------
    (N,) float64 in [0, 1] (1 for a zero radius centre inside the box).
    """
    n = centres.shape[0]
    out = np.empty(n)
    for p in range(n):
        r = radii[p]
        if r <= 0.0:
            inside = True
            for a in range(3):
                if not lo[a] <= centres[p, a] <= hi[a]:
                    inside = False
            out[p] = 1.0 if inside else 0.0
            continue
        u0 = np.empty(3)
        u1 = np.empty(3)
        for a in range(3):
            u0[a] = (lo[a] - centres[p, a]) / r
            u1[a] = (hi[a] - centres[p, a]) / r
        v = 0.0
        for m in range(8):
            x = u1[0] if m & 1 else u0[0]
            y = u1[1] if m & 2 else u0[1]
            z = u1[2] if m & 4 else u0[2]
            sgn = 1.0
            for b in range(3):
                if not (m >> b) & 1:
                    sgn = -sgn
            v += sgn * ball_corner_volume(x, y, z)
        f = v / (4.0 * _PI / 3.0)
        out[p] = min(max(f, 0.0), 1.0)
    return out


@njit(cache=True)
def _axis_range(c, r, lo, hi):
    """Voxel indices [i0, i1) in [lo, hi) whose cells meet the open interval (c-r, c+r)."""
    i0 = int(math.floor(c - r - 0.5)) + 1
    i1 = int(math.ceil(c + r + 0.5))  # exclusive
    if i0 < lo:
        i0 = lo
    if i1 > hi:
        i1 = hi
    return i0, i1


@njit(cache=True)
def _one_sphere(out, oz, oy, ox, cz, cy, cx, r, z_lo, z_hi):
    """Add the partial-volume field of one sphere to ``out`` (rows ``z_lo..z_hi`` only).

    ``out[k, j, i]`` is the voxel at global index ``(oz + k, oy + j, ox + i)``; centre and
    radius in voxels (global coordinates).
    """
    nz, ny, nx = out.shape
    k0, k1 = _axis_range(cz, r, oz + z_lo, oz + z_hi)
    j0, j1 = _axis_range(cy, r, oy, oy + ny)
    i0, i1 = _axis_range(cx, r, ox, ox + nx)
    mz, my, mx = k1 - k0, j1 - j0, i1 - i0
    if mz <= 0 or my <= 0 or mx <= 0:
        return
    inv = 1.0 / r
    r2 = r * r
    r3 = r * r * r
    # corner coordinates (units of r), clamped to [-1, 1], as |u| and sign
    ux = np.empty(mx + 1)
    sx = np.empty(mx + 1)
    dx = np.empty(mx + 1)  # corner offset in voxels, unclamped
    for a in range(mx + 1):
        d = (i0 + a - 0.5) - cx
        dx[a] = d
        ux[a], sx[a] = _clamp_signed(d * inv)
    uy = np.empty(my + 1)
    sy = np.empty(my + 1)
    dy = np.empty(my + 1)
    for a in range(my + 1):
        d = (j0 + a - 0.5) - cy
        dy[a] = d
        uy[a], sy[a] = _clamp_signed(d * inv)
    uz = np.empty(mz + 1)
    sz = np.empty(mz + 1)
    dz = np.empty(mz + 1)
    pz = np.empty(mz + 1)
    for a in range(mz + 1):
        d = (k0 + a - 0.5) - cz
        dz[a] = d
        uz[a], sz[a] = _clamp_signed(d * inv)
        pz[a] = _quarter_primitive(uz[a])
    # per-axis segment tables: S(|u_x|, min(|u_z|, sqrt(1 - u_x^2)))
    tx = np.empty((mx + 1, mz + 1))
    for a in range(mx + 1):
        zc = math.sqrt(max(1.0 - ux[a] * ux[a], 0.0))
        for b in range(mz + 1):
            tx[a, b] = _seg_primitive(ux[a], min(uz[b], zc))
    ty = np.empty((my + 1, mz + 1))
    for a in range(my + 1):
        zc = math.sqrt(max(1.0 - uy[a] * uy[a], 0.0))
        for b in range(mz + 1):
            ty[a, b] = _seg_primitive(uy[a], min(uz[b], zc))
    # column tables over (y corner, x corner)
    z1t = np.empty((my + 1, mx + 1))
    base = np.empty((my + 1, mx + 1))
    for a in range(my + 1):
        for b in range(mx + 1):
            s = 1.0 - ux[b] * ux[b] - uy[a] * uy[a]
            if s > 0.0:
                z1 = math.sqrt(s)
                z1t[a, b] = z1
                # at z1 the chord half-widths are exact: q(x = ux) = uy and q(y = uy) = ux
                base[a, b] = ux[b] * uy[a] * z1 - _quarter_primitive(z1)
                if ux[b] > 0.0 and uy[a] > 0.0:
                    base[a, b] -= _seg_primitive_q(ux[b], z1, uy[a]) \
                        + _seg_primitive_q(uy[a], z1, ux[b])
            else:  # corner column outside the ball: z1 = 0, every primitive is 0 there
                z1t[a, b] = 0.0
                base[a, b] = 0.0
    # corner planes of signed cumulative volumes (unit-ball units), two z planes at a time
    # so the scratch memory is O(r^2), not O(r^3)
    v_lo = np.empty((my + 1, mx + 1))
    v_hi = np.empty((my + 1, mx + 1))
    _corner_plane(v_lo, 0, ux, sx, uy, sy, uz, sz, pz, tx, ty, z1t, base)
    # voxels
    for c in range(mz):
        fz = max(dz[c] * dz[c], dz[c + 1] * dz[c + 1])
        if dz[c] >= 0.0:
            nzd = dz[c] * dz[c]
        elif dz[c + 1] <= 0.0:
            nzd = dz[c + 1] * dz[c + 1]
        else:
            nzd = 0.0
        kk = k0 + c - oz
        _corner_plane(v_hi, c + 1, ux, sx, uy, sy, uz, sz, pz, tx, ty, z1t, base)
        for a in range(my):
            fy = max(dy[a] * dy[a], dy[a + 1] * dy[a + 1])
            if dy[a] >= 0.0:
                nyd = dy[a] * dy[a]
            elif dy[a + 1] <= 0.0:
                nyd = dy[a + 1] * dy[a + 1]
            else:
                nyd = 0.0
            if nzd + nyd >= r2:
                continue
            jj = j0 + a - oy
            for b in range(mx):
                if dx[b] >= 0.0:
                    nxd = dx[b] * dx[b]
                elif dx[b + 1] <= 0.0:
                    nxd = dx[b + 1] * dx[b + 1]
                else:
                    nxd = 0.0
                if nzd + nyd + nxd >= r2:
                    continue
                ii = i0 + b - ox
                fx = max(dx[b] * dx[b], dx[b + 1] * dx[b + 1])
                if fz + fy + fx <= r2:
                    out[kk, jj, ii] += 1.0
                    continue
                f = (v_hi[a + 1, b + 1] - v_hi[a + 1, b] - v_hi[a, b + 1]
                     + v_hi[a, b] - v_lo[a + 1, b + 1] + v_lo[a + 1, b]
                     + v_lo[a, b + 1] - v_lo[a, b]) * r3
                if f > 1.0:
                    f = 1.0
                elif f < 0.0:
                    f = 0.0
                out[kk, jj, ii] += f
        v_lo, v_hi = v_hi, v_lo


@njit(cache=True)
def _corner_plane(v, c, ux, sx, uy, sy, uz, sz, pz, tx, ty, z1t, base):
    """Signed cumulative unit-ball volumes at the corners of z plane ``c`` of a bead."""
    zz = uz[c]
    for a in range(uy.shape[0]):
        yy = uy[a]
        for b in range(ux.shape[0]):
            xx = ux[b]
            if xx <= 0.0 or yy <= 0.0 or zz <= 0.0:
                w = 0.0
            elif zz <= z1t[a, b]:
                w = xx * yy * zz
            else:
                w = base[a, b] + pz[c] + tx[b, c] + ty[a, c]
            v[a, b] = sz[c] * sy[a] * sx[b] * w


@njit(cache=True, parallel=True)
def _add_spheres_kernel(out, oz, oy, ox, centres, radii, n_slabs):
    nz = out.shape[0]
    n = centres.shape[0]
    for s in prange(n_slabs):
        z_lo = (nz * s) // n_slabs
        z_hi = (nz * (s + 1)) // n_slabs
        if z_hi <= z_lo:
            continue
        for p in range(n):
            r = radii[p]
            if r <= 0.0:
                continue
            cz = centres[p, 0]
            if cz + r + 0.5 <= oz + z_lo or cz - r - 0.5 >= oz + z_hi:
                continue
            _one_sphere(out, oz, oy, ox, cz, centres[p, 1], centres[p, 2], r, z_lo, z_hi)


@njit(cache=True, parallel=True)
def _clip_unit(out):
    flat = out.reshape(-1)
    for i in prange(flat.shape[0]):
        if flat[i] > 1.0:
            flat[i] = 1.0


def add_spheres(out, offset, centres, radii, clip=True, n_slabs=None):
    """Add the exact partial-volume field of spheres into a block, in place.

    Parameters
    ----------
    out : (nz, ny, nx) float32 or float64 C-contiguous array
        Block to add into; ``out[k, j, i]`` is the voxel of global index
        ``(offset[0] + k, offset[1] + j, offset[2] + i)``.
    offset : (3,) int
        Global voxel index ``(z, y, x)`` of ``out[0, 0, 0]``.
    centres : (N, 3) float64
        Sphere centres, columns **z, y, x**, in global voxel coordinates.
    radii : (N,) float64
        Radii in voxels.
    clip : bool
        Clip the summed field to 1 (union of overlapping spheres).
    n_slabs : int, optional
        Number of z slabs processed in parallel (default: the numba threads). The result
        does not depend on it: each voxel sums the beads in input order.

    Returns
    -------
    out
    """
    if n_slabs is None:
        # one slab per thread: a bead cut by a slab boundary has its tables built twice
        n_slabs = numba.get_num_threads()
    n_slabs = max(1, min(int(n_slabs), out.shape[0]))
    centres = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    radii = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
    oz, oy, ox = (int(v) for v in offset)
    if centres.shape[0]:
        _add_spheres_kernel(out, oz, oy, ox, centres, radii, n_slabs)
    if clip and out.size:
        _clip_unit(out)
    return out


@njit(cache=True, parallel=True)
def quantise_into(src, dst, lo, hi):
    """``dst[...] = clip(rint(src), lo, hi)`` in one parallel pass (same shapes)."""
    s = src.reshape(-1)
    d = dst.reshape(-1)
    for i in prange(s.shape[0]):
        v = np.rint(s[i])
        if v < lo:
            v = lo
        elif v > hi:
            v = hi
        d[i] = v


# ----------------------------------------------------------------------- 2-D discs (walls)

@njit(cache=True)
def _disc_quadrant(x, y, rho):
    """Area of the disc of radius rho (centre 0) inside ``[0, x] x [0, y]``, x, y >= 0."""
    if x <= 0.0 or y <= 0.0 or rho <= 0.0:
        return 0.0
    if x * x + y * y <= rho * rho:
        return x * y
    xb = min(x, rho)
    if y >= rho:
        xa = 0.0
    else:
        xa = min(math.sqrt(rho * rho - y * y), xb)
    r2 = rho * rho
    hb = 0.5 * (xb * math.sqrt(max(r2 - xb * xb, 0.0)) + r2 * math.asin(min(xb / rho, 1.0)))
    ha = 0.5 * (xa * math.sqrt(max(r2 - xa * xa, 0.0)) + r2 * math.asin(min(xa / rho, 1.0)))
    return y * xa + hb - ha


@njit(cache=True)
def _disc_corner(x, y, rho):
    s = 1.0
    if x < 0.0:
        x = -x
        s = -s
    if y < 0.0:
        y = -y
        s = -s
    return s * _disc_quadrant(x, y, rho)


@njit(cache=True, parallel=True)
def disc_pixel_area(ny, nx, oy, ox, cy, cx, rho):
    """Exact area fraction of each pixel inside a disc.

    Parameters
    ----------
    ny, nx : int
        Shape of the pixel block; pixel ``[j, i]`` has global index ``(oy + j, ox + i)``.
    oy, ox : int
        Global index of pixel ``[0, 0]``.
    cy, cx, rho : float
        Disc centre and radius in voxels.

    Returns
    -------
    (ny, nx) float64 array in [0, 1].
    """
    out = np.zeros((ny, nx))
    for j in prange(ny):
        y0 = oy + j - 0.5 - cy
        y1 = y0 + 1.0
        for i in range(nx):
            x0 = ox + i - 0.5 - cx
            x1 = x0 + 1.0
            nxd = 0.0 if x0 <= 0.0 <= x1 else min(x0 * x0, x1 * x1)
            nyd = 0.0 if y0 <= 0.0 <= y1 else min(y0 * y0, y1 * y1)
            if nxd + nyd >= rho * rho:
                continue
            if max(x0 * x0, x1 * x1) + max(y0 * y0, y1 * y1) <= rho * rho:
                out[j, i] = 1.0
                continue
            a = (_disc_corner(x1, y1, rho) - _disc_corner(x0, y1, rho)
                 - _disc_corner(x1, y0, rho) + _disc_corner(x0, y0, rho))
            out[j, i] = min(max(a, 0.0), 1.0)
    return out


def _interval_overlap(k0, n, lo, hi):
    """Fraction of each voxel ``k0 .. k0+n-1`` (cells [k-0.5, k+0.5)) inside [lo, hi]."""
    k = np.arange(k0, k0 + n, dtype=np.float64)
    return np.clip(np.minimum(k + 0.5, hi) - np.maximum(k - 0.5, lo), 0.0, 1.0)


def add_cylinder_shell(out, offset, center_yx, r_in, r_out, z_floor, z_in, z_top):
    """Add the exact partial volume of a cylindrical container (wall + floor) to a block.

    The container is the solid ``disc(r_out) x [z_floor, z_top]`` minus the cavity
    ``disc(r_in) x [z_in, z_top]`` (axis parallel to z): a side wall of thickness
    ``r_out - r_in`` and a floor of thickness ``z_in - z_floor``. All in voxels, global
    coordinates; ``out`` as in :func:`add_spheres`. Not clipped.
    """
    oz, oy, ox = (int(v) for v in offset)
    nz, ny, nx = out.shape
    cy, cx = (float(v) for v in center_yx)
    a_out = disc_pixel_area(ny, nx, oy, ox, cy, cx, float(r_out))
    a_in = disc_pixel_area(ny, nx, oy, ox, cy, cx, float(r_in))
    f_out = _interval_overlap(oz, nz, z_floor, z_top)
    f_in = _interval_overlap(oz, nz, z_in, z_top)
    for k in range(nz):  # per slice, vectorised over the slice
        if f_out[k] > 0.0:
            sl = f_out[k] * a_out - f_in[k] * a_in
            out[k] += np.clip(sl, 0.0, 1.0).astype(out.dtype, copy=False)
    return out
