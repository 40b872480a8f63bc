"""Accuracy regression: centre noise on a seeded LS packing against the c-law (issue 7)."""

import numpy as np
import pytest

from xct2kg import kgamma as kg
from xct2kg.voronoi import cell_volumes

EPS = 0.01


@pytest.fixture(scope="module")
def ls_packing():
    from synthetic.ls import lubachevsky_stillinger

    return lubachevsky_stillinger(2000, 0.05, seed=7, pressure=1e12).packing


def test_k_bias_follows_the_c_law_and_correction_restores_k(ls_packing):
    p = ls_packing
    v0 = cell_volumes(p, diameter=1.0).volume
    k0, var0 = kg.k_moment(v0), v0.var()
    phi = kg.VS_D3 / v0.mean()
    c = kg.centre_noise_coefficient(phi)
    rng = np.random.default_rng(2024)
    noisy = p.replace(positions=p.positions + rng.normal(0, EPS, p.positions.shape))
    v = cell_volumes(noisy, diameter=1.0).volume
    k_obs = kg.k_moment(v)
    bias = k_obs / k0 - 1
    predicted = 1 / (1 + c * EPS**2 / var0) - 1
    k_fix = kg.k_corrected_for_centre_noise(k_obs, v.var(), EPS, c=c)
    print(f"\nphi {phi:.4f} k0 {k0:.3f}: eps {EPS} d -> bias {bias * 100:+.2f} % "
          f"(c-law {predicted * 100:+.2f} %), corrected k {k_fix:.3f} "
          f"({(k_fix / k0 - 1) * 100:+.2f} %)")
    assert bias == pytest.approx(predicted, abs=0.01)  # within 1 percentage point
    assert k_fix == pytest.approx(k0, rel=0.01)
