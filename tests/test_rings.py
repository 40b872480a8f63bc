"""Ring artefacts measured on the residual and taken out (xct2kg.detect.rings, issue 12).

The pattern is drawn as the scanner makes it: per slice, two independent half-ring profiles
(random in radius, one or two voxels wide), split by a line through the axis, on top of a
model and white noise; the measured field must recover it, and noise alone must give
(almost) nothing.
"""

import math

import numpy as np
import pytest
from scipy import ndimage

from xct2kg.detect.model import render_model
from xct2kg.detect.rings import (MIN_RING_GAIN, RING_SECTORS, ring_field,
                                 subtract_ring_field)


def _balls(rng, shape, n, R):
    return np.c_[rng.uniform(R, shape[0] - R, n), rng.uniform(R, shape[1] - R, n),
                 rng.uniform(R, shape[2] - R, n)]


def _ring_pattern(rng, shape, centre, amp, split_angle):
    """Half-ring pattern: per slice and half, a random radial profile, amplitude ``amp``:
    white on a 0.25 voxel grid, band-passed as the ramp filter of FBP does a detector's
    gain errors (smoothed over 0.7 voxel, less its average over 3 voxels); half 0 on the
    side of the line at ``split_angle`` (from +x) where the angle runs up to pi from it."""
    nz, ny, nx = shape
    yy, xx = np.mgrid[:ny, :nx]
    rho = np.hypot(yy - centre[0], xx - centre[1])
    th = np.mod(np.arctan2(yy - centre[0], xx - centre[1]) - split_angle, 2 * np.pi)
    half = (th >= np.pi).astype(int)
    grid = np.arange(0.0, rho.max() + 2.0, 0.25)
    out = np.empty(shape, np.float32)
    for z in range(nz):
        white = rng.standard_normal((2, grid.size))
        prof = ndimage.gaussian_filter1d(white, 2.8, axis=1) - ndimage.gaussian_filter1d(
            white, 12.0, axis=1)
        prof *= amp / prof.std()
        out[z] = np.where(half == 0, np.interp(rho, grid, prof[0]), np.interp(rho, grid, prof[1]))
    return out


@pytest.mark.parametrize("split_angle", [0.0, math.pi / 4])
def test_ring_field_recovers_half_rings(split_angle):
    rng = np.random.default_rng(3)
    shape, R = (12, 96, 96), 5.0
    cen = _balls(rng, shape, 60, R)
    S = render_model(shape, cen, R, 1.0)
    centre = (47.5, 47.5)
    rings = _ring_pattern(rng, shape, centre, 0.03, split_angle)
    noise = 0.05 * rng.standard_normal(shape).astype(np.float32)
    norm = S + rings + noise
    ring = ring_field(norm, S, (0.0, 1.0), centre_yx=centre)
    # the split is found at the sector boundary on the drawn line
    step = 2 * math.pi / RING_SECTORS
    found = (ring["first_sector"] * step - math.pi) % math.pi
    assert found == pytest.approx(split_angle % math.pi, abs=1e-9)
    est = np.zeros(shape, np.float32)
    subtract_ring_field(est, ring, sign=-1.0)
    yy, xx = np.mgrid[:shape[1], :shape[2]]
    sel = np.broadcast_to((np.hypot(yy - centre[0], xx - centre[1]) > 4)
                          & (np.hypot(yy - centre[0], xx - centre[1]) < 47), shape)
    left = float(np.std((rings - est)[sel]))
    print(f"\nsplit {split_angle:.3f}: ring RMS {rings[sel].std():.4f} -> {left:.4f}, "
          f"shrink {np.round(ring['shrink'][:7], 2)}, gain {ring['gain']:.3f}")
    # most of the pattern is taken: the residual pattern is the estimate's noise (0.05
    # over ~sqrt(pi rho) voxels per half annulus) times the shrinkage
    # (measured 0.0298 -> 0.0097, a third, at both angles; 0.45 leaves room for the seed)
    assert left < 0.45 * float(rings[sel].std())
    # the pattern is 0.03 against noise 0.05: about a quarter of the residual's variance
    # (measured gain 0.2-0.3), far above the applying threshold
    assert ring["gain"] > 20 * MIN_RING_GAIN
    # subtracting and putting back is the identity
    before = norm.copy()
    subtract_ring_field(norm, ring)
    subtract_ring_field(norm, ring, sign=-1.0)
    np.testing.assert_allclose(norm, before, atol=1e-6)


def test_noise_alone_gives_no_ring_field():
    """White noise on a correct model: the shrinkage takes the annulus means to (almost)
    zero, under the gain that applies it."""
    rng = np.random.default_rng(5)
    shape, R = (12, 96, 96), 5.0
    cen = _balls(rng, shape, 60, R)
    S = render_model(shape, cen, R, 1.0)
    norm = S + 0.05 * rng.standard_normal(shape).astype(np.float32)
    ring = ring_field(norm, S, (0.0, 1.0), centre_yx=(47.5, 47.5))
    print(f"\nnoise alone: gain {ring['gain']:.5f}, shrink {np.round(ring['shrink'][:7], 2)}")
    assert ring["gain"] < MIN_RING_GAIN  # measured 0.0029
    # a fifth of the noise of one annulus mean at radius 2 (about 10 voxels a half): a
    # field that takes the noise for rings would be several times this
    assert ring["rms"] < 0.2 * 0.05 / math.sqrt(10)


def test_excluded_voxels_are_not_measured():
    """A masked phase (a wall) with an offset of its own in each slice does not enter the
    field; unmasked, it would."""
    rng = np.random.default_rng(9)
    shape = (16, 64, 64)
    S = np.zeros(shape, np.float32)
    norm = 0.01 * rng.standard_normal(shape).astype(np.float32)
    wall = np.zeros(shape, bool)
    wall[:, :, :8] = True
    norm += np.where(wall, rng.standard_normal(shape[0])[:, None, None], 0.0).astype(np.float32)
    ring = ring_field(norm, S, (0.0, 1.0), centre_yx=(31.5, 31.5), exclude=wall)
    # the noise of an annulus mean is ~0.001 here; a leak of the wall's offsets (RMS 1)
    # into the measured annuli would be 0.1 or more
    assert np.abs(ring["field"]).max() < 0.02
    with_wall = ring_field(norm, S, (0.0, 1.0), centre_yx=(31.5, 31.5))
    assert np.abs(with_wall["field"]).max() > 0.1


def test_a_model_error_constant_along_z_is_not_a_ring():
    """A residual shared by every slice (an axisymmetric model error: layers of beads about
    the axis, a centred wall) is left alone: a detector row's rings are its own."""
    rng = np.random.default_rng(4)
    shape = (24, 64, 64)
    yy, xx = np.mgrid[:64, :64]
    rho = np.hypot(yy - 31.5, xx - 31.5)
    layer = (0.05 * np.cos(2 * np.pi * rho / 3.0)).astype(np.float32)
    S = np.zeros(shape, np.float32)
    norm = layer[None] + 0.01 * rng.standard_normal(shape).astype(np.float32)
    ring = ring_field(norm, S, (0.0, 1.0), centre_yx=(31.5, 31.5))
    print(f"\nz-constant rings of RMS 0.035: field RMS {ring['rms']:.4f}")
    assert ring["rms"] < 0.002  # under 6 % of the pattern (measured 0.0002)


def _ringed_volume(seed=2, amp=0.04):
    """Non-overlapping balls (d = 10 voxels, blur 1) in a reconstruction circle (zeros
    outside), with half rings of RMS ``amp`` of the contrast and white noise of 0.02."""
    rng = np.random.default_rng(seed)
    shape, R, cen = (40, 96, 96), 5.0, []
    while len(cen) < 120:
        p = np.r_[rng.uniform(3, shape[0] - 3), rng.uniform(12, 84, 2)]
        if np.hypot(p[1] - 47.5, p[2] - 47.5) < 38 and all(
                np.linalg.norm(p - q) > 2 * R + 0.5 for q in cen):
            cen.append(p)
    cen = np.array(cen)
    S = render_model(shape, cen, R, math.sqrt(1.0 + 1.0 / 12.0))
    rings = _ring_pattern(rng, shape, (47.5, 47.5), amp, 0.0)
    vol = 0.2 + 0.6 * (S + rings) + 0.02 * rng.standard_normal(shape).astype(np.float32)
    yy, xx = np.mgrid[:96, :96]
    vol[:, np.hypot(yy - 47.5, xx - 47.5) > 46] = 0.0
    return vol.astype(np.float32), cen


def test_detection_takes_the_rings_out_of_a_ct_scan():
    """On a volume whose error is mostly rings, the centres are closer to the truth with
    the rings taken out than without, and ``info["rings"]`` says they were; without
    rings, the same volume comes out (almost) as it was."""
    from scipy.spatial import cKDTree

    from xct2kg.detect import detect

    rms = {}
    for amp in (0.04, 0.0):
        vol, truth = _ringed_volume(amp=amp)
        for mode in ("off", "auto"):
            det = detect(vol, 10.0, rings=mode)
            c = det.centres[det.inside]
            dist, idx = cKDTree(truth).query(c)
            ok = dist < 2.5
            assert ok.sum() >= 100
            rms[amp, mode] = float(np.sqrt(((c[ok] - truth[idx[ok]]) ** 2).sum(1).mean())) / 10
            if mode == "off":
                assert "rings" not in det.info
            elif amp > 0:
                assert det.info["rings"]["applied"], det.info["rings"]
    print("\nringed volume: RMS {:.5f} d without, {:.5f} d with the rings taken out; no rings: "
          "{:.5f} / {:.5f} d".format(rms[0.04, "off"], rms[0.04, "auto"], rms[0.0, "off"],
                                    rms[0.0, "auto"]))
    # measured 0.00311 -> 0.00178 d (0.57x; 0.00115 d without rings); 0.7 leaves room
    assert rms[0.04, "auto"] < 0.7 * rms[0.04, "off"]
    # without rings nothing is subtracted (measured equal to the last digit); 5 % is a
    # tenth of the gain above
    assert rms[0.0, "auto"] < 1.05 * rms[0.0, "off"]
