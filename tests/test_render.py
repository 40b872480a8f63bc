"""Tests of the synthetic tomogram renderer (issue 5): exact partial volume, geometry,
imaging model, chunking, files and the command line.

Tolerances are named where they are asserted. All lengths are voxels unless stated.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from scipy import integrate

from synthetic import render as R
from synthetic._render_kernels import ball_corner_volume, disc_pixel_area
from xct2kg.cli import main
from xct2kg.errors import InputError
from xct2kg.packing import Box, Cylinder, Packing, PeriodicBox, read_packing, read_xyzd
from xct2kg.stack import read_stack, truth_path

from ._common import REFERENCE_XYZD

SPHERE_VOLUME_RTOL = 1e-4      # issue 5: summed partial volume vs 4/3 pi r^3, r >= 3
PHI_TOL = 1e-3                 # issue 5: image volume fraction vs packing phi
NOISE_RTOL = 0.02              # issue 5: measured noise std / SNR vs request
BLUR_TOTAL_RTOL = 1e-6         # issue 5: blur leaves the total grey value unchanged


# --------------------------------------------------------------------------- references

def _quadrant_area(x, y, rho):
    """Area of the disc of radius rho (centre 0) in [0, x] x [0, y] (x, y >= 0), exact."""
    if rho <= 0:
        return 0.0
    if x * x + y * y <= rho * rho:
        return x * y
    xb = min(x, rho)
    xa = min(math.sqrt(rho * rho - y * y), xb) if y < rho else 0.0
    h = lambda t: 0.5 * (t * math.sqrt(max(rho * rho - t * t, 0.0))  # noqa: E731
                         + rho * rho * math.asin(min(t / rho, 1.0)))
    return y * xa + h(xb) - h(xa)


def _corner_volume_quad(x, y, z):
    """Unit-ball volume in [0,x]x[0,y]x[0,z] by adaptive quadrature of the exact slice area,
    split at the breakpoints and with z = zmax sin(t) on each piece (removes the sqrt kinks)."""
    pts = sorted({0.0, z, *[p for p in (math.sqrt(max(0.0, 1 - x * x - y * y)),
                                        math.sqrt(1 - x * x), math.sqrt(1 - y * y)) if 0 < p < z]})
    total = 0.0
    for a, b in zip(pts[:-1], pts[1:]):
        m, h = 0.5 * (a + b), 0.5 * (b - a)
        f = lambda t: _quadrant_area(x, y, math.sqrt(max(1 - (m + h * math.sin(t)) ** 2, 0.0))) \
            * h * math.cos(t)  # noqa: E731
        total += integrate.quad(f, -math.pi / 2, math.pi / 2, epsabs=1e-15, epsrel=1e-13,
                                limit=200)[0]
    return total


@numba.njit(cache=True)
def _supersample(shape, c, r, n, chord):
    """Midpoint supersampling, n^3 points per voxel (chord=False), or n^2 sub-columns per
    voxel with the exact z chord (chord=True: a finer reference at the same cost)."""
    out = np.zeros(shape)
    for k in range(shape[0]):
        for j in range(shape[1]):
            for i in range(shape[2]):
                acc = 0.0
                for b in range(n):
                    y = j - 0.5 + (b + 0.5) / n - c[1]
                    for a in range(n):
                        x = i - 0.5 + (a + 0.5) / n - c[2]
                        rr = r * r - x * x - y * y
                        if rr <= 0:
                            continue
                        if chord:
                            h = math.sqrt(rr)
                            lo = max(k - 0.5 - c[0], -h)
                            hi = min(k + 0.5 - c[0], h)
                            if hi > lo:
                                acc += hi - lo
                        else:
                            for e in range(n):
                                zz = k - 0.5 + (e + 0.5) / n - c[0]
                                if zz * zz < rr:
                                    acc += 1.0 / n
                out[k, j, i] = acc / (n * n)
    return out


def _one_sphere(c, r, shape):
    return R.sphere_field(np.array([c]), np.array([r]), shape, dtype=np.float64)


# --------------------------------------------------------------------------- exactness

def test_corner_volume_matches_quadrature():
    rng = np.random.default_rng(5)
    pts = list(rng.uniform(0, 1, (40, 3))) + [(0.99, 0.1, 0.1), (0.6, 0.8, 0.2), (1, 1, 1),
                                              (0.3, 0.95, 0.31), (0.7, 0.7, 0.05)]
    err = max(abs(ball_corner_volume(*p) - _corner_volume_quad(*p)) for p in pts)
    assert err < 1e-12
    # odd in each argument, saturates beyond the radius, whole octant = pi / 6
    assert ball_corner_volume(-0.3, 0.4, 0.5) == pytest.approx(-ball_corner_volume(0.3, 0.4, 0.5))
    assert ball_corner_volume(5.0, -7.0, 2.0) == pytest.approx(-math.pi / 6, abs=1e-15)


@pytest.mark.parametrize("r, c", [
    (3.0, (7.0, 7.0, 7.0)),        # centred on a voxel centre
    (3.0, (7.5, 7.5, 7.5)),        # centred on a voxel corner
    (3.37, (7.21, 6.93, 7.48)),
    (5.2, (8.1, 8.3, 7.9)),
    (1.3, (7.6, 7.05, 7.33)),
])
def test_partial_volume_per_voxel(r, c):
    c = np.array(c)
    shape = (16, 16, 16)
    f = _one_sphere(c, r, shape)
    ref32 = _supersample(shape, c, r, 32, False)
    fine = _supersample(shape, c, r, 128, True)
    # The 32^3 midpoint reference is itself off by up to ~2e-3 in voxels the surface crosses
    # nearly parallel to a sub-sample plane (it converges to our value as h^2: 64^3 -> 4e-4,
    # 128^3 -> 9e-5). Against 32^3 we can only assert that bound; against the finer
    # (128^2 columns with exact chords) reference the kernel is within 1e-4 per voxel.
    assert np.abs(f - ref32).max() <= 2.5e-3
    assert np.abs(f - ref32).mean() <= 1e-4
    assert np.abs(f - fine).max() <= 1e-4
    assert np.abs(f - fine).max() < np.abs(ref32 - fine).max()
    assert f.min() >= 0 and f.max() <= 1


def test_tabulated_kernel_equals_direct_corner_sums():
    """The per-bead tables reproduce the direct 8-corner sums of the closed form."""
    rng = np.random.default_rng(8)
    for r in (2.2, 6.7):
        c = 9.0 + rng.uniform(-0.5, 0.5, 3)
        f = _one_sphere(c, r, (19, 19, 19))
        idx = np.argwhere((f > 0) & (f < 1))
        for k in idx[rng.choice(len(idx), min(150, len(idx)), replace=False)]:
            lo = (k - 0.5 - c) / r
            hi = (k + 0.5 - c) / r
            v = sum((-1) ** (3 - sum(m)) * ball_corner_volume(*np.where(np.array(m), hi, lo))
                    for m in np.ndindex(2, 2, 2))
            assert f[tuple(k)] == pytest.approx(v * r**3, abs=1e-12)


@pytest.mark.parametrize("r", [3.0, 3.5, 4.7, 10.0, 17.3])
def test_sphere_volume(r):
    rng = np.random.default_rng(int(r * 10))
    n = int(2 * r + 6)
    centres = [(n / 2, n / 2, n / 2), (n / 2 + 0.5,) * 3, tuple(n / 2 + rng.uniform(-1, 1, 3))]
    for c in centres:
        f = _one_sphere(c, r, (n, n, n))
        assert abs(f.sum() / (4 / 3 * math.pi * r**3) - 1) <= SPHERE_VOLUME_RTOL
        # voxels well inside are exactly 1, well outside exactly 0
        k = np.indices(f.shape).reshape(3, -1).T
        d = np.linalg.norm(k - np.asarray(c), axis=1).reshape(f.shape)
        assert np.all(f[d < r - 0.9] == 1.0) and np.all(f[d > r + 0.9] == 0.0)


def test_sub_block_equals_whole_and_axes():
    c = np.array([[7.7, 5.2, 10.3], [3.1, 12.4, 4.9]])  # (z, y, x)
    r = np.array([3.4, 2.6])
    whole = R.sphere_field(c, r, (14, 17, 19))
    blk = R.sphere_field(c, r, (5, 6, 7), offset=(4, 3, 8))
    assert np.array_equal(blk, whole[4:9, 3:9, 8:15])
    # the centroid of an isolated sphere's field is its (z, y, x) centre
    one = R.sphere_field(c[:1], r[:1], (16, 12, 20), dtype=np.float64)
    idx = np.indices(one.shape)
    cen = [(one * idx[a]).sum() / one.sum() for a in range(3)]
    np.testing.assert_allclose(cen, c[0], atol=5e-3)  # voxel-centre centroid bias ~2e-3


def test_overlap_union_is_clipped():
    c = np.array([[8.0, 8.0, 8.0], [8.0, 8.0, 10.0]])
    f = R.sphere_field(c, [4.0, 4.0], (17, 17, 21), dtype=np.float64)
    assert f.max() == 1.0
    single = R.sphere_field(c[:1], [4.0], (17, 17, 21), dtype=np.float64).sum()
    assert single < f.sum() < 2 * single


def test_disc_pixel_area_exact():
    a = disc_pixel_area(40, 40, 0, 0, 19.3, 20.1, 12.7)
    assert a.sum() == pytest.approx(math.pi * 12.7**2, rel=1e-12)


# --------------------------------------------------------------------------- packings

@pytest.fixture(scope="module")
def reference():
    return read_xyzd(REFERENCE_XYZD)


def test_periodic_phi(reference):
    p = reference
    plan = R.plan_render(p, 8)
    assert plan.shape[0] == plan.shape[1] == plan.shape[2]
    # snapped so the box is covered exactly
    assert plan.shape[2] * plan.voxel_size == pytest.approx(p.domain.lengths[0], rel=1e-12)
    vol = R.render(plan, clean=True)
    phi = (4 / 3 * np.pi * p.radii**3).sum() / p.domain.volume
    assert abs(vol.mean(dtype=np.float64) - phi) <= PHI_TOL
    assert abs(vol.mean(dtype=np.float64) - phi) <= 1e-6  # what we actually get
    # periodic images: beads crossing the faces are drawn, so faces are not empty
    assert vol[0].mean() > 0.4 and vol[:, :, -1].mean() > 0.4
    # without images the cut beads are missing
    cut = R.render(R.plan_render(p, 8, periodic_images=False), clean=True)
    assert cut.mean() < phi - 0.01


def test_crop_phi(reference):
    p = reference
    lo, hi = (2.0, 3.0, 4.0), (9.5, 11.0, 8.7)
    plan = R.plan_render(p, 8, crop=(lo, hi))
    vol = R.render(plan, clean=True)
    # exact volume of all (wrapped + imaged) spheres inside the crop region, by the
    # 8-corner sums of the corner-volume function over the region box
    L = np.asarray(p.domain.lengths)
    lo_r = np.asarray(plan.origin_xyz) - 0.5 * plan.voxel_size
    hi_r = lo_r + np.asarray(plan.shape[::-1]) * plan.voxel_size
    total = 0.0
    w = np.mod(p.positions, L)
    for shift in np.ndindex(3, 3, 3):
        c = w + (np.array(shift) - 1) * L
        r = p.radii
        for a in range(p.n):
            u0 = (lo_r - c[a]) / r[a]
            u1 = (hi_r - c[a]) / r[a]
            if np.any(u1 <= -1) or np.any(u0 >= 1):
                continue
            s = 0.0
            for corner in np.ndindex(2, 2, 2):
                u = np.where(np.array(corner) == 1, u1, u0)
                s += (-1) ** (3 - sum(corner)) * ball_corner_volume(*u)
            total += s * r[a] ** 3
    phi = total / np.prod(hi_r - lo_r)
    assert abs(vol.mean(dtype=np.float64) - phi) <= PHI_TOL


def test_cylinder_container_and_truth(tmp_path):
    rng = np.random.default_rng(3)
    # a few beads on a lattice in a tube of inner radius 3 d (centres within 2.5 d), floor
    # top at z = 0, mm units, d = 1 mm
    xs = [(x, y, z) for x in (-1.5, 0, 1.5) for y in (-1.5, 0, 1.5) for z in (0.6, 1.9)]
    pos = np.array(xs) + rng.uniform(-0.05, 0.05, (len(xs), 3))
    wall = np.zeros(len(xs), bool)
    wall[0] = True
    p = Packing(pos, 0.5, Cylinder((0.0, 0.0), 2.5, 0.5, 2.5), units="mm", diameter=1.0,
                wall=wall, extras={"id": np.arange(len(xs)) + 100})
    plan = R.plan_render(p, 10, wall_thickness=0.3)
    vol = R.render(plan, clean=True)           # void 0, grain 1, wall 0.5
    f, w = R._occupancy(plan, 0, plan.shape[0])
    s = plan.voxel_size
    beads = len(xs) * 4 / 3 * np.pi * 0.5**3
    shell = np.pi * (3.3**2 - 3.0**2) * 2.5 + np.pi * 3.3**2 * 0.3
    assert f.sum(dtype=np.float64) * s**3 == pytest.approx(beads, rel=1e-5)
    assert w.sum(dtype=np.float64) * s**3 == pytest.approx(shell, rel=1e-5)
    assert vol.sum(dtype=np.float64) == pytest.approx(f.sum(dtype=np.float64)
                                                      + 0.5 * w.sum(dtype=np.float64), rel=1e-6)
    # files and truth round trip
    out = tmp_path / "S.tif"
    meta = R.write_stack(plan, out, imaging=R.Imaging(dtype="uint16"), seed=4, progress=False)
    truth = read_packing(truth_path(out))
    assert truth.units == "voxel" and truth.n == p.n
    np.testing.assert_array_equal(truth.wall, wall)
    np.testing.assert_array_equal(truth.extras["id"], p.extras["id"])
    np.testing.assert_allclose(truth.positions, (p.positions - plan.origin_xyz) / s, atol=1e-12)
    np.testing.assert_allclose(truth.radii, 0.5 / s)
    # the domain bounds the centres; the tube's inner surface is a bead radius beyond it
    assert isinstance(truth.domain, Cylinder) and truth.domain.radius == pytest.approx(2.5 / s)
    assert plan.container["r_in"] == pytest.approx(3 / s)
    assert plan.container["z_in"] == pytest.approx((0.0 - plan.origin_xyz[2]) / s)
    np.testing.assert_allclose(truth.extras["in_volume"], 1.0)
    stack = read_stack(out)
    assert isinstance(stack.data, np.memmap) and stack.data.shape == plan.shape
    assert stack.voxel_size == (s, s, s)
    assert stack.metadata["seed"] == 4 and meta["grey_levels"]["wall"] == 25000.0
    # each bead's grey centroid sits at its truth centre (x, y, z columns -> z, y, x axes)
    clean = R.render(plan, clean=True, imaging=R.Imaging(grey={"wall": 0.0}))
    idx = np.indices(clean.shape)
    for a in (4, 13):
        x, y, z = truth.positions[a]
        rr = truth.radii[a] + 1.5
        m = ((idx[0] - z) ** 2 + (idx[1] - y) ** 2 + (idx[2] - x) ** 2) < rr**2
        wts = clean * m
        cen = [(wts * idx[k]).sum() / wts.sum() for k in (2, 1, 0)]
        np.testing.assert_allclose(cen, truth.positions[a], atol=5e-3)


def test_box_walls():
    p = Packing([[2.0, 2.0, 1.0]], 0.5, Box((0, 0, 0), (4, 3, 2.5)), units="mm", diameter=1.0)
    plan = R.plan_render(p, 7.3, box_walls=True, wall_thickness=0.3)
    f, w = R._occupancy(plan, 0, plan.shape[0])
    # open top: walls and floor, their inner faces a bead radius beyond the centres' box
    shell = 5.6 * 4.6 * 3.3 - 5 * 4 * 3
    assert w.sum(dtype=np.float64) * plan.voxel_size**3 == pytest.approx(shell, rel=1e-5)
    assert f.sum(dtype=np.float64) * plan.voxel_size**3 == pytest.approx(np.pi / 6, rel=1e-5)
    assert R.plan_render(p, 7.3).container is None  # off by default for boxes


def test_periodic_truth_file(tmp_path, reference):
    p = Packing(reference.positions[:300], reference.radii[:300], reference.domain)
    out = tmp_path / "P.tif"
    plan = R.plan_render(p, 4)
    R.write_stack(plan, out, progress=False, chunk_slices=17)
    t = read_packing(truth_path(out))
    assert isinstance(t.domain, PeriodicBox)
    np.testing.assert_allclose(t.domain.lengths, plan.shape[::-1])
    expect = np.mod(p.positions, p.domain.lengths) / plan.voxel_size - 0.5
    np.testing.assert_allclose(t.positions, expect, atol=1e-9)
    # beads cut by the faces: in_volume < 1, matching the exact cap volume of one bead
    f = t.extras["in_volume"]
    assert np.all((f > 0) & (f <= 1)) and (f < 1).any()
    n = np.array(plan.shape[::-1])
    gaps = np.c_[t.positions + 0.5, n - 0.5 - t.positions]  # distance to the 6 faces
    r = t.radii[:, None]
    one = (gaps < r).sum(axis=1) == 1
    assert one.sum() > 10
    h = (r - gaps).max(axis=1)[one]  # cap height beyond the face
    rr = t.radii[one]
    cap = np.pi * h**2 * (3 * rr - h) / 3
    np.testing.assert_allclose(f[one], 1 - cap / (4 / 3 * np.pi * rr**3), rtol=1e-9)


# --------------------------------------------------------------------------- imaging model

@pytest.fixture(scope="module")
def flat_plan():
    # one big grain (r = 30 voxels) in a 120^3 box: large flat grain and void regions
    p = Packing([[60.0, 60.0, 60.0]], 30.0, Box((0, 0, 0), (120, 120, 120)), units="voxel",
                diameter=60.0)
    return R.plan_render(p, voxel_size=1.0, margin=0)


def _regions(plan):
    z, y, x = np.indices(plan.shape, sparse=True)
    c = plan.centres_zyx[0]
    d = np.sqrt((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2)
    return d < 26, d > 34


@pytest.mark.parametrize("dtype, snr", [("float32", 4.0), ("uint16", 10.0)])
def test_noise_snr(flat_plan, dtype, snr):
    im = R.Imaging(snr=snr, dtype=dtype)
    v = R.render(flat_plan, imaging=im, seed=11).astype(np.float64)
    grain, void = _regions(flat_plan)
    std = v[void].std()
    assert abs(std / im.noise_std - 1) <= NOISE_RTOL
    measured = (v[grain].mean() - v[void].mean()) / std
    assert abs(measured / snr - 1) <= NOISE_RTOL


def test_poisson_noise(flat_plan):
    im = R.Imaging(photons=400.0)
    v = R.render(flat_plan, imaging=im, seed=2).astype(np.float64)
    grain, _ = _regions(flat_plan)
    assert abs(v[grain].std() / (1 / math.sqrt(400.0)) - 1) <= NOISE_RTOL
    assert abs(v[grain].mean() - 1.0) <= 3e-3


def test_blur_conserves_total(flat_plan, reference):
    clean = R.render(flat_plan, clean=True).sum(dtype=np.float64)
    for sigma in (1.0, (0.5, 1.5, 2.0)):
        b = R.render(flat_plan, imaging=R.Imaging(blur=sigma)).sum(dtype=np.float64)
        assert abs(b / clean - 1) <= BLUR_TOTAL_RTOL
    # and it does blur: the edge spreads
    v = R.render(flat_plan, imaging=R.Imaging(blur=2.0))
    assert 0 < v[60, 60, 60 + 34] < 0.05


def test_cupping_and_rings(flat_plan):
    g = R.Imaging(grey={"void": 0.0, "grain": 1.0})
    base = R.render(flat_plan, imaging=g)
    cup = R.render(flat_plan, imaging=R.Imaging(cupping=0.2))
    assert cup[60, 60, 60] == pytest.approx(0.8 * base[60, 60, 60], rel=1e-4)  # 0.7 vox off axis
    rings = R.render(flat_plan, imaging=R.Imaging(rings=4, ring_amplitude=0.1), seed=1) - base
    assert np.allclose(rings[0], rings[-1]) and 0.01 < np.abs(rings).max() <= 0.1 + 1e-6


def test_seed_reproducible_and_chunked_equals_whole(reference):
    p = Packing(reference.positions[:2000], reference.radii[:2000], reference.domain)
    plan = R.plan_render(p, 6, crop=((1, 1, 1), (8, 9, 7)))
    im = R.Imaging(blur=(0.8, 1.0, 1.2), snr=5, photons=2000, cupping=0.05, rings=3,
                   dtype="uint16")
    whole = R.render(plan, imaging=im, seed=7)
    assert np.array_equal(whole, R.render(plan, imaging=im, seed=7))
    assert not np.array_equal(whole, R.render(plan, imaging=im, seed=8))
    for size in (1, 5, 16):
        parts = [blk for _, blk in R.iter_chunks(plan, im, 7, size)]
        assert np.array_equal(np.concatenate(parts), whole)


def test_apply_imaging_and_template(reference):
    p = Packing(reference.positions[:300], reference.radii[:300], reference.domain)
    plan = R.plan_render(p, 5, crop=((0, 0, 0), (5, 5, 5)))
    im = R.Imaging(blur=0.9, snr=6, rings=2, cupping=0.1, dtype="uint16")
    f = R.render(plan, clean=True)
    assert np.array_equal(R.apply_imaging(f, im, seed=4), R.render(plan, imaging=im, seed=4))
    t = R.sphere_template(4.0, sigma=1.0, offset=(0.2, -0.3, 0.1))
    assert t.shape[0] % 2 == 1 and t.sum() == pytest.approx(4 / 3 * np.pi * 64, rel=1e-5)
    idx = np.indices(t.shape)
    cen = [(t * idx[a]).sum() / t.sum() for a in range(3)]
    np.testing.assert_allclose(cen, np.array([t.shape[0] // 2] * 3) + [0.2, -0.3, 0.1],
                               atol=5e-3)


def test_write_stack_equals_render(tmp_path, reference):
    p = Packing(reference.positions[:500], reference.radii[:500], reference.domain)
    plan = R.plan_render(p, 5, crop=((0, 0, 0), (6, 6, 4)))
    im = R.Imaging(blur=0.7, snr=8, dtype="uint8")
    meta = R.write_stack(plan, tmp_path / "s.tif", imaging=im, seed=3, chunk_slices=4,
                         progress=False)
    st = read_stack(tmp_path / "s.tif")
    assert np.array_equal(np.asarray(st.data), R.render(plan, imaging=im, seed=3))
    assert meta["imaging"]["snr"] == 8 and meta["imaging"]["blur"] == [0.7] * 3
    assert meta["geometry"]["affine"]["origin_xyz"] == list(plan.origin_xyz)
    import tifffile
    with tifffile.TiffFile(tmp_path / "s.tif") as tif:
        assert tif.is_imagej and tif.imagej_metadata["spacing"] == pytest.approx(plan.voxel_size)


def test_bigtiff_past_imagej_limit(tmp_path, monkeypatch):
    from synthetic import _stack_writer

    # force the > 4 GiB path on a tiny stack
    monkeypatch.setattr(_stack_writer, "IMAGEJ_MAX_BYTES", 0)
    p = Packing([[5.0, 5.0, 5.0]], 3.0, Box((0, 0, 0), (10, 10, 10)), units="mm")
    meta = R.write_stack(p, tmp_path / "b.tif", 3.0, progress=False, chunk_slices=3)
    assert meta["tiff"] == "bigtiff"
    st = read_stack(tmp_path / "b.tif", sidecar=tmp_path / "missing.json")
    assert isinstance(st.data, np.memmap) and st.voxel_size == pytest.approx((2.0, 2.0, 2.0))
    assert np.array_equal(st.data, R.render(R.plan_render(p, 3.0)))


# --------------------------------------------------------------------------- bad input

def test_bad_input(reference, flat_plan):
    with pytest.raises(InputError, match="voxels per diameter"):
        R.plan_render(reference, 1.5)
    with pytest.raises(InputError, match="SNR"):
        R.Imaging(snr=0)
    with pytest.raises(InputError, match="blur"):
        R.Imaging(blur=-1)
    with pytest.raises(InputError, match="memory budget"):
        R.render(flat_plan, memory_budget=10**6)
    out = Packing([[5.0, 5.0, 5.0], [20.0, 5.0, 5.0]], 1.0, Box((0, 0, 0), (10, 10, 10)),
                  units="voxel")
    with pytest.raises(InputError, match="outside"):
        R.plan_render(out, voxel_size=1.0)


def test_cli(tmp_path, capsys, reference):
    from xct2kg.packing import write_packing

    p = Packing(reference.positions[:400], reference.radii[:400], reference.domain,
                diameter=1.0, metadata={"seed": 9})
    write_packing(p, tmp_path / "p.csv")
    out = tmp_path / "st" / "S.tif"
    rc = main(["render", str(tmp_path / "p.csv"), "--voxels-per-diameter", "4", "--blur",
               "0.8", "--snr", "6", "--seed", "5", "--dtype", "uint8", "--out", str(out),
               "--quiet"])
    assert rc == 0
    st = read_stack(out)
    assert st.data.dtype == np.uint8 and st.metadata["seed"] == 5
    assert read_packing(truth_path(out)).n == 400
    for bad in (["--voxels-per-diameter", "1"], ["--voxels-per-diameter", "4", "--snr", "0"],
                ["--voxels-per-diameter", "4", "--blur", "-1"],
                ["--voxels-per-diameter", "40", "--chunk-slices", "0",
                 "--memory-budget", "10"]):
        capsys.readouterr()
        rc = main(["render", str(tmp_path / "p.csv"), *bad, "--out", str(tmp_path / "b.tif")])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "error" in err
        assert not (tmp_path / "b.tif").exists()


@pytest.mark.slow
def test_big_chunked_stack_equals_whole(tmp_path, reference):
    """10^4 beads at d = 20 voxels (402^3), blur + noise, uint16: chunked file == in memory."""
    plan = R.plan_render(reference, 20)
    im = R.Imaging(blur=1.0, snr=5.0, dtype="uint16")
    R.write_stack(plan, tmp_path / "big.tif", imaging=im, seed=2, chunk_slices=37,
                  progress=False)
    whole = R.render(plan, imaging=im, seed=2, memory_budget=1 << 33)
    assert np.array_equal(np.asarray(read_stack(tmp_path / "big.tif").data), whole)
