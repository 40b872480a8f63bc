"""Grain detection (issue 6): accuracy against renderer truth, robustness, bad input.

Volumes are crops of the embedded Baranau LS packing (phi = 0.646, touching spheres)
rendered by :mod:`synthetic.render` (exact partial volume, Gaussian blur, Gaussian noise at
SNR = contrast / noise sigma). RMS errors are 3-D (|c - c_true|), in units of d, for grains
>= d from the faces and 0.5-1 d from the faces; the tests print the Cramer-Rao bound of one
isolated sphere and the ratio. The issue's cases use 192^3 volumes; here 64^3-96^3 with the
same d, blur and SNR keep the default suite fast (the 192^3 case is in the benchmark and the
slow test).
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg import detect as D
from xct2kg.detect import _kernels as K
from xct2kg.errors import InputError

from ._common import (REFERENCE_XYZD, TOL_DIAMETER_D20, TOL_RMS_BAND_D20_BLUR1_SNR10,
                      TOL_RMS_D10_BLUR1_SNR10, TOL_RMS_D20_BLUR1_SNR10, TOL_RMS_D20_BLUR2_SNR3,
                      evaluate, make_case)

REF = str(REFERENCE_XYZD)


def report(name, res, d, blur, snr, det):
    crb = D.cramer_rao_rms(d, blur, snr)
    print(f"\n{name}: found {res['n_needed'] - res['missed']}/{res['n_needed']}, "
          f"false positives {res['false_pos']}; RMS >= d: {res['inner']:.5f} d "
          f"(n={res['n_inner']}), 0.5-1 d: {res['band']:.5f} d (n={res['n_band']}); "
          f"Cramer-Rao (isolated sphere) {crb:.5f} d, ratio {res['inner'] / crb:.2f}; "
          f"fitted d {det.diameter:.4f} +- {det.diameter_std:.4f}, blur {det.blur:.3f}, "
          f"{det.info['seconds']:.1f} s")


@pytest.fixture(scope="module")
def case_d20():
    vol, truth = make_case(96, 20.0, 1.0, 10.0)
    det = D.detect(vol, 20.0, blur=1.0)
    return vol, truth, det


# ----------------------------------------------------------------------------- model

def test_forward_model_matches_exact_renderer():
    """erf profile with the voxel box folded into the Gaussian vs exact partial volume."""
    from synthetic.render import blur, sphere_field

    for R, sigma in ((10.0, 1.0), (5.0, 1.0), (10.0, 2.0)):
        c = np.array([[20.31, 19.77, 20.13]])
        exact = blur(sphere_field(c, np.array([R]), (41, 41, 41)).astype(np.float64), sigma)
        model = D.render_model((41, 41, 41), c, R, np.sqrt(sigma**2 + D.PV_VARIANCE))
        err = exact - model
        assert np.abs(err).max() < 0.01, (R, sigma)
        assert np.sqrt((err**2).mean()) < 5e-4, (R, sigma)
        # the mismatch is symmetric: it does not move the centre of a sphere
        fit = D.refine(exact.astype(np.float32), c + 0.3, R, blur=sigma, tol=1e-5)
        assert np.abs(fit.centres - c).max() < 2e-3


def test_profile_derivatives():
    r, R, s = 9.3, 10.0, 1.04
    h = 1e-5
    p, dr, dR, ds = K._prof_d(r, R, s)
    assert p == pytest.approx(D.sphere_profile(r, R, s), abs=1e-12)
    assert dr == pytest.approx((K._prof(r + h, R, s) - K._prof(r - h, R, s)) / (2 * h), rel=1e-6)
    assert dR == pytest.approx((K._prof(r, R + h, s) - K._prof(r, R - h, s)) / (2 * h), rel=1e-6)
    assert ds == pytest.approx((K._prof(r, R, s + h) - K._prof(r, R, s - h)) / (2 * h), rel=1e-6)


def test_cramer_rao_matches_issue():
    # the issue quotes 0.00086 d and 0.0040 d for its two d = 20 cases
    assert D.cramer_rao_rms(20, 1, 10) == pytest.approx(0.00086, rel=0.07)
    assert D.cramer_rao_rms(20, 2, 3) == pytest.approx(0.0040, rel=0.05)


# ----------------------------------------------------------------------------- accuracy

def test_d20_blur1_snr10(case_d20):
    vol, truth, det = case_d20
    res = evaluate(det, truth, vol.shape, 20.0)
    report("d=20 blur 1 SNR 10 (96^3)", res, 20.0, 1.0, 10.0, det)
    assert res["missed"] == 0 and res["false_pos"] == 0
    assert res["n_inner"] >= 20 and res["n_band"] >= 20
    assert res["inner"] <= TOL_RMS_D20_BLUR1_SNR10
    assert res["band"] <= TOL_RMS_BAND_D20_BLUR1_SNR10
    assert det.diameter == pytest.approx(20.0, rel=TOL_DIAMETER_D20)
    assert det.blur == pytest.approx(1.0, abs=0.05)
    # flags: cut grains flagged, the table keeps centres inside the volume only
    pk = det.to_packing()
    assert pk.units == "voxel" and pk.n == int(det.inside.sum())
    assert set(pk.extras) >= {"score", "flag"}
    dist = pk.domain.distance_to_boundary(pk.positions)
    cut = (pk.extras["flag"] & D.FLAG_CUT) > 0
    np.testing.assert_array_equal(cut, dist < pk.radii)


def test_d20_blur2_snr3():
    vol, truth = make_case(96, 20.0, 2.0, 3.0, seed=2)
    det = D.detect(vol, 20.0, blur=2.0)
    res = evaluate(det, truth, vol.shape, 20.0)
    report("d=20 blur 2 SNR 3 (96^3)", res, 20.0, 2.0, 3.0, det)
    assert res["missed"] == 0 and res["false_pos"] == 0
    assert res["inner"] <= TOL_RMS_D20_BLUR2_SNR3


def test_d10_blur1_snr10():
    vol, truth = make_case(64, 10.0, 1.0, 10.0, seed=3)
    det = D.detect(vol, 10.0, blur=1.0)
    res = evaluate(det, truth, vol.shape, 10.0)
    report("d=10 blur 1 SNR 10 (64^3)", res, 10.0, 1.0, 10.0, det)
    assert res["missed"] == 0 and res["false_pos"] == 0
    # The issue asks 0.003 d, which is below the Cramer-Rao bound of even an isolated
    # sphere (0.0034 d) for SNR = contrast / noise sigma: unreachable by any unbiased
    # estimator. We hold the measured regression level instead (see the issue note).
    assert D.cramer_rao_rms(10, 1, 10) > 0.003
    assert res["inner"] <= TOL_RMS_D10_BLUR1_SNR10
    assert abs(det.diameter / 10.0 - 1) <= 5e-3, det.diameter


def test_auto_diameter(case_d20):
    vol, truth, det_given = case_d20
    det = D.detect(vol, "auto")
    print(f"\nauto diameter: initial {det.info['diameter_initial']:.3f}, fitted "
          f"{det.diameter:.4f} +- {det.diameter_std:.4f} (truth 20), g(r) contact peak "
          f"{det.info['diameter_gr']:.3f}")
    assert det.info["diameter_initial"] == pytest.approx(20.0, rel=0.1)
    assert abs(det.diameter / 20.0 - 1) <= TOL_DIAMETER_D20
    assert det.info["diameter_gr"] == pytest.approx(20.0, rel=0.02)
    whole = lambda x: x.centres[(x.flag & D.FLAG_CUT) == 0]  # noqa: E731
    dd, _ = cKDTree(whole(det_given)).query(whole(det))
    assert len(dd) == len(whole(det_given)) and dd.max() < 0.02


def test_watershed_separates_touching_grains(case_d20):
    vol, truth, det = case_d20
    norm, _, _ = D.normalise(vol)
    labels = D.watershed_labels(norm, det.centres, det.diameter)
    idx = np.rint(det.centres[det.inside]).astype(int)
    # every grain's centre voxel carries its own label
    np.testing.assert_array_equal(labels[tuple(idx.T)], np.flatnonzero(det.inside) + 1)
    assert len(np.unique(labels)) - 1 == len(det.centres)
    # touching grains are separated: labels agree with the nearest fitted centre for
    # voxels well inside a sphere
    z, y, x = np.nonzero(labels)
    pts = np.stack([z, y, x], axis=1)[::50]
    lab = labels[tuple(pts.T)]
    dist, near = cKDTree(det.centres).query(pts)
    deep = dist < 0.35 * det.diameter
    assert np.mean(lab[deep] == near[deep] + 1) > 0.999


def test_integer_dtype_and_levels():
    vol, truth = make_case(64, 16.0, 1.0, 10.0, seed=4)
    v16 = np.round(10000 + 30000 * vol).clip(0, 65535).astype(np.uint16)
    norm, void, grain = D.normalise(v16)
    assert norm.dtype == np.float32
    assert grain == pytest.approx(40000, abs=3000) and void < grain
    det = D.detect(v16, 16.0)
    # levels in the input's units; at d = 16 a few grains cut by the faces with caps of
    # 1-4 voxels stay undetected, which lifts the fitted void level by ~2 % of the contrast
    assert det.void_level == pytest.approx(10000, abs=1500)
    assert det.grain_level == pytest.approx(40000, abs=600)
    assert det.noise == pytest.approx(3000, rel=0.1)
    res = evaluate(det, truth, vol.shape, 16.0)
    assert res["missed"] == 0 and res["false_pos"] == 0


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("vol,diam,msg", [
    (np.zeros((40, 40)), 10, "3-D"),
    (np.full((40, 40, 40), 7.0), 10, "constant"),
    (np.random.default_rng(0).random((40, 40, 40)), 2.0, "below 3"),
    (np.random.default_rng(0).random((40, 40, 40)), 14.0, "third"),
])
def test_bad_input(vol, diam, msg):
    with pytest.raises(InputError, match=msg):
        D.detect(vol, diam)


def test_no_grains():
    # a two-phase image without spheres: a slab of grain phase
    vol = np.zeros((48, 48, 48), np.float32)
    vol[:, :, 24:] = 1.0
    vol += np.random.default_rng(1).normal(0, 0.05, vol.shape).astype(np.float32)
    with pytest.raises(InputError, match="no grains"):
        D.detect(vol, 10.0)


@pytest.mark.slow
def test_d20_blur1_snr10_192():
    vol, truth = make_case(192, 20.0, 1.0, 10.0)
    det = D.detect(vol, 20.0, blur=1.0)
    res = evaluate(det, truth, vol.shape, 20.0)
    report("d=20 blur 1 SNR 10 (192^3)", res, 20.0, 1.0, 10.0, det)
    assert res["missed"] == 0 and res["false_pos"] == 0
    assert res["inner"] <= TOL_RMS_D20_BLUR1_SNR10
    assert res["band"] <= TOL_RMS_BAND_D20_BLUR1_SNR10


def test_slab_correlation_equals_whole_volume(case_d20):
    """locate() in z slabs finds the same peaks as one whole-volume correlation."""
    vol, _, _ = case_d20
    norm, _, _ = D.normalise(vol)
    score, pad = D.template_score(norm, 20.0, blur=1.0)
    whole, ws, wt = D.find_peaks(score, pad, 20.0, shape=norm.shape)
    for chunk in (16, 40, None):
        c, sc, t = D.locate(norm, 20.0, blur=1.0, chunk_slices=chunk)
        assert len(c) == len(whole) and t == pytest.approx(wt, abs=1e-4)
        dd, ii = cKDTree(whole).query(c)
        assert dd.max() < 1e-3 and np.abs(ws[ii] - sc).max() < 1e-3


def test_fit_radius_per_grain():
    vol, truth = make_case(64, 16.0, 1.0, 10.0, seed=4)
    det = D.detect(vol, 16.0, fit_radius=True)
    res = evaluate(det, truth, vol.shape, 16.0)
    assert res["missed"] == 0 and res["false_pos"] == 0
    whole = det.radii[(det.flag & D.FLAG_CUT) == 0]
    print(f"\nper-grain radii (uncut, n={whole.size}): {whole.mean():.4f} +- {whole.std():.4f} "
          f"(truth 8); RMS >= d {res['inner']:.5f} d")
    assert whole.mean() == pytest.approx(8.0, rel=3e-3) and whole.std() < 0.05
    assert det.diameter == pytest.approx(16.0, rel=3e-3)
    assert res["inner"] < 0.003


def test_container_wall_is_masked():
    """A cylinder container (a third grey phase) is masked out of the fit: levels, noise and
    diameter stay unbiased, every grain is found, none inside the wall."""
    from synthetic.render import Imaging, plan_render, render
    from xct2kg.packing import Cylinder, read_xyzd

    pk = read_xyzd(REF)
    dmin = pk.min_pair_distance()
    p = np.mod(pk.positions, pk.domain.lengths)
    c, rc, z0, z1 = np.array([10.0, 10.0]), 3.5, 2.0, 8.0
    rho = np.hypot(p[:, 0] - c[0], p[:, 1] - c[1])
    keep = (rho < rc - 0.5 * dmin) & (p[:, 2] > z0 + 0.5 * dmin) & (p[:, 2] < z1 - 0.5 * dmin)
    cyl = pk.replace(positions=p[keep], radii=np.full(keep.sum(), 0.5 * dmin), diameter=dmin,
                     domain=Cylinder(c, rc - 0.5 * dmin, z0 + 0.5 * dmin, z1), extras={},
                     wall=None)
    # wall and floor rendered a bead radius beyond the centres' domain: at rc and z0
    plan = plan_render(cyl, voxels_per_diameter=16.0)
    vol = render(plan, imaging=Imaging(blur=1.0, snr=10.0), seed=1)
    det = D.detect(vol, 16.0)
    truth = plan.centres_zyx
    c_in = det.centres[det.inside]
    dd, _ = cKDTree(c_in).query(truth)
    fp, _ = cKDTree(truth).query(c_in)
    rms = float(np.sqrt((dd**2).mean()))
    print(f"\ncontainer: found {(dd < 4).sum()}/{len(truth)}, masked "
          f"{100 * det.info['masked_fraction']:.1f} %, d {det.diameter:.4f}, levels "
          f"{det.void_level:.4f} / {det.grain_level:.4f}, noise {det.noise:.4f}, "
          f"RMS {rms:.4f} voxels, flagged {(det.flag & D.FLAG_UNMODELLED > 0).sum()}")
    assert (dd < 4).all() and (fp < 4).all()
    assert det.info["masked_fraction"] > 0.05
    assert det.diameter == pytest.approx(16.0, rel=1e-3)
    assert det.void_level == pytest.approx(0.0, abs=0.01)
    assert det.noise == pytest.approx(0.1, rel=0.03)
    assert rms < 0.04
    assert (det.flag & D.FLAG_UNMODELLED).any()
