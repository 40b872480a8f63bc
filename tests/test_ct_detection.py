"""Detection on simulated CT scans and honest centre errors (issue 12).

The scans come from :mod:`synthetic.scanner` (beam hardening, rings, Poisson photons, detector
blur, Hann-filtered back projection, zero outside the reconstruction circle): the centre
errors the detector quotes must match the errors against the truth, which the white-noise
errors of the fit do not (FBP noise and the scanner's artefacts are correlated), and the
d = 20 fan-beam geometry must be detected as the issue asks.
"""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from xct2kg.detect import detect
from xct2kg.detect.model import sphere_profile
from xct2kg.detect.noise import (_coupling_functions, derivative_autocorrelation,
                                 neighbour_coupling, residual_autocorrelation)

from ._common import make_case, random_beads_in_tube
from .test_psf_container import _tube_scan

#: quoted centre errors within 30 % of the measured ones: the issue's requirement
TOL_STD = 0.30
#: the white-noise errors of the fit are at least this much too small on a CT scan
#: (measured 3.8x on the tube scan, 4.1x on small_d12, 3.4x on pour_d12)
WHITE_TOO_SMALL = 2.0


def _errors(det, truth, d, min_face):
    """Errors (voxels, z y x) and quoted errors of the grains matched to the truth whose
    centre is at least ``min_face`` diameters inside the volume."""
    c = det.centres[det.inside]
    dist, idx = cKDTree(truth).query(c)
    face = np.minimum(c + 0.5, np.array(det.shape) - 0.5 - c).min(axis=1)
    ok = (dist < 0.25 * d) & (face >= min_face * d)
    return c[ok] - truth[idx[ok]], det.centre_std[det.inside][ok]


def _rms(a):
    return float(np.sqrt((a ** 2).sum(axis=1).mean()))


def test_autocorrelation_of_filtered_noise_matches_the_gaussian():
    """White noise smoothed by a Gaussian of sigma g has rho(D) = exp(-D^2 / (4 g^2))."""
    from scipy.ndimage import gaussian_filter

    g = 1.2
    noise = gaussian_filter(np.random.default_rng(1).normal(size=(64, 64, 64)), g,
                            mode="wrap")
    rho = residual_autocorrelation(noise, None, 4)
    lag = np.arange(5)
    assert rho[4, 4, 4:] == pytest.approx(np.exp(-lag ** 2 / (4 * g * g)), abs=0.02)
    assert rho[4:, 4, 4] == pytest.approx(np.exp(-lag ** 2 / (4 * g * g)), abs=0.02)
    white = residual_autocorrelation(np.random.default_rng(2).normal(size=(48, 48, 48)),
                                     None, 3)
    assert np.abs(white[3, 3, 4:]).max() < 0.02  # 0.02: ~4 standard errors at 110k voxels


def test_derivative_autocorrelation_and_coupling_match_direct_sums():
    """The FFT and Hankel forms against the sums over a voxel grid they stand for."""
    R, s = 6.0, 1.04
    h = 26
    ax = np.arange(-h, h + 1) + 0.3
    z, y, x = np.meshgrid(ax, ax, ax, indexing="ij")

    def grad_x(cx):
        r = np.maximum(np.sqrt((x - cx) ** 2 + y * y + z * z), 1e-9)
        dp = (sphere_profile(r + 1e-4, R, s) - sphere_profile(r - 1e-4, R, s)) / 2e-4
        return dp * (x - cx) / r, dp * y / r

    gx0, gy0 = grad_x(0.0)
    A = derivative_autocorrelation(R, s, 12)
    rho_t, a_t, b_t = _coupling_functions(R, s, 2 * R + 4 * s)
    for lag in (0, 5, 12):
        gx, gy = grad_x(float(lag))
        direct_xx, direct_yy = float((gx0 * gx).sum()), float((gy0 * gy).sum())
        assert A[2][12, 12, 12 + lag] == pytest.approx(direct_xx, rel=1e-3, abs=1e-3)
        assert np.interp(lag, rho_t, a_t) == pytest.approx(direct_xx, rel=2e-3, abs=2e-3)
        assert np.interp(lag, rho_t, b_t) == pytest.approx(direct_yy, rel=2e-3, abs=2e-3)
    # two touching grains: the 6x6 normal matrix inverted by hand, along the contact axis
    r_xx = float(np.interp(12.0, rho_t, a_t) / a_t[0])
    f = neighbour_coupling(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 12.0]]), R, s)
    assert f[0, 2] == pytest.approx(1.0 / math.sqrt(1.0 - r_xx ** 2), rel=1e-6)


def test_neighbour_coupling_threads_give_the_serial_bits():
    """The chunks of neighbour_coupling on a thread pool give exactly the one-thread result
    (a jittered lattice of touching grains, chunks of 64: many chunks, every grain with
    neighbours)."""
    import numba

    rng = np.random.default_rng(3)
    g = np.stack(np.meshgrid(*[np.arange(8.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    c = 12.2 * g + rng.normal(0.0, 0.3, g.shape)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = neighbour_coupling(c, 6.0, 1.0, chunk=64)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)  # all there are
        many = neighbour_coupling(c, 6.0, 1.0, chunk=64)
    finally:
        numba.set_num_threads(before)
    assert np.all(one > 1.0)  # every grain is coupled to its neighbours
    assert np.array_equal(one, many)


def test_quoted_centre_errors_on_an_ideal_render():
    """White noise: the correlation factor stays ~1 and the quoted errors match the truth
    (the rest, ~0.011 voxel per axis at d = 12, is the partial-volume model's own bias,
    measured on the noiseless render)."""
    d = 12.0
    vol, truth = make_case(96, d, 1.0, 10.0, seed=3)
    det = detect(vol, d)
    f = det.info["quality"]["centre_std"]["factor"]
    assert np.allclose(f, 1.0, atol=0.15), f  # 0.15: the factor's scatter at 0.4 Mvoxel
    err, q = _errors(det, truth, d, 1.0)
    assert len(err) > 150
    ratio = _rms(err) / _rms(q)
    print(f"\nideal render: {len(err)} grains, measured / quoted {ratio:.3f}, factor {f}")
    assert abs(ratio - 1.0) < TOL_STD


def test_quoted_centre_errors_on_a_ct_scan(capsys):
    """Beam hardening, rings, Poisson, Hann FBP: quoted within 30 % of the measured errors,
    where the white-noise errors are several times too small. The residual pass adds no
    grain here, so the refit before the mask and levels is skipped (issue 15)."""
    vol, truth, _ = _tube_scan()
    det = detect(vol, 10.0, progress=True)
    log = capsys.readouterr().err
    assert "residual pass: +0 grains" in log and "refit: skipped (no grain added)" in log
    err, q = _errors(det, truth, 10.0, 0.0)
    white = q / np.asarray(det.info["quality"]["centre_std"]["factor"])
    ratio = _rms(err) / _rms(q)
    print(f"\ntube scan: {len(err)} grains, measured / quoted {ratio:.3f}, "
          f"measured / white-noise {_rms(err) / _rms(white):.2f}")
    assert len(err) >= 40
    assert abs(ratio - 1.0) < TOL_STD
    assert _rms(err) / _rms(white) > WHITE_TOO_SMALL


# ----------------------------------------------------------------- d = 20, fan beam

#: centre RMS on a fan-beam scan at d = 20 (hardening, rings, Poisson, Hann), plain
#: ``detect(vol, "auto")`` (no beam-hardening correction, Gaussian PSF): 2x the 0.00197 d
#: measured on this 36-bead scan (one seed: the margin). With ``beam_hardening="auto",
#: psf="anisotropic"`` the 2195-bead fan_d20 scan (benchmarks/make_ct_scans.py) reaches the
#: issue's 0.0015 d (0.00146 d; 0.0025 d without the correction)
TOL_FAN_RMS = 0.004
#: fitted diameter: fan_d20 +0.02 %, parallel_d20 +0.06 %; 0.3 % for a 3-bead-high tube
TOL_FAN_DIAMETER = 0.003
#: quoted centre errors of beads touching a wall or floor: within 60 %
TOL_STD_WALL = 0.60


def _fan_scan_d20():
    """Random non-overlapping beads (d = 20 voxels) in a tube with a floor, fan beam over
    360 deg with beam hardening, gain errors (rings), Poisson photons, detector blur and a
    Hann filter."""
    from synthetic import render as R
    from synthetic import scanner as S
    from xct2kg.packing import Cylinder, Packing

    rng = np.random.default_rng(7)
    Rt, H = 2.6, 3.4
    pts = random_beads_in_tube(rng, Rt, H)
    pk = Packing(pts, 0.5, Cylinder((0.0, 0.0), Rt - 0.5, 0.5, H), units="mm",
                 diameter=1.0)
    plan = R.plan_render(pk, 20, wall_thickness=0.2, margin=0.6)
    sc = S.Scanner(S.Beam.two_energy(0.01, 3.5), geometry="fan", flux=1e3, gain_error=0.003,
                   detector_blur=0.5, filter="hann")
    vol = S.scan(plan, sc, seed=11)
    return vol, np.asarray(plan.truth_xyz)[:, ::-1]


@pytest.mark.slow
def test_fan_beam_d20_scan():
    d = 20.0
    vol, truth = _fan_scan_d20()
    det = detect(vol, "auto")
    q = det.info["quality"]
    assert q["converged"] and not q["at_bounds"], q
    c = det.centres[det.inside]
    dist, idx = cKDTree(c).query(truth)
    face = np.minimum(truth + 0.5, np.array(vol.shape) - 0.5 - truth).min(axis=1)
    need = face >= 0.5 * d
    assert (dist[need] < 0.25 * d).all()  # every bead at least half inside is found
    back, _ = cKDTree(truth).query(c)
    assert (back < 0.25 * d).all()  # no false grains
    err, qs = _errors(det, truth, d, 0.5)
    rms = _rms(err) / d
    print(f"\nfan d=20: {len(truth)} beads, {len(c)} found, RMS {rms:.5f} d, diameter "
          f"{det.diameter:.4f} +- {det.diameter_std:.4f}, measured / quoted centre errors "
          f"{_rms(err) / _rms(qs):.3f}")
    assert rms < TOL_FAN_RMS
    assert det.diameter == pytest.approx(d, rel=TOL_FAN_DIAMETER)
    # in this 5-bead-wide tube 31 of the 36 beads touch the wall or the floor
    # (FLAG_UNMODELLED), whose error the quoted one lacks (measured 1.43x); on the
    # 2195-bead fan_d20 scan measured / quoted is 1.02
    assert abs(_rms(err) / _rms(qs) - 1.0) < TOL_STD_WALL


def test_per_grain_radii_on_a_hardened_scan_of_a_polydisperse_tube():
    """Dense beads (the reference LS packing cut to a tube of 8 d, 6 d high), radii 1 - 0.1 U
    (CV 2.9 %), in a PMMA tube through a two-energy beam, Hann FBP: ``fit_radius=True``
    recovers each grain's radius. The per-grain globals come from the common fit's interior
    region (clear of the tube wall and the field of view's edge), and the beam hardening is
    corrected again from the grains' own radii. Measured: bias +0.009 %, scatter 0.43 %,
    radius CV 2.84 % against a true 2.87 %, centres 0.0038 d (288 beads; without the region
    the bias was -0.065 %). Tolerances: the bias's standard error is 0.43 % / sqrt(288) =
    0.025 %, so 0.1 % is 4 of them; the CV within 5 %."""
    from synthetic import render as R
    from synthetic import scanner as S
    from xct2kg.packing import Cylinder, Packing, read_xyzd

    from ._common import REFERENCE_XYZD

    vpd, Rt, H = 12.0, 4.0, 6.0
    p = np.asarray(read_xyzd(REFERENCE_XYZD, diameter=1.0).positions)
    L = 20.0823593086113  # the reference box's edge (bead diameters)
    keep = (np.hypot(p[:, 0] - L / 2, p[:, 1] - L / 2) < Rt - 0.5) & (p[:, 2] > 2) & \
        (p[:, 2] < 2 + H)
    pos = p[keep] - np.r_[L / 2, L / 2, 1.5]
    rad = 0.5 * (1 - 0.1 * np.random.default_rng(3).random(len(pos)))
    pk = Packing(pos, rad, Cylinder((0.0, 0.0), Rt, 0.0, H + 1.0), units="mm", diameter=1.0)
    plan = R.plan_render(pk, vpd, wall_thickness=0.3, margin=1.0)
    sc = S.Scanner(S.Beam.two_energy(0.03, 3.5), flux=2e3, gain_error=0.003,
                   detector_blur=0.5, filter="hann")
    vol = S.scan(plan, sc, seed=5)
    truth = np.asarray(plan.truth_xyz)[:, ::-1]
    rt = np.asarray(plan.truth_radii)
    det = detect(vol, vpd, fit_radius=True, beam_hardening="auto", fbp_filter="hann")
    c, r = det.centres[det.inside], det.radii[det.inside]
    dist, idx = cKDTree(c).query(truth)
    face = np.minimum(truth + 0.5, np.array(vol.shape) - 0.5 - truth).min(axis=1)
    m = (dist < 0.25 * vpd) & (face >= 0.5 * vpd)
    rel = r[idx][m] / rt[m] - 1.0
    cv, cv_true = (float(np.std(x) / np.mean(x)) for x in (r[idx][m], rt[m]))
    rms = float(np.sqrt(((c[idx] - truth)[m] ** 2).sum(axis=1).mean()) / vpd)
    print(f"\n{m.sum()} of {len(truth)} beads: radius bias {100 * rel.mean():+.3f} %, "
          f"scatter {100 * rel.std():.3f} %, CV {100 * cv:.2f} % (true {100 * cv_true:.2f} "
          f"%), centres {rms:.5f} d, globals {det.info['radii']['globals_region']}")
    assert m.sum() == len(truth)
    assert det.info["beam_hardening"]["applied"]
    assert det.info["radii"]["globals_region"] == "region"
    assert abs(rel.mean()) < 1e-3
    assert abs(cv / cv_true - 1.0) < 0.05
    assert rms < 0.005
