"""The kGamma law of Aste, Delaney and Di Matteo: pdfs, estimators, goodness of fit.

The Voronoi volume ``V`` of a bead follows a Gamma law in the free volume ``V - Vmin`` with
shape ``k`` and scale ``(<V> - Vmin)/k``. Every function takes volumes and ``vmin`` in the
*same* unit (any: ``d^3``, voxels^3, mm^3); ``vmin`` may be a scalar or, for polydisperse
packings analysed per bead, an array of the same length as the volumes (per-bead free volume
``V_i - Vmin_i``). Statistics in units of the bead volume ``Vs`` are made by the caller.

Constants (in units of ``d^3``): :data:`VMIN_D3` = 0.693786 (regular dodecahedron
circumscribing the sphere), :data:`VS_D3` = pi/6.
"""

from __future__ import annotations

import numpy as np
from scipy import optimize, special, stats

__all__ = [
    "VMIN_D3",
    "VS_D3",
    "VARPHI_MAX",
    "pdf_v",
    "pdf_x",
    "pdf_local_phi",
    "k_moment",
    "k_mle",
    "k_mle_free_vmin",
    "ks_statistic",
    "bootstrap_k",
    "dk_dlnd",
    "CENTRE_NOISE_C",
    "k_corrected_for_centre_noise",
    "centre_noise_coefficient",
]

#: Smallest Voronoi cell of a sphere of unit diameter: 5^(5/4) / sqrt(2 (29 + 13 sqrt 5)).
VMIN_D3 = 5 ** 1.25 / np.sqrt(2.0 * (29.0 + 13.0 * np.sqrt(5.0)))
#: Volume of a sphere of unit diameter.
VS_D3 = np.pi / 6.0
#: Largest local packing fraction Vs/Vmin.
VARPHI_MAX = VS_D3 / VMIN_D3


def pdf_x(x, k):
    """kGamma density in the rescaled variable ``x = (V - Vmin)/(<V> - Vmin)``.

    ``p(x) = k^k / Gamma(k) x^(k-1) exp(-k x)`` for ``x > 0``, else 0. Integrates to 1.
    """
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        logp = k * np.log(k) - special.gammaln(k) + (k - 1.0) * np.log(x) - k * x
    return np.where(x > 0, np.exp(logp), 0.0)


def pdf_v(v, k, mean_v, vmin=VMIN_D3):
    """kGamma density of the cell volume ``V`` (same unit as ``mean_v`` and ``vmin``).

    ``p(V) = p_x((V - Vmin)/(<V> - Vmin)) / (<V> - Vmin)``.
    """
    span = float(mean_v) - float(vmin)
    return pdf_x((np.asarray(v, dtype=np.float64) - vmin) / span, k) / span


def pdf_local_phi(varphi, k, phi, varphi_max=VARPHI_MAX):
    """kGamma density of the local packing fraction ``varphi = Vs/V``.

    Parameters
    ----------
    varphi : array_like
        Local packing fraction (dimensionless), ``0 < varphi < varphi_max``.
    k : float
        Shape parameter.
    phi : float
        Global packing fraction ``Vs/<V>``.
    varphi_max : float
        ``Vs/Vmin`` (0.754697 for monodisperse spheres).
    """
    varphi = np.asarray(varphi, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (varphi_max / varphi - 1.0) / (varphi_max / phi - 1.0)
        jac = varphi_max / varphi**2 / (varphi_max / phi - 1.0)
        out = pdf_x(x, k) * jac
    return np.where((varphi > 0) & (varphi < varphi_max), out, 0.0)


def _free(volumes, vmin):
    v = np.asarray(volumes, dtype=np.float64)
    y = v - np.asarray(vmin, dtype=np.float64)
    if y.ndim != 1 or y.size < 2:
        raise ValueError(f"need at least two volumes, got shape {v.shape}")
    return y


def k_moment(volumes, vmin=VMIN_D3) -> float:
    """No-fit moment estimate ``k = (<V> - Vmin)^2 / var(V)`` (population variance).

    With a per-bead ``vmin`` array, ``V - Vmin`` replaces ``V`` in both moments.

    Returns
    -------
    float
        ``inf`` when the variance is zero (a perfect lattice); ``nan`` when ``<V> <= Vmin``.
    """
    y = _free(volumes, vmin)
    mean = y.mean()
    var = y.var()
    if mean <= 0:
        return float("nan")
    # A lattice has volumes equal up to round-off: treat relative spread < 1e-12 as zero.
    if var <= (1e-12 * abs(mean)) ** 2:
        return float("inf")
    return float(mean**2 / var)


def _k_mle_from_free(y):
    """Two-parameter Gamma MLE of the shape for free volumes y > 0."""
    s = np.log(y.mean()) - np.mean(np.log(y))
    if not s > 0:
        return float("inf")
    # Solve log k - digamma(k) = s (monotone decreasing in k); Minka's start + Newton.
    k = (3.0 - s + np.sqrt((s - 3.0) ** 2 + 24.0 * s)) / (12.0 * s)
    for _ in range(50):
        f = np.log(k) - special.digamma(k) - s
        fp = 1.0 / k - special.polygamma(1, k)
        step = f / fp
        k_new = k - step
        if k_new <= 0:
            k_new = k / 2.0
        if abs(k_new - k) <= 1e-13 * k:
            k = k_new
            break
        k = k_new
    return float(k)


def k_mle(volumes, vmin=VMIN_D3) -> float:
    """Maximum-likelihood shape ``k`` of a Gamma law in ``V - Vmin`` with ``Vmin`` fixed.

    The scale is fitted too; its MLE makes the fitted mean equal the sample mean, as the
    kGamma requires. Returns ``nan`` if any ``V <= Vmin`` (the likelihood is zero there).
    """
    y = _free(volumes, vmin)
    if np.any(y <= 0):
        return float("nan")
    return _k_mle_from_free(y)


def k_mle_free_vmin(volumes) -> tuple[float, float]:
    """Maximum-likelihood ``(k, Vmin)`` of a shifted Gamma law with the shift free.

    Maximises the profile likelihood over ``Vmin < min(V)`` (for each ``Vmin`` the shape and
    scale take their MLE).

    Returns
    -------
    k, vmin : float
        ``vmin`` in the unit of ``volumes``. ``(nan, nan)`` if the fit does not converge to
        an interior maximum.
    """
    v = np.asarray(volumes, dtype=np.float64)
    vmax_shift = v.min()
    sd = v.std()
    if not sd > 0:
        return float("inf"), float("nan")

    def negll(vm):
        y = v - vm
        k = _k_mle_from_free(y)
        if not np.isfinite(k):
            return np.inf
        scale = y.mean() / k
        return -np.sum((k - 1.0) * np.log(y) - y / scale) + y.size * (special.gammaln(k)
                                                                     + k * np.log(scale))

    lo = vmax_shift - 30.0 * sd
    hi = vmax_shift - 1e-9 * sd
    res = optimize.minimize_scalar(negll, bounds=(lo, hi), method="bounded",
                                   options={"xatol": 1e-10 * sd})
    vm = float(res.x)
    if not res.success or vm - lo < 1e-6 * sd or hi - vm < 1e-6 * sd:
        return float("nan"), float("nan")
    return _k_mle_from_free(v - vm), vm


def ks_statistic(volumes, k, vmin=VMIN_D3) -> tuple[float, float]:
    """Kolmogorov-Smirnov distance between the free volumes and the kGamma law.

    The reference law is Gamma(shape ``k``, scale ``<V - Vmin>/k``) in ``V - Vmin``.

    Returns
    -------
    statistic, pvalue : float
        The p-value assumes the parameters were not fitted to the same data, so it is
        optimistic when ``k`` comes from the data; the statistic is what we report.
    """
    y = _free(volumes, vmin)
    if not np.isfinite(k) or k <= 0:
        return float("nan"), float("nan")
    res = stats.kstest(y, stats.gamma(a=k, scale=y.mean() / k).cdf)
    return float(res.statistic), float(res.pvalue)


def bootstrap_k(volumes, vmin=VMIN_D3, *, n_boot: int = 1000, seed: int = 0,
                confidence: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the moment estimate ``k``.

    Parameters
    ----------
    volumes : (N,) array_like
    vmin : float or (N,) array_like
    n_boot : int
        Number of resamples.
    seed : int
        Seed of the resampling (reproducible).
    confidence : float
        Central coverage of the interval.

    Returns
    -------
    lo, hi : float
    """
    y = _free(volumes, vmin)
    n = y.size
    rng = np.random.default_rng(seed)
    ks = np.empty(n_boot)
    per_block = max(1, int(4e6 // n))  # bound the index block to ~32 MB
    for start in range(0, n_boot, per_block):
        b = min(per_block, n_boot - start)
        sample = y[rng.integers(0, n, size=(b, n))]
        mean = sample.mean(axis=1)
        var = sample.var(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            ks[start:start + b] = np.where(var > 0, mean**2 / var, np.inf)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(ks, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def dk_dlnd(k, mean_v, vmin=VMIN_D3) -> float:
    """Sensitivity of ``k`` to the bead diameter: ``dk/d(ln d) = -6 k Vmin/(<V> - Vmin)``.

    Volumes measured in units of ``d^3`` scale as ``d^-3`` when ``d`` changes while ``Vmin``
    stays ``0.694 d^3``; differentiating ``k = (<V> - Vmin)^2/var(V)`` gives
    ``dk/k = -6 Vmin/(<V> - Vmin) dd/d``. A 1 % error in ``d`` moves ``k`` by
    ``0.01 * dk_dlnd`` (about -36 % of k at phi = 0.646).
    """
    if not np.isfinite(k):
        return float("nan")
    return float(-6.0 * k * np.mean(vmin) / (float(mean_v) - np.mean(vmin)))


#: Variance added to V (in d^6) per unit squared centre error (per coordinate, in d), measured
#: on jammed LS packings: var(V)_obs = var(V)_0 + c eps^2 d^6 with c = 0.50 +- 0.02
#: (issue 7; confirmed on the Baranau N = 10000 packing: c = 0.498 +- 0.019 at eps = 0.01 d).
CENTRE_NOISE_C = 0.50


def centre_noise_coefficient(phi) -> float:
    """Noise coefficient ``c`` at packing fraction ``phi``, from our LS measurements.

    ``c = 0.493 - 1.63 (phi - 0.646)``: a weighted straight line through c measured on jammed
    LS packings (N = 2000, 2 seeds each at phi = 0.597, 0.622, 0.645, eps = 0.002-0.05 d;
    ``pipelines/accuracy_centre_noise.py``). ``phi`` is clipped to the measured range
    0.59-0.65; outside it use :data:`CENTRE_NOISE_C` or measure.
    """
    phi = float(np.clip(phi, 0.59, 0.65))
    return 0.493 - 1.63 * (phi - 0.646)


def k_corrected_for_centre_noise(k_obs, var_obs, eps, c=CENTRE_NOISE_C) -> float:
    """Undo the variance that Gaussian centre errors add to the cell volumes.

    ``var_obs = var_0 + c eps^2`` (volumes in ``d^3``, ``eps`` the per-coordinate RMS centre
    error in ``d``), so ``k_0 = k_obs var_obs / var_0``, i.e. ``k_0 = k_obs (1 + c eps^2 /
    var_0)``.

    Parameters
    ----------
    k_obs : float
        Moment estimate from the measured centres.
    var_obs : float
        ``var(V)`` of the measured cells in ``d^6``.
    eps : float
        Per-coordinate RMS centre error in bead diameters.
    c : float
        Noise coefficient (:data:`CENTRE_NOISE_C`).

    Returns
    -------
    float
        ``k_0``; ``nan`` if the noise term exceeds the observed variance.
    """
    var0 = float(var_obs) - c * float(eps) ** 2
    if not var0 > 0:
        return float("nan")
    return float(k_obs) * float(var_obs) / var0
