"""Forward-model least squares: centres, radii, blur and grey levels fitted together.

:func:`refine` fits ``I(x) = b + (a - b) * sum_i P(|x - c_i|; R_i, s)`` (:mod:`.model`) by a
block-Jacobi Gauss-Newton iteration: every grain takes its Gauss-Newton step against the
residual of the *full* model, the global parameters take a joint step, and the model is
rebuilt (numba kernels in :mod:`._kernels`). It returns a read-only :class:`Fit`. Lengths
are voxels, centres ``(z, y, x)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._kernels import (_NSIG, _TAB_STEP, _edge_distance, _gn_kernel, _model_kernel,
                       _model_sums_kernel, _nslab, _table_for, _update_model_kernel)
from .model import model_width, psf_sigma

__all__ = ["Fit", "refine", "globals_region", "OMEGA"]

#: with ``globals_region``: voxels where the grains left out of the globals reach more than
#: this (their model, contrast 1: ~R + 3 s) are left out of the globals too
OTHER_TAIL = 1e-3
#: ... and grains with more than this fraction of masked voxels around them (the cube of
#: their reach: a masked wall or floor cuts them)
MAX_MASKED_GLOBALS = 0.02
#: extrapolation of the slow mode (:func:`refine`): the ratio of two successive global steps
#: must lie in this range and their directions agree to this cosine (a reversing step, an
#: oscillation, is left to the plain iteration and its late damping)
EXTRAP_RHO = (0.05, 0.7)
EXTRAP_COS = 0.9
OMEGA = 0.85  # relaxation of the grain steps (block Jacobi; measured best 0.85-0.9)


def _frozen_array(a):
    a = np.asarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Fit:
    """Result of :func:`refine` (voxel units, centres z, y, x); arrays are read-only.

    Attributes
    ----------
    centres : (N, 3) float64
        Fitted centres, voxels (may lie outside the volume).
    radii : (N,) float64
        Fitted radii, voxels.
    s : float
        Fitted Gaussian width of the model, voxels (see :attr:`blur`).
    void, grain : float
        Fitted grey levels, in the units of the normalised volume.
    alive : (N,) bool
        Grains still in the model (a grain whose centre left the volume by more than
        ``R - 1`` is dropped).
    noise : float
        RMS residual over the fitted voxels (NaN when ``final=False``).
    residual : (N,) float64
        RMS residual within ``R + 2`` of each centre over ``noise`` (NaN when not final).
    n_iter : int
    converged : bool
    radius_std, s_std : float
        Standard errors of the common radius and of ``s`` (NaN when not fitted or not final).
    centre_std : (N, 3) float64
        Standard errors of the centres (NaN when not final).
    masked : (N,) float64
        Fraction of each grain's near voxels left out by the mask (NaN when not final).
    diverged : str
        Empty when the fit stayed physical; otherwise what left its bounds (non-finite
        values, the grey levels crossing, a global parameter pinned at a bound).
    at_bounds : tuple of str
        Global parameters that ended at a bound (``"R"``, ``"s"``).
    radius_std_model : float
        Standard error of the common radius from the normal equations alone (white noise);
        :attr:`radius_std` is the largest of it, :attr:`radius_std_grains` and
        :attr:`radius_std_jackknife`.
    radius_std_grains : float
        Standard error of the common radius from the scatter of the grains' own radius
        estimates (captures correlated noise: FBP noise is correlated within a slice).
    radius_std_jackknife : float
        Block-jackknife standard error over spatial blocks of ~3 d (NaN when too few
        blocks); also captures spatially varying systematic error (on CT scans 3-7x the
        scatter over noise seeds, but the only one not exceeded by the error of the
        diameter against the truth on a cupped pour scan).
    n_moving : int
        Grains whose last step exceeded the tolerance.
    moving : (N,) bool
        Those grains (the detector flags them as poor fits).
    """

    centres: np.ndarray
    radii: np.ndarray
    s: float
    void: float
    grain: float
    alive: np.ndarray
    noise: float
    residual: np.ndarray
    n_iter: int
    converged: bool
    radius_std: float
    s_std: float
    centre_std: np.ndarray
    masked: np.ndarray
    diverged: str = ""
    at_bounds: tuple = ()
    radius_std_model: float = float("nan")
    radius_std_jackknife: float = float("nan")
    radius_std_grains: float = float("nan")
    n_moving: int = 0
    moving: np.ndarray = None

    def __post_init__(self):
        for name in ("centres", "radii", "alive", "residual", "centre_std", "masked"):
            _frozen_array(getattr(self, name))
        if self.moving is not None:
            _frozen_array(self.moving)

    @property
    def blur(self) -> float:
        """PSF sigma of the fitted model, voxels: ``sqrt(s^2 - PV_VARIANCE)`` (0 if below)."""
        return psf_sigma(self.s)

    def __len__(self):
        return self.centres.shape[0]

    def take(self, index) -> "Fit":
        """The fit of the grains ``index`` (an integer or boolean index array): every
        per-grain array indexed, the global parameters and the iteration record kept."""
        from dataclasses import replace

        per_grain = {name: getattr(self, name)[index] for name in (
            "centres", "radii", "alive", "residual", "centre_std", "masked")}
        if self.moving is not None:
            per_grain["moving"] = self.moving[index]
        out = replace(self, **per_grain)
        return replace(out, n_moving=int(out.moving.sum()) if out.moving is not None else 0)


def _step_ratio(step, prev):
    """Ratio ``rho`` of ``step`` to ``prev`` along ``prev`` and the cosine of their angle
    (0, 0 for a zero step)."""
    pp = float(prev @ prev)
    ss = float(step @ step)
    if not (pp > 0.0 and ss > 0.0):
        return 0.0, 0.0
    sp = float(step @ prev)
    return sp / pp, sp / math.sqrt(pp * ss)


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


def _joint_step(H, g, gsum, a, b, alive, fit_radius, fit_global, fit_blur=True):
    """One Gauss-Newton step: block-diagonal grain steps (relaxed block Jacobi against the
    full-model residual) and the exact joint step of the global parameters.

    The grain-global coupling is left to the iteration: a Schur-complement coupling built
    from each grain's own derivatives (its neighbours' share left out) was measured to
    destabilise small, dense grains (d ~ 10 voxels).

    Returns per-grain steps (N, k), the global step and the global parameter names.
    """
    npart = H.shape[0]
    k = 4 if fit_radius else 3
    Hg, gg, names = _global_system(gsum, a, b, fit_global and not fit_radius,
                                   fit_global and fit_blur)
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
    if not np.all(np.isfinite(dglob)):
        dglob = np.zeros(len(names))
    return np.clip(OMEGA * step, -2.0, 2.0), dglob, names


def _clear_grains(ex, centres, radius, blur, min_grains: int = 20):
    """Grains whose shell (``R + _NSIG s + 1``) is clear of the voxels ``ex`` and whose centre
    is not in it; None when fewer than ``min_grains``."""
    ex = np.ascontiguousarray(ex, dtype=bool)
    c0 = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    r0 = float(np.max(radius)) + _NSIG * model_width(blur) + 1
    # distance to the excluded set = distance to its boundary for centres outside it
    d = _edge_distance(ex, c0, r0)
    idx = np.clip(np.rint(c0).astype(np.int64), 0, np.array(ex.shape) - 1)
    clear = ~np.isfinite(d) & ~ex[tuple(idx.T)]
    return clear if clear.sum() >= min_grains else None


def _masked_fraction(ex, centres, radius, blur) -> np.ndarray:
    """Fraction of the voxels of ``ex`` in the cube of half-width ``R + _NSIG s + 1`` around
    each centre (a box filter: linear in the volume size)."""
    from scipy.ndimage import uniform_filter

    r0 = float(np.max(radius)) + _NSIG * model_width(blur) + 1
    f = uniform_filter(np.asarray(ex, dtype=np.float32), size=2 * int(math.ceil(r0)) + 1,
                       mode="constant")
    c0 = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    idx = np.clip(np.rint(c0).astype(np.int64), 0, np.array(ex.shape) - 1)
    return f[tuple(idx.T)]


def _region_weights(globals_region, exclude, centres, radius, blur,
                    max_masked: float = MAX_MASKED_GLOBALS):
    """The voxels and grains the global parameters are fitted on, from a
    :func:`globals_region`: the grains whose shell lies in it and that the mask does not cut
    (under ``max_masked`` of their near voxels masked; the common fit's
    :data:`MAX_MASKED_GLOBALS`), and the region's voxels not excluded and clear of the other
    grains' models (:data:`OTHER_TAIL`: cut, near a face, a masked wall or the edge of the
    field of view, their misfit must not reach the globals). Returns ``(weights, grains)``
    (uint8 voxel weights, bool per grain), or None when fewer than 20 grains qualify."""
    region = np.asarray(globals_region, dtype=bool)
    gmask = _clear_grains(~region, centres, radius, blur)
    if gmask is not None and exclude is not None:
        # grains that the mask cuts (a wall, a floor) are left out; a few masked voxels
        # (ring artefacts near the axis) are not a cut
        gmask &= _masked_fraction(exclude, centres, radius, blur) < max_masked
        if gmask.sum() < 20:
            gmask = None
    if gmask is None:
        return None
    if exclude is not None:
        region = region & ~np.asarray(exclude, dtype=bool)
    c0 = np.ascontiguousarray(centres, dtype=np.float64).reshape(-1, 3)
    r0 = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(c0),))
    from .model import render_model

    other = render_model(region.shape, c0[~gmask], r0[~gmask], model_width(blur))
    gw = np.ascontiguousarray(region & (other < OTHER_TAIL)).view(np.uint8)
    del other
    return gw, gmask


def globals_region(shape, exclude, margin: float) -> np.ndarray:
    """Voxels at least ``margin`` (voxels) from every volume face and from every voxel of
    ``exclude`` (outside the field of view, a masked wall or floor): where the sphere model
    is complete, for the global parameters of :func:`refine` (``globals_region``).

    Near a face, the edge of the field of view or a masked phase the model misses what lies
    beyond (cut grains, a tube wall left unmasked next to the field of view's edge, the
    wall beads glued into it), and the grey levels, the width and the common radius fitted
    over those voxels trade against it. :func:`refine` also leaves out the voxels the other
    grains reach (:data:`OTHER_TAIL`) and the grains the mask cuts
    (:data:`MAX_MASKED_GLOBALS`). Measured (diameter bias, common radius): small_d12
    rescanned monochromatic and noise-free (d = 12, the tube unmasked: it lies within a
    grain's reach of the field of view's edge) -0.28 % (ramp) / -0.64 % (Hann, detector
    blur 0.5) over every voxel, -0.02 % / -0.06 % on this interior; a dense packing
    without a tube through the same scanner +0.04 % either way; the demo render
    +0.07 % -> -0.01 %.
    """
    from ._kernels import _far_from

    inside = np.ones(shape, bool) if exclude is None else ~np.asarray(exclude, dtype=bool)
    # = distance_transform_edt(np.pad(inside, 1))[1:-1, 1:-1, 1:-1] >= margin, the same
    # voxels (tests/test_detect_serial_kernels.py), parallel and bounded by the margin:
    # scipy's transform was 6 s wall, single-threaded, of pour_d12's 14 s
    return _far_from(np.ascontiguousarray(inside), float(margin))


def refine(norm, centres, radius, *, blur: float = 1.0, fit_radius: bool = False,
           fit_global: bool = True, fit_blur: bool = True, max_iter: int = 30,
           tol: float = 5e-3, levels=(0.0, 1.0), levels_first: bool = True,
           final: bool = True, exclude=None, psf=None, radius_bounds=None,
           blur_bounds=(0.0, 6.0), max_moving: float = 0.0, progress=None,
           quality: bool = True, globals_region=None) -> Fit:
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
    fit_blur : bool
        With ``fit_global``: fit the blur too (False freezes it at ``blur``).
    max_iter, tol :
        Outer iterations; stop when the largest centre step is below ``tol`` voxels
        (``max_moving``: a fraction of the grains may still move, see below) and
        the global parameters change by less than ``min(tol / 10, 2e-4)`` relative. Once the
        globals have converged they are frozen, the model is updated in place and only grains
        still moving (and their neighbours) are refitted. Where two successive global steps
        keep their direction and shrink by a steady ratio ``rho`` (:data:`EXTRAP_RHO`,
        :data:`EXTRAP_COS`: the slow mode in which the globals and the grains trade, seen on
        CT scans), the next step, grains and globals, is taken ``1 / (1 - rho)`` times (to
        its limit: Aitken), then a plain one: pour_d12's final fit 7 -> 4 iterations,
        small_d12's refit 7 -> 4, the demo's refit 6 -> 5 (each stopped by the same
        tolerances: the centres' RMS error against the truth moved by +0.10 %, -0.02 % and
        +0.09 %). Steps that alternate in sign never qualify (those fits are unchanged to
        the bit).
    levels : (void, grain)
        Initial grey levels of ``norm``.
    levels_first : bool
        Spend the first iteration on the grey levels alone (a safe start when they come from
        the histogram; off when they come from a previous fit).
    final : bool
        Compute the noise, per-grain residuals and standard errors (one more pass).
    quality : bool
        With ``final``: False skips that pass (the tolerances of ``final`` are kept; the
        noise, residuals and standard errors are NaN), for a fit only refitted from.
    exclude : (nz, ny, nx) bool, optional
        True for voxels to leave out of the fit (an unmodelled phase such as a container:
        :func:`~xct2kg.detect.levels.unmodelled_mask`).
    psf : :class:`~xct2kg.detect.psf.PointSpread`, optional
        A point spread other than the isotropic Gaussian (anisotropic or learned; used with
        a common radius, per-grain radii fall back to the isotropic Gaussian); ``s`` is
        then its in-plane width.
    radius_bounds : (lo, hi), optional
        Bounds of the common radius, voxels (default ``[1, inf)``); a radius pinned at a
        bound is reported in :attr:`Fit.at_bounds` and :attr:`Fit.diverged`.
    blur_bounds : (lo, hi)
        Bounds of the PSF sigma, voxels.
    max_moving : float
        Fraction of the grains allowed to still move by more than ``tol`` (but less than
        ``20 tol``) at convergence (grains oscillating at an unmodelled phase or in heavy
        noise; reported as :attr:`Fit.moving`).
    progress : callable, optional
        Called as ``progress(iteration, largest_step, n_moving)`` after each iteration.
    globals_region : (nz, ny, nx) bool, optional
        Voxels the global parameters (grey levels, common radius, width) are fitted on, and
        with them the noise and the globals' standard errors (the grains' own steps use every
        voxel not in ``exclude``): the interior, clear of the faces and of what ``exclude``
        leaves out, where the model is complete (:func:`globals_region`). The common radius
        and width then come from the grains whose shell lies in it. Default: every voxel
        not excluded, and the grains clear of ``exclude``.

    Returns
    -------
    Fit
        Fitted centres (z, y, x), radii, model width ``s``, grey levels, noise, per-grain
        residual ratio, and standard errors from the Gauss-Newton normal equations.
    """
    img = np.ascontiguousarray(norm, dtype=np.float32)
    n0, n1, n2 = img.shape
    # the kernels take a use-mask: uint8, 0 = leave the voxel out, shape (0, 0, 0) = none
    wmask = np.zeros((0, 0, 0), np.uint8) if exclude is None else \
        np.ascontiguousarray(~np.asarray(exclude, dtype=bool)).view(np.uint8)
    npart0 = np.asarray(centres).reshape(-1, 3).shape[0]
    gmask = np.ones(npart0, np.bool_)
    gw = wmask
    if globals_region is not None:
        got = _region_weights(globals_region, exclude, centres, radius, blur)
        if got is None:  # too few grains in it: every voxel, as without a region
            globals_region = None
        else:
            gw, gmask = got
    if globals_region is None:
        # the common radius and blur from grains clear of the masked voxels only: a mask
        # chosen from the residual would bias the ones it cuts
        gmask = None if exclude is None else _clear_grains(exclude, centres, radius, blur)
        if gmask is None:
            gmask = np.ones(npart0, np.bool_)
    cen = np.array(centres, dtype=np.float64).reshape(-1, 3)
    npart = cen.shape[0]
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (npart,)).copy()
    s = model_width(blur)
    r_lo, r_hi = (1.0, math.inf) if radius_bounds is None else (float(v) for v in radius_bounds)
    s_lo = max(0.3, model_width(blur_bounds[0]))
    s_hi = model_width(blur_bounds[1])
    diverged = ""
    pinned = set()
    b, a = (float(v) for v in levels)
    alive = np.ones(npart, np.bool_)
    nslab = _nslab(n0)
    converged = False
    n_moving = 0
    moving = np.zeros(npart, np.bool_)
    prev_step = prev_glob = None
    damp = np.ones(npart)
    gdamp = 1.0
    plain_prev = None  # the last global step when it was a plain (not extrapolated) one
    it = 0
    res_ext = 2.0
    inv_step = 1.0 / _TAB_STEP
    shape_hi = np.array([n0, n1, n2], float) - 0.5
    gsum = None
    frozen = False  # globals converged: model kept and updated in place, active grains only
    gtol = min(0.1 * tol, 2e-4) if final else 0.1 * tol
    if fit_radius:
        # per-grain radii trade against the blur and the grain level (a slow drift that
        # moves no centre): a looser tolerance on the globals
        gtol = max(gtol, 1e-3)
    S = None
    active = alive.copy()
    adjacency = None
    no_deriv = np.zeros_like(gmask)
    for it in range(1, max_iter + 1):
        tab = _table_for(rad, s, psf)
        if frozen:
            if S is None:
                S = _model_kernel(n0, n1, n2, cen, rad, s, alive, nslab, tab, inv_step)
        else:
            # the first iteration of ``levels_first`` needs no dP/dR, dP/ds (the levels alone;
            # the model and the level sums are the same bits without them)
            S, gsum = _model_sums_kernel(img, cen, rad, s, alive, nslab, a, b, tab, inv_step,
                                         gw, no_deriv if it == 1 and levels_first else gmask)
        # first iteration: the grey levels only (linear least squares, exact); the grain
        # normal equations would go unused
        first = it == 1 and levels_first
        if first:
            H, g = np.zeros((npart, 4, 4)), np.zeros((npart, 4))
        else:
            H, g, _ = _gn_kernel(img, S, cen, rad, s, a, b, alive & active, res_ext, tab,
                                 inv_step, False, fit_radius, wmask)
        if not frozen:
            S = None
        step, dglob, names = _joint_step(H, g, gsum, a, b, alive & active, fit_radius,
                                         fit_global and not first, fit_blur)
        if frozen:
            dglob[:] = 0.0
        if first:
            step[:] = 0.0
        # a step that reverses the last one (a period-2 cycle: the block-Jacobi iteration
        # can oscillate between neighbours with per-grain radii) is damped, per grain and
        # for the globals, from the 13th iteration on; the damping relaxes again while the
        # steps keep their direction
        late = it > 12  # fits that converge normally never reach this: unchanged
        if late and prev_step is not None and prev_step.shape == step.shape:
            rev = np.einsum("ij,ij->i", step, prev_step) < -0.25 * (
                np.einsum("ij,ij->i", step, step) + np.einsum("ij,ij->i", prev_step, prev_step))
            damp = np.where(rev, np.maximum(0.5 * damp, 1 / 16), np.minimum(1.0, 1.5 * damp))
            step *= damp[:, None]
        if late and prev_glob is not None and prev_glob.shape == dglob.shape and dglob.any():
            if float(dglob @ prev_glob) < -0.25 * float(dglob @ dglob + prev_glob @ prev_glob):
                gdamp = max(0.5 * gdamp, 1 / 16)
            else:
                gdamp = min(1.0, 1.5 * gdamp)
            dglob = dglob * gdamp
        prev_step, prev_glob = step.copy(), dglob.copy()
        # the slow mode of the block iteration (the globals and the grains trade against
        # each other: the steps shrink geometrically, ratio ~0.4 on pour_d12) is
        # extrapolated to its limit once two plain steps in a row show it (Aitken: the
        # step times 1 / (1 - rho)), then a plain step again
        if plain_prev is not None and not (frozen or first or late or fit_radius) and \
                plain_prev.shape == dglob.shape:
            rho, cosv = _step_ratio(dglob, plain_prev)
            if EXTRAP_RHO[0] < rho < EXTRAP_RHO[1] and cosv > EXTRAP_COS:
                fac = 1.0 / (1.0 - rho)
                dglob = dglob * fac
                step = np.clip(step * fac, -2.0, 2.0)
                plain_prev = None
            else:
                plain_prev = prev_glob
        else:
            plain_prev = None if first else prev_glob
        old_cen = cen.copy() if frozen else None
        was_alive = alive.copy()
        cen += step[:, :3]
        if fit_radius:
            rad = np.clip(rad + step[:, 3], 1.0, None)
        a += dglob[0]
        b += dglob[1]
        rel = 0.0
        pinned.clear()
        for ii, nm in enumerate(names[2:], start=2):
            dv = float(np.clip(dglob[ii], -0.5, 0.5))
            if nm == "R":
                new = float(np.clip(rad[0] + dv, r_lo, r_hi))
                if new in (r_lo, r_hi):
                    pinned.add("R")
                dv = new - float(rad[0])
                rad += dv
                rel = max(rel, abs(dv) / max(float(rad.mean()), 1.0))
            else:
                new = float(np.clip(s + dv, s_lo, s_hi))
                if new in (s_lo, s_hi) and fit_blur:
                    pinned.add("s")
                rel = max(rel, abs(new - s) / new)
                s = new
        if not (math.isfinite(a) and math.isfinite(b) and np.isfinite(cen).all()):
            diverged = "non-finite parameters"
            break
        if not (a - b > 0.2 and abs(a) < 4.0 and abs(b) < 4.0):
            diverged = f"grey levels left their bounds (void {b:.3g}, grain {a:.3g})"
            break
        # grains whose centre left the volume by more than R - 1 are invisible: drop
        lim = (rad - 1.0)[:, None]
        gone = ((cen < -0.5 - lim) | (cen > shape_hi + lim)).any(axis=1)
        alive &= ~gone
        smax = np.abs(step[:, :3]).max(axis=1)
        dmax = float(smax[alive].max()) if alive.any() else 0.0
        if progress is not None:
            progress(it, dmax, int((smax[alive] > 0.1).sum()))
        glob_ok = rel < gtol and abs(dglob[0]) < gtol and abs(dglob[1]) < gtol
        # grains whose centre lies outside the volume are not reported (their caps leave
        # radius and centre degenerate): they do not hold up convergence
        inside = ~((cen < -0.5) | (cen > shape_hi)).any(axis=1)
        moving = alive & inside & (smax >= tol)
        n_moving = int(moving.sum())
        dmax = float(smax[alive & inside].max()) if (alive & inside).any() else 0.0
        if glob_ok and (dmax < tol or (n_moving <= max_moving * max(int(alive.sum()), 1)
                                       and dmax < 20.0 * tol)):
            converged = True
            break
        if frozen:
            moved = (smax > 0) & was_alive
            _update_model_kernel(S, old_cen, cen, rad, s, moved | (was_alive & ~alive),
                                 moved & alive, nslab, _table_for(rad, s, psf), inv_step)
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
    at_bounds = tuple(sorted(pinned))
    if at_bounds and not diverged:
        diverged = "global parameter at its bound: " + ", ".join(
            {"R": f"radius {rad[0]:.3g} in [{r_lo:.3g}, {r_hi:.3g}]",
             "s": f"blur {psf_sigma(s):.3g} in [{blur_bounds[0]:.3g}, {blur_bounds[1]:.3g}]"}[k]
            for k in at_bounds)
    if diverged:
        converged = False
    if not (final and quality) or diverged:
        nan = np.full(npart, np.nan)
        return Fit(centres=cen, radii=rad, s=s, void=b, grain=a, alive=alive,
                   noise=float("nan"), residual=nan, n_iter=it, converged=converged,
                   radius_std=float("nan"), s_std=float("nan"),
                   centre_std=np.full((npart, 3), np.nan), masked=nan.copy(),
                   diverged=diverged, at_bounds=at_bounds, n_moving=n_moving,
                   moving=moving)
    # final quality pass at the converged parameters
    tab = _table_for(rad, s, psf)
    S, gsum = _model_sums_kernel(img, cen, rad, s, alive, nslab, a, b, tab, inv_step,
                                 gw, gmask)
    nv = gsum[0]
    noise = math.sqrt(max(gsum[15], 0.0) / max(nv, 1.0))
    H, g, Q = _gn_kernel(img, S, cen, rad, s, a, b, alive, res_ext, tab, inv_step, True,
                         True, wmask)
    del S
    resid = np.sqrt(Q[:, 0] / np.maximum(Q[:, 1], 1.0)) / max(noise, 1e-12)
    masked = Q[:, 2] / np.maximum(Q[:, 1] + Q[:, 2], 1.0)
    # standard errors: noise^2 (J^T J)^-1, per grain (3x3); globals from their system
    cstd = np.full((npart, 3), np.nan)
    okk = alive & (np.einsum("nii->ni", H[:, :3, :3]).min(axis=1) > 1e-9)
    if okk.any():
        cov = np.linalg.pinv(H[okk, :3, :3])  # pinv: a singular block gives no exception
        cstd[okk] = noise * np.sqrt(np.maximum(np.einsum("nii->ni", cov), 0.0))
    Hg, _, names = _global_system(gsum, a, b, not fit_radius, True)
    try:
        cg = np.linalg.inv(Hg) * noise**2
        r_std = math.sqrt(cg[2, 2]) if "R" in names else float("nan")
        s_std = math.sqrt(cg[names.index("s"), names.index("s")])
    except (np.linalg.LinAlgError, ValueError):
        r_std = s_std = float("nan")
    r_jk = r_gr = float("nan")
    if not fit_radius:
        r_jk = _radius_jackknife(H, g, cen, alive, float(rad[0]), noise)
        r_gr = _radius_jackknife(H, g, cen, alive, float(rad[0]), noise, per_grain=True)
    r_model = r_std
    # quoted: the largest of the three (the white-noise one misses correlated noise, the
    # grain scatter misses spatially varying systematic error; measured on CT scans of a
    # pour against the truth, only the block jackknife was not exceeded by 3x)
    cands = [v for v in (r_std, r_gr, r_jk) if math.isfinite(v)]
    r_std = max(cands) if cands else float("nan")
    return Fit(centres=cen, radii=rad, s=s, void=b, grain=a, alive=alive, noise=noise,
               residual=resid, n_iter=it, converged=converged, radius_std=r_std, s_std=s_std,
               centre_std=cstd, masked=masked, diverged=diverged, at_bounds=at_bounds,
               radius_std_model=r_model, radius_std_jackknife=r_jk, radius_std_grains=r_gr,
               n_moving=n_moving,
               moving=moving)


def _radius_jackknife(H, g, cen, alive, R, noise, *, min_blocks: int = 8,
                      per_grain: bool = False):
    """Block-jackknife standard error of the common radius (voxels).

    Each grain's own Gauss-Newton radius offset ``dR_i`` (its 4x4 system at the common
    fit: centre and radius) is a local estimate of ``R``; their inverse-variance weighted
    mean over spatial blocks of about 3 diameters (at least ``min_blocks`` blocks) is
    jackknifed block by block. Correlated noise, slowly varying levels and model error
    that the white-noise covariance misses show up in the spread between blocks.
    ``per_grain``: the standard error of that mean from the scatter of the grain estimates
    (no spatial blocks).
    """
    ok = alive & (np.einsum("nii->ni", H).min(axis=1) > 1e-9)
    if ok.sum() < 4 * min_blocks:
        return float("nan")
    Hk = H[ok] + 1e-9 * np.eye(4)
    try:
        step = np.linalg.solve(Hk, g[ok][..., None])[..., 0]
        var = noise**2 * np.linalg.inv(Hk)[:, 3, 3]
    except np.linalg.LinAlgError:
        return float("nan")
    dR = step[:, 3]
    good = np.isfinite(dR) & (var > 0) & (np.abs(dR) < 0.5 * max(R, 1.0))
    if good.sum() < 4 * min_blocks:
        return float("nan")
    c, dR, w = cen[ok][good], dR[good], 1.0 / var[good]
    span = c.max(axis=0) - c.min(axis=0) + 1.0
    side = max(6.0 * R, float(np.prod(span) / (2 * min_blocks)) ** (1 / 3))
    while True:
        key = np.floor((c - c.min(axis=0)) / side).astype(np.int64)
        _, blk = np.unique(key, axis=0, return_inverse=True)
        nb = int(blk.max()) + 1
        if nb >= min_blocks or side <= 2.0 * R:
            break
        side *= 0.7
    if nb < min_blocks:
        return float("nan")
    if per_grain:
        # every grain its own block: the standard error of the weighted mean from the
        # observed scatter of the grain estimates
        m = (w * dR).sum() / w.sum()
        return float(math.sqrt((w**2 * (dR - m) ** 2).sum()) / w.sum())
    sw = np.bincount(blk.ravel(), w, nb)
    swx = np.bincount(blk.ravel(), w * dR, nb)
    loo = (swx.sum() - swx) / (sw.sum() - sw)
    return float(math.sqrt((nb - 1) / nb * ((loo - loo.mean()) ** 2).sum()))
