"""Accuracy regression: packing -> render -> detect -> stats against the truth chain (issue 7).

Each case renders a seeded LS packing (periodic box with a 1.5 d halo of periodic images),
detects it with the forward-model fit and tessellates the detected centres in the same
periodic box as the true ones (``pipelines/accuracy_image.py``).
"""

import pytest

from pipelines.accuracy_image import one_case
from pipelines._common import ls_packing


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("packings")


def _report(r):
    print(f"\nd={r['d']:g} blur={r['blur']:g} SNR={r['snr']:g} CV={r['cv']:g}: found "
          f"{r['found']}/{r['n_true']}, false {r['false_pos']}, "
          f"per-coordinate RMS {r['rms_axis_err_d']:.5f} d, "
          f"diameter {r['diameter_err'] * 100:+.3f} %, k {r['k_measured']:.3f} vs "
          f"{r['k_true']:.3f} (ratio {r['k_ratio']:.4f}), phi error {r['phi_err']:+.5f}")


def test_d16_blur1_snr10_k_within_1p5_percent(cache):
    r = one_case(ls_packing(cache, 500, 0.05, 1), {"d": 16.0, "blur": 1.0, "snr": 10.0,
                                                    "cv": 0.0}, seed=1)
    _report(r)
    assert r["found"] == r["n_true"] and r["false_pos"] == 0
    assert r["k_ratio"] == pytest.approx(1.0, abs=0.015)
    assert abs(r["phi_err"]) < 0.002


#: Laguerre k of the detected centres and per-grain radii against the truth chain: the
#: issue's 3 %. Measured -0.9..+2.1 % over d = 12-16, blur 1-1.5, SNR 5-15, CV 3 % on
#: N = 300 packings (the radii's common-mode bias was -0.25..-0.75 % before the per-grain
#: fit refitted the globals on the interior, and this case's k ratio 1.042, bound 5 %).
TOL_K_LAGUERRE = 0.03


def _polydisperse_case(cache, seed):
    r = one_case(ls_packing(cache, 500, 0.05, seed, polydispersity=0.03),
                 {"d": 16.0, "blur": 1.0, "snr": 10.0, "cv": 0.03}, seed=seed)
    _report(r)
    assert r["found"] == r["n_true"] and r["false_pos"] == 0
    assert r["k_ratio"] == pytest.approx(1.0, abs=TOL_K_LAGUERRE)


def test_polydisperse_cv3_laguerre_k_within_3_percent(cache):
    _polydisperse_case(cache, 1)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3])
def test_polydisperse_cv3_laguerre_k_other_packings(cache, seed):
    _polydisperse_case(cache, seed)
