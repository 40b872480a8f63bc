"""Honest centre errors: the fit residual's autocorrelation and what it does to a centre.

:func:`~.fit.refine` quotes ``noise^2 (J^T J)^-1`` per grain, the covariance for white noise.
The residual of a reconstructed scan is not white: filtered back projection and detector
blur correlate the noise over a few voxels, and streaks, rings and the mismatch between the
model's point spread and the scanner's leave structure over a bead's size. For a residual
field ``e`` with autocovariance ``C(D)`` the covariance of a least-squares centre is the
sandwich ``H^-1 (J^T C J) H^-1``; for one grain and one axis this is the white-noise variance
times

``f^2 = sum_D rho(D) A_J(D) / A_J(0)``,

with ``rho = C / C(0)`` the residual's autocorrelation (measured here from the data, in the
field of view, outside the masked voxels and away from the faces, after the grains' mean
edge profile as the data show it is taken out: an edge mismatch every grain shares moves no
centre) and ``A_J`` the autocorrelation of the centre derivative ``dP/dc`` of the model
ball. The sum runs over lags within :data:`CORR_RANGE` model widths (the range of the
reconstruction's noise correlation; longer-range structure of a CT residual is locked to the
packing and the stationary sandwich over-counts it). The detector multiplies its quoted
centre errors by ``f`` per axis (:func:`centre_std_inflation`); ``f = 1`` for white noise.
:func:`neighbour_coupling` adds what the one-grain-at-a-time covariance leaves out: the
overlap of neighbouring grains' models (a few per cent). Lengths are voxels, arrays
``(z, y, x)``.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import numba

from .model import render_model, sphere_profile

__all__ = ["residual_autocorrelation", "derivative_autocorrelation", "centre_std_inflation",
           "neighbour_coupling", "sample_slabs", "MAX_CORR_VOXELS", "CORR_RANGE",
           "SAMPLE_VOXELS", "SAMPLE_SLABS"]

#: the whole-volume estimate measures the autocorrelation on at most this many voxels (a
#: central z slab)
MAX_CORR_VOXELS = 2 ** 24
#: volumes over twice this many voxels: the centre-error statistics from about this many
#: voxels in SAMPLE_SLABS z slabs spread over the height (the quoted errors' factors move by
#: ~1 %, issue 15), not the whole volume
SAMPLE_VOXELS = 2 ** 22
SAMPLE_SLABS = 4
#: range of the residual's correlation that counts as noise, in model widths ``s``: the
#: reconstruction's noise is correlated over the width of its point spread (FBP filter,
#: detector blur, PSF). The residual of a CT scan is also correlated over a bead's size
#: (streaks and contacts locked to the packing), which the sandwich over-counts: with every
#: lag up to 2R + 3s the quoted errors came out 1.6x the measured ones on the d = 20 scans,
#: 1.3x on small_d12; with 3 s, 0.8-1.1x on the CT scans (see tests/test_ct_detection.py)
CORR_RANGE = 3.0


def residual_autocorrelation(resid, use, max_lag: int, *, overwrite: bool = False) -> np.ndarray:
    """Autocorrelation ``rho(D)`` of a residual field over the voxels ``use``, lags
    ``|D_k| <= max_lag`` per axis.

    Parameters
    ----------
    resid : (nz, ny, nx) float array
        Residual (data minus model); values outside ``use`` are ignored.
    use : (nz, ny, nx) bool array or None
        Voxels that take part (None: all).
    max_lag : int
        Largest lag per axis, voxels.
    overwrite : bool
        ``resid`` (float32, C-contiguous) may be overwritten: no copy of the volume.

    Returns
    -------
    (2 L + 1,) * 3 float64
        ``rho`` with ``rho[L, L, L] = 1`` (the mean over the pairs of voxels both in ``use``
        at each lag, over the variance); NaN where no pair exists.
    """
    num, den = _autocovariance_sums(resid, use, max_lag, overwrite=overwrite)
    return _rho(num, den, int(max_lag))


def _rho(num, den, L):
    """``rho`` from the lag sums of :func:`_autocovariance_sums` (summed over samples)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = np.where(den > 0.5, num / den, np.nan)
    return cov / cov[L, L, L]


def _autocovariance_sums(resid, use, max_lag: int, *, overwrite: bool = False):
    """Lag sums ``(sum_x e(x) e(x + D), number of pairs)`` of the residual over ``use``
    (minus its mean there), lags ``|D_k| <= max_lag``: what :func:`residual_autocorrelation`
    divides; sums of several samples (z slabs) pool them."""
    from scipy import fft as sfft

    L = int(max_lag)
    shape = [sfft.next_fast_len(n + L, real=(k == 2)) for k, n in enumerate(resid.shape)]
    # the mask as float32, zero padded to the transform's shape (what rfftn(s=shape) pads
    # it to: the same transform, one volume-size array less)
    m = np.zeros(shape, np.float32)
    core = tuple(slice(0, n) for n in resid.shape)
    m[core] = 1.0 if use is None else use
    # e = resid on the voxels used, 0 elsewhere, minus its mean on them (in place when
    # allowed: fresh volume-size arrays cost page faults, more than the arithmetic)
    own = overwrite and isinstance(resid, np.ndarray) and resid.dtype == np.float32 and \
        resid.flags.c_contiguous
    e = resid if own else np.array(resid, dtype=np.float32, order="C")
    if use is not None:
        off = ~np.asarray(use, bool)
        np.copyto(e, np.float32(0.0), where=off)
    c = np.float32(e.sum(dtype=np.float64) / max(float(m.sum(dtype=np.float64)), 1.0))
    if use is None:
        e -= c
    else:
        np.subtract(e, c, out=e, where=~off)
        del off

    def acorr(a):
        f = sfft.rfftn(a, s=shape, workers=-1)
        f *= np.conj(f)
        out = sfft.irfftn(f, s=shape, workers=-1)
        idx = [np.r_[np.arange(n - L, n), np.arange(0, L + 1)] for n in shape]
        return out[np.ix_(*idx)].astype(np.float64)

    num = acorr(e)
    den = acorr(m)
    return num, den


def derivative_autocorrelation(radius: float, s: float, max_lag: int) -> np.ndarray:
    """Autocorrelation ``A_k(D)`` of the centre derivatives ``dP/dc_k`` (k = z, y, x) of the
    model ball (:func:`~.model.sphere_profile`, radius ``radius``, width ``s``, voxels), lags
    ``|D_k| <= max_lag``; shape ``(3, 2 L + 1, 2 L + 1, 2 L + 1)``."""
    from scipy import fft as sfft

    L = int(max_lag)
    h = int(math.ceil(radius + 5.0 * s)) + 1
    ax = np.arange(-h, h + 1, dtype=np.float64) + 0.27  # off-grid centre
    z, y, x = np.meshgrid(ax, ax - 0.11, ax + 0.19, indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    eps = 1e-4
    dp = (sphere_profile(r + eps, radius, s) - sphere_profile(r - eps, radius, s)) / (2 * eps)
    n = sfft.next_fast_len(2 * h + 1 + L)
    idx = np.r_[np.arange(n - L, n), np.arange(0, L + 1)]
    out = np.empty((3, 2 * L + 1, 2 * L + 1, 2 * L + 1))
    for k, comp in enumerate((z, y, x)):
        f = sfft.rfftn(dp * comp / r, s=(n, n, n))
        f *= np.conj(f)
        out[k] = sfft.irfftn(f, s=(n, n, n))[np.ix_(idx, idx, idx)]
    return out


def sample_slabs(shape, *, sample_voxels: int | None = SAMPLE_VOXELS,
                 n_slabs: int = SAMPLE_SLABS, min_thickness: int = 1):
    """The z slabs ``[(z0, z1), ...]`` on which :func:`centre_std_inflation` estimates its
    statistics: None (the whole volume) up to ``2 sample_voxels`` voxels, else ``n_slabs``
    slabs of equal thickness (at least ``min_thickness``), together about ``sample_voxels``
    voxels, centred at ``(k + 1/2) nz / n_slabs`` (spread over the height: a pour's floor,
    bulk and free surface). Deterministic."""
    nz, ny, nx = (int(v) for v in shape)
    if sample_voxels is None or nz * ny * nx <= 2 * sample_voxels:
        return None
    n = max(1, int(n_slabs))
    t = max(int(min_thickness), int(math.ceil(sample_voxels / max(ny * nx, 1) / n)))
    if n * t >= nz:
        return None
    out = []
    for k in range(n):
        z0 = int(round((k + 0.5) * nz / n - 0.5 * t))
        z0 = min(max(z0, 0), nz - t)
        out.append((z0, z0 + t))
    return out


def _slab_grains(fit, z0, z1, margin):
    """The live grains within ``margin`` (voxels) of the z slab ``[z0, z1)`` and their
    centres in the slab's frame."""
    sel = fit.alive & (fit.centres[:, 0] > z0 - margin) & (fit.centres[:, 0] < z1 + margin)
    return sel, fit.centres[sel] - np.array([z0, 0.0, 0.0])


def pooled_edge_profile(norm, fit, slabs, *, psf=None, exclude=None) -> dict:
    """:func:`~.psf.learn_profile` from the z slabs ``[(z0, z1), ...]`` only: every voxel
    of a slab is a sample of the edge profile at its ``(t, direction)`` with every grain
    that reaches it modelled, so the slabs' sums pool (a partition of the volume gives the
    whole volume's profile, to rounding). Same dict as ``learn_profile``."""
    from .psf import learn_profile

    R = float(np.median(fit.radii[fit.alive]))
    margin = R + 6.0 * float(fit.s)
    acc = cnt = learned = None
    for z0, z1 in slabs:
        sel, cen = _slab_grains(fit, z0, z1, margin)
        sub = SimpleNamespace(centres=cen, radii=fit.radii[sel], alive=np.ones(len(cen), bool),
                              s=fit.s, grain=fit.grain, void=fit.void)
        learned = learn_profile(norm[z0:z1], sub, psf=psf,
                                exclude=None if exclude is None else exclude[z0:z1])
        a_ = learned["profile"] * learned["count"]
        acc = a_ if acc is None else acc + a_
        cnt = learned["count"] if cnt is None else cnt + learned["count"]
    return dict(learned, profile=acc / np.maximum(cnt, 1e-12), count=cnt)


def centre_std_inflation(norm, fit, exclude=None, *, psf=None,
                         max_voxels: int = MAX_CORR_VOXELS,
                         sample_voxels: int | None = SAMPLE_VOXELS,
                         n_slabs: int = SAMPLE_SLABS, slabs=None) -> dict:
    """Per-axis factors ``f_z, f_y, f_x`` by which correlated residuals enlarge the
    white-noise centre errors of ``fit`` (module docstring).

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        The volume ``fit`` was fitted to.
    fit : :class:`~.fit.Fit`
    exclude : (nz, ny, nx) bool, optional
        Voxels left out of the fit (outside the field of view, unmodelled phases).
    psf : :class:`~.psf.PointSpread`, optional
        The fit's point spread, when not the isotropic Gaussian.
    max_voxels : int
        Whole-volume estimate: the residual is taken on a central z slab of at most this
        many voxels (the edge profile on the whole volume).
    sample_voxels, n_slabs : int
        Volumes over ``2 sample_voxels`` voxels: both statistics (the residual's
        autocorrelation and the grains' mean edge profile) from ``n_slabs`` z slabs of
        together about ``sample_voxels`` voxels (:func:`sample_slabs`; None: the whole
        volume). Measured against the whole volume (issue 15): the factors move by
        -0.4 % on pour_d12 (d = 12, 15.8 M voxels) and +0.3 % on fan_d20 (d = 20, 24 M);
        two further disjoint slab sets moved them by -0.6 / +0.2 % and -0.6 / +0.7 %
        (a sample's scatter ~0.5 %), for a fifth of the CPU time.
    slabs : list of (z0, z1), optional
        These z slabs instead (a precision check: disjoint sets).

    Returns
    -------
    dict
        ``factor`` (3 floats, z, y, x; at least 0.5), ``max_lag`` (voxels),
        ``rho_nearest`` (the autocorrelation at lag 1 along z, y, x), ``n_voxels`` and
        ``slabs`` (the z slabs sampled; None: the whole-volume estimate).
    """
    alive = fit.alive
    nz, ny, nx = norm.shape
    R = float(np.median(fit.radii[alive]))
    # the lags over which the residual counts as correlated noise: the range of the point
    # spread, CORR_RANGE model widths (per axis: longer along z for an anisotropic one)
    ratio = 1.0 if psf is None else float(psf.ratio)
    reach = CORR_RANGE * float(fit.s) * np.array([ratio, 1.0, 1.0])
    if slabs is None:
        slabs = sample_slabs(norm.shape, sample_voxels=sample_voxels, n_slabs=n_slabs,
                             min_thickness=4 * int(math.ceil(float(reach.max()))))
    if slabs is None:
        nzs = max(1, min(nz, int(max_voxels // max(ny * nx, 1))))
        z0 = (nz - nzs) // 2
        rho_slabs, learn_slabs = [(z0, z0 + nzs)], [(0, nz)]
        L = max(1, int(math.ceil(min(float(reach.max()), 0.25 * min(nzs, ny, nx)))))
    else:
        slabs = [(int(z0), int(z1)) for z0, z1 in slabs]
        rho_slabs = learn_slabs = slabs
        L = max(1, int(math.ceil(min(float(reach.max()), 0.25 * min(nz, ny, nx)))))
    margin = R + 6.0 * fit.s

    def grains(z0, z1):
        return _slab_grains(fit, z0, z1, margin)

    # the grains' mean edge profile as the data show it: a mismatch of the model's edge
    # that every grain shares is symmetric about each centre and moves none, so it must
    # not count as correlated noise
    from .psf import PointSpread, _clean, learn_profile

    base = psf if psf is not None else PointSpread()
    if base.is_learned:
        mean_psf = base
    elif learn_slabs == [(0, nz)]:
        mean_psf = _clean(learn_profile(norm, fit, psf=base, exclude=exclude), base.ratio)
    else:
        learned = pooled_edge_profile(norm, fit, learn_slabs, psf=base, exclude=exclude)
        mean_psf = _clean(learned, base.ratio)
    # voxels near the faces: cut grains, and grains beyond the faces nobody fitted
    edge = int(math.ceil(R + 3.0 * fit.s))
    num = den = None
    n_used = 0
    for z0, z1 in rho_slabs:
        nzs = z1 - z0
        sel, cen = grains(z0, z1)
        model = render_model((nzs, ny, nx), cen, fit.radii[sel], fit.s,
                             levels=(fit.void, fit.grain), psf=mean_psf)
        np.subtract(norm[z0:z1], model, out=model)
        face = np.ones((nzs, ny, nx), bool)
        zlo = edge if z0 == 0 else 0
        zhi = nzs - edge if z1 == nz else nzs
        face[max(zlo, 0):max(zhi, 0), edge:ny - edge, edge:nx - edge] = False
        use = ~face if exclude is None else ~(face | np.asarray(exclude[z0:z1], bool))
        n_used += int(use.sum())
        nu, de = _autocovariance_sums(model, use, L, overwrite=True)
        del model
        num, den = (nu, de) if num is None else (num + nu, den + de)
    rho = _rho(num, den, L)
    A = derivative_autocorrelation(R, fit.s, L)
    g = np.arange(-L, L + 1, dtype=np.float64)
    ok = np.isfinite(rho) & ((g[:, None, None] / reach[0]) ** 2 + (g[None, :, None] / reach[1])
                             ** 2 + (g[None, None, :] / reach[2]) ** 2 <= 1.0)
    f2 = [float((rho[ok] * A[k][ok]).sum() / A[k][L, L, L]) for k in range(3)]
    fac = [max(0.5, math.sqrt(max(v, 0.0))) for v in f2]
    return {"factor": fac, "max_lag": L,
            "rho_nearest": [float(rho[L + 1, L, L]), float(rho[L, L + 1, L]),
                            float(rho[L, L, L + 1])],
            "n_voxels": n_used, "slabs": slabs}


def _coupling_functions(radius: float, s: float, rho_max: float):
    """Radial parts of the gradient cross-correlation ``G(D) = sum_x grad P(x) grad P(x - D)^T``
    of the model ball (radius, width ``s``, voxels): ``G = -(Q'' n n^T + Q'/rho (1 - n n^T))``
    with ``Q`` the ball's autocorrelation, by Hankel transforms. Returns ``(rho, a, b)`` with
    ``G(D) = a(rho) n n^T + b(rho) (1 - n n^T)`` tabulated on ``rho`` in ``[0, rho_max]``."""
    r_max = radius + 7.0 * s
    dr = min(0.05, s / 10.0)
    r = np.arange(0.5 * dr, r_max, dr)
    P = sphere_profile(r, radius, s)
    dk = math.pi / (4.0 * (rho_max + r_max))
    k = np.arange(0.5 * dk, 7.0 / s, dk)
    kr = np.outer(k, r)
    Ph = 4.0 * math.pi * (np.sinc(kr / math.pi) * (P * r * r)).sum(axis=1) * dr
    F = Ph * Ph * k ** 4 * dk / (2.0 * math.pi ** 2)
    rho = np.linspace(0.0, rho_max, 512)
    x = np.outer(rho, k)
    xs = np.where(x > 1e-6, x, 1.0)
    j0 = np.sinc(x / math.pi)
    j1_over_x = np.where(x > 1e-3, (np.sin(xs) / xs - np.cos(xs)) / (xs * xs), 1.0 / 3.0)
    qp_over_rho = -(j1_over_x * F).sum(axis=1)
    qpp = ((-j0 + 2.0 * j1_over_x) * F).sum(axis=1)
    return rho, -qpp, -qp_over_rho


def neighbour_coupling(centres, radius: float, s: float, *, chunk: int = 512) -> np.ndarray:
    """Per-grain, per-axis factors (>= 1 in general) by which the overlap of neighbouring
    grains' models enlarges the centre errors over the block-diagonal (one grain at a time)
    ones that :func:`~.fit.refine` quotes.

    The centres' normal matrix has off-diagonal blocks ``(a - b)^2 G(c_j - c_i)`` between
    grains whose blurred edges overlap (:func:`_coupling_functions`); the variance of a
    centre is the diagonal of the inverse, taken here from each grain's local system with its
    neighbours (Schur complement; the neighbours' own outer neighbours are left out), over
    the isolated grain's ``G(0)^-1``. Lengths in voxels; ``centres`` ``(N, 3)`` z, y, x.
    """
    from scipy.spatial import cKDTree

    c = np.asarray(centres, np.float64).reshape(-1, 3)
    n = len(c)
    out = np.ones((n, 3))
    cut = 2.0 * radius + 4.0 * s
    if n < 2:
        return out
    rho_t, a_t, b_t = _coupling_functions(radius, s, cut)
    g0 = float(a_t[0])
    if not g0 > 0:
        return out

    def block(d):
        # G(d) for separation vectors d (..., 3)
        rr = np.linalg.norm(d, axis=-1)
        nn = d / np.maximum(rr, 1e-12)[..., None]
        a = np.interp(rr, rho_t, a_t) / g0
        b = np.interp(rr, rho_t, b_t) / g0
        outer = nn[..., :, None] * nn[..., None, :]
        return a[..., None, None] * outer + b[..., None, None] * (np.eye(3) - outer)

    tree = cKDTree(c)
    kq = min(n, 16)
    while True:  # neighbour lists (N, m) padded with -1, grown until every list fits
        dist, nbr = tree.query(c, k=kq, distance_upper_bound=cut)
        if kq >= n or not np.isfinite(dist[:, -1]).any():
            break
        kq = min(n, 2 * kq)
    dist, nbr = dist.reshape(n, -1)[:, 1:], nbr.reshape(n, -1)[:, 1:]  # the grain itself
    nbr = np.where(np.isfinite(dist), nbr, -1)
    m = int(np.isfinite(dist).sum(axis=1).max()) if dist.size else 0
    if m == 0:
        return out
    nbr = nbr[:, :m]

    def one_chunk(i0):
        idx = np.arange(i0, min(n, i0 + chunk))
        k = len(idx)
        J = nbr[idx]
        valid = J >= 0
        pj = np.where(valid[..., None], c[np.maximum(J, 0)], np.nan)
        Cin = block(pj - c[idx][:, None, :])                       # (k, m, 3, 3)
        Cin[~valid] = 0.0
        Mnn = block(pj[:, None, :, :] - pj[:, :, None, :])           # (k, m, m, 3, 3)
        pair = valid[:, :, None] & valid[:, None, :]
        Mnn[~pair] = 0.0
        eye = np.eye(3)
        diag = np.arange(m)
        Mnn[:, diag, diag] = eye
        M = Mnn.transpose(0, 1, 3, 2, 4).reshape(k, 3 * m, 3 * m)
        B = Cin.transpose(0, 1, 2, 3).reshape(k, 3 * m, 3)
        X = np.linalg.solve(M, B)
        schur = eye - np.einsum("kai,kaj->kij", B, X)
        cov = np.linalg.inv(schur)
        out[idx] = np.sqrt(np.clip(np.einsum("kii->ki", cov), 1.0, None))

    # the chunks are independent (each writes its own rows) and numpy's array and linalg
    # loops release the GIL: threads, as many as numba's, same bits as one at a time
    starts = range(0, n, chunk)
    workers = min(len(starts), max(1, numba.get_num_threads()))
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as ex:
            list(ex.map(one_chunk, starts))
    else:
        for i0 in starts:
            one_chunk(i0)
    return out
