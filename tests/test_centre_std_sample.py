"""The centre-error statistics estimated on z slabs (issue 15): the slabs, the pooled edge
profile and the factors against the whole-volume estimate."""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from xct2kg.detect import refine
from xct2kg.detect.noise import (SAMPLE_VOXELS, centre_std_inflation, pooled_edge_profile,
                                 sample_slabs)
from xct2kg.detect.psf import learn_profile

from ._common import make_case

D = 10.0
#: a partition of the volume into slabs pools to the whole volume's sums: equal to float
#: rounding (the sums are float64 over ~1e5 samples)
TOL_POOL = 1e-9
#: two disjoint half-volume samples of a 64^3 volume (~100 grains) agree with the whole
#: volume's factors to a few per cent (the statistical error of ~2e5 residual voxels); the
#: production sample (4 M voxels) was measured within 1 % on the CT scans
TOL_HALF = 0.05


@pytest.fixture(scope="module")
def fitted():
    vol, truth = make_case(64, D, 1.0, 1000.0)
    # correlated noise (a Gaussian-smoothed white field, sigma 1.2 voxels): factors ~2
    rng = np.random.default_rng(3)
    vol = vol + np.float32(0.08) * gaussian_filter(rng.normal(size=vol.shape), 1.2) \
        .astype(np.float32) / np.float32(0.12)
    vol = vol.astype(np.float32)
    fit = refine(vol, truth, 0.5 * D, blur=1.0, tol=1e-3)
    return vol, fit


def test_sample_slabs_spread_and_sized():
    assert sample_slabs((150, 124, 124)) is None           # small: the whole volume
    assert sample_slabs((304, 228, 228), sample_voxels=None) is None
    sl = sample_slabs((304, 228, 228))
    assert len(sl) == 4
    th = {z1 - z0 for z0, z1 in sl}
    assert len(th) == 1
    n = sum(z1 - z0 for z0, z1 in sl) * 228 * 228
    assert SAMPLE_VOXELS <= n < SAMPLE_VOXELS + 4 * 228 * 228   # one slice per slab over
    assert all(0 <= z0 < z1 <= 304 for z0, z1 in sl)
    assert all(a[1] <= b[0] for a, b in zip(sl, sl[1:]))      # ordered, disjoint
    mids = np.array([0.5 * (z0 + z1) for z0, z1 in sl])
    assert mids == pytest.approx(304 * (np.arange(4) + 0.5) / 4, abs=1.0)
    assert sample_slabs((304, 228, 228), min_thickness=40)[0][1] - \
        sample_slabs((304, 228, 228), min_thickness=40)[0][0] == 40


def test_pooled_profile_of_a_partition_is_the_whole_volumes(fitted):
    vol, fit = fitted
    whole = learn_profile(vol, fit)
    part = pooled_edge_profile(vol, fit, [(0, 20), (20, 41), (41, 64)])
    assert part["count"] == pytest.approx(whole["count"], rel=TOL_POOL, abs=1e-9)
    ok = whole["count"] > 0
    assert part["profile"][ok] == pytest.approx(whole["profile"][ok], rel=1e-7, abs=1e-9)


def test_one_whole_slab_is_the_whole_volume_estimate(fitted):
    vol, fit = fitted
    full = centre_std_inflation(vol, fit)
    assert full["slabs"] is None                           # 64^3: whole-volume estimate
    one = centre_std_inflation(vol, fit, slabs=[(0, vol.shape[0])])
    assert one["factor"] == pytest.approx(full["factor"], rel=1e-9)
    assert one["n_voxels"] == full["n_voxels"]


def test_disjoint_half_samples_agree_with_the_whole(fitted):
    vol, fit = fitted
    full = centre_std_inflation(vol, fit)
    f = np.asarray(full["factor"])
    assert f.min() > 1.3                                   # the noise is correlated
    halves = [centre_std_inflation(vol, fit, slabs=[(0, 16), (32, 48)]),
              centre_std_inflation(vol, fit, slabs=[(16, 32), (48, 64)])]
    for h in halves:
        print(f"\nfactors whole {f}, sample {h['factor']}")
        assert np.asarray(h["factor"]) == pytest.approx(f, rel=TOL_HALF)
    # forced by the budget: the same machinery as on a large scan
    auto = centre_std_inflation(vol, fit, sample_voxels=vol.size // 4, n_slabs=2)
    assert auto["slabs"] is not None and len(auto["slabs"]) == 2
    assert np.asarray(auto["factor"]) == pytest.approx(f, rel=TOL_HALF)
