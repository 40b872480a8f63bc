"""The detector's fast paths (issue 15 item 2) against the general code they replace.

Each fast path is checked against an independent computation of the same quantity: the
local-maximum kernel against ``scipy.ndimage.maximum_filter``, the isotropic branch-free
(SIMD) kernels that read the radial table against the general path that evaluates the
exact profile (no table), the bounded field-of-view distance against the unbounded one,
and a fit without its quality pass against the one with it. Small inputs (seconds).
"""

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, maximum_filter

from xct2kg import detect as D
from xct2kg.detect import _kernels as K

#: table (1/128-voxel linear interpolation) vs exact profile: the profile agrees to < 1e-6
#: per sphere and its radial derivative to ~1e-5 of its peak; sums over a shell to 1e-4 of
#: their largest entry (a wrong column, sign or mask in a fast path is an O(1) error)
TOL_TABLE_P = 1e-5
TOL_TABLE_SUMS = 1e-4


@pytest.mark.parametrize("shape,size,smooth", [((30, 41, 37), 9, 0.0), ((30, 41, 37), 9, 1.5),
                                               ((12, 20, 9), 5, 1.0), ((6, 6, 6), 3, 0.0)])
def test_local_maxima_equal_maximum_filter(shape, size, smooth):
    rng = np.random.default_rng(7)
    a = rng.normal(size=shape)
    if smooth:
        a = gaussian_filter(a, smooth) * 4
    a = np.round(a, 1).astype(np.float32)  # many ties, as flat score plateaus have
    ref = (a == maximum_filter(a, size=size, mode="constant", cval=-np.inf)) & (a > 0.15)
    got = K._local_max_mask(a, size // 2, np.float32(0.15))
    assert ref.any()
    assert np.array_equal(got, ref)


EXACT = np.empty((1, 0, 5))  # an empty table: the kernels' exact isotropic profile


@pytest.fixture(scope="module")
def spheres():
    rng = np.random.default_rng(3)
    shape = (40, 44, 38)
    cen = rng.uniform(4, 34, size=(12, 3))
    rad = np.full(12, 5.3)
    s = D.model_width(1.0)
    img = D.render_model(shape, cen, rad, s) + rng.normal(0, 0.05, shape).astype(np.float32)
    mask = np.ones(shape, bool)
    mask[:, :5] = False  # a masked slab, as the field of view or a wall gives
    return img.astype(np.float32), cen + 0.2, rad, s, np.ascontiguousarray(mask).view(np.uint8)


def test_fast_model_and_sums_equal_the_general_path(spheres):
    img, cen, rad, s, wmask = spheres
    tab = K._table_for(rad, s)
    inv = 1.0 / K._TAB_STEP
    alive = np.ones(len(cen), bool)
    n = K._nslab(img.shape[0])
    S_fast, g_fast = K._model_sums_kernel(img, cen, rad, s, alive, n, 0.9, 0.05, tab, inv,
                                          wmask, alive)
    S_gen, g_gen = K._model_sums_kernel(img, cen, rad, s, alive, n, 0.9, 0.05, EXACT, inv,
                                        wmask, alive)
    assert np.abs(S_fast - S_gen).max() <= TOL_TABLE_P
    for u in range(16):  # each sum against its own scale
        assert abs(g_fast[u] - g_gen[u]) <= TOL_TABLE_SUMS * max(abs(g_gen[u]), 1.0), u
    M = K._model_kernel(*img.shape, cen, rad, s, alive, n, tab, inv)
    assert np.array_equal(M, S_fast)


@pytest.mark.parametrize("final", [False, True])
@pytest.mark.parametrize("masked", [False, True])
def test_fast_grain_normal_equations_equal_the_general_path(spheres, masked, final):
    # final: the quality pass's fast path (radius column and residual sums too)
    img, cen, rad, s, wmask = spheres
    wm = wmask if masked else np.zeros((0, 0, 0), np.uint8)
    tab = K._table_for(rad, s)
    inv = 1.0 / K._TAB_STEP
    alive = np.ones(len(cen), bool)
    S = K._model_kernel(*img.shape, cen, rad, s, alive, K._nslab(img.shape[0]), tab, inv)
    H1, g1, Q1 = K._gn_kernel(img, S, cen, rad, s, 0.9, 0.05, alive, 2.0, tab, inv, final,
                              final, wm)
    H2, g2, Q2 = K._gn_kernel(img, S, cen, rad, s, 0.9, 0.05, alive, 2.0, EXACT, inv, final,
                              final, wm)
    scale_h, scale_g = np.abs(H2).max(), np.abs(g2).max()
    assert scale_h > 0 and scale_g > 0
    assert np.abs(H1 - H2).max() <= TOL_TABLE_SUMS * scale_h
    assert np.abs(g1 - g2).max() <= TOL_TABLE_SUMS * scale_g
    if final:  # the radius column is there, and the residual sums agree
        assert np.abs(H2[:, 3, 3]).min() > 0
        assert np.array_equal(Q1[:, 1:], Q2[:, 1:])  # voxel counts: exact
        assert np.abs(Q1[:, 0] - Q2[:, 0]).max() <= TOL_TABLE_SUMS * np.abs(Q2[:, 0]).max()
        if masked:
            assert Q2[:, 2].max() > 0
    if masked:  # the mask matters here (else the check could not fail on it)
        H0, _, _ = K._gn_kernel(img, S, cen, rad, s, 0.9, 0.05, alive, 2.0, tab, inv, final,
                                final, np.zeros((0, 0, 0), np.uint8))
        assert np.abs(H0 - H1).max() > 100 * TOL_TABLE_SUMS * scale_h


def test_bounded_fov_distance_keeps_every_decision():
    from xct2kg.detect.pipeline import _fov_distance

    n = 48
    yy, xx = np.mgrid[:n, :n] - (n - 1) / 2
    outside = np.broadcast_to(np.hypot(yy, xx) > 20, (30, n, n)).copy()
    c = np.random.default_rng(5).uniform(-2, n + 1, size=(400, 3))
    c[:, 0] = np.random.default_rng(6).uniform(0, 29, 400)
    full = _fov_distance(outside, c)
    for bound in (1.5, 4.0, 7.0):
        got = _fov_distance(outside, c, bound)
        near = np.abs(full) < bound
        assert np.array_equal(got[near], full[near])
        assert np.array_equal(np.sign(got), np.sign(full))
        for thr in (-bound + 1e-9, 0.0, bound - 1e-9):
            assert np.array_equal(got < thr, full < thr)


def test_fit_without_quality_pass_has_the_same_parameters(spheres):
    img, cen, rad, s, _ = spheres
    a = D.refine(img, cen, 5.0, blur=1.0, tol=1e-3)
    b = D.refine(img, cen, 5.0, blur=1.0, tol=1e-3, quality=False)
    assert np.array_equal(a.centres, b.centres) and a.s == b.s and a.n_iter == b.n_iter
    assert np.isfinite(a.noise) and np.isnan(b.noise) and np.isnan(b.centre_std).all()


@pytest.mark.parametrize("seed", [0, 1])
def test_edge_distance_equals_erosion_and_kdtree(seed):
    """The bounded distance to an excluded set's edge (a parallel scan of each ball: the
    fit's grains clear of the mask, the field-of-view distances) against the construction
    it replaced: the set's edge by erosion and a k-d tree of the edge voxels (centres
    inside, outside and beyond the volume)."""
    from scipy.ndimage import binary_dilation, binary_erosion
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    shape = (40, 46, 52)
    ex = binary_dilation(rng.random(shape) < 2e-4, iterations=3)  # blobs
    ex[:, :, :4] = True  # and a wall at a face
    cen = rng.uniform(-6.0, np.array(shape) + 6.0, size=(600, 3))
    r0 = 7.3
    edge = np.argwhere(ex & ~binary_erosion(ex, border_value=1))
    d, _ = cKDTree(edge).query(cen, distance_upper_bound=r0)
    idx = np.clip(np.rint(cen).astype(np.int64), 0, np.array(shape) - 1)
    ref = ~np.isfinite(d) & ~ex[tuple(idx.T)]
    assert 50 < ref.sum() < 550  # both outcomes are well represented
    got = K._edge_distance(ex, cen, r0)
    assert np.array_equal(np.isfinite(got), np.isfinite(d))
    # the same nearest edge voxel: distances to rounding
    assert np.allclose(got[np.isfinite(d)], d[np.isfinite(d)], rtol=1e-14, atol=0)
    clear = ~np.isfinite(got) & ~ex[tuple(idx.T)]
    assert np.array_equal(clear, ref)
