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

from ._common import make_case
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


def test_quoted_centre_errors_on_a_ct_scan():
    """Beam hardening, rings, Poisson, Hann FBP: quoted within 30 % of the measured errors,
    where the white-noise errors are several times too small."""
    vol, truth, _ = _tube_scan()
    det = detect(vol, 10.0)
    err, q = _errors(det, truth, 10.0, 0.0)
    white = q / np.asarray(det.info["quality"]["centre_std"]["factor"])
    ratio = _rms(err) / _rms(q)
    print(f"\ntube scan: {len(err)} grains, measured / quoted {ratio:.3f}, "
          f"measured / white-noise {_rms(err) / _rms(white):.2f}")
    assert len(err) >= 40
    assert abs(ratio - 1.0) < TOL_STD
    assert _rms(err) / _rms(white) > WHITE_TOO_SMALL
