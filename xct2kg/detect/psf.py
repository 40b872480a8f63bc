"""Point spreads that are not an isotropic Gaussian: anisotropic (long in z) and learned.

The forward model of :mod:`.model` blurs every ball by an isotropic Gaussian of width ``s``.
Real scans do not: a confocal stack is blurred more along z than in-plane, and a Hann- or
Shepp-Logan-filtered back projection gives an edge with overshoot that no Gaussian has.
A :class:`PointSpread` replaces the profile ``P(r; R, s)`` of the model by a profile that
also depends on the direction ``w = cos^2(theta) = dz^2 / r^2`` of the voxel seen from the
centre:

``PointSpread.anisotropic(ratio)``
    a ball blurred by a Gaussian of width ``s`` in-plane and ``ratio * s`` along z: the
    isotropic analytic profile of the narrower width, blurred further along the other
    axes by Gauss-Hermite quadrature (:func:`~._kernels._make_table_aniso`). (Blurring the
    edge in each direction by its own width ``s sqrt(1 + (ratio^2 - 1) w)`` misses the
    curvature: at d = 12 and a z blur of 2 voxels it left a model error of 5 % of the
    contrast and centre errors 2.5x the isotropic ones.)
``PointSpread.learned(t, w, profile)``
    a tabulated edge profile ``T_w((r - R) / s)`` per direction bin, measured from the data
    by :func:`learn_profile` (the average radial profile around the fitted centres with
    every neighbour's model subtracted), so FBP overshoot and filter blur are modelled.
    ``s`` stays a fitted width scale (the learned shape is stretched by ``s / s_learn``).

Both become the radial lookup table of the numba kernels (:mod:`._kernels`, shape
``(nw, m, 5)``: ``P, dP/dr, dP/dR, dP/ds, dP/dw``), so the fit, the model and the Jacobians
use them unchanged. :func:`fit_point_spread` is the detector's stage: learn the profile
after a first fit, estimate the z/in-plane width ratio from it, and refit.
Lengths are voxels, arrays ``(z, y, x)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._kernels import (_NSIG, _TAB_STEP, _make_table_aniso, _model_kernel, _nslab,
                       _profile_sums_kernel, _table_for)
from .model import sphere_profile

__all__ = ["PointSpread", "learn_profile", "fit_point_spread", "RATIO_MIN_CHANGE"]

#: a z/in-plane width ratio closer to 1 than this is taken as isotropic (measured spread
#: of the ratio estimated on isotropic renders: below 0.05)
RATIO_MIN_CHANGE = 0.12
_NW = 17         # direction nodes of the tables (w = 0, 1/16, ..., 1)
_NGH = 16        # Gauss-Hermite nodes of the extra z blur (ratio > 1)
_NGH2 = 8        # ... per in-plane axis (ratio < 1)
_NBIN = 5        # direction bins of the learned profile
_DT = 0.05       # bin width of the learned profile, in units of s


def _gauss_hermite(n):
    """Nodes and weights (sum 1) of n-point Gauss-Hermite quadrature for N(0, 1)."""
    x, w = np.polynomial.hermite_e.hermegauss(n)
    return np.ascontiguousarray(x), np.ascontiguousarray(w / w.sum())


@dataclass(frozen=True, eq=False)
class PointSpread:
    """A direction-dependent edge profile for the forward model (see the module doc).

    Attributes
    ----------
    ratio : float
        Width along z over the in-plane width of the model (1 = isotropic).
    t : (nt,) float64 or None
        Offsets ``(r - R) / s`` of the learned profile (None: Gaussian).
    w : (nb,) float64 or None
        Direction-bin centres (``cos^2`` of the angle to z) of the learned profile.
    profile : (nb, nt) float64 or None
        Learned profile ``T_w(t)`` (1 inside, 0 outside the ball).
    """

    ratio: float = 1.0
    t: np.ndarray | None = None
    w: np.ndarray | None = None
    profile: np.ndarray | None = None

    @classmethod
    def anisotropic(cls, ratio: float) -> PointSpread:
        """Gaussian of width ``ratio * s`` along z and ``s`` in-plane."""
        ratio = float(ratio)
        if not (0.2 <= ratio <= 5.0):
            raise ValueError(f"z/in-plane width ratio {ratio} outside [0.2, 5]")
        return cls(ratio=ratio)

    @classmethod
    def learned(cls, t, w, profile, ratio: float = 1.0) -> PointSpread:
        """Tabulated profile ``profile[b]`` at offsets ``t`` (units of ``s``) for the
        direction bins ``w[b]``."""
        t = np.asarray(t, np.float64)
        w = np.asarray(w, np.float64)
        prof = np.asarray(profile, np.float64).reshape(len(w), len(t))
        for a in (t, w, prof):
            a.setflags(write=False)
        return cls(ratio=float(ratio), t=t, w=w, profile=prof)

    @property
    def is_learned(self) -> bool:
        return self.profile is not None

    @property
    def isotropic_gaussian(self) -> bool:
        return not self.is_learned and self.ratio == 1.0

    def widths(self, s: float) -> tuple[float, float]:
        """Model widths (z, in-plane) in voxels for an in-plane width ``s``."""
        return self.ratio * float(s), float(s)

    def table(self, R: float, s: float, step: float = _TAB_STEP) -> np.ndarray:
        """The kernels' radial table ``(nw, m, 5)`` for radius ``R`` and width ``s``."""
        if not self.is_learned:
            xg, wg = _gauss_hermite(_NGH if self.ratio >= 1.0 else _NGH2)
            return _make_table_aniso(float(R), float(s), self.ratio, _NW, float(step), xg, wg)
        t, w, prof = self.t, self.w, self.profile
        tmax = float(t[-1])
        m = int(math.ceil((R + tmax * s) / step)) + 2
        r = np.arange(m) * step
        tt = (r - R) / s
        dprof = np.gradient(prof, t, axis=1)
        wq = np.linspace(0.0, 1.0, _NW)
        tab = np.zeros((_NW, m, 5))
        for q, wv in enumerate(wq):
            # linear interpolation between direction bins (clamped at the ends)
            if len(w) == 1:
                pq, dq = prof[0], dprof[0]
            else:
                b = int(np.clip(np.searchsorted(w, wv) - 1, 0, len(w) - 2))
                h = float(np.clip((wv - w[b]) / (w[b + 1] - w[b]), 0.0, 1.0))
                pq = (1 - h) * prof[b] + h * prof[b + 1]
                dq = (1 - h) * dprof[b] + h * dprof[b + 1]
            p = np.interp(tt, t, pq, left=1.0, right=0.0)
            dp = np.interp(tt, t, dq, left=0.0, right=0.0) / s  # dP/dr
            tab[q, :, 0] = p
            tab[q, :, 1] = dp
            tab[q, :, 2] = -dp                 # a shift of the edge
            tab[q, :, 3] = -dp * tt            # a stretch about the edge
        tab[:, :, 4] = np.gradient(tab[:, :, 0], wq, axis=0)
        return np.ascontiguousarray(tab)

    def to_dict(self, s: float) -> dict:
        """JSON-ready description for the sidecar (widths in voxels)."""
        from .model import psf_sigma

        out = {"kind": "learned" if self.is_learned else
               ("gaussian" if self.ratio == 1.0 else "anisotropic_gaussian"),
               "ratio_z": self.ratio, "model_width_z": self.ratio * float(s),
               "model_width_xy": float(s), "blur_z": psf_sigma(self.ratio * float(s)),
               "blur_xy": psf_sigma(float(s))}
        if self.is_learned:
            out["direction_bins_cos2"] = [float(v) for v in self.w]
        return out


def learn_profile(norm, fit, *, psf: PointSpread | None = None, exclude=None,
                  tmax: float | None = None, n_bins: int = _NBIN) -> dict:
    """Average radial edge profile of the grains, per direction bin, from the data.

    For every voxel near a fitted grain ``p`` the grain's own profile is what is left after
    the model of every *other* grain is taken away:
    ``y = (I - b) / (a - b) - (S - P_p)``, binned (linear weights) by ``t = (r - R_p) / s``
    and by direction ``w = dz^2 / r^2``.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume the fit was made on.
    fit : :class:`~xct2kg.detect.fit.Fit`
        A converged fit (common radius).
    psf : PointSpread, optional
        The point spread the fit used (default isotropic Gaussian).
    exclude : (nz, ny, nx) bool, optional
        Voxels to leave out (a container wall or floor, outside the field of view).
    tmax : float, optional
        Half range of ``t`` (units of ``s``); default ``_NSIG * max(ratio, 1)``.
    n_bins : int
        Direction bins, equal in ``w`` (each holds the same solid angle).

    Returns
    -------
    dict
        ``t`` (nt,), ``w`` (n_bins,) bin centres, ``profile`` (n_bins, nt), ``count``
        (n_bins, nt) sample weights, ``s`` the fit's width.
    """
    psf = psf or PointSpread()
    s = float(fit.s)
    if tmax is None:
        tmax = _NSIG * max(psf.ratio, 1.0)
    nt = int(round(2 * tmax / _DT)) + 1
    t = np.linspace(-tmax, tmax, nt)
    img = np.ascontiguousarray(norm, dtype=np.float32)
    wmask = np.zeros((0, 0, 0), np.uint8) if exclude is None else \
        np.ascontiguousarray(~np.asarray(exclude, dtype=bool)).view(np.uint8)
    cen = np.ascontiguousarray(fit.centres, np.float64)
    rad = np.ascontiguousarray(fit.radii, np.float64)
    tab = _table_for(rad, s, psf)
    alive = np.ascontiguousarray(fit.alive)
    n0, n1, n2 = img.shape
    S = _model_kernel(n0, n1, n2, cen, rad, s, alive, _nslab(n0), tab, 1.0 / _TAB_STEP)
    acc, cnt = _profile_sums_kernel(img, S, cen, rad, s, alive, float(fit.grain),
                                    float(fit.void), tab, 1.0 / _TAB_STEP, wmask, -tmax, _DT,
                                    nt, n_bins, _nslab(len(cen)))
    prof = acc / np.maximum(cnt, 1e-12)
    w = (np.arange(n_bins) + 0.5) / n_bins
    return {"t": t, "w": w, "profile": prof, "count": cnt, "s": s}


def _edge_width(t, prof, cnt, R, s):
    """Width (voxels) of the Gaussian ball edge that best fits one learned profile."""
    from scipy.optimize import minimize_scalar

    ok = cnt > 0.5 * np.median(cnt[cnt > 0])
    r = R + t[ok] * s
    y = prof[ok]
    wt = cnt[ok]

    def cost(sw):
        return float((wt * (sphere_profile(r, R, sw) - y) ** 2).sum())

    res = minimize_scalar(cost, bounds=(0.3 * s, 6.0 * s), method="bounded",
                          options={"xatol": 1e-4})
    return float(res.x)


def width_ratio(learned: dict, R: float) -> tuple[float, float]:
    """z / in-plane width ratio and in-plane model width (voxels) of the anisotropic
    Gaussian ball (:meth:`PointSpread.anisotropic`) that best fits the learned profiles of
    every direction bin (weighted least squares, Nelder-Mead in ``(log ratio, log s)``).
    """
    from scipy.optimize import minimize

    t, w, prof, cnt = learned["t"], learned["w"], learned["profile"], learned["count"]
    s_l = float(learned["s"])
    ok = cnt > 0.2 * np.median(cnt[cnt > 0])
    r = R + t * s_l
    step = 1.0 / 32.0

    def cost(x):
        ratio, s = math.exp(x[0]), math.exp(x[1])
        if not (0.2 <= ratio <= 5.0):
            return 1e30
        tab = PointSpread.anisotropic(ratio).table(R, s, step)
        kk = np.clip(r / step, 0, tab.shape[1] - 1.001)
        k = kk.astype(int)
        f = kk - k
        nw = tab.shape[0]
        tot = 0.0
        for b, wb in enumerate(w):
            q = min(int(wb * (nw - 1)), nw - 2)
            h = wb * (nw - 1) - q
            pq = (1 - h) * tab[q, :, 0] + h * tab[q + 1, :, 0]
            model = (1 - f) * pq[k] + f * pq[np.minimum(k + 1, len(pq) - 1)]
            model[r >= (tab.shape[1] - 2) * step] = 0.0
            tot += float((cnt[b] * ok[b] * (model - prof[b]) ** 2).sum())
        return tot

    res = minimize(cost, x0=[0.0, math.log(s_l)], method="Nelder-Mead",
                   options={"xatol": 2e-3, "fatol": 1e-10, "maxiter": 200})
    return float(math.exp(res.x[0])), float(math.exp(res.x[1]))


def _clean(learned: dict, ratio: float) -> PointSpread:
    """Learned profiles -> a :class:`PointSpread`: tapered to exactly 1 / 0 at the ends of
    the range and shifted per bin so that the profile holds the volume of a ball of radius
    ``R`` (``int (T - H(-t)) (R + t s)^2 dt = 0``: the radius stays the volume-equivalent
    one, as for the Gaussian model)."""
    t = learned["t"]
    prof = learned["profile"].copy()
    cnt = learned["count"]
    # bins with few samples (the far ends): the neighbouring well-sampled value
    for b in range(prof.shape[0]):
        good = cnt[b] > 0.2 * np.median(cnt[b][cnt[b] > 0])
        prof[b] = np.interp(t, t[good], prof[b][good])
    ramp = np.clip((np.abs(t) - (t[-1] - 1.0)) / 1.0, 0.0, 1.0)  # last unit of t: taper
    target = (t < 0).astype(np.float64)
    prof = (1 - ramp) * prof + ramp * target
    return PointSpread.learned(t, learned["w"], prof, ratio=ratio)


def _recentre(psf: PointSpread, R: float, s: float) -> PointSpread:
    t = psf.t
    out = np.empty_like(psf.profile)
    for b in range(psf.profile.shape[0]):
        p = psf.profile[b]

        def excess(shift, p=p):
            q = np.interp(t - shift, t, p, left=1.0, right=0.0)
            return float(np.trapezoid((q - (t < 0)) * (R + t * s) ** 2, t))

        lo, hi = -1.0, 1.0
        shift = 0.0
        if excess(lo) * excess(hi) < 0:
            from scipy.optimize import brentq

            shift = brentq(excess, lo, hi, xtol=1e-5)
        out[b] = np.interp(t - shift, t, p, left=1.0, right=0.0)
    return PointSpread.learned(t, psf.w, out, ratio=psf.ratio)


def fit_point_spread(norm, fit, refit, *, kind: str = "auto", exclude=None,
                     log=None):
    """The detector's point-spread stage: learn, decide, refit.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
    fit : Fit
        Converged fit with the isotropic Gaussian model (common radius).
    refit : callable
        ``refit(fit, psf) -> Fit``: a refit from ``fit`` with the point spread ``psf``.
    kind : {"gaussian", "auto", "anisotropic", "learned"}
        ``gaussian``: keep the fit. ``anisotropic``: fit the z/in-plane width ratio (from
        the learned profiles) and refit with that Gaussian. ``auto``: the same, but refit
        only when the ratio differs from 1 by more than :data:`RATIO_MIN_CHANGE`.
        ``learned``: refit with the learned tabulated profile (anisotropic where the
        ratio says so), relearned once at the refit.
    exclude : (nz, ny, nx) bool, optional
        Voxels left out of the fit.

    Returns
    -------
    fit : Fit
    psf : PointSpread
    info : dict
        ``psf`` (sidecar description), ``psf_ratio_measured`` (and ``_2`` after the
        anisotropic refit).
    """
    info = {}
    psf = PointSpread()
    if kind == "gaussian" or np.unique(fit.radii[fit.alive]).size != 1:
        return fit, psf, {"psf": psf.to_dict(fit.s)}
    R = float(np.median(fit.radii[fit.alive]))
    learned = learn_profile(norm, fit, exclude=exclude)
    ratio, _ = width_ratio(learned, R)
    info["psf_ratio_measured"] = ratio
    if log:
        log(f"point spread: z/in-plane width ratio {ratio:.3f}")
    if kind in ("auto", "anisotropic"):
        if kind == "anisotropic" or abs(ratio - 1.0) > RATIO_MIN_CHANGE:
            # the profiles were measured with the previous model's neighbours subtracted:
            # iterate (measured on d = 12, z blur 2x: 1.49 -> 1.76 -> 1.86 of a true 1.94)
            for n in range(2, 5):
                psf = PointSpread.anisotropic(ratio)
                fit = refit(fit, psf)
                learned = learn_profile(norm, fit, psf=psf, exclude=exclude)
                new, _ = width_ratio(learned, float(np.median(fit.radii[fit.alive])))
                info[f"psf_ratio_measured_{n}"] = new
                if log:
                    log(f"point spread: z/in-plane width ratio {new:.3f}")
                done = abs(new - ratio) < 0.02
                ratio = new
                if done:
                    break
    elif kind == "learned":
        iso = abs(ratio - 1.0) <= RATIO_MIN_CHANGE
        base = PointSpread() if iso else PointSpread.anisotropic(ratio)
        if not iso:
            fit = refit(fit, base)
            learned = learn_profile(norm, fit, psf=base, exclude=exclude)
        if iso:  # one direction bin: 5x the samples per bin
            learned = _merge_bins(learned)
        for _ in range(2):
            psf = _recentre(_clean(learned, ratio if not iso else 1.0),
                            float(np.median(fit.radii[fit.alive])), float(fit.s))
            fit = refit(fit, psf)
            learned = learn_profile(norm, fit, psf=psf, exclude=exclude)
            if iso:
                learned = _merge_bins(learned)
    else:
        raise ValueError(f"unknown point-spread kind {kind!r}")
    info["psf"] = psf.to_dict(fit.s)
    return fit, psf, info


def _merge_bins(learned: dict) -> dict:
    cnt = learned["count"]
    tot = cnt.sum(axis=0)
    prof = (learned["profile"] * cnt).sum(axis=0) / np.maximum(tot, 1e-12)
    return {**learned, "w": np.array([0.5]), "profile": prof[None], "count": tot[None]}
