"""Per-grain radii a Laguerre analysis can trust: the fit, standard errors and shrinkage.

:func:`fit_radii` fits each grain's centre and radius after the common-radius fit, with the
grey levels, the blur and the radii's common mode refitted on the volume's interior (near a
face the model is incomplete, and through the globals that biased every radius by
-0.1..-0.3 %);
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
           "NEAR_FACE_ERROR_FACTOR", "GLOBAL_MARGIN_S", "RADIUS_ERROR_CALIBRATION",
           "RADIUS_ERROR_FLOOR", "radius_error"]

#: Per-grain radii are used (Laguerre) only where the estimated true CV of the radii is more
#: than this many times the median relative standard error of one radius.
RESOLVED_RATIO = 3.0

#: The actual radius error over the stated noise-only one (:func:`radius_errors`) allowed for
#: in the decision: the largest ratio measured against truth in the bulk, 1.30 (crops of
#: four packings at d = 14, blur 1.2, SNR 8: 1.08-1.30; periodic renders at d = 12-16, blur
#: 1-1.5, SNR 5-15: 0.8-1.1), rounded up. The stated error holds the neighbours and the
#: globals fixed; their share is what the ratio covers. Where the noise is small, a model
#: error the noise-only figure cannot see shows: :data:`RADIUS_ERROR_FLOOR`.
RADIUS_ERROR_CALIBRATION = 1.4

#: The floor of the actual relative radius error, added in quadrature to the calibrated one
#: (:func:`radius_error`): the ``--full`` run's N = 10^4 periodic renders measured actual /
#: stated 1.06 (d = 12, blur 1.5, SNR 5, CV 1 %: 0.389 % for 0.366 %), 1.34 (d = 16, blur
#: 1.2, SNR 10, CV 2 %: 0.131 % for 0.098 %) and 2.52 (d = 20, blur 1, SNR 15, CV 3 %:
#: 0.127 % for 0.050 %), which ``actual^2 = stated^2 + f^2`` fits with ``f`` 0.13, 0.087 and
#: 0.117 % of the radius; the largest (pipelines/results/full/).
RADIUS_ERROR_FLOOR = 0.0013

#: The radius error of a grain centred within a diameter of a volume face, over its
#: noise-only standard error: its neighbours across the face are cut grains, fitted less well,
#: and their errors reach it through the contacts. Measured 1.4, 1.95, 2.1 and 2.4 (four
#: packings, d = 14, blur 1.2, SNR 8, centres 0.5-1 d inside; mean 1.95) with the globals
#: refitted on the interior (2.4-2.7 before, when the face effects reached every grain
#: through the levels and the blur).
NEAR_FACE_ERROR_FACTOR = 2.0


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


#: The grey levels, the model width and the common mode of the radii are refitted on the
#: voxels at least ``R + GLOBAL_MARGIN_S * s`` from every volume face (R the median radius).
#: Near a face the model is incomplete (grains centred outside are not all in it, a
#: renderer's reflect-mode blur): there the common fit's levels and width trade against the
#: radii of every grain. Measured on a clean render (d = 16, blur 1, CV 2 %): with every
#: voxel the radii come out -0.066 %, the void level +0.005 and the width -0.7 %; with the
#: faces' half-diameter left out +0.0001 %, levels and width exact. ``R + 3 s`` is the
#: deepest a grain centred outside the volume reaches in (3 s: its blur tail to 1e-3).
GLOBAL_MARGIN_S = 3.0

#: Least share of the fitted voxels the interior of :data:`GLOBAL_MARGIN_S` must hold for
#: the globals to be refitted there; below it (a volume of a few diameters) they are refitted
#: on every voxel and ``info["globals_region"]`` says so.
MIN_INTERIOR_FRACTION = 0.1


#: With a ``globals_region`` (:func:`fit_radii`): the grains the globals come from may have
#: up to this fraction of their near voxels masked (the common fit allows
#: :data:`~xct2kg.detect.fit.MAX_MASKED_GLOBALS`, 2 %). On the hardened polydisperse CT
#: proxy (d = 12, CV 3 %, loose in the middle) the unmodelled mask of the first fit takes
#: 17 % of the interior's voxels, in the large pores, and 2 % or 5 % left fewer than 20
#: grains (the region unused); 10 % and 30 % gave the same radii (bias -0.25 / -0.23 %)
REGION_MAX_MASKED = 0.1
#: Least number of grains with their whole shell in that interior for the common radius
#: shift (otherwise the whole volume is used).
MIN_DEEP_GRAINS = 20

#: The grain steps are damped where they reverse from this iteration on.
DAMP_FROM = 8


def _interior_weights(shape, margin, exclude):
    """uint8 weights: 1 on voxels at least ``margin`` from every face (and not excluded)."""
    n = np.asarray(shape)
    ax = [np.minimum(np.arange(k), k - 1 - np.arange(k)) >= margin for k in n]
    w = (ax[0][:, None, None] & ax[1][None, :, None] & ax[2][None, None, :])
    if exclude is not None:
        w = w & ~np.asarray(exclude, dtype=bool)
    return np.ascontiguousarray(w).view(np.uint8)


def fit_radii(norm, centres, radius, s, levels, noise, *, exclude=None, max_iter: int = 40,
              tol: float = 2e-3, omega: float = 0.85, fit_globals: bool = True,
              blur_bounds=(0.0, 6.0), globals_region=None):
    """Per-grain radii (and centres) from a converged common-radius fit.

    Each iteration is two Gauss-Newton steps in turn: (1) the globals -- grey levels, model
    width ``s`` and a shift common to every radius -- exactly, from the normal equations of
    the voxels in the interior (:data:`GLOBAL_MARGIN_S`); (2) each grain's centre and radius
    (block Jacobi against the full-model residual, relaxed by ``omega``) with the globals
    held. Fitting both at once (``refine(fit_radius=True)``) lets the common mode of the
    radii and the levels / blur correct the same residual in the same step and drifts away
    (measured at d = 14, blur 1.2, SNR 8: steps growing ~11 % per iteration); holding the
    globals at the common fit's values instead leaves the radii biased by that fit's
    levels and width (-0.13 % at d = 16, blur 1, SNR 10, CV 2 %; the levels alone moved it
    to -0.09 % over three alternations). In turn the two steps converge in ~10-20
    iterations.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
    centres : (N, 3), radius : float or (N,)
        Starting centres (z, y, x) and radii, voxels (from the common-radius fit).
    s, levels, noise :
        Model width, (void, grain) levels and RMS noise of that fit (starting values of the
        globals when ``fit_globals``).
    exclude : (nz, ny, nx) bool, optional
        Voxels left out of the fit.
    max_iter, tol :
        Stop when the largest centre or radius step of a grain centred inside the volume
        and the common radius and width steps are below ``tol`` voxels.
    omega : float
        Relaxation of the grain steps.
    fit_globals : bool
        Refit the levels, the width and the common radius (False holds them).
    blur_bounds : (lo, hi)
        PSF sigma bounds (voxels) of the refitted width.
    globals_region : (nz, ny, nx) bool, optional
        The globals from these voxels and the grains whose shell lies in them, as the
        common fit's (:func:`~xct2kg.detect.fit.globals_region`: clear of the faces and of
        ``exclude``, the field of view's edge and a masked wall, by a grain's reach; the
        detector passes the one its common fit used). Default: the voxels
        :data:`GLOBAL_MARGIN_S` widths of a grain's reach from the faces and not excluded,
        and the grains whose shell lies there, its voxels next to a masked tube wall and
        the field of view's edge included. Measured on the hardened polydisperse CT proxy
        (d = 12, CV 3 %, Hann FBP, tube): radius bias noise-free -0.60 % -> -0.25 %, at
        flux 1000 -0.72 % -> -0.44 %; its monochromatic noise-free twin -0.17 % -> -0.02 %.

    Returns
    -------
    centres : (N, 3), radii : (N,), std : (N,) float64, n_iter : int, converged : bool,
    globals : dict
        ``std`` is :func:`radius_errors` at the result; ``globals`` holds ``s``, ``void``,
        ``grain`` and ``region`` (``"interior"``, ``"region"`` (``globals_region``),
        ``"whole volume"`` or ``"held"``).
    """
    from ._kernels import _TAB_STEP, _gn_kernel, _model_kernel, _model_sums_kernel, _nslab, \
        _table_for
    from .fit import _global_system
    from .model import model_width

    img = np.ascontiguousarray(norm, dtype=np.float32)
    cen = np.array(centres, dtype=np.float64).reshape(-1, 3)
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(cen),)).copy()
    s = float(s)
    n0, n1, n2 = img.shape
    nslab = _nslab(n0)
    alive = np.ones(len(rad), np.bool_)
    wmask = np.zeros((0, 0, 0), np.uint8) if exclude is None else \
        np.ascontiguousarray(~np.asarray(exclude, dtype=bool)).view(np.uint8)
    b, a = (float(v) for v in levels)
    r_med = float(np.median(rad))
    r_lo, r_hi = 0.5 * r_med, 2.0 * r_med
    s_lo, s_hi = max(0.3, model_width(blur_bounds[0])), model_width(blur_bounds[1])
    # convergence is judged on the grains centred inside the volume: a cap of a grain
    # centred outside (3 voxels out at d = 12) has too little information to stop moving
    inside = np.all((cen >= -0.5) & (cen <= np.asarray(img.shape) - 0.5), axis=1)
    region = "held"
    got = None
    if fit_globals and globals_region is not None:
        from .fit import _region_weights
        from .model import psf_sigma

        got = _region_weights(globals_region, exclude, cen, rad, psf_sigma(s),
                              max_masked=REGION_MAX_MASKED)
    if got is not None:
        gw, gmask = got
        gmask = np.ascontiguousarray(gmask)
        region = "region"
    elif fit_globals:
        reach = r_med + GLOBAL_MARGIN_S * s
        gw = _interior_weights(img.shape, reach, exclude)
        n_fit = img.size if exclude is None else int(wmask.sum())
        # the common radius shift and the width's derivatives from the grains whose whole
        # shell lies in the interior: the grain steps of the others see the faces, and with
        # them in the common shift the two steps had no common fixed point (a shift of
        # 5e-4 voxel undone by the grain steps every iteration, d = 12, blur 1.5)
        face = np.minimum(cen + 0.5, np.asarray(img.shape) - 0.5 - cen).min(axis=1)
        gmask = np.ascontiguousarray(face >= 2.0 * reach)
        region = "interior"
        if int(gw.sum()) < MIN_INTERIOR_FRACTION * n_fit or gmask.sum() < MIN_DEEP_GRAINS:
            gw, region = wmask, "whole volume"
            gmask = np.ones(len(rad), np.bool_)
    damp = np.ones(len(rad))
    prev = None
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        gstep = 0.0
        if fit_globals:
            tab = _table_for(rad, s)
            _, gsum = _model_sums_kernel(img, cen, rad, s, alive, nslab, a, b, tab,
                                         1.0 / _TAB_STEP, gw, gmask)
            Hg, gg, _ = _global_system(gsum, a, b, True, True)
            try:
                dv = np.linalg.solve(Hg, gg)
            except np.linalg.LinAlgError:
                dv = np.zeros(4)
            if np.all(np.isfinite(dv)):
                a += float(dv[0])
                b += float(dv[1])
                dR = float(np.clip(dv[2], -0.5, 0.5))
                rad = np.where(gmask, np.clip(rad + dR, r_lo, r_hi), rad)
                s_new = float(np.clip(s + np.clip(dv[3], -0.5, 0.5), s_lo, s_hi))
                gstep = max(abs(dR), abs(s_new - s))
                s = s_new
        tab = _table_for(rad, s)  # exact profile where the radii differ
        S = _model_kernel(n0, n1, n2, cen, rad, s, alive, nslab, tab, 1.0 / _TAB_STEP)
        H, g, _ = _gn_kernel(img, S, cen, rad, s, a, b, alive, 2.0, tab,
                             1.0 / _TAB_STEP, False, True, wmask)
        del S
        diag = np.einsum("nii->ni", H)
        ok = diag.min(axis=1) > 1e-9
        step = np.zeros((len(rad), 4))
        if ok.any():
            A = H[ok] + 1e-6 * np.einsum("ni,ij->nij", diag[ok], np.eye(4))
            step[ok] = np.linalg.solve(A, g[ok][..., None])[..., 0]
        step = np.clip(omega * step, -1.0, 1.0)
        # a grain whose step reverses its last one (a period-2 cycle between neighbours,
        # seen on cut grains at d = 12, blur 1.5) is damped; the damping relaxes again while
        # its steps keep their direction (as in :func:`~xct2kg.detect.fit.refine`)
        if prev is not None and it > DAMP_FROM:
            rev = np.einsum("ij,ij->i", step, prev) < -0.25 * (
                np.einsum("ij,ij->i", step, step) + np.einsum("ij,ij->i", prev, prev))
            damp = np.where(rev, np.maximum(0.5 * damp, 1 / 16), np.minimum(1.0, 1.5 * damp))
            step *= damp[:, None]
        prev = step.copy()
        cen += step[:, :3]
        rad = np.clip(rad + step[:, 3], r_lo, r_hi)
        moved = float(np.abs(step[inside]).max()) if inside.any() else 0.0
        if max(moved, gstep) < tol:
            converged = True
            break
    std = radius_errors(img, cen, rad, s, (b, a), noise, exclude=exclude)
    return cen, rad, std, it, converged, {"s": s, "void": b, "grain": a, "region": region}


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


def radius_error(cv_noise: float, calibration: float = RADIUS_ERROR_CALIBRATION,
                 floor: float = RADIUS_ERROR_FLOOR) -> float:
    """The actual relative error of one radius allowed for, from its stated (noise-only)
    one: ``sqrt((calibration * cv_noise)^2 + floor^2)`` (:data:`RADIUS_ERROR_CALIBRATION`,
    :data:`RADIUS_ERROR_FLOOR`)."""
    return math.hypot(calibration * cv_noise, floor)


def assess_radii(cv_true: float, cv_noise: float, ratio: float = RESOLVED_RATIO,
                 calibration: float = RADIUS_ERROR_CALIBRATION,
                 floor: float = RADIUS_ERROR_FLOOR):
    """Whether per-grain radii resolve the polydispersity:
    ``cv_true > ratio * radius_error(cv_noise)``.

    Parameters
    ----------
    cv_true : float
        Estimated CV of the true radii.
    cv_noise : float
        Median stated (noise-only) relative error of one radius.
    ratio : float
        How many times the radius error the spread must exceed.
    calibration : float
        Actual over stated radius error allowed for (:data:`RADIUS_ERROR_CALIBRATION`).
    floor : float
        Relative radius error added in quadrature (:data:`RADIUS_ERROR_FLOOR`).

    Returns
    -------
    (resolved, reason) : (bool, str)
    """
    if not (np.isfinite(cv_true) and np.isfinite(cv_noise)):
        return False, "no radius standard errors"
    err = radius_error(cv_noise, calibration, floor)
    what = (f"radius error {100 * err:.3f} % (stated {100 * cv_noise:.3f} % x {calibration:g}, "
            f"the largest actual/stated ratio measured against truth, and a floor of "
            f"{100 * floor:.2f} % in quadrature)")
    if cv_true > ratio * err:
        return True, f"estimated true CV {100 * cv_true:.2f} % > {ratio:g} x {what}"
    return False, (f"estimated true CV {100 * cv_true:.2f} % <= {ratio:g} x {what}: the "
                   f"per-grain radii do not resolve the polydispersity")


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


def per_grain_radii(norm, fit, *, exclude=None, globals_region=None):
    """The per-grain radii stage of :func:`~xct2kg.detect.detect` (``fit_radius=True``).

    From a converged common-radius :class:`~xct2kg.detect.fit.Fit`: :func:`fit_radii` (the
    grains' centres and radii, and the globals refitted on the interior), then
    :func:`shrink_radii` with ``mean`` and ``tau`` set by the grains centred a diameter or
    more inside the volume (at least 20 of them, else those not cut by a face); the errors
    of grains closer to a face are multiplied by :data:`NEAR_FACE_ERROR_FACTOR`.
    ``exclude`` and ``globals_region`` go to :func:`fit_radii`.

    Returns
    -------
    fit : Fit
        ``fit`` with the refitted centres, the posterior-mean radii (live grains), and the
        refitted model width and grey levels.
    std : (N,) float64
        Posterior standard deviation of each radius (voxels; NaN for dead grains).
    info : dict
        :attr:`RadiusEstimate.info` plus ``mean``, ``tau`` (voxels), ``n_iter``,
        ``converged``, ``globals_region`` (where the globals were refitted).
    """
    import dataclasses

    al = np.asarray(fit.alive)
    cen, rad, sd, it, conv, glob = fit_radii(norm, fit.centres[al], fit.radii[al], fit.s,
                                             (fit.void, fit.grain), fit.noise,
                                             exclude=exclude, globals_region=globals_region)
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
    info = dict(est.info, mean=est.mean, tau=est.tau, n_iter=it, converged=conv,
                globals_region=glob["region"])
    if not conv:
        info["resolved"] = False
        info["reason"] = f"the per-grain radius fit did not converge in {it} iterations"
    fit = dataclasses.replace(fit, centres=centres, radii=radii, s=glob["s"],
                              void=glob["void"], grain=glob["grain"])
    return fit, std, info


def laguerre_decision(radii_info, requested: bool = True) -> dict:
    """The ``radii`` block of a summary: are the per-grain radii used for Laguerre cells?

    Decided here from the numbers, not taken from a flag: the per-grain fit converged and
    the estimated true CV exceeds :data:`RESOLVED_RATIO` times the radius error, the stated
    (noise-only) one times :data:`RADIUS_ERROR_CALIBRATION` (:func:`assess_radii`).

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
        ``used`` (bool), ``reason``, ``cv_measured``, ``cv_noise`` (median stated relative
        standard error of one radius), ``cv_error`` (:func:`radius_error` of it),
        ``cv_true`` (estimated true CV), ``ratio_required``, ``error_calibration``,
        ``globals_region`` (where levels, blur and the radii's common mode were refitted).
    """
    out = {"used": False, "ratio_required": RESOLVED_RATIO,
           "error_calibration": RADIUS_ERROR_CALIBRATION,
           "error_floor": RADIUS_ERROR_FLOOR, "cv_measured": None,
           "cv_noise": None, "cv_error": None, "cv_true": None, "globals_region": None}
    if radii_info is None:
        out["reason"] = ("no per-grain radius assessment (fit_radius off, or a chunked "
                         "detection): Voronoi "
                         "cells" if requested else "not requested")
        return out
    for k in ("cv_measured", "cv_noise", "cv_true"):
        v = radii_info.get(k)
        out[k] = float(v) if v is not None and np.isfinite(v) else None
    if out["cv_noise"] is not None:
        out["cv_error"] = radius_error(out["cv_noise"])
    out["globals_region"] = radii_info.get("globals_region")
    if not requested:
        out["reason"] = "Laguerre cells not requested"
        return out
    if not radii_info.get("converged", True):
        out["reason"] = (f"the per-grain radius fit did not converge "
                         f"({radii_info.get('n_iter')} iterations)")
    elif out["cv_true"] is None or out["cv_noise"] is None:
        out["reason"] = str(radii_info.get("reason") or "no radius standard errors")
    else:
        out["used"], out["reason"] = assess_radii(out["cv_true"], out["cv_noise"])
    if out["globals_region"] == "whole volume":
        out["reason"] += ("; levels, blur and the radii's common mode fitted on every voxel "
                          "(the volume has no interior a grain's reach from its faces)")
    if not out["used"]:
        out["reason"] += "; Voronoi cells with one diameter instead"
    return out
