"""Per-grain radii a Laguerre analysis can trust: standard errors and shrinkage.

:func:`radius_errors` gives each fitted radius its standard error from the grain's own
Gauss-Newton normal equations (centre and radius jointly, at the converged model);
:func:`shrink_radii` is an empirical-Bayes (normal-normal) estimate: the spread of the true
radii ``tau`` is what the measured spread leaves after the errors, and each radius is pulled
towards the common one by ``sigma_i^2 / (sigma_i^2 + tau^2)``. :func:`assess_radii` says
whether the per-grain radii resolve the polydispersity (their error well below the spread).
Lengths are voxels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RadiusEstimate", "fit_radii", "radius_errors", "per_grain_radii",
           "laguerre_decision", "shrink_radii", "assess_radii", "RESOLVED_RATIO",
           "NEAR_FACE_ERROR_FACTOR"]

#: Per-grain radii are used (Laguerre) only where the estimated true CV of the radii is more
#: than this many times the median relative standard error of one radius.
RESOLVED_RATIO = 3.0

#: The radius error of a grain centred within a diameter of a volume face, over its
#: noise-only standard error: its neighbours across the face are cut grains, fitted less well,
#: and their errors reach it through the contacts. Measured 2.4 (d = 10, blur 1, SNR 10) and
#: 2.7 (d = 14, blur 1.5, SNR 10) for centres 0.5-1 d inside, against 1.1-1.4 deeper in.
NEAR_FACE_ERROR_FACTOR = 2.5


@dataclass(frozen=True, eq=False)
class RadiusEstimate:
    """Noise-aware per-grain radii (voxels); arrays read-only.

    Attributes
    ----------
    radii : (N,) float64
        Posterior-mean radii (shrunk towards ``mean``).
    std : (N,) float64
        Posterior standard deviations of the radii.
    raw, raw_std : (N,) float64
        The fitted radii and their standard errors.
    mean, tau : float
        Common (mean) radius and the estimated spread of the true radii (voxels).
    info : dict
        ``cv_measured`` (CV of the raw radii), ``cv_noise`` (median ``raw_std / raw``),
        ``cv_true`` (``tau / mean``), ``n_hyper`` (grains used for ``mean`` and ``tau``),
        ``resolved`` and ``reason`` (:func:`assess_radii`).
    """

    radii: np.ndarray
    std: np.ndarray
    raw: np.ndarray
    raw_std: np.ndarray
    mean: float
    tau: float
    info: dict

    def __post_init__(self):
        for name in ("radii", "std", "raw", "raw_std"):
            np.asarray(getattr(self, name)).setflags(write=False)


def radius_errors(norm, centres, radii, s, levels, noise, *, exclude=None) -> np.ndarray:
    """Standard error of each fitted radius (voxels) from its 4x4 normal equations.

    ``noise^2 [(J^T J)^-1]_RR`` with ``J`` the derivatives of the full model in the grain's
    window with respect to its centre and radius (the centre is marginalised). The globals
    (levels, blur) and the neighbours are held, so this is the noise-only error of a grain
    given the rest of the model.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume the fit was made on.
    centres : (N, 3), radii : (N,)
        Fitted centres (z, y, x) and radii, voxels.
    s : float
        Fitted model width.
    levels : (void, grain)
        Fitted grey levels of ``norm``.
    noise : float
        RMS residual of the fit (units of ``norm``).
    exclude : (nz, ny, nx) bool, optional
        Voxels left out of the fit.

    Returns
    -------
    (N,) float64; NaN where the grain has no information.
    """
    from ._kernels import _TAB_STEP, _gn_kernel, _model_kernel, _nslab, _table_for

    img = np.ascontiguousarray(norm, dtype=np.float32)
    cen = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    rad = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
    n0, n1, n2 = img.shape
    alive = np.ones(len(rad), np.bool_)
    tab = _table_for(rad, float(s))  # exact profile where the radii differ
    wmask = np.zeros((0, 0, 0), np.uint8) if exclude is None else \
        np.ascontiguousarray(~np.asarray(exclude, dtype=bool)).view(np.uint8)
    S = _model_kernel(n0, n1, n2, cen, rad, float(s), alive, _nslab(n0), tab, 1.0 / _TAB_STEP)
    b, a = (float(v) for v in levels)
    H, _, _ = _gn_kernel(img, S, cen, rad, float(s), a, b, alive, 2.0, tab, 1.0 / _TAB_STEP,
                         False, True, wmask)
    del S
    out = np.full(len(rad), np.nan)
    diag = np.einsum("nii->ni", H)
    ok = diag.min(axis=1) > 1e-9
    if ok.any():
        cov = np.linalg.pinv(H[ok])
        out[ok] = float(noise) * np.sqrt(np.maximum(cov[:, 3, 3], 0.0))
    return out


def fit_radii(norm, centres, radius, s, levels, noise, *, exclude=None, max_iter: int = 20,
              tol: float = 2e-3, omega: float = 0.85):
    """Per-grain radii (and centres) with the globals of a converged common-radius fit held.

    Block-Jacobi Gauss-Newton on each grain's centre and radius against the full-model
    residual, the model width ``s`` and grey levels fixed. Fitting the radii together with
    the globals (``refine(fit_radius=True)``) lets the common mode of the radii and the
    levels / blur correct the same residual at once and drifts away (measured at d = 14,
    blur 1.2, SNR 8: steps growing ~11 % per iteration after 10 iterations); with the
    globals held the grains' steps are only weakly coupled through their contacts.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
    centres : (N, 3), radius : float or (N,)
        Starting centres (z, y, x) and radii, voxels (from the common-radius fit).
    s, levels, noise :
        Model width, (void, grain) levels and RMS noise of that fit.
    exclude : (nz, ny, nx) bool, optional
        Voxels left out of the fit.
    max_iter, tol :
        Stop when the largest centre or radius step is below ``tol`` voxels.
    omega : float
        Relaxation of the grain steps.

    Returns
    -------
    centres : (N, 3), radii : (N,), std : (N,) float64, n_iter : int, converged : bool
        ``std`` is :func:`radius_errors` at the result.
    """
    from ._kernels import _TAB_STEP, _gn_kernel, _model_kernel, _nslab, _table_for

    img = np.ascontiguousarray(norm, dtype=np.float32)
    cen = np.array(centres, dtype=np.float64).reshape(-1, 3)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(cen),)).copy()
    n0, n1, n2 = img.shape
    alive = np.ones(len(rad), np.bool_)
    wmask = np.zeros((0, 0, 0), np.uint8) if exclude is None else \
        np.ascontiguousarray(~np.asarray(exclude, dtype=bool)).view(np.uint8)
    b, a = (float(v) for v in levels)
    r_lo, r_hi = 0.5 * float(np.median(rad)), 2.0 * float(np.median(rad))
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        tab = _table_for(rad, float(s))  # exact profile where the radii differ
        S = _model_kernel(n0, n1, n2, cen, rad, float(s), alive, _nslab(n0), tab,
                          1.0 / _TAB_STEP)
        H, g, _ = _gn_kernel(img, S, cen, rad, float(s), a, b, alive, 2.0, tab,
                             1.0 / _TAB_STEP, False, True, wmask)
        del S
        diag = np.einsum("nii->ni", H)
        ok = diag.min(axis=1) > 1e-9
        step = np.zeros((len(rad), 4))
        if ok.any():
            A = H[ok] + 1e-6 * np.einsum("ni,ij->nij", diag[ok], np.eye(4))
            step[ok] = np.linalg.solve(A, g[ok][..., None])[..., 0]
        step = np.clip(omega * step, -1.0, 1.0)
        cen += step[:, :3]
        rad = np.clip(rad + step[:, 3], r_lo, r_hi)
        if float(np.abs(step).max()) < tol:
            converged = True
            break
    std = radius_errors(img, cen, rad, s, levels, noise, exclude=exclude)
    return cen, rad, std, it, converged


def _hyper(r, v, iters=200):
    """ML mean and variance of N(mu, tau^2 + v_i) observations ``r`` (fixed point)."""
    mu = float(np.median(r))
    tau2 = max(float(np.var(r) - np.mean(v)), 0.0)
    for _ in range(iters):
        w = 1.0 / (tau2 + v)
        mu_new = float(np.sum(w * r) / np.sum(w))
        # EM update of tau^2 (stays >= 0)
        post_var = tau2 * v / (tau2 + v)
        post_mean = mu_new + tau2 / (tau2 + v) * (r - mu_new)
        tau2_new = float(np.mean((post_mean - mu_new) ** 2 + post_var))
        if abs(tau2_new - tau2) <= 1e-12 + 1e-9 * tau2 and abs(mu_new - mu) < 1e-12:
            mu, tau2 = mu_new, tau2_new
            break
        mu, tau2 = mu_new, tau2_new
    return mu, tau2


def assess_radii(cv_true: float, cv_noise: float, ratio: float = RESOLVED_RATIO):
    """Whether per-grain radii resolve the polydispersity: ``cv_true > ratio * cv_noise``.

    Returns
    -------
    (resolved, reason) : (bool, str)
    """
    if not (np.isfinite(cv_true) and np.isfinite(cv_noise)):
        return False, "no radius standard errors"
    if cv_true > ratio * cv_noise:
        return True, (f"estimated true CV {100 * cv_true:.2f} % > {ratio:g} x radius error "
                      f"{100 * cv_noise:.2f} %")
    return False, (f"estimated true CV {100 * cv_true:.2f} % <= {ratio:g} x radius error "
                   f"{100 * cv_noise:.2f} %: the per-grain radii do not resolve the "
                   f"polydispersity")


def shrink_radii(radii, std, *, use=None, ratio: float = RESOLVED_RATIO) -> RadiusEstimate:
    """Empirical-Bayes radii: each fitted radius pulled towards the common one by its error.

    Model: ``raw_i = r_i + e_i``, ``e_i ~ N(0, std_i^2)``, ``r_i ~ N(mean, tau^2)``; ``mean``
    and ``tau`` by maximum likelihood over the grains in ``use``; posterior mean
    ``mean + tau^2 / (tau^2 + std_i^2) (raw_i - mean)`` and posterior std
    ``tau std_i / sqrt(tau^2 + std_i^2)``.

    Parameters
    ----------
    radii, std : (N,) array
        Fitted radii and their standard errors (voxels). A NaN error counts as infinite
        (that grain gets the common radius).
    use : (N,) bool, optional
        Grains that set ``mean`` and ``tau`` (default all with a finite error); e.g. leave
        out grains cut by a face or fitted poorly.
    ratio : float
        See :func:`assess_radii`.

    Returns
    -------
    RadiusEstimate
    """
    raw = np.asarray(radii, dtype=np.float64).reshape(-1)
    sd = np.asarray(std, dtype=np.float64).reshape(-1)
    fin = np.isfinite(sd) & np.isfinite(raw)
    sel = fin if use is None else (fin & np.asarray(use, dtype=bool))
    if sel.sum() < 3:
        sel = fin
    if sel.sum() < 3:
        mean = float(np.nanmedian(raw)) if raw.size else float("nan")
        info = {"cv_measured": float("nan"), "cv_noise": float("nan"), "cv_true": float("nan"),
                "n_hyper": int(sel.sum()), "resolved": False,
                "reason": "fewer than 3 grains with a radius error"}
        return RadiusEstimate(np.full(raw.size, mean), np.full(raw.size, np.nan), raw, sd,
                              mean, float("nan"), info)
    r, v = raw[sel], sd[sel] ** 2
    mu, tau2 = _hyper(r, v)
    var = np.where(fin, sd, 0.0) ** 2
    shrink = np.where(fin, tau2 / np.maximum(tau2 + var, 1e-300), 0.0) if tau2 > 0 \
        else np.zeros(raw.size)
    post = mu + shrink * np.where(fin, raw - mu, 0.0)
    # posterior std: tau sd / sqrt(tau^2 + sd^2); a grain without an error keeps the prior
    post_std = np.where(fin, np.sqrt(shrink * var), math.sqrt(tau2))
    cv_true = math.sqrt(tau2) / mu
    cv_noise = float(np.median(sd[sel] / raw[sel]))
    resolved, reason = assess_radii(cv_true, cv_noise, ratio)
    info = {"cv_measured": float(np.std(r) / np.mean(r)), "cv_noise": cv_noise,
            "cv_true": cv_true, "n_hyper": int(sel.sum()), "resolved": resolved,
            "reason": reason, "mean_shrinkage": float(np.mean(1.0 - shrink[sel]))}
    return RadiusEstimate(post, post_std, raw, sd, mu, math.sqrt(tau2), info)


def per_grain_radii(norm, fit, *, exclude=None):
    """The per-grain radii stage of :func:`~xct2kg.detect.detect` (``fit_radius=True``).

    From a converged common-radius :class:`~xct2kg.detect.fit.Fit`: :func:`fit_radii` with
    its globals held, then :func:`shrink_radii` with ``mean`` and ``tau`` set by the grains
    centred a diameter or more inside the volume (at least 20 of them, else those not cut by
    a face); the errors of grains closer to a face are multiplied by
    :data:`NEAR_FACE_ERROR_FACTOR`.

    Returns
    -------
    fit : Fit
        ``fit`` with the refitted centres and the posterior-mean radii (live grains).
    std : (N,) float64
        Posterior standard deviation of each radius (voxels; NaN for dead grains).
    info : dict
        :attr:`RadiusEstimate.info` plus ``mean``, ``tau`` (voxels), ``n_iter``,
        ``converged``.
    """
    import dataclasses

    al = np.asarray(fit.alive)
    cen, rad, sd, it, conv = fit_radii(norm, fit.centres[al], fit.radii[al], fit.s,
                                       (fit.void, fit.grain), fit.noise, exclude=exclude)
    n = np.asarray(norm.shape, dtype=np.float64)
    face = np.minimum(cen + 0.5, n - 0.5 - cen).min(axis=1)
    near = face < 2.0 * rad
    sd = np.where(near, NEAR_FACE_ERROR_FACTOR * sd, sd)
    # the common radius and the spread from grains a diameter clear of the faces
    use = ~near if (~near).sum() >= 20 else face >= rad
    est = shrink_radii(rad, sd, use=use)
    centres = np.array(fit.centres)
    radii = np.array(fit.radii)
    std = np.full(len(radii), np.nan)
    centres[al], radii[al], std[al] = cen, est.radii, est.std
    info = dict(est.info, mean=est.mean, tau=est.tau, n_iter=it, converged=conv)
    return dataclasses.replace(fit, centres=centres, radii=radii), std, info


def laguerre_decision(radii_info, requested: bool = True) -> dict:
    """The ``radii`` block of a summary: are the per-grain radii used for Laguerre cells?

    Parameters
    ----------
    radii_info : dict or None
        ``Detection.info["radii"]`` (from ``detect(..., fit_radius=True)``); None when the
        radii were not fitted per grain.
    requested : bool
        Whether a Laguerre tessellation was asked for.

    Returns
    -------
    dict
        ``used`` (bool), ``reason``, ``cv_measured``, ``cv_noise`` (median relative
        standard error of one radius), ``cv_true`` (estimated true CV), ``ratio_required``.
    """
    out = {"used": False, "ratio_required": RESOLVED_RATIO, "cv_measured": None,
           "cv_noise": None, "cv_true": None}
    if radii_info is None:
        out["reason"] = ("no per-grain radius assessment (fit_radius off, or a chunked "
                         "detection): Voronoi "
                         "cells" if requested else "not requested")
        return out
    for k in ("cv_measured", "cv_noise", "cv_true"):
        v = radii_info.get(k)
        out[k] = float(v) if v is not None and np.isfinite(v) else None
    if not requested:
        out["reason"] = "Laguerre cells not requested"
        return out
    out["used"] = bool(radii_info.get("resolved", False))
    out["reason"] = str(radii_info.get("reason", ""))
    if not out["used"]:
        out["reason"] += "; Voronoi cells with one diameter instead"
    return out
