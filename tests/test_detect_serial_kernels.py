"""Serial numpy stages of the detector moved into numba kernels (issue 15) give what the numpy
code gave: the field of view's face flood fill equals the components of
``scipy.ndimage.label`` that touch a face (random masks near the percolation threshold: many
components, long winding ones; a reconstruction circle), and the level drift's block sums
are those of the float64 slab code, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import label

from xct2kg.detect._kernels import _face_flood
from xct2kg.detect.levels import _block_edges, _level_block_sums, field_of_view, level_field


def _by_label(const):
    lab, n = label(const)
    border = np.zeros(n + 1, bool)
    for f in (lab[0], lab[-1], lab[:, 0], lab[:, -1], lab[:, :, 0], lab[:, :, -1]):
        border[np.unique(f)] = True
    border[0] = False
    return border[lab]


@pytest.mark.parametrize("p", [0.2, 0.3, 0.32, 0.4, 0.7])
@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 1, 5), (17, 23, 29), (40, 41, 9)])
def test_flood_equals_label(p, shape):
    rng = np.random.default_rng(int(p * 100) + sum(shape))
    const = rng.random(shape) < p
    np.testing.assert_array_equal(_face_flood(const), _by_label(const))


def test_field_of_view_circle_with_inner_constant_pocket():
    """Outside a circle the reconstruction is 0; a pocket of 0 inside the volume (not
    connected to a face) is no part of the outside."""
    n = (20, 48, 48)
    z, y, x = np.meshgrid(*[np.arange(m) for m in n], indexing="ij")
    vol = (1000 + (7 * x + 13 * y + 3 * z) % 50).astype(np.uint16)
    r2 = (y - 23.5) ** 2 + (x - 23.5) ** 2
    vol[:, r2[0] > 22.0 ** 2] = 0
    vol[8:11, 20:24, 20:24] = 0  # an inner pocket
    out = field_of_view(vol)
    np.testing.assert_array_equal(out, _by_label(vol == 0))
    assert out.sum() == n[0] * int((r2[0] > 22.0 ** 2).sum())


def _level_sums_numpy(norm, model, exclude, suspect, block):
    """The block sums as level_field computed them before (float64 slabs, numpy)."""
    edges = [_block_edges(n, block) for n in norm.shape]
    iz, iy, ix = (e[:-1] for e in edges)
    sums = np.zeros((6, iz.size, iy.size, ix.size))
    for kz in range(iz.size):
        z0, z1 = edges[0][kz], edges[0][kz + 1]
        img = norm[z0:z1].astype(np.float64)
        S = model[z0:z1].astype(np.float64)
        w = np.ones_like(img) if exclude is None else (~exclude[z0:z1]).astype(np.float64)
        for q, arr in enumerate((w, w * S, w * S * S, w * img, w * img * S)):
            sums[q, kz] = np.add.reduceat(np.add.reduceat(arr.sum(axis=0), iy, 0), ix, 1)
        if suspect is not None:
            sus = suspect[z0:z1].sum(axis=0, dtype=np.float64)
            sums[5, kz] = np.add.reduceat(np.add.reduceat(sus, iy, 0), ix, 1)
    return sums


@pytest.mark.parametrize("masks", ["none", "exclude", "both", "suspect"])
def test_level_field_block_sums_bit_identical(masks):
    rng = np.random.default_rng(11)
    shape = (61, 47, 53)  # 8 z blocks: two kernel calls of 4 (_LEVEL_GROUP)
    norm = rng.normal(0.5, 0.3, shape).astype(np.float32)
    model = rng.random(shape).astype(np.float32)
    ex = rng.random(shape) < 0.2 if masks in ("exclude", "both") else None
    sus = rng.random(shape) < 0.01 if masks in ("both", "suspect") else None
    edges = [_block_edges(n, 8.0) for n in shape]
    np.testing.assert_array_equal(_level_block_sums(norm, model, ex, sus, edges),
                                  _level_sums_numpy(norm, model, ex, sus, 8.0))
    assert level_field(norm, model, ex, suspect=sus, block=8.0) is not None


@pytest.mark.parametrize("p", [0.0005, 0.02, 0.3])
@pytest.mark.parametrize("it", [1, 2, 3])
def test_dilate_cross_equals_scipy(p, it):
    from scipy.ndimage import binary_dilation

    from xct2kg.detect._kernels import _dilate_cross

    rng = np.random.default_rng(int(1e4 * p) + it)
    mask = rng.random((23, 31, 19)) < p
    mask[0, 0, 0] = mask[-1, 5, -1] = True  # corners and faces: the border is 0
    np.testing.assert_array_equal(_dilate_cross(mask, it), binary_dilation(mask, iterations=it))


@pytest.mark.parametrize("sigma", [0.6, 1.5, 2.3])
@pytest.mark.parametrize("shape", [(1, 4, 3), (7, 5, 30), (33, 29, 31)])
def test_gaussian_nearest_bit_identical_to_scipy(sigma, shape):
    from scipy.ndimage import gaussian_filter

    from xct2kg.detect.levels import _gaussian_nearest

    rng = np.random.default_rng(int(10 * sigma) + shape[0])
    a = (rng.normal(size=shape) * 3.0 + 1.0).astype(np.float32)
    ref = gaussian_filter(a.copy(), sigma, output=None, mode="nearest")
    got = a.copy()
    _gaussian_nearest(got, sigma)
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("masked", [False, True])
def test_residual_autocorrelation_direct_and_in_place(masked):
    """rho from the FFTs equals the direct mean of lagged products over the pairs of used
    voxels (TOL 1e-5: float32 transforms), and overwriting the residual gives the same
    bits as copying it."""
    from xct2kg.detect.noise import residual_autocorrelation

    rng = np.random.default_rng(8)
    shape, L = (12, 13, 14), 2
    r = rng.normal(size=shape).astype(np.float32)
    r = (r + np.roll(r, 1, axis=2)).astype(np.float32)  # some correlation along x
    use = rng.random(shape) > 0.3 if masked else None
    rho = residual_autocorrelation(r, use, L)
    rho2 = residual_autocorrelation(r.copy(), use, L, overwrite=True)
    np.testing.assert_array_equal(rho, rho2)
    u = np.ones(shape, bool) if use is None else use
    e = np.where(u, r.astype(np.float64) - r[u].astype(np.float64).mean(), 0.0)
    cov = np.empty((2 * L + 1,) * 3)
    for dz in range(-L, L + 1):
        for dy in range(-L, L + 1):
            for dx in range(-L, L + 1):
                sl0 = tuple(slice(max(0, -d), n - max(0, d)) for d, n in zip((dz, dy, dx), shape))
                sl1 = tuple(slice(max(0, d), n - max(0, -d)) for d, n in zip((dz, dy, dx), shape))
                pair = u[sl0] & u[sl1]
                cov[dz + L, dy + L, dx + L] = (e[sl0] * e[sl1])[pair].mean()
    np.testing.assert_allclose(rho, cov / cov[L, L, L], atol=1e-5)


def test_apply_level_field_bit_identical():
    """The numba flattening equals the numpy loop (taken for non-contiguous input)."""
    from xct2kg.detect.levels import apply_level_field

    rng = np.random.default_rng(9)
    shape = (50, 37, 41)
    norm = rng.normal(0.5, 0.3, shape).astype(np.float32)
    model = (rng.random(shape) > 0.5).astype(np.float32)
    field = level_field(norm, model, block=8.0)
    field["grain"] = field["grain"] + 0.1 * rng.random(field["grain"].shape)
    field["grain"].flat[0] = field["void"].flat[0]  # a contrast below 1e-3: the floor
    a = apply_level_field(norm.copy(), field)
    big = np.zeros(shape + (2,), np.float32)
    big[..., 0] = norm
    b = apply_level_field(big[..., 0], field)  # strided: the numpy loop
    np.testing.assert_array_equal(a, b)


def test_apply_level_field_without_shift_is_the_scale():
    """``shift=False`` brings a difference image to the flattened units: flattening ``x +
    c`` equals flattening ``x`` plus ``c`` flattened without the shift (float32 rounding),
    in both the numba kernel and the numpy loop; outside voxels are left alone."""
    from xct2kg.detect.levels import apply_level_field

    rng = np.random.default_rng(11)
    shape = (40, 33, 29)
    x = rng.normal(0.5, 0.3, shape).astype(np.float32)
    c = rng.normal(0.0, 0.2, shape).astype(np.float32)
    model = (rng.random(shape) > 0.5).astype(np.float32)
    field = level_field(x, model, block=8.0)
    field["grain"] = field["grain"] + 0.5 + 0.3 * rng.random(field["grain"].shape)
    outside = np.zeros(shape, bool)
    outside[:, :3] = True
    c[outside] = 0.0
    whole = apply_level_field(x + c, field, outside)
    part = apply_level_field(x.copy(), field, outside)
    cc = apply_level_field(c.copy(), field, outside, shift=False)
    np.testing.assert_allclose(part[~outside] + cc[~outside], whole[~outside], atol=2e-6)
    assert not cc[outside].any()
    big = np.zeros(shape + (2,), np.float32)
    big[..., 0] = c
    np.testing.assert_array_equal(apply_level_field(big[..., 0], field, shift=False),
                                  apply_level_field(c.copy(), field, shift=False))


@pytest.mark.parametrize("frac", [0.0, 0.01, 0.2, 0.7])
@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 5, 7), (20, 31, 17)])
def test_globals_region_equals_scipy_edt(frac, shape):
    """fit.globals_region (a bounded separable numba transform) keeps exactly the voxels that
    scipy's exact Euclidean distance transform puts at >= margin from the excluded voxels and
    the faces, for random exclusions, margins below, at and above the box and a cylinder."""
    from scipy.ndimage import distance_transform_edt

    from xct2kg.detect.fit import globals_region

    rng = np.random.default_rng(len(shape) + int(frac * 100) + shape[0])
    exclude = rng.random(shape) < frac
    z, y, x = np.mgrid[:shape[0], :shape[1], :shape[2]]
    tube = (y - shape[1] / 2) ** 2 + (x - shape[2] / 2) ** 2 > (0.45 * shape[1]) ** 2
    for ex in (exclude, exclude | tube, None):
        inside = np.ones(shape, bool) if ex is None else ~ex
        dist = distance_transform_edt(np.pad(inside, 1))[1:-1, 1:-1, 1:-1]
        for m in (0.5, 1.0, 2.0, 3.7, 8.0, 100.0):
            assert np.array_equal(globals_region(shape, ex, m), dist >= m), m


def _residual_over_noise_one_thread(norm, fit, exclude, max_slices=24):
    """The quality ratio as it was computed before its slices went on threads (a slice
    rendered by ``render_model`` at a time)."""
    import math

    from xct2kg.detect.model import render_model

    nz = norm.shape[0]
    zs = np.unique(np.linspace(0, nz - 1, min(nz, max_slices)).round().astype(int))
    num = den = 0.0
    nn = nd = 0
    for z in zs:
        sel = fit.alive & (np.abs(fit.centres[:, 0] - z) < fit.radii + 6 * fit.s)
        if not sel.any():
            continue
        cen = fit.centres[sel] - np.array([z, 0.0, 0.0])
        S = render_model((1,) + norm.shape[1:], cen, fit.radii[sel], fit.s)[0]
        e = norm[z] - (fit.void + (fit.grain - fit.void) * S)
        use = np.ones(e.shape, bool) if exclude is None else ~exclude[z]
        core = use & (S > 0.999)
        num += float((e[use] ** 2).sum())
        nn += int(use.sum())
        den += float((e[core] ** 2).sum())
        nd += int(core.sum())
    return math.sqrt((num / nn) / (den / nd))


@pytest.mark.parametrize("masked", [False, True])
def test_residual_over_noise_threads_same_bits(masked):
    """The quality ratio's slices on threads (issue 15): the same bits as one slice at a
    time through ``render_model``; and the serial model kernel it uses = the parallel one."""
    from xct2kg.detect import _kernels as K
    from xct2kg.detect.fit import refine
    from xct2kg.detect.pipeline import _residual_over_noise

    from ._common import make_case

    vol, truth = make_case(48, 12.0, 1.0, 10.0)
    fit = refine(vol, truth, 6.0, tol=0.05, max_iter=4, final=False)
    ex = None
    if masked:
        ex = np.zeros(vol.shape, bool)
        ex[:, :6] = True
    got = _residual_over_noise(vol, fit, ex)
    assert np.isfinite(got) and 0.9 < got < 2.0
    assert got == _residual_over_noise_one_thread(vol, fit, ex)
    tab = K._table_for(fit.radii, fit.s)
    a = K._model_serial(*vol.shape, fit.centres, fit.radii.copy(), fit.s, fit.alive, tab,
                        1.0 / K._TAB_STEP)
    b = K._model_kernel(*vol.shape, fit.centres, fit.radii.copy(), fit.s, fit.alive, 1, tab,
                        1.0 / K._TAB_STEP)
    assert np.array_equal(a, b)


def test_residual_over_noise_uses_the_fits_point_spread():
    """The quality ratio is that of the model the fit used (issue 12): on a volume made by
    the anisotropic model itself plus white noise, the ratio with the fit's point spread is
    1 (the residual is the noise everywhere; measured 1.01), with the Gaussian in its place
    it reads the model difference as residual (measured 2.77 here, 2.24 against 1.13 on a
    flux-1e4 rescan of small_d12); an isotropic point spread gives the Gaussian's bits."""
    from types import SimpleNamespace

    from xct2kg.detect.model import render_model
    from xct2kg.detect.pipeline import _residual_over_noise
    from xct2kg.detect.psf import PointSpread

    rng = np.random.default_rng(4)
    cen = np.array([[10.0 + 12 * i + rng.uniform(-1, 1), 16.0 + 12 * j, 16.0 + 12 * k]
                    for i in range(3) for j in range(3) for k in range(3)])
    psf = PointSpread.anisotropic(0.52)
    s, R = 1.06, 5.0
    vol = render_model((48, 48, 48), cen, R, s, psf=psf)
    vol += rng.normal(0, 0.01, vol.shape).astype(np.float32)
    fit = SimpleNamespace(centres=cen, radii=np.full(len(cen), R), s=s, void=0.0, grain=1.0,
                          alive=np.ones(len(cen), bool))
    right = _residual_over_noise(vol, fit, None, psf=psf)
    wrong = _residual_over_noise(vol, fit, None)
    assert right == pytest.approx(1.0, abs=0.05)  # 0.05: ~5 standard errors of the ratio
    assert wrong > 1.5
    assert _residual_over_noise(vol, fit, None, psf=PointSpread()) == wrong
