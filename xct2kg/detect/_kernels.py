"""Numba kernels of the detector (private): the blurred-ball profile and its radial table,
the forward model, the normal-equation sums of the fit, and the Fourier-space template.

Every kernel sees contiguous arrays of one dtype; the public stages (:mod:`.locate`,
:mod:`.fit`, :mod:`.model`) validate and cast before calling them. Lengths are voxels.

The radial table ``tab`` has shape ``(nw, m, 5)``: rows at ``r = 0, step, 2 step, ...`` of
``(P, dP/dr, dP/dR, dP/ds, dP/dw)`` for ``nw`` directions ``w = cos^2(theta) = dz^2 / r^2``
equally spaced in ``[0, 1]`` (bilinear interpolation in ``(w, r)``). ``nw = 1`` is an
isotropic profile (``dP/dw = 0``); ``m = 0`` means the exact isotropic Gaussian profile
(per-grain radii). Tables for an anisotropic or learned point spread come from
:class:`~xct2kg.detect.psf.PointSpread`.

Every kernel releases the GIL (``nogil``): threads (dask's threaded scheduler) run them at
once. None uses ``fastmath``: numba's freshly compiled and cache-loaded copies of
reassociated sums rounded differently (the bit-identical chunked results across processes
need one rounding). The SIMD comes from loops LLVM vectorises without reassociating
anything: elementwise row loops, and sums kept as ``_LANES`` partial sums per quantity
(by the voxel's position modulo ``_LANES``) added in a fixed order at the end.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_SQRTPI = math.sqrt(math.pi)
_NSIG = 4.0  # profile support: |r - R| < _NSIG * s (tail below 4e-5)
_NSIG_J = 3.0  # Jacobian support: |r - R| < _NSIG_J * s
_TAB_STEP = 1.0 / 128.0  # radial table spacing, voxels (linear interpolation error < 1e-6)


# =========================================================================== the profile

@njit(cache=True, nogil=True)
def _prof(r, R, s):
    """Blurred-ball profile P(r; R, s) (value in [0, 1])."""
    if r < 1e-6:
        r = 1e-6
    a = 1.0 / (_SQRT2 * s)
    u = (R - r) * a
    v = (R + r) * a
    c = s / (r * _SQRT2PI)
    return 0.5 * (math.erf(u) + math.erf(v)) + c * (math.exp(-v * v) - math.exp(-u * u))


@njit(cache=True, nogil=True)
def _prof_d(r, R, s):
    """P and its derivatives dP/dr, dP/dR, dP/ds."""
    if r < 1e-6:
        r = 1e-6
    a = 1.0 / (_SQRT2 * s)
    u = (R - r) * a
    v = (R + r) * a
    eu = math.exp(-u * u)
    ev = math.exp(-v * v)
    c = s / (r * _SQRT2PI)
    p = 0.5 * (math.erf(u) + math.erf(v)) + c * (ev - eu)
    k = 1.0 / (s * _SQRT2PI)
    q = s * s / (r * r)
    dr = k * (-(R / r + q) * ev + (q - R / r) * eu)
    dR = (R / r) * k * (eu - ev)
    ds = -(u * eu + v * ev) / (s * _SQRTPI) + (c / s) * (ev - eu) \
        + (c / s) * 2.0 * (v * v * ev - u * u * eu)
    return p, dr, dR, ds


@njit(cache=True, nogil=True)
def _make_table(R, s, step):
    """Isotropic rows (P, dP/dr, dP/dR, dP/ds, 0) at r = 0, step, ... past R + _NSIG s,
    shape (1, m, 5)."""
    m = int(math.ceil((R + _NSIG * s + 2.0) / step)) + 2
    tab = np.zeros((1, m, 5))
    for k in range(m):
        p, dr, dR, ds = _prof_d(k * step, R, s)
        tab[0, k, 0] = p
        tab[0, k, 1] = dr
        tab[0, k, 2] = dR
        tab[0, k, 3] = ds
    return tab


@njit(cache=True, nogil=True)
def _make_table_aniso(R, s, ratio, nw, step, xg, wg):
    """Rows for a ball blurred by a Gaussian of width ``s`` in-plane and ``ratio * s`` along
    z, at ``nw`` directions ``w = cos^2(theta)`` in [0, 1]; shape (nw, m, 5).

    The anisotropic blur is the isotropic one of the narrower width (analytic profile)
    followed by the extra Gaussian along z (``ratio > 1``) or in-plane (``ratio < 1``), of
    width ``s |ratio^2 - 1|^(1/2)``, integrated by Gauss-Hermite quadrature (nodes ``xg``,
    weights ``wg`` summing to 1, for the standard normal). Columns P, dP/dR, dP/ds come
    from the quadrature; dP/dr and dP/dw are the table's own differences (consistent with
    its bilinear interpolation). Support: ``R + _NSIG * s * max(ratio, 1)``.
    """
    smax = s * max(ratio, 1.0)
    m = int(math.ceil((R + _NSIG * smax) / step)) + 2  # support (m - 2) step: _support
    tab = np.zeros((nw, m, 5))
    ng = xg.shape[0]
    if ratio >= 1.0:
        s0 = s
        ds0 = 1.0
        c = math.sqrt(ratio * ratio - 1.0)
    else:
        s0 = ratio * s
        ds0 = ratio
        c = math.sqrt(1.0 - ratio * ratio)
    se = s * c
    kin = int((R - _NSIG * smax) / step) - 2
    for q in range(nw):
        w = q / (nw - 1.0) if nw > 1 else 0.0
        cw = math.sqrt(w)
        sw = math.sqrt(max(1.0 - w, 0.0))
        for k in range(m):
            if k < kin:
                tab[q, k, 0] = 1.0
                continue
            r = k * step
            z = r * cw
            rho = r * sw
            p = 0.0
            dR = 0.0
            ds = 0.0
            if ratio >= 1.0:
                for a in range(ng):
                    zz = z + se * xg[a]
                    rr = math.sqrt(rho * rho + zz * zz)
                    pv, dr1, dR1, ds1 = _prof_d(rr, R, s0)
                    p += wg[a] * pv
                    dR += wg[a] * dR1
                    ds += wg[a] * (ds1 * ds0 + dr1 * zz * xg[a] * c / max(rr, 1e-9))
            else:
                for a in range(ng):
                    for b in range(ng):
                        xx = rho + se * xg[a]
                        yy = se * xg[b]
                        rr = math.sqrt(xx * xx + yy * yy + z * z)
                        wt = wg[a] * wg[b]
                        pv, dr1, dR1, ds1 = _prof_d(rr, R, s0)
                        p += wt * pv
                        dR += wt * dR1
                        ds += wt * (ds1 * ds0 + dr1 * (xx * xg[a] + yy * xg[b]) * c
                                    / max(rr, 1e-9))
            tab[q, k, 0] = p
            tab[q, k, 2] = dR
            tab[q, k, 3] = ds
    for q in range(nw):
        for k in range(m):
            if k == 0:
                tab[q, k, 1] = (tab[q, 1, 0] - tab[q, 0, 0]) / step
            elif k == m - 1:
                tab[q, k, 1] = (tab[q, k, 0] - tab[q, k - 1, 0]) / step
            else:
                tab[q, k, 1] = (tab[q, k + 1, 0] - tab[q, k - 1, 0]) / (2.0 * step)
            if nw > 1:
                dw = 1.0 / (nw - 1.0)
                if q == 0:
                    tab[q, k, 4] = (tab[1, k, 0] - tab[0, k, 0]) / dw
                elif q == nw - 1:
                    tab[q, k, 4] = (tab[q, k, 0] - tab[q - 1, k, 0]) / dw
                else:
                    tab[q, k, 4] = (tab[q + 1, k, 0] - tab[q - 1, k, 0]) / (2.0 * dw)
    return tab


@njit(cache=True, nogil=True)
def _bil(tab, q, k, c, c00, c01, c10, c11):
    """Bilinear combination of column c at rows (q, k), (q, k + 1), (q + 1, k), (q + 1, k + 1)."""
    return (c00 * tab[q, k, c] + c01 * tab[q, k + 1, c] + c10 * tab[q + 1, k, c]
            + c11 * tab[q + 1, k + 1, c])


@njit(cache=True, nogil=True)
def _lookup(tab, inv_step, r, w, R, s):
    """P, dP/dr, dP/dR, dP/ds, dP/dw at (r, w): interpolated from ``tab`` or, if it is
    empty, the exact isotropic profile."""
    m = tab.shape[1]
    if m == 0:
        p, dr, dR, ds = _prof_d(r, R, s)
        return p, dr, dR, ds, 0.0
    x = r * inv_step
    k = int(x)
    if k >= m - 1:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    f = x - k
    g = 1.0 - f
    nw = tab.shape[0]
    if nw == 1:
        return (g * tab[0, k, 0] + f * tab[0, k + 1, 0], g * tab[0, k, 1] + f * tab[0, k + 1, 1],
                g * tab[0, k, 2] + f * tab[0, k + 1, 2], g * tab[0, k, 3] + f * tab[0, k + 1, 3],
                0.0)
    y = w * (nw - 1)
    q = int(y)
    if q > nw - 2:
        q = nw - 2
    h = y - q
    c00 = g * (1.0 - h)
    c01 = f * (1.0 - h)
    c10 = g * h
    c11 = f * h
    o0 = _bil(tab, q, k, 0, c00, c01, c10, c11)
    o1 = _bil(tab, q, k, 1, c00, c01, c10, c11)
    o2 = _bil(tab, q, k, 2, c00, c01, c10, c11)
    o3 = _bil(tab, q, k, 3, c00, c01, c10, c11)
    o4 = _bil(tab, q, k, 4, c00, c01, c10, c11)
    return o0, o1, o2, o3, o4


@njit(cache=True, nogil=True)
def _lookup_dr(tab, inv_step, r, w, R, s):
    """dP/dr and dP/dw at (r, w) (interpolated, or exact for an empty table)."""
    m = tab.shape[1]
    if m == 0:
        return _prof_d(r, R, s)[1], 0.0
    x = r * inv_step
    k = int(x)
    if k >= m - 1:
        return 0.0, 0.0
    f = x - k
    nw = tab.shape[0]
    if nw == 1:
        return (1.0 - f) * tab[0, k, 1] + f * tab[0, k + 1, 1], 0.0
    y = w * (nw - 1)
    q = int(y)
    if q > nw - 2:
        q = nw - 2
    h = y - q
    c00 = (1.0 - f) * (1.0 - h)
    c01 = f * (1.0 - h)
    c10 = (1.0 - f) * h
    c11 = f * h
    o1 = _bil(tab, q, k, 1, c00, c01, c10, c11)
    o4 = _bil(tab, q, k, 4, c00, c01, c10, c11)
    return o1, o4


@njit(cache=True, nogil=True)
def _lookup_p(tab, inv_step, r, w, R, s):
    m = tab.shape[1]
    if m == 0:
        return _prof(r, R, s)
    x = r * inv_step
    k = int(x)
    if k >= m - 1:
        return 0.0
    f = x - k
    nw = tab.shape[0]
    if nw == 1:
        return (1.0 - f) * tab[0, k, 0] + f * tab[0, k + 1, 0]
    y = w * (nw - 1)
    q = int(y)
    if q > nw - 2:
        q = nw - 2
    h = y - q
    return ((1.0 - f) * (1.0 - h) * tab[q, k, 0] + f * (1.0 - h) * tab[q, k + 1, 0]
            + (1.0 - f) * h * tab[q + 1, k, 0] + f * h * tab[q + 1, k + 1, 0])


@njit(cache=True, nogil=True)
def _support(tab, inv_step, R, s):
    """Outer radius of the profile: the table's end, or R + _NSIG s for the exact profile."""
    if tab.shape[1] == 0:
        return R + _NSIG * s
    return (tab.shape[1] - 2) / inv_step


# =========================================================================== model and fit sums

@njit(cache=True, nogil=True)
def _span(c, ext, n):
    lo = int(math.ceil(c - ext))
    hi = int(math.floor(c + ext))
    if lo < 0:
        lo = 0
    if hi > n - 1:
        hi = n - 1
    return lo, hi


@njit(cache=True, inline='always')
def _misses(cz, R, s, tab, inv_step, z0, z1):
    """True when a sphere at height ``cz`` cannot reach rows z0..z1-1 (a bound on the
    reach of :func:`_add_one`, tested before the call: most grains miss most slabs)."""
    ext = max(R + _NSIG * s, _support(tab, inv_step, R, s))
    return cz + ext < z0 - 1.0 or cz - ext > z1


@njit(cache=True, parallel=True, nogil=True)
def _model_kernel(n0, n1, n2, cen, rad, s, alive, nslab, tab, inv_step):
    out = np.zeros((n0, n1, n2), np.float32)
    npart = cen.shape[0]
    for sl in prange(nslab):
        z0 = (n0 * sl) // nslab
        z1 = (n0 * (sl + 1)) // nslab
        for p in range(npart):
            if not alive[p] or _misses(cen[p, 0], rad[p], s, tab, inv_step, z0, z1):
                continue
            _add_one(out, out, out, z0, z1, cen[p, 0], cen[p, 1], cen[p, 2], rad[p], s, False,
                     tab, inv_step)
    return out


@njit(cache=True, nogil=True)
def _model_serial(n0, n1, n2, cen, rad, s, alive, tab, inv_step):
    """:func:`_model_kernel` with one slab, on the calling thread (no prange: for small
    volumes, single slices, rendered on several Python threads at once); the same bits."""
    out = np.zeros((n0, n1, n2), np.float32)
    for p in range(cen.shape[0]):
        if not alive[p] or _misses(cen[p, 0], rad[p], s, tab, inv_step, 0, n0):
            continue
        _add_one(out, out, out, 0, n0, cen[p, 0], cen[p, 1], cen[p, 2], rad[p], s, False,
                 tab, inv_step)
    return out


@njit(cache=True, parallel=True, nogil=True)
def _update_model_kernel(S, old, new, rad, s, sub, add, nslab, tab, inv_step):
    """In place: S -= P(old_p) where sub[p], S += P(new_p) where add[p] (slab-parallel)."""
    n0 = S.shape[0]
    npart = old.shape[0]
    for sl in prange(nslab):
        z0 = (n0 * sl) // nslab
        z1 = (n0 * (sl + 1)) // nslab
        for p in range(npart):
            if sub[p] and not _misses(old[p, 0], rad[p], s, tab, inv_step, z0, z1):
                _add_one(S, S, S, z0, z1, old[p, 0], old[p, 1], old[p, 2], rad[p], s, False,
                         tab, inv_step, -1.0)
            if add[p] and not _misses(new[p, 0], rad[p], s, tab, inv_step, z0, z1):
                _add_one(S, S, S, z0, z1, new[p, 0], new[p, 1], new[p, 2], rad[p], s, False,
                         tab, inv_step, 1.0)


@njit(cache=True, inline='always')
def _iso_row_d(Sf, o, JRf, Jsf, oj, xb, n, tab0):
    """One row of :func:`_add_one` with derivatives, isotropic table ``tab0`` (m, 5): adds
    P, dP/dR, dP/ds at the table coordinates ``xb[:n]`` (r / step; -1 in the core, P = 1)
    to ``Sf[o:o + n]``, ``JRf[oj:oj + n]``, ``Jsf[oj:oj + n]`` (flat arrays). Unsigned
    indices: no negative-index wraparound in the loop."""
    mq = tab0.shape[0] - 2
    for u in range(np.uint64(n)):
        x = xb[u]
        if x < 0.0:
            Sf[o + u] += 1.0
            JRf[oj + u] += 0.0
            Jsf[oj + u] += 0.0
            continue
        q = min(int(x), mq)  # r < ext <= the table's end
        f = x - q
        g = 1.0 - f
        qa = np.uint64(q)
        qb = qa + np.uint64(1)
        Sf[o + u] += g * tab0[qa, 0] + f * tab0[qb, 0]
        JRf[oj + u] += g * tab0[qa, 2] + f * tab0[qb, 2]
        Jsf[oj + u] += g * tab0[qa, 3] + f * tab0[qb, 3]


@njit(cache=True, inline='always')
def _iso_row(Sf, o, xb, n, tab0, w):
    """One row of :func:`_add_one` without derivatives (weight ``w``): see
    :func:`_iso_row_d`."""
    mq = tab0.shape[0] - 2
    for u in range(np.uint64(n)):
        x = xb[u]
        if x < 0.0:
            Sf[o + u] += w * 1.0
            continue
        q = min(int(x), mq)
        f = x - q
        g = 1.0 - f
        qa = np.uint64(q)
        qb = qa + np.uint64(1)
        Sf[o + u] += w * (g * tab0[qa, 0] + f * tab0[qb, 0])


@njit(cache=True, nogil=True)
def _add_one(S, JR, Js, z0, z1, cz, cy, cx, R, s, deriv, tab, inv_step, w=1.0):
    """Add one sphere's profile to rows z0..z1-1 of S (and dP/dR, dP/ds to the slab
    buffers JR, Js, indexed from z0, when ``deriv``)."""
    n0, n1, n2 = S.shape
    ext = min(R + _NSIG * s, _support(tab, inv_step, R, s)) if tab.shape[0] == 1 else \
        _support(tab, inv_step, R, s)
    ext2 = ext * ext
    inner = R - (ext - R)
    inner2 = inner * inner if inner > 0.0 else -1.0
    aniso = tab.shape[0] > 1
    iso = tab.shape[0] == 1 and tab.shape[1] > 0
    k0, k1 = _span(cz, ext, n0)
    if k0 < z0:
        k0 = z0
    if k1 > z1 - 1:
        k1 = z1 - 1
    if k0 > k1:
        return
    j0, j1 = _span(cy, ext, n1)
    # row buffer of the table coordinate r / step (isotropic path)
    xb = np.empty(int(2.0 * ext) + 3 if iso else 0)
    tab0 = tab[0]
    # flat views, unsigned offsets: no negative-index wraparound in the row loops
    Sf = S.reshape(S.size)
    JRf = JR.reshape(JR.size)
    Jsf = Js.reshape(Js.size)
    for k in range(k0, k1 + 1):
        dz2 = (k - cz) * (k - cz)
        for j in range(j0, j1 + 1):
            d2 = dz2 + (j - cy) * (j - cy)
            if d2 >= ext2:
                continue
            h = math.sqrt(ext2 - d2)
            i0, i1 = _span(cx, h, n2)
            if iso:
                # isotropic table: the square roots first, in a loop without loads (LLVM
                # vectorises it; elementwise, so the same bits), -1 marks the core
                n = i1 - i0 + 1
                for v in range(n):
                    dx = (i0 + v) - cx
                    r2 = d2 + dx * dx
                    xb[v] = math.sqrt(r2) * inv_step if r2 >= inner2 else -1.0
                o = np.uint64((k * n1 + j) * n2 + i0)
                if deriv:
                    oj = np.uint64(((k - z0) * n1 + j) * n2 + i0)
                    _iso_row_d(Sf, o, JRf, Jsf, oj, xb, n, tab0)
                else:
                    _iso_row(Sf, o, xb, n, tab0, w)
                continue
            for i in range(i0, i1 + 1):
                r2 = d2 + (i - cx) * (i - cx)
                if r2 < inner2:
                    S[k, j, i] += w
                    continue
                # the direction w only for a direction-dependent table (nw > 1)
                wz = dz2 / r2 if r2 > 1e-12 and aniso else 0.0
                if deriv:
                    p, dr, dR, ds, dw = _lookup(tab, inv_step, math.sqrt(r2), wz, R, s)
                    S[k, j, i] += p
                    JR[k - z0, j, i] += dR
                    Js[k - z0, j, i] += ds
                else:
                    S[k, j, i] += w * _lookup_p(tab, inv_step, math.sqrt(r2), wz, R, s)


@njit(cache=True, nogil=True)
def _slab_sums(img, S, JR, Js, wmask, z0, z1, b, D, use_mask):
    """The 16 sums of :func:`_model_sums_kernel` over rows z0..z1-1 (``JR``, ``Js`` indexed
    from z0); masked voxels weigh 0.

    No ``fastmath`` (numba's freshly compiled and cache-loaded copies of reassociated sums
    rounded differently, so a dask worker or a second CLI process and the first run
    differed in the last bits: the bit-identical chunked results across schedulers and
    after ``--resume`` need a fixed order). The sums are blocked instead: ``_LANES``
    partial sums per quantity by the voxel's x modulo ``_LANES``, updated elementwise
    (LLVM vectorises that without reassociating anything), then added in lane order.
    """
    n0, n1, n2 = img.shape
    acc = np.zeros(16 * _LANES)
    imf = img.reshape(img.size)
    sf = S.reshape(S.size)
    rf = JR.reshape(JR.size)
    jf = Js.reshape(Js.size)
    wf = wmask.reshape(wmask.size)
    for k in range(z0, z1):
        for j in range(n1):
            o = np.uint64((k * n1 + j) * n2)
            oj = np.uint64(((k - z0) * n1 + j) * n2)
            for c0 in range(0, n2, _LANES):
                nl = np.uint64(min(_LANES, n2 - c0))
                cu = np.uint64(c0)
                if use_mask:
                    for lu in range(nl):
                        v = o + cu + lu
                        vj = oj + cu + lu
                        _sum16(acc, lu, float(wf[v]), float(sf[v]), float(imf[v]),
                               float(rf[vj]), float(jf[vj]), b, D)
                else:
                    for lu in range(nl):
                        v = o + cu + lu
                        vj = oj + cu + lu
                        _sum16(acc, lu, 1.0, float(sf[v]), float(imf[v]), float(rf[vj]),
                               float(jf[vj]), b, D)
    t = _lane_total(acc, 16)
    return (t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10], t[11], t[12],
            t[13], t[14], t[15])


@njit(cache=True, inline='always')
def _sum16(acc, lu, w, s0, i0, r0, j0, b, D):
    """Add one voxel's 16 terms of :func:`_slab_sums` to lane ``lu`` of ``acc``."""
    sv = s0 * w
    iv = i0 * w
    jr = r0 * w
    js = j0 * w
    e = iv - (b + D * sv) * w
    acc[lu] += w
    acc[lu + np.uint64(1 * _LANES)] += sv
    acc[lu + np.uint64(2 * _LANES)] += sv * sv
    acc[lu + np.uint64(3 * _LANES)] += iv
    acc[lu + np.uint64(4 * _LANES)] += iv * sv
    acc[lu + np.uint64(5 * _LANES)] += iv * iv
    acc[lu + np.uint64(6 * _LANES)] += e * jr
    acc[lu + np.uint64(7 * _LANES)] += e * js
    acc[lu + np.uint64(8 * _LANES)] += jr * jr
    acc[lu + np.uint64(9 * _LANES)] += js * js
    acc[lu + np.uint64(10 * _LANES)] += jr * js
    acc[lu + np.uint64(11 * _LANES)] += sv * jr
    acc[lu + np.uint64(12 * _LANES)] += sv * js
    acc[lu + np.uint64(13 * _LANES)] += jr
    acc[lu + np.uint64(14 * _LANES)] += js
    acc[lu + np.uint64(15 * _LANES)] += e * e


@njit(cache=True, parallel=True, nogil=True)
def _model_sums_kernel(img, cen, rad, s, alive, nslab, a, b, tab, inv_step, wmask,
                       gmask):
    """Model S = sum_i P_i and the exact normal-equation sums of the global parameters.

    With e = I - b - D S (D = a - b), J_a = S, J_b = 1 - S, J_R = D sum_i dP_i/dR,
    J_s = D sum_i dP_i/ds. Returns S and the per-slab-summed vector
    [n, sum S, sum S^2, sum I, sum I S, sum I^2, sum e jR, sum e js, sum jR^2, sum js^2,
     sum jR js, sum S jR, sum S js, sum jR, sum js, sum e^2] with jR, js the undimensioned
    sums of dP/dR, dP/ds (multiply by D for J).
    """
    n0, n1, n2 = img.shape
    S = np.zeros((n0, n1, n2), np.float32)
    npart = cen.shape[0]
    acc = np.zeros((nslab, 16))
    D = a - b
    for sl in prange(nslab):
        z0 = (n0 * sl) // nslab
        z1 = (n0 * (sl + 1)) // nslab
        if z1 <= z0:
            continue
        JR = np.zeros((z1 - z0, n1, n2), np.float32)
        Js = np.zeros((z1 - z0, n1, n2), np.float32)
        for p in range(npart):
            if not alive[p] or _misses(cen[p, 0], rad[p], s, tab, inv_step, z0, z1):
                continue
            _add_one(S, JR, Js, z0, z1, cen[p, 0], cen[p, 1], cen[p, 2], rad[p], s, gmask[p],
                     tab, inv_step)
        t = _slab_sums(img, S, JR, Js, wmask, z0, z1, b, D, wmask.shape[0] == n0)
        for u in range(16):
            acc[sl, u] = t[u]
    return S, acc.sum(axis=0)


_LANES = 16  # partial sums per quantity in the blocked sums (fixed: the rounding is fixed)


@njit(cache=True, inline='always')
def _gn_grain_rows(img, S, wmask, use_mask, cz, cy, cx, ext2, inner2, outer2, rq2, k0, k1,
                   j0, j1, tab, inv_step, b, D, final):
    """Lane sums of one grain's window: the body of :func:`_gn_grain_fast` (``final`` False:
    9 centre sums) and :func:`_gn_grain_final` (``final`` True: 17 sums with the radius
    column and the residuals). ``final`` is a constant in each caller (inlined: LLVM drops
    the other path), so each keeps its own loops.

    Deterministic SIMD without ``fastmath`` (reassociated sums rounded differently in
    numba's freshly compiled and cache-loaded copies, which broke the bit-identical
    chunked results across processes): each row in three loops -- the radii (no loads),
    the table reads (scalar: the table could alias the buffers), and the sums, which go
    to ``_LANES`` partial sums per quantity by the voxel's position in its row (``l %
    _LANES``), elementwise, so LLVM vectorises them and the rounding is that of the source
    order; the partial sums are added in a fixed order at the end.

    Sum layout (``_LANES`` lanes each): 0-8 the centre sums zz, zy, zx, yy, yx, xx, ze,
    ye, xe; with ``final`` 9-13 zR, yR, xR, RR, Re and 14-16 sum e^2, voxel count and
    masked-voxel count within ``rq2``.
    """
    n0, n1, n2 = img.shape
    mq = tab.shape[1] - 2
    tab0 = tab[0]
    nmax = int(math.sqrt(max(ext2, 0.0)) * 2.0) + 3
    nq = 17 if final else 9
    xb = np.empty(nmax)
    rb = np.empty(nmax)
    fb = np.empty(nmax)
    qb = np.empty(nmax if final else 0)
    gb = np.empty(nmax if final else 0)
    acc = np.zeros(nq * _LANES)
    imf = img.reshape(img.size)
    sf = S.reshape(S.size)
    wf = wmask.reshape(wmask.size)
    nD = -D
    for k in range(k0, k1 + 1):
        dz = k - cz
        for j in range(j0, j1 + 1):
            dy = j - cy
            d2 = dz * dz + dy * dy
            if d2 >= ext2:
                continue
            h = math.sqrt(ext2 - d2)
            i0, i1 = _span(cx, h, n2)
            n = i1 - i0 + 1
            # 1: table coordinate, shell weight / r, residual weight (no loads: vectorised)
            for v in range(n):
                dx = (i0 + v) - cx
                r2 = d2 + dx * dx
                r = math.sqrt(r2)
                xb[v] = r * inv_step
                shell = 1.0 if (r2 >= inner2 and r2 < outer2) else 0.0
                rb[v] = shell / max(r, 1e-6)
                if final:
                    qb[v] = shell + (2.0 if r2 < rq2 else 0.0)
            # 2: -D dP/dr / r (and D dP/dR) from the table (scalar gathers)
            for v in range(n):
                x = xb[v]
                q = min(int(x), mq)  # r < R + 3 s: inside the table
                f = x - q
                qa = np.uint64(q)
                qc = qa + np.uint64(1)
                fb[v] = nD * ((1.0 - f) * tab0[qa, 1] + f * tab0[qc, 1]) * rb[v]
                if final:
                    gb[v] = D * ((1.0 - f) * tab0[qa, 2] + f * tab0[qc, 2]) * (qb[v] % 2.0)
            # 3: the sums, blocked by lanes (vectorised)
            o = np.uint64((k * n1 + j) * n2 + i0)
            for c0 in range(0, n, _LANES):
                nl = min(_LANES, n - c0)
                cu = np.uint64(c0)
                for lu in range(np.uint64(nl)):
                    v = o + cu + lu
                    w = float(wf[v]) if use_mask else 1.0
                    fr = fb[cu + lu] * w
                    e = float(imf[v]) - b - D * float(sf[v])
                    dx = float((i0 + c0) + np.int64(lu)) - cx
                    jz = fr * dz
                    jy = fr * dy
                    jx = fr * dx
                    acc[lu] += jz * jz
                    acc[lu + np.uint64(1 * _LANES)] += jz * jy
                    acc[lu + np.uint64(2 * _LANES)] += jz * jx
                    acc[lu + np.uint64(3 * _LANES)] += jy * jy
                    acc[lu + np.uint64(4 * _LANES)] += jy * jx
                    acc[lu + np.uint64(5 * _LANES)] += jx * jx
                    acc[lu + np.uint64(6 * _LANES)] += jz * e
                    acc[lu + np.uint64(7 * _LANES)] += jy * e
                    acc[lu + np.uint64(8 * _LANES)] += jx * e
                    if final:
                        jR = gb[cu + lu] * w
                        rw = 1.0 if qb[cu + lu] >= 2.0 else 0.0
                        acc[lu + np.uint64(9 * _LANES)] += jz * jR
                        acc[lu + np.uint64(10 * _LANES)] += jy * jR
                        acc[lu + np.uint64(11 * _LANES)] += jx * jR
                        acc[lu + np.uint64(12 * _LANES)] += jR * jR
                        acc[lu + np.uint64(13 * _LANES)] += jR * e
                        acc[lu + np.uint64(14 * _LANES)] += (rw * w) * (e * e)
                        acc[lu + np.uint64(15 * _LANES)] += rw * w
                        acc[lu + np.uint64(16 * _LANES)] += rw * (1.0 - w)
    return _lane_total(acc, nq)


@njit(cache=True, nogil=True)
def _gn_grain_fast(img, S, wmask, use_mask, cz, cy, cx, ext2, inner2, outer2, k0, k1, j0, j1,
                   tab, inv_step, b, D):
    """Centre sums (H 3x3 upper, g: zz, zy, zx, yy, yx, xx, ze, ye, xe) of one grain's
    shell: the isotropic fast path of :func:`_gn_kernel` (centre columns only, no
    residuals); voxels outside the shell or masked weigh 0. Loops: :func:`_gn_grain_rows`.
    """
    return _gn_grain_rows(img, S, wmask, use_mask, cz, cy, cx, ext2, inner2, outer2, 0.0, k0,
                          k1, j0, j1, tab, inv_step, b, D, False)


@njit(cache=True, nogil=True)
def _gn_grain_final(img, S, wmask, use_mask, cz, cy, cx, ext2, inner2, outer2, rq2, k0, k1,
                    j0, j1, tab, inv_step, b, D):
    """Centre and radius sums (H 4x4 upper, g) and the residual sums (sum e^2, voxel and
    masked-voxel counts within ``rq2``) of one grain: the isotropic fast path of
    :func:`_gn_kernel` with ``want_res`` and ``with_r`` (the quality pass). The same
    per-voxel terms as the general path; order of the 17 sums and loops:
    :func:`_gn_grain_rows`."""
    return _gn_grain_rows(img, S, wmask, use_mask, cz, cy, cx, ext2, inner2, outer2, rq2, k0,
                          k1, j0, j1, tab, inv_step, b, D, True)


@njit(cache=True, nogil=True)
def _lane_total(acc, nq):
    """Totals of ``nq`` quantities of ``_LANES`` partial sums each, added in lane order."""
    out = np.zeros(nq)
    for u in range(nq):
        t = 0.0
        for v in range(_LANES):
            t += acc[u * _LANES + v]
        out[u] = t
    return out


@njit(cache=True, nogil=True)
def _tile_order(cen, side):
    """Grains ordered by tiles of ``side`` voxels in (z, y), then x: consecutive grains'
    windows overlap, so they share cache lines (the order changes no result)."""
    n = cen.shape[0]
    key = np.empty(n, np.float64)
    for p in range(n):
        tz = math.floor(cen[p, 0] / side)
        ty = math.floor(cen[p, 1] / side)
        key[p] = (tz * 4096.0 + ty) * 65536.0 + cen[p, 2]
    return np.argsort(key)


@njit(cache=True, parallel=True, nogil=True)
def _gn_kernel(img, S, cen, rad, s, a, b, alive, res_ext, tab, inv_step, want_res,
               with_r, wmask):
    """Per-grain Gauss-Newton normal equations against the full-model residual.

    With e = I - b - D S (D = a - b) on grain p's window and local parameters
    u = (cz, cy, cx, R_p), globals v = (a, b, R, s):

    Returns
    -------
    H : (N, 4, 4)  sum J_u J_u^T
    g : (N, 4)     sum J_u e
    Q : (N, 3)     sum e^2, voxel count and masked-voxel count within R_p + res_ext of the
                   centre (when ``want_res``)

    Voxels where ``wmask`` is 0 are left out (``wmask`` of shape (0, 0, 0): none).
    """
    n0, n1, n2 = img.shape
    npart = cen.shape[0]
    H = np.zeros((npart, 4, 4))
    g = np.zeros((npart, 4))
    Q = np.zeros((npart, 3))
    use_mask = wmask.shape[0] == n0
    D = a - b
    # grains in tiles of (z, y): neighbouring windows share cache lines (each grain's sums
    # are its own, so the order changes no result)
    order = _tile_order(cen, 2.0 * (float(rad.max()) if npart else 1.0))
    # isotropic table, centre columns only, no residuals (every iteration of a common-radius
    # fit): a branch-free row loop without the direction terms (dP/dw = 0)
    fast = tab.shape[0] == 1 and tab.shape[1] > 0 and not want_res and not with_r
    # the same with the radius column and the residuals (the quality pass)
    fast_final = tab.shape[0] == 1 and tab.shape[1] > 0 and want_res and with_r
    for q in prange(npart):
        p = order[q]
        if not alive[p]:
            continue
        cz = cen[p, 0]
        cy = cen[p, 1]
        cx = cen[p, 2]
        R = rad[p]
        # derivatives beyond 3 s carry < 3e-5 of the information: skip them
        sj = _NSIG_J * s if tab.shape[0] == 1 else \
            (_support(tab, inv_step, R, s) - R) * (_NSIG_J / _NSIG)
        ext = max(R + sj, R + res_ext) if want_res else R + sj
        ext2 = ext * ext
        outer2 = (R + sj) * (R + sj)
        inner = R - sj
        inner2 = inner * inner if inner > 0.0 else -1.0
        rq2 = (R + res_ext) * (R + res_ext)
        k0, k1 = _span(cz, ext, n0)
        j0, j1 = _span(cy, ext, n1)
        h00 = h01 = h02 = h03 = h11 = h12 = h13 = h22 = h23 = h33 = 0.0
        g0 = g1 = g2 = g3 = 0.0
        e2 = 0.0
        ne = 0.0
        nm = 0.0
        if fast:
            t = _gn_grain_fast(img, S, wmask, use_mask, cz, cy, cx, ext2, inner2, outer2, k0,
                               k1, j0, j1, tab, inv_step, b, D)
            h00, h01, h02, h11, h12, h22, g0, g1, g2 = (t[0], t[1], t[2], t[3], t[4], t[5],
                                                        t[6], t[7], t[8])
            k1 = k0 - 1  # done: no row loop below
        elif fast_final:
            t = _gn_grain_final(img, S, wmask, use_mask, cz, cy, cx, ext2, inner2, outer2,
                                rq2, k0, k1, j0, j1, tab, inv_step, b, D)
            (h00, h01, h02, h11, h12, h22, g0, g1, g2, h03, h13, h23, h33, g3, e2, ne,
             nm) = (t[0], t[1], t[2], t[3], t[4], t[5], t[6], t[7], t[8], t[9], t[10], t[11],
                    t[12], t[13], t[14], t[15], t[16])
            k1 = k0 - 1
        for k in range(k0, k1 + 1):
            dz = k - cz
            for j in range(j0, j1 + 1):
                dy = j - cy
                d2 = dz * dz + dy * dy
                if d2 >= ext2:
                    continue
                h = math.sqrt(ext2 - d2)
                i0, i1 = _span(cx, h, n2)
                for i in range(i0, i1 + 1):
                    dx = i - cx
                    r2 = d2 + dx * dx
                    if use_mask and wmask[k, j, i] == 0:
                        if r2 < rq2 and want_res:
                            nm += 1.0
                        continue
                    if r2 < rq2 and want_res:
                        ev = float(img[k, j, i]) - b - D * float(S[k, j, i])
                        e2 += ev * ev
                        ne += 1.0
                    if r2 < inner2 or r2 >= outer2:
                        continue
                    e = float(img[k, j, i]) - b - D * float(S[k, j, i])
                    r = math.sqrt(r2)
                    rr = max(r2, 1e-12)
                    wz = dz * dz / rr
                    if with_r:
                        pv, dr, dR, ds, dw = _lookup(tab, inv_step, r, wz, R, s)
                        jR = D * dR
                    else:  # centre columns only
                        dr, dw = _lookup_dr(tab, inv_step, r, wz, R, s)
                        jR = 0.0
                    f = -D * dr / max(r, 1e-6)   # d model / d c = D dP/dr (c - x) / r
                    # + D dP/dw dw/dc with w = dz^2 / r^2
                    fw = 2.0 * D * dw / rr
                    jz = f * dz - fw * dz * (1.0 - wz)
                    jy = f * dy + fw * wz * dy
                    jx = f * dx + fw * wz * dx
                    h00 += jz * jz
                    h01 += jz * jy
                    h02 += jz * jx
                    h03 += jz * jR
                    h11 += jy * jy
                    h12 += jy * jx
                    h13 += jy * jR
                    h22 += jx * jx
                    h23 += jx * jR
                    h33 += jR * jR
                    g0 += jz * e
                    g1 += jy * e
                    g2 += jx * e
                    g3 += jR * e
        H[p, 0, 0] = h00
        H[p, 0, 1] = H[p, 1, 0] = h01
        H[p, 0, 2] = H[p, 2, 0] = h02
        H[p, 0, 3] = H[p, 3, 0] = h03
        H[p, 1, 1] = h11
        H[p, 1, 2] = H[p, 2, 1] = h12
        H[p, 1, 3] = H[p, 3, 1] = h13
        H[p, 2, 2] = h22
        H[p, 2, 3] = H[p, 3, 2] = h23
        H[p, 3, 3] = h33
        g[p, 0] = g0
        g[p, 1] = g1
        g[p, 2] = g2
        g[p, 3] = g3
        Q[p, 0] = e2
        Q[p, 1] = ne
        Q[p, 2] = nm
    return H, g, Q



@njit(cache=True, parallel=True, nogil=True)
def _edge_distance(ex, cen, bound):
    """Distance (voxels) from each centre (N, 3) to the nearest edge voxel of ``ex`` closer
    than ``bound`` (finite), inf when there is none: the bounded nearest-neighbour query of
    a k-d tree of ``argwhere(ex & ~binary_erosion(ex, border_value=1))`` (an edge voxel is
    in ``ex`` with a 6-neighbour inside the volume that is not), without building the edge
    list or the tree. Scans each centre's ball of radius ``bound`` (parallel over centres).
    """
    n0, n1, n2 = ex.shape
    npart = cen.shape[0]
    out = np.full(npart, np.inf)
    b2 = bound * bound
    for p in prange(npart):
        cz = cen[p, 0]
        cy = cen[p, 1]
        cx = cen[p, 2]
        best = b2
        found = False
        k0, k1 = _span(cz, bound, n0)
        j0, j1 = _span(cy, bound, n1)
        i0, i1 = _span(cx, bound, n2)
        for k in range(k0, k1 + 1):
            for j in range(j0, j1 + 1):
                d2 = (k - cz) * (k - cz) + (j - cy) * (j - cy)
                if d2 >= best:
                    continue
                for i in range(i0, i1 + 1):
                    if not ex[k, j, i]:
                        continue
                    r2 = d2 + (i - cx) * (i - cx)
                    if r2 >= best:
                        continue
                    if ((k > 0 and not ex[k - 1, j, i]) or (k < n0 - 1 and not ex[k + 1, j, i])
                            or (j > 0 and not ex[k, j - 1, i])
                            or (j < n1 - 1 and not ex[k, j + 1, i])
                            or (i > 0 and not ex[k, j, i - 1])
                            or (i < n2 - 1 and not ex[k, j, i + 1])):
                        best = r2
                        found = True
        if found:
            out[p] = math.sqrt(best)
    return out


def _table_for(radii, s, psf=None):
    """Radial table for a common radius (isotropic Gaussian, or ``psf.table`` for a
    :class:`~xct2kg.detect.psf.PointSpread`); an empty table (exact isotropic profile) for
    per-grain radii."""
    radii = np.asarray(radii, dtype=np.float64)
    if radii.size and np.all(radii == radii[0]):
        if psf is not None and not psf.isotropic_gaussian:
            return psf.table(float(radii[0]), float(s), _TAB_STEP)
        return _make_table(float(radii[0]), float(s), _TAB_STEP)
    return np.empty((1, 0, 5))


_NSLAB = 64


def _nslab(n0):
    """Number of z slabs of the slab-parallel kernels: fixed (not the thread count), so the
    per-slab partial sums, and the fit's last bits, are the same with any number of threads
    (dask workers, ``NUMBA_NUM_THREADS``): issue 14."""
    return max(1, min(n0, _NSLAB))



# =========================================================================== correlation

@njit(cache=True, nogil=True)
def _template_ft(q, R, Rout, alpha, s):
    """Fourier transform of P(.; R) - alpha P(.; Rout) (both blurred by s) at |q|."""
    gauss = math.exp(-0.5 * q * q * s * s)
    if q < 1e-6:
        return (4.0 / 3.0) * math.pi * (R ** 3 - alpha * Rout ** 3) * gauss
    qr = q * R
    qo = q * Rout
    t1 = 4.0 * math.pi * (math.sin(qr) - qr * math.cos(qr)) / (q * q * q)
    t2 = 4.0 * math.pi * (math.sin(qo) - qo * math.cos(qo)) / (q * q * q)
    return (t1 - alpha * t2) * gauss


@njit(cache=True, parallel=True, nogil=True)
def _apply_template(spec, n0, n1, n2, R, Rout, alpha, s):
    """Multiply an rfftn spectrum (of an ``(n0, n1, n2)`` array) in place by the Fourier
    transform of ``P(.; R) - alpha P(.; Rout)`` (the template is symmetric, so correlation
    and convolution agree). The radial transform is tabulated (linear interpolation on a
    grid 16x finer than the sampling of |q|)."""
    m = 16 * (max(n0, n1, n2) + 1) + 2
    qmax = math.pi * math.sqrt(3.0) * 1.0001
    dq = qmax / (m - 2)
    tab = np.empty(m)
    for u in range(m):
        tab[u] = _template_ft(u * dq, R, Rout, alpha, s)
    inv = 1.0 / dq
    m2 = spec.shape[2]
    for k in prange(spec.shape[0]):
        fz = k if k <= n0 // 2 else k - n0
        qz = 2.0 * math.pi * fz / n0
        for j in range(spec.shape[1]):
            fy = j if j <= n1 // 2 else j - n1
            qy = 2.0 * math.pi * fy / n1
            qzy = qz * qz + qy * qy
            for i in range(m2):
                qx = 2.0 * math.pi * i / n2
                x = math.sqrt(qzy + qx * qx) * inv
                u = int(x)
                f = x - u
                spec[k, j, i] *= (1.0 - f) * tab[u] + f * tab[u + 1]



@njit(cache=True, parallel=True, nogil=True)
def _divide_visible(score, fz, fy, fx, fmin):
    for k in prange(score.shape[0]):
        for j in range(score.shape[1]):
            fzy = fz[k] * fy[j]
            for i in range(score.shape[2]):
                f = fzy * fx[i]
                if f < fmin:
                    score[k, j, i] = 0.0
                elif f < 0.999:
                    score[k, j, i] /= f



@njit(cache=True, parallel=True, nogil=True)
def _local_max_mask(score, h, floor):
    """True where ``score > floor`` and no value in the cube of half-width ``h`` around the
    voxel (clipped to the array) is larger: ``score == maximum_filter(score, 2 h + 1,
    mode="constant", cval=-inf)``. The 26 nearest neighbours are checked first (most
    voxels above the floor fail there), then the cube."""
    n0, n1, n2 = score.shape
    out = np.zeros((n0, n1, n2), np.bool_)
    for k in prange(n0):
        for j in range(n1):
            for i in range(n2):
                v = score[k, j, i]
                if not v > floor:
                    continue
                ok = True
                for kk in range(max(k - 1, 0), min(k + 2, n0)):
                    for jj in range(max(j - 1, 0), min(j + 2, n1)):
                        for ii in range(max(i - 1, 0), min(i + 2, n2)):
                            if score[kk, jj, ii] > v:
                                ok = False
                if not ok:
                    continue
                for kk in range(max(k - h, 0), min(k + h + 1, n0)):
                    for jj in range(max(j - h, 0), min(j + h + 1, n1)):
                        for ii in range(max(i - h, 0), min(i + h + 1, n2)):
                            if score[kk, jj, ii] > v:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
                        break
                out[k, j, i] = ok
    return out



# =========================================================================== learned profile

@njit(cache=True, parallel=True, nogil=True)
def _profile_sums_kernel(img, S, cen, rad, s, alive, a, b, tab, inv_step, wmask, t0, dt, nt,
                         nbins, nchunk):
    """Binned sums of each grain's own profile ``y = (I - b) / (a - b) - (S - P_p)`` by
    ``t = (r - R_p) / s`` (linear weights, bins ``t0 + k dt``) and direction bin
    ``int(w nbins)``, ``w = dz^2 / r^2``, over ``nchunk`` parallel chunks of grains.
    Returns (sum y, sum weight), each (nbins, nt)."""
    n0, n1, n2 = img.shape
    npart = cen.shape[0]
    nchunk = max(1, min(npart, nchunk))
    acc = np.zeros((nchunk, nbins, nt))
    cnt = np.zeros((nchunk, nbins, nt))
    use_mask = wmask.shape[0] == n0
    inv_d = 1.0 / (a - b)
    tmax = t0 + (nt - 1) * dt
    for ch in prange(nchunk):
        p0 = (npart * ch) // nchunk
        p1 = (npart * (ch + 1)) // nchunk
        for p in range(p0, p1):
            if not alive[p]:
                continue
            cz = cen[p, 0]
            cy = cen[p, 1]
            cx = cen[p, 2]
            R = rad[p]
            lo = R + t0 * s
            hi = R + tmax * s
            lo2 = lo * lo if lo > 0.0 else -1.0
            hi2 = hi * hi
            k0, k1 = _span(cz, hi, n0)
            j0, j1 = _span(cy, hi, n1)
            for k in range(k0, k1 + 1):
                dz = k - cz
                for j in range(j0, j1 + 1):
                    dy = j - cy
                    d2 = dz * dz + dy * dy
                    if d2 >= hi2:
                        continue
                    h = math.sqrt(hi2 - d2)
                    i0, i1 = _span(cx, h, n2)
                    for i in range(i0, i1 + 1):
                        if use_mask and wmask[k, j, i] == 0:
                            continue
                        dx = i - cx
                        r2 = d2 + dx * dx
                        if r2 < lo2:
                            continue
                        r = math.sqrt(r2)
                        wz = dz * dz / max(r2, 1e-12)
                        own = _lookup_p(tab, inv_step, r, wz, R, s)
                        y = (float(img[k, j, i]) - b) * inv_d - float(S[k, j, i]) + own
                        x = ((r - R) / s - t0) / dt
                        u = int(math.floor(x))
                        f = x - u
                        q = int(wz * nbins)
                        if q > nbins - 1:
                            q = nbins - 1
                        if u >= 0 and u < nt:
                            acc[ch, q, u] += (1.0 - f) * y
                            cnt[ch, q, u] += 1.0 - f
                        if u + 1 >= 0 and u + 1 < nt:
                            acc[ch, q, u + 1] += f * y
                            cnt[ch, q, u + 1] += f
    return acc.sum(axis=0), cnt.sum(axis=0)


# =========================================================================== field of view

@njit(cache=True, nogil=True)
def _flood_sweep(const, out, k, j, i, n0, n1, n2):
    """Mark voxel (k, j, i) of ``const`` when a 6-neighbour is marked; True if it changed."""
    if not const[k, j, i] or out[k, j, i]:
        return False
    if ((i > 0 and out[k, j, i - 1]) or (i < n2 - 1 and out[k, j, i + 1])
            or (j > 0 and out[k, j - 1, i]) or (j < n1 - 1 and out[k, j + 1, i])
            or (k > 0 and out[k - 1, j, i]) or (k < n0 - 1 and out[k + 1, j, i])):
        out[k, j, i] = True
        return True
    return False


@njit(cache=True, nogil=True)
def _face_flood(const):
    """True on the voxels of ``const`` 6-connected (through ``const``) to a voxel of it on a
    face of the volume: the components of ``scipy.ndimage.label(const)`` that touch a face
    (labelling the whole volume cost 0.8 CPU-s on 15.8 Mvoxel). Seeds: ``const`` on the
    faces; then raster sweeps, forward and backward, mark every ``const`` voxel next to a
    marked one until a pair of sweeps marks none (a sweep carries the mark along any path
    that runs with it, so the outside of a reconstruction circle takes 2-3 pairs)."""
    n0, n1, n2 = const.shape
    out = np.zeros((n0, n1, n2), np.bool_)
    for k in range(n0):
        for j in range(n1):
            for i in range(n2):
                if const[k, j, i] and (k == 0 or k == n0 - 1 or j == 0 or j == n1 - 1
                                       or i == 0 or i == n2 - 1):
                    out[k, j, i] = True
    changed = True
    while changed:
        changed = False
        for k in range(n0):
            for j in range(n1):
                for i in range(n2):
                    if _flood_sweep(const, out, k, j, i, n0, n1, n2):
                        changed = True
        for k in range(n0 - 1, -1, -1):
            for j in range(n1 - 1, -1, -1):
                for i in range(n2 - 1, -1, -1):
                    if _flood_sweep(const, out, k, j, i, n0, n1, n2):
                        changed = True
    return out


# =========================================================================== level drift

@njit(cache=True, parallel=True, nogil=True)
def _level_row_sums(norm, model, keep, suspect, ez):
    """The z sums of :func:`~xct2kg.detect.levels.level_field`'s block regressions:
    (nbz, 6, ny, nx) of ``w``, ``w S``, ``w S^2``, ``w I``, ``w I S`` (``w`` = ``keep``, 1
    where it has shape (0, 0, 0)) and the count of ``suspect`` voxels (0 where it has shape
    (0, 0, 0)) over the rows ``ez[kz]:ez[kz + 1]`` of each z block. Float64, added in z order
    as numpy's ``arr.sum(axis=0)`` of the float64 slab products does (the same bits, one
    pass instead of a float64 copy and a product array per sum); parallel over z blocks."""
    nbz = ez.shape[0] - 1
    n0, n1, n2 = norm.shape
    use_keep = keep.shape[0] == n0
    use_sus = suspect.shape[0] == n0
    out = np.zeros((nbz, 6, n1, n2))
    for kz in prange(nbz):
        for k in range(ez[kz], ez[kz + 1]):
            for j in range(n1):
                for i in range(n2):
                    w = 1.0
                    if use_keep:
                        w = 1.0 if keep[k, j, i] else 0.0
                    S = float(model[k, j, i])
                    img = float(norm[k, j, i])
                    out[kz, 0, j, i] += w
                    out[kz, 1, j, i] += w * S
                    out[kz, 2, j, i] += w * S * S
                    out[kz, 3, j, i] += w * img
                    out[kz, 4, j, i] += w * img * S
                    if use_sus:
                        out[kz, 5, j, i] += 1.0 if suspect[k, j, i] else 0.0
    return out


@njit(cache=True, nogil=True)
def _dilate_cross(mask, iterations):
    """``scipy.ndimage.binary_dilation(mask, iterations=iterations)`` (the 6-neighbour
    cross, border 0): True within city-block distance ``iterations`` of a True voxel (the
    box is convex, so the repeated dilation's paths stay inside it). Each True voxel sets
    its city-block ball: the cost is the True voxels', not ``iterations`` passes over the
    volume."""
    n0, n1, n2 = mask.shape
    out = np.zeros((n0, n1, n2), np.bool_)
    r = iterations
    for k in range(n0):
        for j in range(n1):
            for i in range(n2):
                if not mask[k, j, i]:
                    continue
                for kk in range(max(k - r, 0), min(k + r, n0 - 1) + 1):
                    rk = r - abs(kk - k)
                    for jj in range(max(j - rk, 0), min(j + rk, n1 - 1) + 1):
                        rj = rk - abs(jj - j)
                        for ii in range(max(i - rj, 0), min(i + rj, n2 - 1) + 1):
                            out[kk, jj, ii] = True
    return out


@njit(cache=True, inline='always')
def _gauss_line(buf, h, fw, n, out_row):
    """Symmetric correlation of the padded double line ``buf`` (``h`` edge values each
    side) with the half weights ``fw`` (``fw[0]`` the centre), into ``out_row[:n]``
    (float32): scipy's ``NI_Correlate1D`` for a symmetric filter, in its order
    (``o = x[0] w[0]``, then ``o += (x[-d] + x[d]) w[d]`` for d = h ... 1)."""
    for ll in range(n):
        c = ll + h
        o = buf[c] * fw[0]
        for d in range(h, 0, -1):
            o += (buf[c - d] + buf[c + d]) * fw[d]
        out_row[ll] = np.float32(o)


@njit(cache=True, inline='always')
def _gauss_cols(buf, h, fw, n, m, acc):
    """:func:`_gauss_line` along the first axis of the padded double plane ``buf``
    (``n + 2 h``, ``m``) for all ``m`` columns at once (elementwise over them: vectorised;
    each value's sums in the same order); row ``l`` of the result in ``acc[l]``."""
    for ll in range(n):
        c = ll + h
        for i in range(m):
            acc[ll, i] = buf[c, i] * fw[0]
        for d in range(h, 0, -1):
            w = fw[d]
            for i in range(m):
                acc[ll, i] += (buf[c - d, i] + buf[c + d, i]) * w


@njit(cache=True, inline='always')
def _gauss_plane_axis0(p, h, fw):
    """In place along the first axis of the float32 plane ``p`` (n, m) (a view): padded
    "nearest" by ``h`` rows, filtered in double by :func:`_gauss_cols`, rounded to float32."""
    n, m = p.shape
    buf = np.empty((n + 2 * h, m))
    acc = np.empty((n, m))
    for k in range(n + 2 * h):
        kk = min(max(k - h, 0), n - 1)
        for i in range(m):
            buf[k, i] = p[kk, i]
    _gauss_cols(buf, h, fw, n, m, acc)
    for k in range(n):
        for i in range(m):
            p[k, i] = np.float32(acc[k, i])


@njit(cache=True, parallel=True, nogil=True)
def _gauss_nearest_f32(a, fw):
    """In place: ``scipy.ndimage.gaussian_filter(a, sigma, output=a, mode="nearest")`` of a
    float32 volume, the half weights ``fw`` (centre first) from
    :func:`~xct2kg.detect.levels._gauss_weights`: the axes in order z, y, x, each line in
    double from the float32 values, rounded to float32 after each axis, sums in scipy's
    order (the same bits; parallel over planes)."""
    n0, n1, n2 = a.shape
    h = fw.shape[0] - 1
    # z: per y plane, the (z, x) plane
    for j in prange(n1):
        _gauss_plane_axis0(a[:, j, :], h, fw)
    # y, then x: per z plane
    for k in prange(n0):
        _gauss_plane_axis0(a[k], h, fw)
        line = np.empty(n2 + 2 * h)
        row = np.empty(n2, np.float32)
        for j in range(n1):
            for i in range(n2 + 2 * h):
                ii = min(max(i - h, 0), n2 - 1)
                line[i] = a[k, j, ii]
            _gauss_line(line, h, fw, n2, row)
            for i in range(n2):
                a[k, j, i] = row[i]
    return a


@njit(cache=True, parallel=True, nogil=True)
def _apply_levels(norm, Wz, tb, ta, shift):
    """In place, per z: ``norm[z] = (norm[z] - b_z) * float32(1 / max(a_z - b_z, 1e-3))``
    (without ``- b_z`` where not ``shift``: an image of differences, e.g. a correction)
    with ``b_z = sum_j Wz[z, j] tb[j]`` (and ``a_z`` from ``ta``) over the j where ``Wz[z, j]
    != 0``, in j order, float64, rounded to float32 as
    :func:`~xct2kg.detect.levels.apply_level_field`'s numpy loop did (the same bits);
    parallel over z."""
    n0, n1, n2 = norm.shape
    nb = Wz.shape[1]
    for k in prange(n0):
        for j in range(n1):
            for i in range(n2):
                bz = 0.0
                az = 0.0
                for q in range(nb):
                    w = Wz[k, q]
                    if w != 0.0:
                        bz = bz + w * tb[q, j, i]
                        az = az + w * ta[q, j, i]
                d = az - bz
                if not (d >= 1e-3 or d != d):  # np.maximum(d, 1e-3): NaN stays NaN
                    d = 1e-3
                inv = np.float32(1.0 / d)
                if shift:
                    norm[k, j, i] = (norm[k, j, i] - np.float32(bz)) * inv
                else:
                    norm[k, j, i] = norm[k, j, i] * inv
    return norm


@njit(cache=True, inline='always')
def _envelope_line(src, dst, n, w, cap):
    """``dst[i] = min(src[i + k] + k*k for |k| <= w)`` along one line of ``n`` values, the
    positions -1 and ``n`` (beyond the faces) counting as excluded (value 0); capped."""
    for i in range(n):
        best = src[i]
        for k in range(1, w + 1):
            kk = k * k
            if kk >= best:
                break
            j = i - k
            v = kk if j < 0 else src[j] + kk
            if v < best:
                best = v
            j = i + k
            v = kk if j >= n else src[j] + kk
            if v < best:
                best = v
            if i - k < 0 and i + k >= n:
                break
        dst[i] = cap if best > cap else best


@njit(cache=True, parallel=True, nogil=True)
def _far_from(inside, margin):
    """Voxels of ``inside`` (z, y, x) at a Euclidean distance >= ``margin`` (voxels) from
    every voxel not in it and from the faces (the voxels beyond them count as outside):
    ``distance_transform_edt(pad(inside, 1))[1:-1, 1:-1, 1:-1] >= margin``, the same voxels,
    by three separable passes of squared distances bounded by ``margin`` (exact below it)."""
    nz, ny, nx = inside.shape
    w = int(math.ceil(margin))
    cap = np.int64(3 * (w + 1) * (w + 1))
    d2 = np.empty((nz, ny, nx), np.int64)
    # x: squared distance to the nearest outside voxel along the row (two sweeps)
    for zy in prange(nz * ny):
        z = zy // ny
        y = zy - z * ny
        last = -1
        for x in range(nx):
            if not inside[z, y, x]:
                last = x
                d2[z, y, x] = 0
            else:
                d = x - last
                d2[z, y, x] = cap if d * d > cap else d * d
        last = nx
        for x in range(nx - 1, -1, -1):
            if not inside[z, y, x]:
                last = x
            else:
                d = last - x
                dd = cap if d * d > cap else d * d
                if dd < d2[z, y, x]:
                    d2[z, y, x] = dd
    # y, then z: the lower envelope of the previous pass plus the squared offset
    for zx in prange(nz * nx):
        z = zx // nx
        x = zx - z * nx
        src = np.empty(ny, np.int64)
        dst = np.empty(ny, np.int64)
        for y in range(ny):
            src[y] = d2[z, y, x]
        _envelope_line(src, dst, ny, w, cap)
        for y in range(ny):
            d2[z, y, x] = dst[y]
    out = np.empty((nz, ny, nx), np.bool_)
    for yx in prange(ny * nx):
        y = yx // nx
        x = yx - y * nx
        src = np.empty(nz, np.int64)
        dst = np.empty(nz, np.int64)
        for z in range(nz):
            src[z] = d2[z, y, x]
        _envelope_line(src, dst, nz, w, cap)
        for z in range(nz):
            out[z, y, x] = math.sqrt(float(dst[z])) >= margin
    return out


# =========================================================================== radius shells

@njit(cache=True, nogil=True, inline="always")
def _prof_dR(r, R, s):
    """dP/dR alone (as :func:`_prof_d` computes it, without the error functions)."""
    if r < 1e-6:
        r = 1e-6
    a = 1.0 / (_SQRT2 * s)
    u = (R - r) * a
    v = (R + r) * a
    return (R / r) * (1.0 / (s * _SQRT2PI)) * (math.exp(-u * u) - math.exp(-v * v))


@njit(cache=True, nogil=True, inline="always")
def _shell_extent(R, s):
    """Outer reach, squared inner and outer radii of the shell ``|r - R| < _NSIG_J s``."""
    ext = R + _NSIG_J * s
    inner = R - _NSIG_J * s
    return ext, inner * inner if inner > 0.0 else -1.0, ext * ext


@njit(cache=True, nogil=True)
def _shell_sums(r, rs, z_off, k_lo, k_hi, cen, rad, s, skip, num, den, gs, ss):
    """Per-grain sums of the radius derivative ``g = dP/dR`` times the residual ``r`` and of
    ``g^2``, over rows ``k_lo..k_hi-1`` of the volume (``r``'s row 0 is row ``z_off``) and the
    shell ``|dist - R| < _NSIG_J s``; voxels with ``skip`` (the slab's rows) left out.
    Also the sums of ``g rs`` and ``rs^2`` of a smoothed residual ``rs`` (the same rows): how
    much of the shell's residual the radius explains. Exact isotropic profile; the radius
    mismatch of one grain alone (neighbours ignored)."""
    n1 = r.shape[1]
    n2 = r.shape[2]
    for p in range(cen.shape[0]):
        R = rad[p]
        ext, inner2, ext2 = _shell_extent(R, s)
        if cen[p, 0] + ext < k_lo - 1.0 or cen[p, 0] - ext > k_hi:
            continue
        k0, k1 = _span(cen[p, 0], ext, k_hi)
        if k0 < k_lo:
            k0 = k_lo
        j0, j1 = _span(cen[p, 1], ext, n1)
        a = 0.0
        b = 0.0
        c = 0.0
        e = 0.0
        for k in range(k0, k1 + 1):
            dz2 = (k - cen[p, 0]) ** 2
            for j in range(j0, j1 + 1):
                d2 = dz2 + (j - cen[p, 1]) ** 2
                if d2 >= ext2:
                    continue
                i0, i1 = _span(cen[p, 2], math.sqrt(ext2 - d2), n2)
                for i in range(i0, i1 + 1):
                    r2 = d2 + (i - cen[p, 2]) ** 2
                    if r2 < inner2 or r2 >= ext2 or skip[k - z_off, j, i]:
                        continue
                    g = _prof_dR(math.sqrt(r2), R, s)
                    a += g * r[k - z_off, j, i]
                    b += g * g
                    q = rs[k - z_off, j, i]
                    c += g * q
                    e += q * q
        num[p] += a
        den[p] += b
        gs[p] += c
        ss[p] += e


@njit(cache=True, nogil=True)
def _shell_subtract(r, z_off, cen, rad, s, dR):
    """Subtract ``dR_p * dP/dR`` of every grain from the residual slab ``r`` (row 0 is row
    ``z_off`` of the volume), in place: the linearised change of the model when each grain's
    radius moves by ``dR_p``."""
    n0, n1, n2 = r.shape
    for p in range(cen.shape[0]):
        if dR[p] == 0.0:
            continue
        R = rad[p]
        ext, inner2, ext2 = _shell_extent(R, s)
        cz = cen[p, 0] - z_off
        if cz + ext < -1.0 or cz - ext > n0:
            continue
        k0, k1 = _span(cz, ext, n0)
        j0, j1 = _span(cen[p, 1], ext, n1)
        for k in range(k0, k1 + 1):
            dz2 = (k - cz) ** 2
            for j in range(j0, j1 + 1):
                d2 = dz2 + (j - cen[p, 1]) ** 2
                if d2 >= ext2:
                    continue
                i0, i1 = _span(cen[p, 2], math.sqrt(ext2 - d2), n2)
                for i in range(i0, i1 + 1):
                    r2 = d2 + (i - cen[p, 2]) ** 2
                    if r2 < inner2 or r2 >= ext2:
                        continue
                    r[k, j, i] -= np.float32(dR[p] * _prof_dR(math.sqrt(r2), R, s))
