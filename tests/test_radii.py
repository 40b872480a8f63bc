"""Per-grain radii (issue 16, item 3): bias, scatter and calibration against renderer truth,
the empirical-Bayes shrinkage, and the Laguerre decision of ``analyse``.

Volumes are renders of small LS packings with log-normal radii (CV 2 %), the quick table's
XCT setting d = 14, blur 1.2, SNR 8 (the case where the radii fitted jointly with the blur
and levels came out +1 % with extra scatter).
"""

import math
import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg.detect import FLAG_CUT, detect
from xct2kg.detect.radii import (RADIUS_ERROR_CALIBRATION, RADIUS_ERROR_FLOOR, RESOLVED_RATIO,
                                 laguerre_decision, shrink_radii)

#: |mean relative radius error| of whole grains. Measured -0.012, -0.035, +0.016 and
#: +0.062 % on crops of four packings (seeds 1-4; the std. error of one mean over ~140
#: grains is 0.02-0.025 %); -0.09 % before the globals were refitted on the interior. 0.1 %
#: is 4 of those std. errors, a tenth of the +1 % this issue removes and 1/20 of the CV.
TOL_RADIUS_BIAS = 1e-3
#: RMS relative radius error (bias removed) of whole grains: measured 0.20-0.30 % (four
#: packings); the bound 0.5 % keeps it an order below the 2 % spread that a Laguerre
#: analysis must resolve.
TOL_RADIUS_SCATTER = 5e-3
#: the fitted diameter (twice the median of the detected whole grains' radii) against twice
#: the median of their true radii: measured -0.15 % with a mean radius error of -0.03 %;
#: the shrunk radii have a narrower distribution than the true ones, so the two medians
#: differ by up to the median's sampling error (1.25 x 1.7 % / sqrt(140) = 0.18 %): 0.3 %.
TOL_DIAMETER_MEDIAN = 3e-3
#: the estimated true CV against the true CV of the same (~70) grains: 0.2 % absolute is
#: ~1.4x the sampling error of a CV from 70 grains (1.7 %/sqrt(2n) = 0.14 %) plus the
#: radius errors' share (0.16 %, removed in quadrature).
TOL_CV_TRUE = 2e-3


def _ls(n, cv, seed):
    from synthetic.ls import lubachevsky_stillinger

    return lubachevsky_stillinger(n, 0.5, seed, polydispersity=cv, pressure=1e12).packing


def _crop_case(seed):
    from synthetic.render import Imaging, plan_render, render

    pk = _ls(500, 0.02, seed)
    # a crop of a larger render: the faces cut the grains as a real crop does (the renderer's
    # reflect-mode blur at its own faces would make cut grains look ~1 % larger)
    m = 8
    mg = m * pk.diameter / 14.0
    plan = plan_render(pk, 14.0, crop=((0.5 - mg,) * 3, (6.5 + mg,) * 3))
    vol = render(plan, imaging=Imaging(blur=1.2, snr=8.0, dtype="uint16"), seed=seed)
    vol = np.ascontiguousarray(vol[m:-m, m:-m, m:-m])
    det = detect(vol, 14.0, blur=1.2, fit_radius=True, backend="scipy")
    return plan.centres_zyx - m, plan.radii, det


@pytest.fixture(scope="module")
def poly_case():
    return _crop_case(1)


def _check_bias(case):
    centres, radii, det = case
    dd, ii = cKDTree(centres).query(det.centres)
    whole = (dd < 0.25 * 14.0) & ((det.flag & FLAG_CUT) == 0)
    true = radii[ii[whole]]
    rel = det.radii[whole] / true - 1
    info = det.info["radii"]
    print(f"\nwhole grains n={whole.sum()}: bias {100 * rel.mean():+.3f} %, scatter "
          f"{100 * rel.std():.3f} %; true CV {100 * true.std() / true.mean():.2f} %, "
          f"estimated {100 * info['cv_true']:.2f} %, radius error {100 * info['cv_noise']:.3f} %"
          f", globals on the {info['globals_region']}")
    assert whole.sum() > 100
    assert info["converged"] and info["globals_region"] == "interior"
    assert abs(rel.mean()) < TOL_RADIUS_BIAS
    assert rel.std() < TOL_RADIUS_SCATTER
    # the fitted diameter is twice the median radius of the whole grains
    assert det.diameter / 2 == pytest.approx(np.median(true), rel=TOL_DIAMETER_MEDIAN)
    return dd, ii, whole, info


def test_per_grain_radii_unbiased(poly_case):
    """Whole grains: radius bias and scatter against truth, the estimated true CV."""
    centres, radii, det = poly_case
    dd, ii, whole, info = _check_bias(poly_case)
    # the spread is estimated from the grains a diameter or more inside
    from xct2kg.detect import face_distance

    deep = (dd < 0.25 * 14.0) & (face_distance(det.centres, det.shape) >= 14.0)
    t_deep = radii[ii[deep]]
    print(f"true CV of the grains >= d inside {100 * t_deep.std() / t_deep.mean():.2f} %")
    assert info["cv_true"] == pytest.approx(t_deep.std() / t_deep.mean(), abs=TOL_CV_TRUE)
    assert info["resolved"] and info["cv_true"] > RESOLVED_RATIO * info["cv_noise"]
    assert det.radius_std is not None and np.all(det.radius_std[whole] > 0)


#: actual RMS radius error (bias removed) over the stated posterior std, four packings (crops,
#: seeds 1-4): 1.08-1.30 in the bulk, 0.69-1.19 within a diameter of a face (there the
#: noise-only error times NEAR_FACE_ERROR_FACTOR, itself the mean of those four). The ratio
#: from ~70 grains has a sampling error of ~9 % (1 / sqrt(2n)); 0.6-1.6 holds the measured
#: range with that margin on both sides.
CALIBRATION_RANGE = (0.6, 1.6)


def _check_calibration(case):
    from xct2kg.detect import face_distance

    centres, radii, det = case
    dd, ii = cKDTree(centres).query(det.centres)
    err = det.radii - radii[ii]
    fd = face_distance(det.centres, det.shape) / 14.0
    for lo, hi in ((1.0, 9.0), (0.5, 1.0)):
        m = (dd < 3.5) & (fd >= lo) & (fd < hi)
        ratio = np.std(err[m]) / np.median(det.radius_std[m])
        print(f"\nface distance {lo}-{hi} d: n={m.sum()}, actual/stated error {ratio:.2f}")
        assert m.sum() >= 40
        assert CALIBRATION_RANGE[0] < ratio < CALIBRATION_RANGE[1]
        if lo >= 1.0:  # the decision's allowance covers the bulk
            assert ratio < RADIUS_ERROR_CALIBRATION


def test_radius_errors_calibrated(poly_case):
    """The stated radius std against the actual error, in the bulk and within a diameter of
    a face (where the noise-only error is multiplied by NEAR_FACE_ERROR_FACTOR)."""
    _check_calibration(poly_case)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3, 4])
def test_radii_bias_and_calibration_other_packings(seed):
    """The same bounds on three more packings (the calibration bound of one packing failed
    on another before)."""
    case = _crop_case(seed)
    _check_bias(case)
    _check_calibration(case)


def test_shrinkage_recovers_spread_and_lowers_error():
    """Normal-normal empirical Bayes on draws with known spread and heteroscedastic errors:
    tau within its sampling error, posterior error below the raw error, calibrated std."""
    rng = np.random.default_rng(3)
    n, mu, tau = 4000, 7.0, 0.07
    r = rng.normal(mu, tau, n)
    sd = rng.uniform(0.02, 0.12, n)
    obs = r + rng.normal(0, 1, n) * sd
    est = shrink_radii(obs, sd)
    # sampling error of tau from n draws whose variance is tau^2 + sd^2: ~ (tau^2+<sd^2>)/
    # (tau sqrt(2n)) = 0.0017; 4 of them
    assert est.tau == pytest.approx(tau, abs=4 * 0.0017)
    assert est.mean == pytest.approx(mu, abs=4 * np.sqrt((tau**2 + np.mean(sd**2)) / n))
    raw_rms = np.sqrt(np.mean((obs - r) ** 2))
    post_rms = np.sqrt(np.mean((est.radii - r) ** 2))
    assert post_rms < 0.8 * raw_rms  # theory: sqrt(<tau^2 sd^2/(tau^2+sd^2)>)/raw = 0.69
    z = (est.radii - r) / est.std
    assert np.std(z) == pytest.approx(1.0, abs=0.05)  # 4x the sampling error 1/sqrt(2n)
    # no spread at all: tau -> 0, every radius shrunk to the mean, not resolved
    est0 = shrink_radii(mu + rng.normal(0, 1, n) * sd, sd)
    assert est0.tau < 0.01 and not est0.info["resolved"]


def test_laguerre_decision():
    no = laguerre_decision({"cv_measured": 0.004, "cv_noise": 0.002, "cv_true": 0.001,
                            "resolved": False, "reason": "x"})
    assert not no["used"] and "Voronoi" in no["reason"]
    yes = laguerre_decision({"cv_measured": 0.02, "cv_noise": 0.002, "cv_true": 0.02,
                             "resolved": True, "reason": "y"})
    assert yes["used"]
    assert not laguerre_decision(None)["used"]
    assert not laguerre_decision(yes | {}, requested=False)["used"]
    # decided from the numbers with the calibrated error, not taken from the flag: a spread
    # 3.3x the stated error is below 3x the calibrated one
    cv_noise = 0.002
    cv_true = 1.1 * RESOLVED_RATIO * cv_noise
    assert cv_true < RESOLVED_RATIO * RADIUS_ERROR_CALIBRATION * cv_noise
    flagged = laguerre_decision({"cv_measured": cv_true, "cv_noise": cv_noise,
                                 "cv_true": cv_true, "resolved": True, "reason": "y"})
    assert not flagged["used"]
    assert flagged["cv_error"] == pytest.approx(math.hypot(RADIUS_ERROR_CALIBRATION * cv_noise,
                                                           RADIUS_ERROR_FLOOR))
    assert "actual/stated" in flagged["reason"]
    # where the stated error is tiny, the floor decides: a 0.35 % spread over a stated 0.02 %
    # is within 3x the 0.13 % floor (the d = 20 renders of the --full run measured 0.127 %
    # actual for 0.050 % stated)
    tiny = laguerre_decision({"cv_measured": 0.0035, "cv_noise": 0.0002, "cv_true": 0.0035,
                              "resolved": True, "reason": "y"})
    assert not tiny["used"] and "floor" in tiny["reason"]
    assert laguerre_decision({"cv_measured": 0.03, "cv_noise": 0.0002, "cv_true": 0.03,
                              "resolved": True, "reason": "y"})["used"]
    # a per-grain fit that did not converge is not used, whatever its spread
    stuck = laguerre_decision({"cv_measured": 0.02, "cv_noise": 0.002, "cv_true": 0.02,
                               "resolved": True, "reason": "y", "converged": False,
                               "n_iter": 40})
    assert not stuck["used"] and "did not converge" in stuck["reason"]


def test_analyse_monodisperse_falls_back_to_voronoi(tmp_path):
    """Equal spheres: the fitted radii do not resolve a spread, so ``analyse(laguerre=True)``
    keeps Voronoi cells and says why in ``summary["radii"]``."""
    from xct2kg.analyse import analyse

    from ._common import make_case

    vol, _ = make_case(64, 16.0, 1.0, 10.0, seed=4)
    res = analyse(vol, 16.0, fit_radius=True, laguerre=True, n_boot=50, backend="scipy",
                  out=tmp_path / "o")
    rb = res.summary["radii"]
    print(f"\nmonodisperse: {rb}")
    assert rb["used"] is False and res.summary["tessellation"] == "voronoi"
    assert rb["cv_true"] < RESOLVED_RATIO * rb["cv_noise"]
    # the written summary and the HTML report carry the block
    import json
    from html.parser import HTMLParser

    from xct2kg.html_report import write_report

    assert json.loads((tmp_path / "o" / "summary.json").read_text())["radii"] == rb
    page = write_report(tmp_path / "o", command="test").read_text()
    HTMLParser().feed(page)
    assert "Per-grain radii for Laguerre cells" in page


#: Laguerre k of the detected grains against the truth chain of the same packing: the issue's
#: 3 %. Measured -0.21 % (N = 250, seed 1); +1.6 / +1.7 % (N = 250) and +0.3 / +0.9 %
#: (N = 1000) before the per-grain fit refitted the globals on the interior (a -0.1 %
#: common radius bias times dln k / dln d ~ -20; free volume = V - 0.694 d^3).
TOL_K_LAGUERRE = 0.03


def _laguerre_k_pair(n, vpd, seed, blur=1.2, snr=8.0):
    """Laguerre k of (detected, truth) for a periodic render with a halo (quick-table path)."""
    from pipelines._common import as_periodic, periodic_plan
    from synthetic.render import Imaging, render
    from xct2kg.report import compute_stats

    pk = _ls(n, 0.02, seed)
    plan = periodic_plan(pk, vpd)
    vol = render(plan, imaging=Imaging(blur=blur, snr=snr, dtype="uint16"), seed=seed)
    det = detect(vol, vpd, blur=blur, fit_radius=True, backend="scipy")
    found = as_periodic(det, plan, pk)
    decision = laguerre_decision(found.metadata["radii"])
    s = compute_stats(found, laguerre=decision["used"], n_boot=10).summary
    st = compute_stats(pk, laguerre=True, n_boot=10).summary
    return s["k"], st["k"], decision, found.n


def test_laguerre_k_matches_truth_chain():
    """d = 14, blur 1.2, SNR 8, CV 2 % (the quick table's first XCT row, N = 250): the
    detected radii are used and the Laguerre k is within 3 % of the truth chain's (it was
    10.18 against 14.75 with the radii fitted jointly with the globals)."""
    k, kt, decision, n = _laguerre_k_pair(250, 14.0, 1)
    print(f"\nLaguerre k detected {k:.3f}, truth chain {kt:.3f} ({100 * (k / kt - 1):+.2f} %); "
          f"{decision['reason']}")
    assert n == 250 and decision["used"]
    assert k == pytest.approx(kt, rel=TOL_K_LAGUERRE)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_laguerre_k_matches_truth_chain_n1000(seed):
    """The quick table's size (N = 1000): k within 3 % of the truth chain for two seeds."""
    k, kt, decision, n = _laguerre_k_pair(1000, 14.0, seed)
    print(f"\nN = 1000 seed {seed}: k {k:.3f} vs truth {kt:.3f} ({100 * (k / kt - 1):+.2f} %)")
    assert n == 1000 and decision["used"]
    assert k == pytest.approx(kt, rel=TOL_K_LAGUERRE)


@pytest.mark.slow
@pytest.mark.parametrize("vpd,seed", [(12.0, 1), (12.0, 2), (20.0, 1), (20.0, 2)])
def test_laguerre_k_matches_truth_chain_blur15(vpd, seed):
    """Blur 1.5 (where the radii's common-mode bias was largest, -0.75 % at d = 12), CV 2 %,
    SNR 8, N = 300, two packings per resolution: k within 3 % of the truth chain."""
    k, kt, decision, n = _laguerre_k_pair(300, vpd, seed, blur=1.5)
    print(f"\nd = {vpd:g} seed {seed}: k {k:.3f} vs truth {kt:.3f} ({100 * (k / kt - 1):+.2f} %)"
          f"; {decision['reason']}")
    assert n == 300 and decision["used"]
    assert k == pytest.approx(kt, rel=TOL_K_LAGUERRE)
