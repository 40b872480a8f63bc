"""Grain centres from a tomogram: normalisation -> template correlation -> peaks ->
forward-model least-squares refinement (+ watershed labels and per-grain quality).

Conventions (DESIGN.md section 3): arrays are ``(z, y, x)``; voxel ``i`` covers
``[i - 0.5, i + 0.5)`` and its centre is at coordinate ``i``; every length here is in
**voxels**. Centres are returned as ``(z, y, x)`` columns; :meth:`Detection.to_packing`
gives the packing table (columns x, y, z).

Pipeline (each step a public function)
--------------------------------------
1. :func:`normalise` -- void and grain grey levels from the two main peaks of the histogram
   (a third phase such as a container wall, smaller than both, is ignored); returns the
   volume mapped to void 0, grain 1 (float32).
2. :func:`template_score` -- FFT correlation (:mod:`xct2kg.fft`) of the mean-free volume with
   a zero-mean "Mexican hat" sphere template ``P(r; R) - (R/R_out)^3 P(r; R_out)`` of the given
   diameter, pre-blurred; the volume is zero padded by ``R_out`` so that grains cut by a face
   keep a peak. The template is applied analytically in Fourier space (no template spectrum
   array). Scores are normalised so an isolated ideal sphere scores 1.
3. :func:`find_peaks` -- local maxima with a minimum separation of ``0.7 d`` and an
   adaptive threshold (half the median score of the strongest peaks, at least 0.15),
   parabolic sub-voxel positions.
4. :func:`refine` -- global least-squares fit of the forward model

       I(x) = b + (a - b) * sum_i P(|x - c_i|; R_i, s)

   where ``P`` is the analytic profile of a ball of radius ``R`` convolved with an isotropic
   Gaussian of width ``s`` (the voxel's partial-volume box is folded into ``s``:
   ``s^2 = sigma_psf^2 + 1/12``). All centres, one radius (or one per grain), the blur and
   both grey levels are fitted together by a block-Jacobi Gauss-Newton iteration: every grain
   takes its Gauss-Newton step against the residual of the *full* model (every neighbour,
   including grains cut by the faces, whose centres may lie outside the volume), the global
   parameters take a joint Gauss-Newton step, and the model is rebuilt. Kernels are numba
   (parallel over z slabs / grains) and only visit each grain's local window.
   Missed grains are recovered from the residual (a second correlation pass), duplicates
   merged.
5. per-grain quality in :class:`Detection`: ``score`` (correlation peak), ``residual``
   (RMS of the fit residual near the grain over the global noise), ``flag`` bits
   (:data:`FLAG_CUT`, :data:`FLAG_OUTSIDE`, :data:`FLAG_POOR_FIT`, :data:`FLAG_ADDED`).

:func:`watershed_labels` (scikit-image) gives one label per grain from the centres, separating
touching grains; it is not needed for the centres and is off the default path.
:func:`detect` runs the pipeline; ``diameter="auto"`` estimates the diameter first
(:func:`estimate_diameter`) and then fits it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numba import njit, prange

from .errors import InputError

__all__ = [
    "Detection", "normalise", "template_score", "find_peaks", "locate", "refine", "detect",
    "estimate_diameter", "contact_peak", "watershed_labels", "sphere_profile", "render_model",
    "cramer_rao_rms", "validate_volume", "visible_fraction_axes", "FLAG_CUT", "FLAG_OUTSIDE", "FLAG_POOR_FIT",
    "FLAG_ADDED", "FLAG_UNMODELLED", "PV_VARIANCE", "unmodelled_mask",
]

#: Variance (voxel^2) of the unit voxel box folded into the Gaussian width of the model.
PV_VARIANCE = 1.0 / 12.0
#: flag bits
FLAG_CUT = 1        # sphere cut by a volume face (centre closer than R to a face)
FLAG_OUTSIDE = 2    # centre outside the volume (kept in the model, not in tables)
FLAG_POOR_FIT = 4   # local residual well above the noise
FLAG_ADDED = 8      # found in the residual pass, not by the first correlation
FLAG_UNMODELLED = 16  # > 2 % of the grain's near voxels masked as an unmodelled phase
                      # (a container wall or floor, or an undetected grain)

_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
_SQRTPI = math.sqrt(math.pi)
OMEGA = 0.85  # relaxation of the grain steps (block Jacobi; measured best 0.85-0.9)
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


def sphere_profile(r, radius, s):
    """Analytic profile of a ball of ``radius`` blurred by a Gaussian of width ``s``.

    Parameters
    ----------
    r : array_like
        Distance from the centre, voxels.
    radius, s : float
        Ball radius and Gaussian standard deviation, voxels. For a voxelised image use
        ``s = sqrt(sigma_psf**2 + PV_VARIANCE)``.

    Returns
    -------
    ndarray of float64 in [0, 1]
    """
    r = np.maximum(np.asarray(r, dtype=np.float64), 1e-6)
    from scipy.special import erf

    a = 1.0 / (_SQRT2 * s)
    u = (radius - r) * a
    v = (radius + r) * a
    return 0.5 * (erf(u) + erf(v)) + s / (r * _SQRT2PI) * (np.exp(-v * v) - np.exp(-u * u))


# =========================================================================== numba kernels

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


@njit(cache=True)
def _score_at(score, pts):
    """Score at the (rounded) points, 0 outside."""
    n0, n1, n2 = score.shape
    out = np.zeros(pts.shape[0])
    for p in range(pts.shape[0]):
        k = int(round(pts[p, 0]))
        j = int(round(pts[p, 1]))
        i = int(round(pts[p, 2]))
        if 0 <= k < n0 and 0 <= j < n1 and 0 <= i < n2:
            out[p] = score[k, j, i]
    return out


def _table_for(radii, s):
    """Radial table for a common radius; an empty table (exact profile) otherwise."""
    radii = np.asarray(radii, dtype=np.float64)
    if radii.size and np.all(radii == radii[0]):
        return _make_table(float(radii[0]), float(s), _TAB_STEP)
    return np.empty((0, 4))


def _nslab(n0):
    return max(1, min(n0, 4 * numba.get_num_threads()))


def render_model(shape, centres, radii, s, levels=(0.0, 1.0)) -> np.ndarray:
    """Evaluate the forward model ``b + (a - b) * sum_i P(|x - c_i|; R_i, s)`` on a grid.

    Parameters
    ----------
    shape : (nz, ny, nx)
    centres : (N, 3) array
        Centres, columns z, y, x, voxels (may lie outside the grid).
    radii : float or (N,) array
        Radii, voxels.
    s : float
        Gaussian width of the model, voxels (``sqrt(sigma_psf^2 + 1/12)`` for a voxelised
        image).
    levels : (b, a)
        Void and grain levels.

    Returns
    -------
    (nz, ny, nx) float32
    """
    centres = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (centres.shape[0],)).copy()
    alive = np.ones(centres.shape[0], np.bool_)
    tab = _table_for(radii, float(s))
    S = _model_kernel(int(shape[0]), int(shape[1]), int(shape[2]), centres, radii, float(s),
                      alive, _nslab(int(shape[0])), tab, 1.0 / _TAB_STEP)
    b, a = levels
    if (b, a) != (0.0, 1.0):
        S *= np.float32(a - b)
        S += np.float32(b)
    return S


# =========================================================================== validation

def validate_volume(volume, diameter=None) -> None:
    """Raise :class:`InputError` for volumes and diameters detection cannot use.

    Checks: 3-D, at least 8 voxels along every axis, finite values, not constant;
    ``3 <= diameter <= min(shape) / 3`` voxels.
    """
    vol = volume
    if vol.ndim != 3:
        raise InputError(f"need a 3-D volume, got {vol.ndim}-D with shape {vol.shape}")
    if min(vol.shape) < 8:
        raise InputError(f"volume {vol.shape} is too small (need at least 8 voxels per axis)")
    if vol.dtype.kind not in "iufb":
        raise InputError(f"volume dtype {vol.dtype} is not numeric")
    if diameter is not None and diameter != "auto":
        d = float(diameter)
        if not np.isfinite(d) or d < 3.0:
            raise InputError(f"diameter {diameter} voxels is below 3: too few voxels per bead")
        if d > min(vol.shape) / 3.0:
            raise InputError(f"diameter {d:g} voxels exceeds a third of the smallest volume "
                             f"dimension {min(vol.shape)}")


# =========================================================================== 1. normalise

def normalise(volume, *, levels=None, sample: int = 2_000_000):
    """Map the volume to void 0, grain 1 from the two main peaks of its histogram.

    Parameters
    ----------
    volume : (nz, ny, nx) array, any integer or float dtype
    levels : (void, grain), optional
        Known grey levels; skip the histogram.
    sample : int
        Number of voxels (strided) used for the histogram.

    Returns
    -------
    norm : (nz, ny, nx) float32
        ``(volume - void) / (grain - void)``.
    void, grain : float
        The grey levels found, in the volume's units.

    Raises
    ------
    InputError
        Constant or non-finite image, or no two-phase histogram.
    """
    from scipy.ndimage import gaussian_filter1d

    vol = np.asarray(volume)
    if levels is None:
        step = max(1, int((vol.size / sample) ** (1 / 3)))
        sub = np.asarray(vol[::step, ::step, ::step], dtype=np.float64).ravel()
        if not np.all(np.isfinite(sub)):
            raise InputError("the volume contains NaN or infinite values")
        lo, hi = np.percentile(sub, [0.1, 99.9])
        if not hi > lo:
            raise InputError("the volume is constant (no contrast between grains and void)")
        from skimage.filters import threshold_otsu

        nb = 256
        hist, edges = np.histogram(sub, bins=nb, range=(lo, hi))
        centres_h = 0.5 * (edges[1:] + edges[:-1])
        sm = gaussian_filter1d(hist.astype(np.float64), 1.5)
        # Otsu splits void from grain; each level is the mode of its side (a third, smaller
        # phase such as a container wall does not move the modes)
        t = threshold_otsu(hist=(hist, centres_h))
        below = centres_h < t
        if below.sum() < 2 or (~below).sum() < 2:
            raise InputError("no two-phase histogram: cannot tell grains from void")
        out = []
        for n_side, side in enumerate((below, ~below)):
            idx = np.flatnonzero(side)
            i = int(idx[np.argmax(sm[idx])])
            if n_side == 0 and i == idx[-1]:
                # no void peak (small, blurred pores): the 1st percentile, refined later by
                # the fit of the grey levels
                out.append(float(np.percentile(sub, 1.0)))
                continue
            off = 0.0
            if 0 < i < nb - 1:  # parabolic refinement of the mode
                y0, y1, y2 = sm[i - 1], sm[i], sm[i + 1]
                den = y0 - 2 * y1 + y2
                if den < 0:
                    off = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
            out.append(centres_h[i] + off * (edges[1] - edges[0]))
        void, grain = (float(v) for v in out)
        if not grain > void:
            raise InputError("no two-phase histogram: cannot tell grains from void")
    else:
        void, grain = (float(v) for v in levels)
        if grain == void:
            raise InputError("grain and void levels are equal")
    norm = np.empty(vol.shape, np.float32)
    np.subtract(vol, void, out=norm, casting="unsafe")
    norm *= np.float32(1.0 / (grain - void))
    return norm, void, grain


# =========================================================================== 2. correlation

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


def _template_norm(R, Rout, alpha, s):
    """Score of an ideal isolated sphere at its centre: sum_x t(x) (P(x) - 0)."""
    h = int(math.ceil(Rout + 4 * s)) + 1
    ax = np.arange(-h, h + 1, dtype=np.float64)
    r = np.sqrt(ax[:, None, None] ** 2 + ax[None, :, None] ** 2 + ax[None, None, :] ** 2)
    # template in real space: ball(R) - alpha ball(Rout), both blurred by s; correlated with
    # a blurred ideal sphere ~ ball(R) blurred by sqrt(2) s in total.
    t = sphere_profile(r, R, s) - alpha * sphere_profile(r, Rout, s)
    img = sphere_profile(r, R, s)
    return float((t * img).sum())


def _outside_cap(t, R):
    """Fraction of a ball of radius R beyond a plane at signed distance t from its centre."""
    t = np.clip(t, -R, R)
    return (R - t) ** 2 * (2 * R + t) / (4 * R**3)


def visible_fraction_axes(shape, pad, radius):
    """Per-axis visible fractions of a ball centred at each padded grid position.

    Returns three 1-D arrays whose outer product approximates the fraction of a ball of
    ``radius`` (voxels) centred at padded index ``(k, j, i)`` that lies inside the volume
    ``[-0.5, n - 0.5]^3`` (exact away from edges and corners).
    """
    out = []
    for n in shape:
        x = np.arange(n + 2 * pad, dtype=np.float64) - pad
        f = 1.0 - _outside_cap(x + 0.5, radius) - _outside_cap(n - 0.5 - x, radius)
        out.append(np.clip(f, 0.0, 1.0).astype(np.float32))
    return out


def template_score(norm, diameter, *, blur: float = 1.0, backend=None, threads=None,
                   visible: bool = True, min_visible: float = 0.08):
    """FFT correlation of a normalised volume with a zero-mean sphere template.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        From :func:`normalise` (void 0, grain 1).
    diameter : float
        Sphere diameter, voxels.
    blur : float
        Gaussian width of the template, voxels (the PSF of the image; pre-blurs the template).
    backend, threads :
        FFT backend (:mod:`xct2kg.fft`).
    visible : bool
        Divide the score by the fraction of the sphere inside the volume, so spheres cut by
        a face score like whole ones; positions where that fraction is below
        ``min_visible`` score 0.

    Returns
    -------
    score : float32 array of shape ``norm.shape + 2 * pad``
        Normalised correlation (an isolated ideal sphere scores 1), on the padded grid.
    pad : int
        Padding, voxels: ``score[k + pad, j + pad, i + pad]`` is the score at voxel
        ``(k, j, i)``; centres up to ``pad`` outside the volume have a score.
    """
    from . import fft

    R = 0.5 * float(diameter)
    Rout = R + max(2.0, 0.35 * R)
    alpha = (R / Rout) ** 3
    s = math.sqrt(blur**2 + PV_VARIANCE)
    pad = int(math.ceil(Rout))
    mean = float(norm.mean(dtype=np.float64))
    shape = fft.fast_shape(tuple(n + 2 * pad for n in norm.shape))
    work = np.zeros(shape, np.float32)
    work[pad:pad + norm.shape[0], pad:pad + norm.shape[1], pad:pad + norm.shape[2]] = norm
    work[pad:pad + norm.shape[0], pad:pad + norm.shape[1], pad:pad + norm.shape[2]] -= mean
    spec = fft.rfftn(work, backend=backend, threads=threads)
    del work
    _apply_template(spec, shape[0], shape[1], shape[2], R, Rout, alpha, s)
    out = fft.irfftn(spec, shape, backend=backend, threads=threads)
    del spec
    out *= np.float32(1.0 / _template_norm(R, Rout, alpha, s))
    full = tuple(n + 2 * pad for n in norm.shape)
    if full != shape:
        out = np.ascontiguousarray(out[:full[0], :full[1], :full[2]])
    if visible:
        fz, fy, fx = visible_fraction_axes(norm.shape, pad, R)
        _divide_visible(out, fz, fy, fx, np.float32(min_visible))
    return out, pad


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


# =========================================================================== 3. peaks

def _local_maxima(score, size, floor):
    """Indices and values of the local maxima (cube ``size``) of ``score`` above ``floor``,
    with parabolic sub-voxel positions (index units of ``score``)."""
    from scipy.ndimage import maximum_filter

    mx = maximum_filter(score, size=size, mode="constant", cval=-np.inf)
    cand = np.argwhere((score == mx) & (score > floor))
    del mx
    vals = score[tuple(cand.T)].astype(np.float64)
    pos = cand.astype(np.float64)
    n = np.array(score.shape)
    for ax in range(3):
        lo = cand.copy()
        hi = cand.copy()
        lo[:, ax] = np.maximum(cand[:, ax] - 1, 0)
        hi[:, ax] = np.minimum(cand[:, ax] + 1, n[ax] - 1)
        y0 = score[tuple(lo.T)].astype(np.float64)
        y2 = score[tuple(hi.T)].astype(np.float64)
        den = y0 - 2 * vals + y2
        off = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
        pos[:, ax] += np.clip(off, -0.5, 0.5)
    return pos, vals


def _select_peaks(pos, vals, diameter, shape, *, threshold=None, min_separation=None,
                  max_outside=None, floor=0.15):
    """Adaptive threshold, centres allowed outside the volume, minimum separation."""
    from scipy.spatial import cKDTree

    d = float(diameter)
    sep = 0.7 * d if min_separation is None else float(min_separation)
    if max_outside is None:
        max_outside = max(0.0, 0.5 * d - 2.0)
    if threshold is None:
        if vals.size:
            top = np.sort(vals)[::-1][: max(1, vals.size // 2)]
            threshold = max(floor, 0.5 * float(np.median(top)))
        else:
            threshold = floor
    keep = vals > threshold
    pos, vals = pos[keep], vals[keep]
    lim_lo = -max_outside - 0.5
    lim_hi = np.array(shape) - 0.5 + max_outside
    inside = np.all((pos >= lim_lo) & (pos <= lim_hi), axis=1)
    pos, vals = pos[inside], vals[inside]
    if len(pos) > 1:
        order = np.argsort(vals)[::-1]
        pos, vals = pos[order], vals[order]
        pairs = cKDTree(pos).query_pairs(sep, output_type="ndarray")
        if len(pairs):
            dead = np.zeros(len(pos), bool)
            pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
            for i, j in pairs:  # pairs (i < j): j is weaker; greedy in strength order
                if not dead[i]:
                    dead[j] = True
            pos, vals = pos[~dead], vals[~dead]
    return pos, vals, float(threshold)


def _peak_size(diameter, min_separation=None):
    sep = 0.7 * float(diameter) if min_separation is None else float(min_separation)
    return max(3, 2 * int(0.5 * sep) + 1)


def find_peaks(score, pad, diameter, *, threshold=None, min_separation=None, shape=None,
               max_outside=None):
    """Local maxima of a correlation score, with an adaptive threshold.

    Parameters
    ----------
    score : float32 array (padded grid from :func:`template_score`)
    pad : int
    diameter : float
        Voxels.
    threshold : float, optional
        Minimum normalised score. Default: adaptive, half the median score of the strongest
        peaks (the top half of candidates above 0.15), at least 0.15.
    min_separation : float, optional
        Minimum peak distance (voxels); default ``0.7 * diameter``.
    shape : tuple, optional
        The unpadded volume shape (default ``score.shape - 2 pad``).
    max_outside : float, optional
        Keep peaks whose centre lies at most this far outside the volume (voxels); default
        ``diameter / 2 - 2``.

    Returns
    -------
    centres : (M, 3) float64
        Sub-voxel (parabolic) peak positions, z, y, x, in unpadded voxel coordinates.
    scores : (M,) float64
    threshold : float
    """
    if shape is None:
        shape = tuple(n - 2 * pad for n in score.shape)
    pos, vals = _local_maxima(score, _peak_size(diameter, min_separation), 0.15)
    pos -= pad
    return _select_peaks(pos, vals, diameter, shape, threshold=threshold,
                         min_separation=min_separation, max_outside=max_outside)


def locate(norm, diameter, *, blur: float = 1.0, threshold=None, chunk_slices=None,
           mean=None, backend=None, threads=None):
    """Correlation peaks of a whole volume, computed in z slabs to bound memory.

    Equivalent to :func:`template_score` + :func:`find_peaks` on the whole volume, but each
    slab of ``chunk_slices`` z rows is correlated on its own (with a halo of the template
    support plus the peak neighbourhood, zero padded only at the true volume faces), so the
    FFT buffers hold a slab, not the volume.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume (or a residual: pass its neutral ``mean``, e.g. 0).
    diameter, blur, threshold :
        As in :func:`template_score` and :func:`find_peaks`.
    chunk_slices : int, optional
        Core slab thickness; default such that a slab's FFT buffer is about half the
        volume's float32 size, and at least twice the halo (whole volume in one piece if
        that is smaller).
    mean : float, optional
        Value subtracted before correlating (default the volume mean).

    Returns
    -------
    centres (M, 3), scores (M,), threshold
    """
    from . import fft

    nz, ny, nx = norm.shape
    d = float(diameter)
    R = 0.5 * d
    Rout = R + max(2.0, 0.35 * R)
    alpha = (R / Rout) ** 3
    s = math.sqrt(blur**2 + PV_VARIANCE)
    pad = int(math.ceil(Rout))                   # centres scored up to pad outside
    sup = int(math.ceil(Rout + 3.0 * s))         # template support
    size = _peak_size(d)
    m = size // 2 + 1                            # peak neighbourhood halo (+ parabola)
    if mean is None:
        mean = float(norm.mean(dtype=np.float64))
    tnorm = 1.0 / _template_norm(R, Rout, alpha, s)
    fz_all, fy_all, fx_all = visible_fraction_axes(norm.shape, pad, R)
    plane = (ny + 2 * sup) * (nx + 2 * sup) * 4
    total = nz + 2 * pad
    if chunk_slices is None:
        # a slab's FFT buffer about half the volume's size, the halo at most half the work
        budget = norm.nbytes / 2.0
        chunk_slices = max(2 * (sup + m), int(budget / plane) - 2 * (sup + m))
    chunk_slices = int(min(max(chunk_slices, 1), total))
    all_pos, all_val = [], []
    for c0 in range(-pad, nz + pad, chunk_slices):
        c1 = min(c0 + chunk_slices, nz + pad)
        s0, s1 = c0 - m, c1 + m                  # score rows needed
        w0, w1 = s0 - sup, s1 + sup              # image rows needed (zero outside)
        shape = fft.fast_shape((w1 - w0, ny + 2 * sup, nx + 2 * sup))
        work = np.zeros(shape, np.float32)
        r0, r1 = max(w0, 0), min(w1, nz)
        if r1 > r0:
            blk = work[r0 - w0:r1 - w0, sup:sup + ny, sup:sup + nx]
            blk[...] = norm[r0:r1]
            blk -= np.float32(mean)
        spec = fft.rfftn(work, backend=backend, threads=threads)
        del work
        _apply_template(spec, shape[0], shape[1], shape[2], R, Rout, alpha, s)
        out = fft.irfftn(spec, shape, backend=backend, threads=threads)
        del spec
        # score rows s0..s1 and y, x from -pad .. n + pad
        sc = np.ascontiguousarray(out[s0 - w0:s1 - w0, sup - pad:sup + ny + pad,
                                      sup - pad:sup + nx + pad])
        del out
        sc *= np.float32(tnorm)
        zi = np.arange(s0, s1) + pad             # rows in the padded-z index of fz_all
        fz = np.where((zi >= 0) & (zi < fz_all.size), fz_all[np.clip(zi, 0, fz_all.size - 1)],
                      0.0).astype(np.float32)
        _divide_visible(sc, fz, fy_all, fx_all, np.float32(0.08))
        pos, vals = _local_maxima(sc, size, 0.15)
        pos[:, 0] += s0
        pos[:, 1:] -= pad
        core = (pos[:, 0] >= c0 - 0.5) & (pos[:, 0] < c1 - 0.5)
        all_pos.append(pos[core])
        all_val.append(vals[core])
        del sc
    pos = np.concatenate(all_pos) if all_pos else np.empty((0, 3))
    vals = np.concatenate(all_val) if all_val else np.empty(0)
    return _select_peaks(pos, vals, d, norm.shape, threshold=threshold)


# =========================================================================== 4. refinement

@dataclass
class _Fit:
    centres: np.ndarray
    radii: np.ndarray
    s: float
    void: float
    grain: float
    alive: np.ndarray
    noise: float = float("nan")
    residual: np.ndarray = None
    n_iter: int = 0
    converged: bool = False
    radius_std: float = float("nan")
    s_std: float = float("nan")
    centre_std: np.ndarray = None
    masked: np.ndarray = None


def _global_system(gsum, a, b, with_R, with_s):
    """Normal equations (H, g) of the global parameters from :func:`_model_sums_kernel`."""
    (nv, sS, sSS, sI, sIS, _, ejr, ejs, jrr, jss, jrs, sjr, sjs, jr, js, _) = gsum
    D = a - b
    eS = sIS - b * sS - D * sSS          # sum e S
    e1 = sI - b * nv - D * sS            # sum e
    names = ["a", "b"]
    rows = {"a": (sSS, sS - sSS), "b": (sS - sSS, nv - 2 * sS + sSS)}
    gv = {"a": eS, "b": e1 - eS}
    if with_R:
        names.append("R")
        gv["R"] = D * ejr
    if with_s:
        names.append("s")
        gv["s"] = D * ejs
    # cross terms with J_a = S, J_b = 1 - S, J_R = D jr, J_s = D js
    cross = {("a", "R"): D * sjr, ("b", "R"): D * (jr - sjr), ("R", "R"): D * D * jrr,
             ("a", "s"): D * sjs, ("b", "s"): D * (js - sjs), ("s", "s"): D * D * jss,
             ("R", "s"): D * D * jrs}
    m = len(names)
    H = np.zeros((m, m))
    for i, ni in enumerate(names):
        for j, nj in enumerate(names):
            if ni in "ab" and nj in "ab":
                H[i, j] = rows[ni]["ab".index(nj)]
            else:
                H[i, j] = cross.get((ni, nj), cross.get((nj, ni), 0.0))
    return H, np.array([gv[n] for n in names]), names


def _global_step(gsum, a, b, with_R, with_s):
    H, g, names = _global_system(gsum, a, b, with_R, with_s)
    try:
        return np.linalg.solve(H, g), names
    except np.linalg.LinAlgError:
        return np.zeros(len(names)), names


def _joint_step(H, g, gsum, a, b, alive, fit_radius, fit_global):
    """One Gauss-Newton step: block-diagonal grain steps (relaxed block Jacobi against the
    full-model residual) and the exact joint step of the global parameters.

    The grain-global coupling is left to the iteration: a Schur-complement coupling built
    from each grain's own derivatives (its neighbours' share left out) was measured to
    destabilise small, dense grains (d ~ 10 voxels).

    Returns per-grain steps (N, k), the global step and the global parameter names.
    """
    npart = H.shape[0]
    k = 4 if fit_radius else 3
    Hg, gg, names = _global_system(gsum, a, b, fit_global and not fit_radius, fit_global)
    A = H[:, :k, :k].copy()
    diag = np.einsum("nii->ni", A)
    ok = alive & (diag.min(axis=1) > 1e-9)
    A[ok] += 1e-6 * np.einsum("ni,ij->nij", diag[ok], np.eye(k))
    step = np.zeros((npart, k))
    if ok.any():
        step[ok] = np.linalg.solve(A[ok], g[ok, :k][..., None])[..., 0]
    try:
        dglob = np.linalg.solve(Hg, gg)
    except np.linalg.LinAlgError:
        dglob = np.zeros(len(names))
    return np.clip(OMEGA * step, -2.0, 2.0), dglob, names


def refine(norm, centres, radius, *, blur: float = 1.0, fit_radius: bool = False,
           fit_global: bool = True, max_iter: int = 30, tol: float = 5e-3,
           levels=(0.0, 1.0), levels_first: bool = True, final: bool = True,
           mask=None, progress=None) -> _Fit:
    """Global least-squares fit of blurred partial-volume spheres to a normalised volume.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume (void ~0, grain ~1).
    centres : (N, 3) array
        Initial centres z, y, x (voxels); may lie outside the volume (cut grains).
    radius : float or (N,) array
        Initial radius (voxels).
    blur : float
        Initial PSF sigma (voxels); fitted when ``fit_global``.
    fit_radius : bool
        One radius per grain instead of a common radius.
    fit_global : bool
        Fit the common radius (unless ``fit_radius``) and the blur; the grey levels are
        always fitted.
    max_iter, tol :
        Outer iterations; stop when the largest centre step is below ``tol`` voxels and
        the global parameters change by less than ``min(tol / 10, 2e-4)`` relative. Once the
        globals have converged they are frozen, the model is updated in place and only grains
        still moving (and their neighbours) are refitted.
    levels : (void, grain)
        Initial grey levels of ``norm``.
    levels_first : bool
        Spend the first iteration on the grey levels alone (a safe start when they come from
        the histogram; off when they come from a previous fit).
    final : bool
        Compute the noise, per-grain residuals and standard errors (one more pass).
    mask : (nz, ny, nx) uint8, optional
        0 for voxels to leave out of the fit (an unmodelled phase such as a container).

    Returns
    -------
    _Fit
        Fitted centres (z, y, x), radii, model width ``s``, grey levels, noise, per-grain
        residual ratio, and standard errors from the Gauss-Newton normal equations.
    """
    img = np.ascontiguousarray(norm, dtype=np.float32)
    n0, n1, n2 = img.shape
    wmask = np.zeros((0, 0, 0), np.uint8) if mask is None else \
        np.ascontiguousarray(mask, dtype=np.uint8)
    npart0 = np.asarray(centres).reshape(-1, 3).shape[0]
    gmask = np.ones(npart0, np.bool_)
    if mask is not None:
        # the common radius and blur from grains clear of the masked voxels only: a mask
        # chosen from the residual would bias the ones it cuts
        from scipy.spatial import cKDTree

        bad = np.argwhere(wmask == 0)
        if len(bad):
            r0 = float(np.max(radius)) + _NSIG * math.sqrt(float(blur) ** 2 + PV_VARIANCE) + 1
            d, _ = cKDTree(bad).query(np.asarray(centres).reshape(-1, 3),
                                      distance_upper_bound=r0)
            clear = ~np.isfinite(d)
            if clear.sum() >= 20:
                gmask = clear
    cen = np.array(centres, dtype=np.float64).reshape(-1, 3)
    npart = cen.shape[0]
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (npart,)).copy()
    s = math.sqrt(float(blur) ** 2 + PV_VARIANCE)
    b, a = (float(v) for v in levels)
    alive = np.ones(npart, np.bool_)
    nslab = _nslab(n0)
    converged = False
    it = 0
    res_ext = 2.0
    inv_step = 1.0 / _TAB_STEP
    shape_hi = np.array([n0, n1, n2], float) - 0.5
    gsum = None
    frozen = False  # globals converged: model kept and updated in place, active grains only
    gtol = min(0.1 * tol, 2e-4) if final else 0.1 * tol
    S = None
    active = alive.copy()
    adjacency = None
    for it in range(1, max_iter + 1):
        tab = _table_for(rad, s)
        if frozen:
            if S is None:
                S = _model_kernel(n0, n1, n2, cen, rad, s, alive, nslab, tab, inv_step)
        else:
            S, gsum = _model_sums_kernel(img, cen, rad, s, alive, nslab, a, b, tab, inv_step,
                                         wmask, gmask)
        H, g, _ = _gn_kernel(img, S, cen, rad, s, a, b, alive & active, res_ext, tab,
                             inv_step, False, fit_radius, wmask)
        if not frozen:
            S = None
        # first iteration: the grey levels only (linear least squares, exact)
        first = it == 1 and levels_first
        step, dglob, names = _joint_step(H, g, gsum, a, b, alive & active, fit_radius,
                                         fit_global and not first)
        if frozen:
            dglob[:] = 0.0
        if first:
            step[:] = 0.0
        old_cen = cen.copy() if frozen else None
        was_alive = alive.copy()
        cen += step[:, :3]
        if fit_radius:
            rad = np.clip(rad + step[:, 3], 1.0, None)
        a += dglob[0]
        b += dglob[1]
        rel = 0.0
        for ii, nm in enumerate(names[2:], start=2):
            dv = float(np.clip(dglob[ii], -0.5, 0.5))
            if nm == "R":
                rad += dv
                rel = max(rel, abs(dv) / max(float(rad.mean()), 1.0))
            else:
                s = max(0.3, s + dv)
                rel = max(rel, abs(dv) / s)
        # grains whose centre left the volume by more than R - 1 are invisible: drop
        lim = (rad - 1.0)[:, None]
        gone = ((cen < -0.5 - lim) | (cen > shape_hi + lim)).any(axis=1)
        alive &= ~gone
        smax = np.abs(step[:, :3]).max(axis=1)
        dmax = float(smax[alive].max()) if alive.any() else 0.0
        if progress is not None:
            progress(it, dmax, int((smax[alive] > 0.1).sum()))
        glob_ok = rel < gtol and abs(dglob[0]) < gtol and abs(dglob[1]) < gtol
        if dmax < tol and glob_ok:
            converged = True
            break
        if frozen:
            moved = (smax > 0) & was_alive
            _update_model_kernel(S, old_cen, cen, rad, s, moved | (was_alive & ~alive),
                                 moved & alive, nslab, _table_for(rad, s), inv_step)
            # next: grains still moving and their neighbours
            big = (smax > 0.25 * tol) & alive
            active = big | ((adjacency @ big.astype(np.float64)) > 0)
        elif (it > 2 or not levels_first) and glob_ok and not fit_radius:
            frozen = True
            from scipy.spatial import cKDTree

            tree = cKDTree(cen)
            reach = 2.0 * float(rad.max()) + 2.0 * _NSIG * s + 2.0
            adjacency = tree.sparse_distance_matrix(tree, reach, output_type="coo_matrix").tocsr()
            adjacency.data[:] = 1.0
    S = None
    if not final:
        return _Fit(centres=cen, radii=rad, s=s, void=b, grain=a, alive=alive,
                    n_iter=it, converged=converged)
    # final quality pass at the converged parameters
    tab = _table_for(rad, s)
    S, gsum = _model_sums_kernel(img, cen, rad, s, alive, nslab, a, b, tab, inv_step,
                                         wmask, gmask)
    nv = gsum[0]
    noise = math.sqrt(max(gsum[15], 0.0) / max(nv, 1.0))
    H, g, Q = _gn_kernel(img, S, cen, rad, s, a, b, alive, res_ext, tab, inv_step, True,
                         fit_radius, wmask)
    del S
    resid = np.sqrt(Q[:, 0] / np.maximum(Q[:, 1], 1.0)) / max(noise, 1e-12)
    masked = Q[:, 2] / np.maximum(Q[:, 1] + Q[:, 2], 1.0)
    # standard errors: noise^2 (J^T J)^-1, per grain (3x3); globals from their system
    cstd = np.full((npart, 3), np.nan)
    okk = alive & (np.einsum("nii->ni", H[:, :3, :3]).min(axis=1) > 1e-9)
    if okk.any():
        cov = np.linalg.inv(H[okk, :3, :3])
        cstd[okk] = noise * np.sqrt(np.maximum(np.einsum("nii->ni", cov), 0.0))
    Hg, _, names = _global_system(gsum, a, b, not fit_radius, True)
    try:
        cg = np.linalg.inv(Hg) * noise**2
        r_std = math.sqrt(cg[2, 2]) if "R" in names else float("nan")
        s_std = math.sqrt(cg[names.index("s"), names.index("s")])
    except np.linalg.LinAlgError:
        r_std = s_std = float("nan")
    return _Fit(centres=cen, radii=rad, s=s, void=b, grain=a, alive=alive, noise=noise,
                residual=resid, n_iter=it, converged=converged, masked=masked,
                radius_std=r_std, s_std=s_std,
                centre_std=cstd)


# =========================================================================== diameter

def estimate_diameter(norm) -> float:
    """Rough bead diameter (voxels) from the distance transform of the grain phase.

    The median of the distance-transform maxima of ``norm > 0.5`` (one per grain, at least
    a radius apart) plus half a voxel, times two. Good to a few per cent; :func:`detect`
    then fits the radius.
    """
    from scipy.ndimage import distance_transform_edt, maximum_filter

    mask = norm > 0.5
    if mask.mean() < 1e-3:
        raise InputError("no grains found: almost no voxel is above the mid grey level")
    edt = distance_transform_edt(mask).astype(np.float32)
    mx = maximum_filter(edt, size=5)
    peaks = edt[(edt == mx) & (edt >= 1.5)]
    if peaks.size == 0:
        raise InputError("no grains found by the distance transform")
    # the grain maxima are the largest values; small saddle maxima sit in necks
    top = np.sort(peaks)[::-1]
    r0 = float(np.median(top[: max(1, top.size // 4)]))
    # iterate once with a separation matched to the first guess
    mx = maximum_filter(edt, size=max(3, 2 * int(0.6 * r0) + 1))
    peaks = edt[(edt == mx) & (edt >= 0.6 * r0)]
    r = float(np.median(peaks)) + 0.5
    return 2.0 * r


def contact_peak(centres, diameter, *, window=0.2) -> float:
    """Position of the contact peak of the pair-distance distribution g(r), voxels.

    Pair distances within ``(1 +- window) * diameter`` are histogrammed in bins of
    ``diameter / 500``, smoothed over 3 bins, and the mode is refined by a parabola. For
    packings of touching beads this is the bead diameter (a cross-check of the fit).
    """
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial import cKDTree

    c = np.asarray(centres, dtype=np.float64)
    if len(c) < 2:
        return float("nan")
    d = float(diameter)
    pairs = cKDTree(c).query_pairs((1 + window) * d, output_type="ndarray")
    if not len(pairs):
        return float("nan")
    r = np.linalg.norm(c[pairs[:, 0]] - c[pairs[:, 1]], axis=1)
    r = r[r > (1 - window) * d]
    if r.size < 3:
        return float("nan")
    w = d / 500.0
    edges = np.arange((1 - window) * d, (1 + window) * d + w, w)
    h, _ = np.histogram(r, bins=edges)
    sm = gaussian_filter1d(h.astype(np.float64), 3.0)
    i = int(np.argmax(sm))
    off = 0.0
    if 0 < i < len(sm) - 1:
        den = sm[i - 1] - 2 * sm[i] + sm[i + 1]
        if den < 0:
            off = float(np.clip(0.5 * (sm[i - 1] - sm[i + 1]) / den, -0.5, 0.5))
    return float(edges[i] + (0.5 + off) * w)


# =========================================================================== watershed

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


def unmodelled_mask(norm, fit, *, level: float = 0.12, smooth: float = 1.5, grow: int = 2,
                    min_fraction: float = 0.02):
    """Voxels the sphere model cannot explain (a container wall or floor, debris).

    The residual of the fit, in units of the contrast, smoothed by a Gaussian of ``smooth``
    voxels (noise drops ~20x), above ``level`` in magnitude, dilated by ``grow`` voxels.

    Returns
    -------
    mask : uint8 array (1 = use the voxel) or None when under ``min_fraction`` of the
        voxels are bad. Below 2 % the bad voxels are the caps of grains cut by the faces too
        thin to detect: masking them lowers the RMS centre error near the faces (e.g. 0.0013
        -> 0.0009 d at d = 20) but, being chosen from the residual, biases the radii by
        +0.1 to +0.4 %, so it is not done by default.
    """
    from scipy.ndimage import binary_dilation, gaussian_filter

    nz = norm.shape[0]
    cen = fit.centres[fit.alive]
    rad = fit.radii[fit.alive]
    halo = int(math.ceil(4 * smooth)) + 1
    step = max(16, int(4e6 // max(1, norm.shape[1] * norm.shape[2])))  # ~16 MB slabs
    bad = np.zeros(norm.shape, bool)
    inv = np.float32(1.0 / (fit.grain - fit.void))
    for z0 in range(0, nz, step):          # slab by slab: no full-volume temporaries
        z1 = min(nz, z0 + step)
        a0, a1 = max(0, z0 - halo), min(nz, z1 + halo)
        near = (cen[:, 0] > a0 - rad - 6 * fit.s) & (cen[:, 0] < a1 + rad + 6 * fit.s)
        shifted = cen[near] - np.array([a0, 0.0, 0.0])
        r = render_model((a1 - a0,) + norm.shape[1:], shifted, rad[near], fit.s,
                         levels=(fit.void, fit.grain))
        np.subtract(norm[a0:a1], r, out=r)
        r *= inv
        gaussian_filter(r, smooth, output=r, mode="nearest")
        bad[z0:z1] = np.abs(r[z0 - a0:z1 - a0]) > level
        del r
    if bad.mean() < min_fraction:
        return None
    bad = binary_dilation(bad, iterations=grow)
    return (~bad).view(np.uint8)


# =========================================================================== pipeline

@dataclass(frozen=True, eq=False)
class Detection:
    """Detected grains of one volume (voxel units, centres z, y, x).

    Attributes
    ----------
    centres : (N, 3) float64
        Fitted centres z, y, x, voxels. Includes grains whose centre lies outside the volume
        (flag :data:`FLAG_OUTSIDE`), kept because they were part of the model.
    radii : (N,) float64
        Fitted radii, voxels.
    score : (N,) float64
        Normalised correlation score of the grain's peak (an ideal isolated sphere scores 1).
    residual : (N,) float64
        RMS fit residual within ``R + 2`` of the centre over the global noise (1 = noise).
    flag : (N,) int64
        Bit mask of ``FLAG_*``.
    centre_std : (N, 3) float64
        Standard errors of the centres from the fit, voxels.
    diameter, diameter_std : float
        Fitted common diameter (twice the mean radius) and its standard error, voxels.
    blur : float
        Fitted PSF sigma, voxels (model width ``s = sqrt(blur^2 + 1/12)``).
    void_level, grain_level, noise : float
        In the input volume's grey units.
    shape : tuple
        Volume shape (z, y, x).
    info : dict
        Iterations, convergence, thresholds, timings, diameter estimates.
    """

    centres: np.ndarray
    radii: np.ndarray
    score: np.ndarray
    residual: np.ndarray
    flag: np.ndarray
    centre_std: np.ndarray
    diameter: float
    diameter_std: float
    blur: float
    void_level: float
    grain_level: float
    noise: float
    shape: tuple
    info: dict = field(default_factory=dict)

    def __len__(self):
        return self.centres.shape[0]

    @property
    def inside(self) -> np.ndarray:
        """Grains whose centre lies inside the volume."""
        return (self.flag & FLAG_OUTSIDE) == 0

    def to_packing(self, *, voxel_size=None, metadata=None):
        """The detected grains with centres inside the volume as a :class:`Packing`.

        Positions are x, y, z in voxels, the domain the volume's box
        ``[-0.5, n - 0.5]`` per axis, extras ``score``, ``flag``, ``residual`` and
        ``centre_error`` (per-coordinate RMS standard error of the centre, voxels: the
        statistics' uncertainty budget uses it); ``metadata["diameter_rel_uncertainty"]``.
        """
        from .packing import Box, Packing

        m = self.inside
        nz, ny, nx = self.shape
        meta = {"source": {"kind": "xct2kg.detect", **{k: v for k, v in self.info.items()
                                                         if isinstance(v, (int, float, str))}},
                "diameter_rel_uncertainty": float(self.diameter_std / self.diameter)}
        if metadata:
            meta.update(metadata)
        return Packing(positions=self.centres[m][:, ::-1], radii=self.radii[m],
                       domain=Box((-0.5, -0.5, -0.5), (nx - 0.5, ny - 0.5, nz - 0.5)),
                       units="voxel", diameter=self.diameter,
                       extras={"score": self.score[m], "flag": self.flag[m],
                               "residual": self.residual[m],
                               "centre_error": np.sqrt(np.mean(self.centre_std[m] ** 2,
                                                               axis=1))},
                       voxel_size=voxel_size, metadata=meta)


def _merge_duplicates(cen, score, radius):
    from scipy.spatial import cKDTree

    if len(cen) < 2:
        return np.ones(len(cen), bool)
    tree = cKDTree(cen)
    pairs = tree.query_pairs(0.5 * 2 * radius, output_type="ndarray")
    keep = np.ones(len(cen), bool)
    for i, j in pairs:
        if keep[i] and keep[j]:
            keep[j if score[j] < score[i] else i] = False
    return keep


def detect(volume, diameter, *, blur: float | None = None, fit_radius: bool = False,
           levels=None, threshold=None, max_iter: int = 30, tol: float = 5e-3,
           residual_pass: bool = True, mask_unmodelled: bool = True, backend=None,
           progress: bool = False) -> Detection:
    """Find grain centres in a tomogram (the whole pipeline).

    Parameters
    ----------
    volume : (nz, ny, nx) array, any integer or float dtype (a numpy memmap is fine)
    diameter : float or "auto"
        Bead diameter, voxels; ``"auto"`` estimates it (:func:`estimate_diameter`) and fits
        it. A given diameter is the starting value; the common radius is always fitted.
    blur : float, optional
        PSF sigma in voxels (starting value; fitted). Default 1.
    fit_radius : bool
        Fit one radius per grain.
    levels : (void, grain), optional
        Known grey levels (skip the histogram).
    threshold : float, optional
        Correlation threshold (default adaptive, see :func:`find_peaks`).
    max_iter, tol :
        See :func:`refine`.
    residual_pass : bool
        Look for missed grains in the residual and refit.
    mask_unmodelled : bool
        Leave out voxels the sphere model cannot explain (a container wall or floor:
        :func:`unmodelled_mask`) and refit; grains next to them are flagged
        :data:`FLAG_UNMODELLED`.
    backend : str, optional
        FFT backend (:mod:`xct2kg.fft`).
    progress : bool
        Print stages to stderr.

    Returns
    -------
    Detection

    Raises
    ------
    InputError
        Not a 3-D numeric volume, constant image, bad diameter, no grains found.
    """
    import sys
    import time

    t_start = time.perf_counter()
    times = {}

    def log(msg):
        if progress:
            print(f"detect: {msg} ({time.perf_counter() - t_start:.1f} s)", file=sys.stderr)

    validate_volume(volume, diameter)
    blur0 = 1.0 if blur is None else float(blur)
    t0 = time.perf_counter()
    norm, void, grain = normalise(volume, levels=levels)
    times["normalise"] = time.perf_counter() - t0
    info = {}
    if diameter == "auto":
        t0 = time.perf_counter()
        d0 = estimate_diameter(norm)
        info["diameter_initial"] = d0
        times["estimate_diameter"] = time.perf_counter() - t0
        log(f"initial diameter estimate {d0:.2f} voxels")
        validate_volume(volume, d0)
    else:
        d0 = float(diameter)
    R0 = 0.5 * d0
    t0 = time.perf_counter()
    cen, sc, thr = locate(norm, d0, blur=blur0, threshold=threshold, backend=backend)
    times["correlate_peaks"] = time.perf_counter() - t0
    info["threshold"] = thr
    log(f"{len(cen)} correlation peaks above {thr:.3f}")
    if len(cen) == 0:
        raise InputError("no grains found (no correlation peak above the threshold); "
                         "check the diameter")
    added = np.zeros(len(cen), bool)
    t0 = time.perf_counter()
    # coarse fit, then look for missed grains in the residual, then the full fit
    fit = refine(norm, cen, R0, blur=blur0, fit_radius=fit_radius, max_iter=max_iter,
                 tol=max(tol, 0.2) if residual_pass else tol, final=not residual_pass)
    log(f"fit: {fit.n_iter} iterations")
    if not fit.alive.any():
        raise InputError("no grains found (no correlation peak survived the fit); "
                         "check the diameter")
    if residual_pass:
        rmed = float(np.median(fit.radii[fit.alive]))
        keep = fit.alive & _merge_duplicates(fit.centres, sc, rmed)
        model = render_model(norm.shape, fit.centres[keep], fit.radii[keep], fit.s,
                             levels=(fit.void, fit.grain))
        np.subtract(norm, model, out=model)
        model *= np.float32(1.0 / (fit.grain - fit.void))
        new, nsc, _ = locate(model, 2 * rmed, blur=math.sqrt(max(fit.s**2 - PV_VARIANCE, 0.01)),
                             threshold=max(thr, 0.5), mean=0.0, backend=backend)
        del model
        if len(new) and keep.any():
            from scipy.spatial import cKDTree

            dist, _ = cKDTree(fit.centres[keep]).query(new)
            new, nsc = new[dist > 0.6 * d0], nsc[dist > 0.6 * d0]
        log(f"residual pass: +{len(new)} grains, -{int((~keep).sum())} duplicates/lost")
        cen = np.vstack([fit.centres[keep], new])
        sc = np.r_[sc[keep], nsc]
        added = np.r_[np.zeros(int(keep.sum()), bool), np.ones(len(new), bool)]
        rad0 = np.r_[fit.radii[keep], np.full(len(new), rmed)] if fit_radius else rmed
        fit = refine(norm, cen, rad0, blur=math.sqrt(max(fit.s**2 - PV_VARIANCE, 0.01)),
                     fit_radius=fit_radius, max_iter=max_iter, tol=tol,
                     levels=(fit.void, fit.grain), levels_first=False)
        log(f"refit: {fit.n_iter} iterations, converged={fit.converged}")
    # an unmodelled phase (container wall, floor): mask it out and refit
    mask = unmodelled_mask(norm, fit) if mask_unmodelled else None
    if mask is not None:
        info["masked_fraction"] = float(1.0 - mask.mean())
        log(f"masking {100 * info['masked_fraction']:.2f} % unmodelled voxels, refit")
        keep = fit.alive
        cen, sc, added = fit.centres[keep], sc[keep], added[keep]
        fit = refine(norm, cen, fit.radii[keep] if fit_radius else float(np.median(fit.radii[keep])),
                     blur=math.sqrt(max(fit.s**2 - PV_VARIANCE, 0.01)), fit_radius=fit_radius,
                     max_iter=max_iter, tol=tol, levels=(fit.void, fit.grain),
                     levels_first=False, mask=mask)
        del mask
        log(f"masked refit: {fit.n_iter} iterations, converged={fit.converged}")
    times["refine"] = time.perf_counter() - t0
    alive = fit.alive
    if not alive.any():
        raise InputError("no grains found (no correlation peak survived the fit)")
    c = fit.centres[alive]
    r = fit.radii[alive]
    added = added[alive]
    sc = sc[alive]
    if len(c) == 0:
        raise InputError("no grains found")
    shape = np.array(norm.shape, float)
    dist_face = np.minimum(c + 0.5, shape - 0.5 - c).min(axis=1)
    flag = np.zeros(len(c), np.int64)
    flag[dist_face < r] |= FLAG_CUT
    flag[dist_face < 0] |= FLAG_OUTSIDE
    resid = fit.residual[alive]
    med = float(np.median(resid))
    flag[resid > max(1.25, 1.25 * med)] |= FLAG_POOR_FIT
    flag[added] |= FLAG_ADDED
    if fit.masked is not None:
        flag[fit.masked[alive] > 0.02] |= FLAG_UNMODELLED
    scale = grain - void
    blur_fit = math.sqrt(max(fit.s**2 - PV_VARIANCE, 0.0))
    if fit_radius:
        # per-grain radii: the diameter from the grains not cut by a face
        whole = r[(flag & FLAG_CUT) == 0]
        whole = whole if whole.size >= 2 else r
        diameter = 2.0 * float(np.median(whole))
        diameter_std = 2.0 * 1.2533 * float(np.std(whole)) / math.sqrt(whole.size)
    else:
        diameter = 2.0 * float(np.mean(r))
        diameter_std = 2.0 * fit.radius_std
    info["diameter_gr"] = contact_peak(c, diameter)
    info.update({
        "n_iter": fit.n_iter, "converged": fit.converged, "n_found": int(len(c)),
        "n_inside": int((flag & FLAG_OUTSIDE == 0).sum()), "n_added": int(added.sum()),
        "model_width": fit.s, "blur_std": fit.s_std * fit.s / max(blur_fit, 1e-9),
        "seconds": time.perf_counter() - t_start,
        **{f"seconds_{k}": v for k, v in times.items()},
    })
    return Detection(
        centres=c, radii=r, score=sc, residual=resid, flag=flag,
        centre_std=fit.centre_std[alive], diameter=diameter, diameter_std=diameter_std,
        blur=blur_fit, void_level=void + fit.void * scale, grain_level=void + fit.grain * scale,
        noise=fit.noise * scale, shape=tuple(int(v) for v in norm.shape), info=info)


# =========================================================================== accuracy bound

def cramer_rao_rms(diameter, blur, snr) -> float:
    """Cramer-Rao bound of the 3-D RMS centre error of one isolated sphere, in units of d.

    Model: :func:`sphere_profile` with ``s = sqrt(blur^2 + 1/12)``, contrast 1, white
    Gaussian noise of standard deviation ``1 / snr`` per voxel (SNR = grain-void contrast over
    noise sigma). The centre decouples from radius, blur and levels by symmetry, so the
    bound is ``sqrt(3) / (snr * sqrt(sum_x (dP/dx)^2))`` per the 3 axes.
    """
    R = 0.5 * float(diameter)
    s = math.sqrt(float(blur) ** 2 + PV_VARIANCE)
    h = int(math.ceil(R + 6 * s)) + 1
    ax = np.arange(-h, h + 1, dtype=np.float64) + 0.3  # off-grid centre (result ~independent)
    z, y, x = np.meshgrid(ax, ax - 0.1, ax + 0.17, indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    eps = 1e-4
    dp = (sphere_profile(r + eps, R, s) - sphere_profile(r - eps, R, s)) / (2 * eps)
    fx = float(((dp * x / r) ** 2).sum())
    fy = float(((dp * y / r) ** 2).sum())
    fz = float(((dp * z / r) ** 2).sum())
    var = (1.0 / fx + 1.0 / fy + 1.0 / fz) / snr**2
    return math.sqrt(var) / float(diameter)
