"""Each detection stage on small hand-built inputs with a known answer (no rendering).

Two deltas and a flat peak for the peak finder, an empty score map, a bimodal histogram
with a third phase for the grey levels, one ideal sphere for the fit and its read-only
record, and the shared rules (face flags, suppression of close points, the scorer).
"""

import dataclasses
import math

import numpy as np
import pytest

from xct2kg import detect as D
from synthetic.score import score_detection

#: positions of exact (noise-free) inputs are recovered to rounding: 1e-9 voxel
TOL_EXACT = 1e-9


def _two_deltas(shape=(40, 40, 40), a=(10, 12, 14), b=(28, 27, 25), va=1.0, vb=0.8):
    score = np.zeros(shape, np.float32)
    score[a] = va
    score[b] = vb
    return score


def test_two_deltas_are_two_peaks_at_their_voxels():
    score = _two_deltas()
    c, s, thr = D.find_peaks(score, 0, 10.0)
    # a delta has equal neighbours on both sides: the parabola puts it on its voxel
    np.testing.assert_allclose(c, [[10, 12, 14], [28, 27, 25]], atol=TOL_EXACT)
    np.testing.assert_allclose(s, [1.0, 0.8], rtol=1e-6)
    # adaptive threshold: half the median of the top half of the candidates, >= 0.15
    assert thr == pytest.approx(0.5, rel=1e-6)


def test_two_deltas_closer_than_the_separation_keep_the_stronger():
    score = _two_deltas(a=(10, 12, 14), b=(13, 12, 14), va=0.7, vb=0.9)  # 3 voxels apart
    c, s, _ = D.find_peaks(score, 0, 10.0, min_separation=5.0)
    np.testing.assert_allclose(c, [[13, 12, 14]], atol=TOL_EXACT)
    assert s.tolist() == pytest.approx([0.9])


def test_flat_peak_is_one_peak_inside_the_plateau():
    score = np.zeros((30, 30, 30), np.float32)
    score[14:16, 10, 10] = 1.0          # two equal maxima side by side
    c, s, _ = D.find_peaks(score, 0, 8.0)
    assert len(c) == 1 and s[0] == pytest.approx(1.0)
    assert 14 - TOL_EXACT <= c[0, 0] <= 15 + TOL_EXACT
    np.testing.assert_allclose(c[0, 1:], [10, 10], atol=TOL_EXACT)


def test_empty_score_map_gives_no_peaks():
    c, s, thr = D.find_peaks(np.zeros((24, 24, 24), np.float32), 0, 8.0)
    assert c.shape == (0, 3) and s.shape == (0,) and thr == pytest.approx(0.15)
    c, s, thr = D.locate(np.zeros((32, 32, 32), np.float32), 8.0)
    assert c.shape == (0, 3) and s.shape == (0,)


def test_bimodal_histogram_with_a_third_phase():
    """Void 100 (60 %), grain 1000 (35 %), a wall at 400 (5 %): the levels are the two main
    modes, to within the histogram's resolution (1/256 of the 0.1-99.9 % range)."""
    rng = np.random.default_rng(0)
    n = 64**3
    phase = rng.choice(3, size=n, p=[0.60, 0.35, 0.05])
    vol = np.array([100.0, 1000.0, 400.0])[phase] + rng.normal(0.0, 20.0, n)
    vol = vol.reshape(64, 64, 64).astype(np.float32)
    norm, void, grain = D.normalise(vol)
    lo, hi = np.percentile(vol, [0.1, 99.9])
    bin_width = (hi - lo) / 256
    assert void == pytest.approx(100.0, abs=bin_width)
    assert grain == pytest.approx(1000.0, abs=bin_width)
    assert norm.dtype == np.float32
    np.testing.assert_allclose(norm, (vol - void) / (grain - void), rtol=1e-5, atol=1e-5)


def test_template_parameters_in_one_place():
    t = D.Template.for_diameter(20.0, blur=1.0)
    assert (t.R, t.R_out, t.pad) == (10.0, 13.5, 14)
    assert t.alpha == pytest.approx((10 / 13.5) ** 3)
    assert t.s == pytest.approx(math.sqrt(1 + D.PV_VARIANCE))
    assert t.support == math.ceil(13.5 + 3 * t.s)
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.R = 3.0
    # model width and PSF sigma are inverse; the restart floor keeps a blur of 0.1
    assert D.psf_sigma(D.model_width(1.3)) == pytest.approx(1.3, rel=1e-12)
    assert D.psf_sigma(D.model_width(0.0)) == 0.0
    assert D.psf_sigma(D.model_width(0.0), 0.01) == pytest.approx(0.1)


@pytest.fixture(scope="module")
def one_sphere():
    """One ideal sphere (R = 5, blur 1) off the grid in a 24^3 volume, exact model."""
    c = np.array([[11.3, 12.6, 11.8]])
    img = D.render_model((24, 24, 24), c, 5.0, D.model_width(1.0))
    return img, c


def test_fit_of_an_ideal_sphere_and_its_read_only_record(one_sphere):
    img, c = one_sphere
    fit = D.refine(img, c + 0.4, 4.8, blur=1.2, tol=1e-6)
    assert isinstance(fit, D.Fit) and len(fit) == 1
    # noise-free data from the fit's own model: centre, radius and blur are recovered
    np.testing.assert_allclose(fit.centres, c, atol=1e-4)
    assert fit.radii[0] == pytest.approx(5.0, abs=1e-4)
    assert fit.blur == pytest.approx(1.0, abs=1e-4)
    assert fit.blur == pytest.approx(D.psf_sigma(fit.s))
    with pytest.raises(dataclasses.FrozenInstanceError):
        fit.s = 1.0
    for name in ("centres", "radii", "alive", "residual", "centre_std", "masked"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(fit, name)[...] = 0
    # nothing unexplained: an all-False mask, never None
    bad = D.unmodelled_mask(img, fit)
    assert bad.dtype == bool and bad.shape == img.shape and not bad.any()


def test_unmodelled_mask_keeps_a_thin_wall_and_drops_a_small_blob():
    """Under 2 % bad voxels the mask is chosen by structure size: a one-voxel plate of
    0.5 % of the voxels is masked (the 2 % rule alone left such a wall in: a tube wall in a
    large tile biased the radius -0.26 %), a blob smaller than one grain volume is not (a
    cap of a grain cut by a face)."""
    c = np.array([[30.3, 31.6, 30.8]])
    n = 64
    img = D.render_model((n, n, n), c, 5.0, D.model_width(1.0))
    img[:, :20, 45] += 0.8                    # the plate: 0.49 % of the voxels; its
    plate = np.zeros(img.shape, bool)         # smoothed residual is ~1.5 %: the 2 %
    plate[:, :20, 45] = True                  # rule alone masked nothing here (checked)
    blob = (slice(8, 11), slice(40, 43), slice(8, 11))
    img[blob] += 0.8                          # 27 voxels << 4/3 pi 5^3 = 524
    fit = D.refine(img, c, 5.0, blur=1.0, fit_global=False, tol=1e-3)
    bad = D.unmodelled_mask(img, fit)
    assert plate.mean() < 0.005
    assert bad[plate].mean() > 0.99           # the whole plate (grown by 2 voxels)
    assert not bad[blob].any()
    # the sphere, 9 voxels from the plate, keeps its voxels
    zz, yy, xx = np.indices(img.shape)
    inner = (zz - c[0, 0]) ** 2 + (yy - c[0, 1]) ** 2 + (xx - c[0, 2]) ** 2 < 36
    assert not bad[inner].any()


def test_unmodelled_mask_takes_each_grains_radius_mismatch_out():
    """Polydisperse grains fitted with one common radius leave a shell of residual at each
    edge: without the per-grain radius shells 5 % of the voxels away from a plate (a wall)
    are masked (at d = 20, CV 3 % the same masked 8.4 % of a container-free scan, and the
    final fit did not converge); with them, none, and the plate still is."""
    rng = np.random.default_rng(3)
    g = np.arange(4) * 17.0 + 12.0
    c = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    c += rng.uniform(-1, 1, c.shape)
    radii = 8.0 * (1 + 0.04 * rng.standard_normal(len(c)))   # CV 3.7 % measured
    n = 82
    img = D.render_model((n, n, n), c, radii, D.model_width(1.0))
    img[:, :, 76] += 0.8                     # the plate, 4.5 voxels from the nearest edge
    fit = D.refine(img, c, 8.0, blur=1.0, tol=1e-3)
    assert fit.converged and np.ptp(fit.radii) == 0
    away = (slice(None), slice(None), slice(0, 68))
    bad0 = D.unmodelled_mask(img, fit, radius_shells=0.0)
    assert bad0[away].mean() > 0.03
    bad = D.unmodelled_mask(img, fit)
    assert not bad[away].any()
    assert bad[:, :, 76].all()


def test_fit_not_final_has_the_same_fields(one_sphere):
    img, c = one_sphere
    fit = D.refine(img, c + 0.2, 5.0, final=False)
    assert fit.residual.shape == (1,) and np.isnan(fit.residual).all()
    assert fit.centre_std.shape == (1, 3) and math.isnan(fit.noise)


def test_detection_arrays_are_read_only():
    det = D.Detection(centres=np.zeros((2, 3)), radii=np.ones(2), score=np.ones(2),
                      residual=np.ones(2), flag=np.zeros(2, np.int64),
                      centre_std=np.zeros((2, 3)), diameter=2.0, diameter_std=0.0, blur=1.0,
                      void_level=0.0, grain_level=1.0, noise=0.1, shape=(8, 8, 8))
    for name in ("centres", "radii", "score", "residual", "flag", "centre_std"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(det, name)[0] = 1


def test_face_flags():
    shape = (20, 30, 40)
    c = np.array([[10.0, 15.0, 20.0],    # 9.5 from the z faces: whole at R = 5
                  [2.0, 15.0, 20.0],     # 2.5 from z = -0.5: cut
                  [-1.0, 15.0, 20.0],    # outside
                  [10.0, 15.0, 38.0]])   # 1.5 from x = 39.5: cut
    np.testing.assert_allclose(D.face_distance(c, shape), [9.5, 2.5, -0.5, 1.5])
    np.testing.assert_array_equal(D.face_flags(c, 5.0, shape),
                                  [0, D.FLAG_CUT, D.FLAG_CUT | D.FLAG_OUTSIDE, D.FLAG_CUT])


def test_suppress_close_strongest_first_and_periodic():
    # a chain a - b - c with only neighbours closer than 1: a (strongest) kills b, and c,
    # whose only close neighbour was suppressed, stays
    pts = np.array([[0.0, 0, 0], [0.8, 0, 0], [1.6, 0, 0]])
    keep = D.suppress_close(pts, 1.0, order=np.array([0, 1, 2]))
    assert keep.tolist() == [True, False, True]
    keep = D.suppress_close(pts, 1.0, order=np.array([1, 0, 2]))   # b strongest
    assert keep.tolist() == [False, True, False]
    # periodic: 0.2 and 9.9 are 0.3 apart in a box of 10
    pts = np.array([[0.2, 5, 5], [9.9, 5, 5]])
    assert D.suppress_close(pts, 0.5).tolist() == [True, True]
    assert D.suppress_close(pts, 0.5, box=[10, 10, 10]).tolist() == [True, False]


def test_scorer_names_its_rms_and_handles_periodic_boxes():
    rng = np.random.default_rng(1)
    truth = rng.uniform(0, 50, (40, 3))
    err = rng.normal(0, 0.1, (40, 3))
    found = truth + err
    # periodic box: wrap half the detections to the other side, nothing changes
    L = np.array([50.0, 50.0, 50.0])
    sc = score_detection(np.mod(found, L), truth, None, 10.0, box=L)
    assert sc["n_found"] == 40 and sc["false_pos"] == 0 and sc["n_all"] == 40
    assert "3-D" in sc["rms_kind"]
    assert sc["rms3d_all"] == pytest.approx(np.sqrt((err**2).sum(axis=1).mean()) / 10.0,
                                            rel=1e-9)
    # one detection exactly a match radius (d/4) from its truth is a false positive and
    # leaves its true centre unfound: the two rules are complements
    sc = score_detection([[12.5, 10.0, 10.0]], [[10.0, 10.0, 10.0]], None, 10.0, box=L)
    assert sc["n_found"] == 0 and sc["false_pos"] == 1
