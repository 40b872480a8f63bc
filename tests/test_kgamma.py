"""kGamma pdfs and estimators against known truth (draws from a kGamma law)."""

import numpy as np
import pytest
from scipy import integrate

from xct2kg import kgamma as kg


def _draws(k, mean_v, n, seed):
    rng = np.random.default_rng(seed)
    return kg.VMIN_D3 + rng.gamma(k, (mean_v - kg.VMIN_D3) / k, n)


def test_constants():
    assert kg.VMIN_D3 == pytest.approx(0.693786, abs=1e-6)
    assert kg.VARPHI_MAX == pytest.approx(0.754697, abs=1e-6)


@pytest.mark.parametrize("k", [2.0, 13.0, 40.0])
def test_pdfs_integrate_to_one(k):
    mean_v, phi = kg.VS_D3 / 0.62, 0.62
    assert integrate.quad(kg.pdf_x, 0, 20, args=(k,), limit=200)[0] == pytest.approx(1, abs=1e-8)
    assert integrate.quad(kg.pdf_v, kg.VMIN_D3, 10, args=(k, mean_v), limit=200,
                          points=[mean_v])[0] == pytest.approx(1, abs=1e-8)
    assert integrate.quad(kg.pdf_local_phi, 0.05, kg.VARPHI_MAX, args=(k, phi), limit=400,
                          points=[phi])[0] == pytest.approx(1, abs=1e-6)


def test_pdf_v_mean_is_mean_v():
    mean_v = 0.85
    m = integrate.quad(lambda v: v * kg.pdf_v(v, 13, mean_v), kg.VMIN_D3, 5, points=[mean_v])[0]
    assert m == pytest.approx(mean_v, rel=1e-9)


def test_mle_recovers_k_on_1e5_draws():
    # Standard error of the shape MLE at k = 13, n = 1e5: ~ sqrt(2 k^2 / n) ~ 0.06 (0.45 %).
    v = _draws(13.0, 0.81, 100_000, seed=11)
    assert kg.k_mle(v) == pytest.approx(13.0, rel=0.01)
    assert kg.k_moment(v) == pytest.approx(13.0, rel=0.015)
    k_free, vmin_free = kg.k_mle_free_vmin(v)
    assert k_free == pytest.approx(13.0, rel=0.05)
    assert vmin_free == pytest.approx(kg.VMIN_D3, abs=0.003)


def test_bootstrap_interval_covers_truth_at_nominal_rate():
    # 40 independent samples of n = 2000: a 95 % interval should cover k = 13 about 38 times;
    # binomial(40, 0.95) puts >= 33 covers above the 0.1 % quantile.
    covered = 0
    for seed in range(40):
        v = _draws(13.0, 0.81, 2000, seed=100 + seed)
        lo, hi = kg.bootstrap_k(v, n_boot=300, seed=seed)
        covered += lo <= 13.0 <= hi
    assert covered >= 33


def test_bootstrap_is_reproducible():
    v = _draws(13.0, 0.81, 500, seed=1)
    assert kg.bootstrap_k(v, n_boot=100, seed=7) == kg.bootstrap_k(v, n_boot=100, seed=7)


def test_ks_small_for_own_law_large_for_wrong_law():
    v = _draws(13.0, 0.81, 20000, seed=3)
    d_own, _ = kg.ks_statistic(v, 13.0)
    d_wrong, _ = kg.ks_statistic(v, 6.0)
    assert d_own < 1.36 / np.sqrt(v.size) * 1.5  # ~ the 5 % critical value
    assert d_wrong > 0.05


def test_dk_dlnd_matches_finite_difference():
    # Rescale the diameter by (1 + h): volumes in d^3 units scale by (1 + h)^-3.
    v = _draws(13.0, kg.VS_D3 / 0.646, 50000, seed=5)
    k0 = kg.k_moment(v)
    h = 1e-6
    k1 = kg.k_moment(v / (1 + h) ** 3)
    fd = (k1 - k0) / np.log1p(h)
    assert kg.dk_dlnd(k0, v.mean()) == pytest.approx(fd, rel=1e-4)
    # About -36 dd/d relative at phi = 0.646 (DESIGN.md).
    assert kg.dk_dlnd(k0, v.mean()) / k0 == pytest.approx(-36, abs=1)


def test_lattice_and_degenerate_inputs():
    assert kg.k_moment(np.full(10, 0.7071)) == np.inf
    assert np.isnan(kg.k_mle(np.array([0.5, 0.8, 0.9])))  # a volume below Vmin
    with pytest.raises(ValueError):
        kg.k_moment([1.0])


def test_centre_noise_correction_recovers_k_on_the_reference_packing():
    # Perturb the true centres of the reference packing by eps = 0.01 d per coordinate; the
    # correction with c = 0.50 must bring k back within the scatter of c (+-0.02 -> +-0.2 %
    # of k at this eps) plus sampling noise of one realisation (~0.5 %).
    from xct2kg.packing import read_xyzd
    from xct2kg.voronoi import cell_volumes
    from tests._common import REFERENCE_XYZD

    p = read_xyzd(REFERENCE_XYZD, diameter=1.0)
    k0 = kg.k_moment(cell_volumes(p).volume)
    rng = np.random.default_rng(12)
    eps = 0.01
    noisy = p.replace(positions=p.positions + rng.normal(0, eps, p.positions.shape))
    v = cell_volumes(noisy).volume
    k_obs = kg.k_moment(v)
    assert k_obs / k0 - 1 == pytest.approx(-0.054, abs=0.01)  # issue 7: -5.4 % at 0.01 d
    k_fix = kg.k_corrected_for_centre_noise(k_obs, v.var(), eps)
    assert k_fix == pytest.approx(k0, rel=0.01)
