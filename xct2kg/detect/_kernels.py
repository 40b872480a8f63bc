"""Numba kernels of the detector (private): the blurred-ball profile and its radial table,
the forward model, the normal-equation sums of the fit, and the Fourier-space template.

Every kernel sees contiguous arrays of one dtype; the public stages (:mod:`.locate`,
:mod:`.fit`, :mod:`.model`) validate and cast before calling them. Lengths are voxels.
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

@njit(cache=True)
def _prof(r, R, s):
    """Blurred-ball profile P(r; R, s) (value in [0, 1])."""
    if r < 1e-6:
        r = 1e-6
    a = 1.0 / (_SQRT2 * s)
    u = (R - r) * a
    v = (R + r) * a
    c = s / (r * _SQRT2PI)
    return 0.5 * (math.erf(u) + math.erf(v)) + c * (math.exp(-v * v) - math.exp(-u * u))


@njit(cache=True)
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


@njit(cache=True)
def _make_table(R, s, step):
    """Rows (P, dP/dr, dP/dR, dP/ds) at r = 0, step, 2 step, ... past R + _NSIG s."""
    m = int(math.ceil((R + _NSIG * s + 2.0) / step)) + 2
    tab = np.empty((m, 4))
    for k in range(m):
        p, dr, dR, ds = _prof_d(k * step, R, s)
        tab[k, 0] = p
        tab[k, 1] = dr
        tab[k, 2] = dR
        tab[k, 3] = ds
    return tab


@njit(cache=True)
def _lookup(tab, inv_step, r, R, s):
    """P, dP/dr, dP/dR, dP/ds at r: interpolated from ``tab`` or, if it is empty, exact."""
    m = tab.shape[0]
    if m == 0:
        return _prof_d(r, R, s)
    x = r * inv_step
    k = int(x)
    if k >= m - 1:
        return 0.0, 0.0, 0.0, 0.0
    f = x - k
    g = 1.0 - f
    return (g * tab[k, 0] + f * tab[k + 1, 0], g * tab[k, 1] + f * tab[k + 1, 1],
            g * tab[k, 2] + f * tab[k + 1, 2], g * tab[k, 3] + f * tab[k + 1, 3])


@njit(cache=True)
def _lookup_dr(tab, inv_step, r, R, s):
    """dP/dr at r (interpolated, or exact for an empty table)."""
    m = tab.shape[0]
    if m == 0:
        return _prof_d(r, R, s)[1]
    x = r * inv_step
    k = int(x)
    if k >= m - 1:
        return 0.0
    f = x - k
    return (1.0 - f) * tab[k, 1] + f * tab[k + 1, 1]


@njit(cache=True)
def _lookup_p(tab, inv_step, r, R, s):
    m = tab.shape[0]
    if m == 0:
        return _prof(r, R, s)
    x = r * inv_step
    k = int(x)
    if k >= m - 1:
        return 0.0
    f = x - k
    return (1.0 - f) * tab[k, 0] + f * tab[k + 1, 0]



# =========================================================================== model and fit sums

@njit(cache=True)
def _span(c, ext, n):
    lo = int(math.ceil(c - ext))
    hi = int(math.floor(c + ext))
    if lo < 0:
        lo = 0
    if hi > n - 1:
        hi = n - 1
    return lo, hi


@njit(cache=True, parallel=True)
def _model_kernel(n0, n1, n2, cen, rad, s, alive, nslab, tab, inv_step):
    out = np.zeros((n0, n1, n2), np.float32)
    npart = cen.shape[0]
    for sl in prange(nslab):
        z0 = (n0 * sl) // nslab
        z1 = (n0 * (sl + 1)) // nslab
        for p in range(npart):
            if not alive[p]:
                continue
            _add_one(out, out, out, z0, z1, cen[p, 0], cen[p, 1], cen[p, 2], rad[p], s, False,
                     tab, inv_step)
    return out


@njit(cache=True, parallel=True)
def _update_model_kernel(S, old, new, rad, s, sub, add, nslab, tab, inv_step):
    """In place: S -= P(old_p) where sub[p], S += P(new_p) where add[p] (slab-parallel)."""
    n0 = S.shape[0]
    npart = old.shape[0]
    for sl in prange(nslab):
        z0 = (n0 * sl) // nslab
        z1 = (n0 * (sl + 1)) // nslab
        for p in range(npart):
            if sub[p]:
                _add_one(S, S, S, z0, z1, old[p, 0], old[p, 1], old[p, 2], rad[p], s, False,
                         tab, inv_step, -1.0)
            if add[p]:
                _add_one(S, S, S, z0, z1, new[p, 0], new[p, 1], new[p, 2], rad[p], s, False,
                         tab, inv_step, 1.0)


@njit(cache=True)
def _add_one(S, JR, Js, z0, z1, cz, cy, cx, R, s, deriv, tab, inv_step, w=1.0):
    """Add one sphere's profile to rows z0..z1-1 of S (and dP/dR, dP/ds to the slab
    buffers JR, Js, indexed from z0, when ``deriv``)."""
    n0, n1, n2 = S.shape
    ext = R + _NSIG * s
    ext2 = ext * ext
    inner = R - _NSIG * s
    inner2 = inner * inner if inner > 0.0 else -1.0
    k0, k1 = _span(cz, ext, n0)
    if k0 < z0:
        k0 = z0
    if k1 > z1 - 1:
        k1 = z1 - 1
    if k0 > k1:
        return
    j0, j1 = _span(cy, ext, n1)
    for k in range(k0, k1 + 1):
        dz2 = (k - cz) * (k - cz)
        for j in range(j0, j1 + 1):
            d2 = dz2 + (j - cy) * (j - cy)
            if d2 >= ext2:
                continue
            h = math.sqrt(ext2 - d2)
            i0, i1 = _span(cx, h, n2)
            for i in range(i0, i1 + 1):
                r2 = d2 + (i - cx) * (i - cx)
                if r2 < inner2:
                    S[k, j, i] += w
                elif deriv:
                    p, dr, dR, ds = _lookup(tab, inv_step, math.sqrt(r2), R, s)
                    S[k, j, i] += p
                    JR[k - z0, j, i] += dR
                    Js[k - z0, j, i] += ds
                else:
                    S[k, j, i] += w * _lookup_p(tab, inv_step, math.sqrt(r2), R, s)


@njit(cache=True, parallel=True)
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
            if not alive[p]:
                continue
            _add_one(S, JR, Js, z0, z1, cen[p, 0], cen[p, 1], cen[p, 2], rad[p], s, gmask[p],
                     tab, inv_step)
        t0 = t1 = t2 = t3 = t4 = t5 = t6 = t7 = t8 = t9 = 0.0
        t10 = t11 = t12 = t13 = t14 = t15 = 0.0
        use_mask = wmask.shape[0] == n0
        cnt = 0.0
        for k in range(z0, z1):
            for j in range(n1):
                for i in range(n2):
                    if use_mask and wmask[k, j, i] == 0:
                        continue
                    cnt += 1.0
                    sv = float(S[k, j, i])
                    iv = float(img[k, j, i])
                    jr = float(JR[k - z0, j, i])
                    js = float(Js[k - z0, j, i])
                    e = iv - b - D * sv
                    t1 += sv
                    t2 += sv * sv
                    t3 += iv
                    t4 += iv * sv
                    t5 += iv * iv
                    t6 += e * jr
                    t7 += e * js
                    t8 += jr * jr
                    t9 += js * js
                    t10 += jr * js
                    t11 += sv * jr
                    t12 += sv * js
                    t13 += jr
                    t14 += js
                    t15 += e * e
        t0 = cnt
        t = (t0, t1, t2, t3, t4, t5, t6, t7, t8, t9, t10, t11, t12, t13, t14, t15)
        for u in range(16):
            acc[sl, u] = t[u]
    return S, acc.sum(axis=0)


@njit(cache=True, parallel=True)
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
    for p in prange(npart):
        if not alive[p]:
            continue
        cz = cen[p, 0]
        cy = cen[p, 1]
        cx = cen[p, 2]
        R = rad[p]
        # derivatives beyond 3 s carry < 3e-5 of the information: skip them
        ext = max(R + _NSIG_J * s, R + res_ext) if want_res else R + _NSIG_J * s
        ext2 = ext * ext
        outer2 = (R + _NSIG_J * s) * (R + _NSIG_J * s)
        inner = R - _NSIG_J * s
        inner2 = inner * inner if inner > 0.0 else -1.0
        rq2 = (R + res_ext) * (R + res_ext)
        k0, k1 = _span(cz, ext, n0)
        j0, j1 = _span(cy, ext, n1)
        h00 = h01 = h02 = h03 = h11 = h12 = h13 = h22 = h23 = h33 = 0.0
        g0 = g1 = g2 = g3 = 0.0
        e2 = 0.0
        ne = 0.0
        nm = 0.0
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
                    if with_r:
                        pv, dr, dR, ds = _lookup(tab, inv_step, r, R, s)
                        jR = D * dR
                    else:  # centre columns only: one interpolation
                        dr = _lookup_dr(tab, inv_step, r, R, s)
                        jR = 0.0
                    f = -D * dr / max(r, 1e-6)   # d model / d c = D dP/dr (c - x) / r
                    jz = f * dz
                    jy = f * dy
                    jx = f * dx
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



def _table_for(radii, s):
    """Radial table for a common radius; an empty table (exact profile) otherwise."""
    radii = np.asarray(radii, dtype=np.float64)
    if radii.size and np.all(radii == radii[0]):
        return _make_table(float(radii[0]), float(s), _TAB_STEP)
    return np.empty((0, 4))


_NSLAB = 64


def _nslab(n0):
    """Number of z slabs of the slab-parallel kernels: fixed (not the thread count), so the
    per-slab partial sums, and the fit's last bits, are the same with any number of threads
    (dask workers, ``NUMBA_NUM_THREADS``): issue 14."""
    return max(1, min(n0, _NSLAB))



# =========================================================================== correlation

@njit(cache=True)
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


@njit(cache=True, parallel=True)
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



@njit(cache=True, parallel=True)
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

