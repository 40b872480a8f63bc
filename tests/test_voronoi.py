"""Voronoi / Laguerre cell volumes: invariants, known values, and independent checks."""

from types import SimpleNamespace

import numpy as np
import pytest

from xct2kg import kgamma as kg
from xct2kg.errors import InputError
from xct2kg.packing import Box, Cylinder, Packing, PeriodicBox, read_xyzd
from xct2kg.voronoi import cell_volumes
from tests._common import REFERENCE_XYZD, periodic_volumes_by_qhull


@pytest.fixture(scope="module")
def reference():
    return read_xyzd(REFERENCE_XYZD, diameter=1.0)


@pytest.fixture(scope="module")
def reference_cells(reference):
    return cell_volumes(reference)


def test_periodic_volumes_sum_to_box(reference, reference_cells):
    # Invariant of any tessellation of a periodic box (DESIGN.md: relative 1e-9).
    assert reference_cells.volume.sum() == pytest.approx(reference.domain.volume, rel=1e-9)
    assert reference_cells.used.all()


def test_laguerre_equal_radii_equals_voronoi(reference, reference_cells):
    lag = cell_volumes(reference, laguerre=True)
    assert lag.tessellation == "laguerre"
    np.testing.assert_allclose(lag.volume, reference_cells.volume, rtol=1e-12, atol=0)


def test_laguerre_polydisperse_sums_to_box_and_favours_big_beads():
    rng = np.random.default_rng(5)
    n, L = 2000, 15.0
    radii = rng.lognormal(np.log(0.4), 0.2, n)
    p = Packing(rng.random((n, 3)) * L, radii, PeriodicBox((L, L, L)))
    lag = cell_volumes(p, laguerre=True, diameter=0.8)
    vor = cell_volumes(p, diameter=0.8)
    assert lag.volume.sum() == pytest.approx(L**3, rel=1e-9)
    # Radical planes move away from big beads: their cells grow relative to Voronoi.
    big = radii > np.quantile(radii, 0.8)
    small = radii < np.quantile(radii, 0.2)
    assert (lag.volume - vor.volume)[big].mean() > 0 > (lag.volume - vor.volume)[small].mean()


def test_poisson_voronoi_reduced_variance():
    # 3-D Poisson-Voronoi: var(V)/<V>^2 = 0.1790 (Kiang; Ferenc & Neda). N = 20,000 gives a
    # statistical error of ~0.9 % (1 sigma, from the 4th moment), so 2 % is ~2 sigma.
    rng = np.random.default_rng(20000)
    n, L = 20000, 27.0
    p = Packing(rng.random((n, 3)) * L, 0.0, PeriodicBox((L, L, L)), diameter=1.0)
    v = cell_volumes(p).volume
    assert v.var() / v.mean() ** 2 == pytest.approx(0.1790, rel=0.02)


def test_fcc_lattice_cells_are_rhombic_dodecahedra():
    # FCC with nearest-neighbour distance d = 1: cubic cell a = sqrt(2), V = d^3/sqrt(2).
    a = np.sqrt(2.0)
    m = 5
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    cells = np.array([[i, j, k] for i in range(m) for j in range(m) for k in range(m)])
    pos = ((cells[:, None, :] + base[None]) * a).reshape(-1, 3) + 0.1
    p = Packing(pos, 0.5, PeriodicBox((m * a,) * 3))
    v = cell_volumes(p).volume
    np.testing.assert_allclose(v, 1 / np.sqrt(2), rtol=1e-10)
    assert kg.k_moment(v) == np.inf  # reported as infinite, not a crash


def test_reference_packing_phi_and_k_against_qhull(reference, reference_cells):
    # True diameter 1 (see xct2kg/data README trap): phi = N pi/6 / L^3.
    L = reference.domain.lengths[0]
    v = reference_cells.volume
    assert kg.VS_D3 / v.mean() == pytest.approx(0.64648, abs=5e-6)
    vq = periodic_volumes_by_qhull(np.mod(reference.positions, L), L)
    k_ours, k_qhull = kg.k_moment(v), kg.k_moment(vq)
    assert k_ours == pytest.approx(k_qhull, rel=5e-3)  # the 0.5 %
    assert k_ours == pytest.approx(14.792, abs=0.001)  # what both give (not 14.74, see README)
    # The diameter trap: the stale stored d = 0.99919 changes k by ~3 %.
    d_stale = 2 * reference.radii[0]
    k_stale = kg.k_moment(v / d_stale**3)
    assert k_stale / k_ours - 1 == pytest.approx(0.03, abs=0.005)


@pytest.mark.parametrize("domain_kind", ["cylinder", "box"])
def test_bounded_interior_cells_equal_periodic_ones(reference, reference_cells, domain_kind):
    L = reference.domain.lengths[0]
    pos = np.mod(reference.positions, L)
    if domain_kind == "cylinder":
        dom = Cylinder((L / 2, L / 2), L / 2 - 0.3, 0.3, L - 0.3)
    else:
        dom = Box((0.3, 0.3, 0.3), (L - 0.3, L - 0.3, L - 0.3))
    inside = dom.distance_to_boundary(pos) > 0
    cut = Packing(pos[inside], 0.5, dom, diameter=1.0)
    cells = cell_volumes(cut, margin=2.0)
    assert 0.2 * inside.sum() < cells.n_used < inside.sum()
    ref = reference_cells.volume[inside]
    np.testing.assert_allclose(cells.volume[cells.used], ref[cells.used], rtol=1e-9, atol=0)
    # Every used cell is >= 2 d from the boundary; every flagged cell says why.
    assert np.all(dom.distance_to_boundary(pos[inside][cells.used]) >= 2.0)
    assert set(np.unique(cells.reason[~cells.used])) <= {"near_boundary",
                                                         "cell_reaches_boundary"}


def test_cells_reaching_the_wall_are_flagged_even_with_zero_margin():
    # Sparse points: with margin 0, cells that reach the cylinder wall are still left out.
    rng = np.random.default_rng(3)
    dom = Cylinder((0, 0), 5.0, 0, 10)
    pts = rng.uniform(-5, 5, (3000, 3)) * [1, 1, 0] + rng.uniform(0, 10, (3000, 1)) * [0, 0, 1]
    pts = pts[dom.distance_to_boundary(pts) > 0]
    cells = cell_volumes(Packing(pts, 0.05, dom, diameter=0.1), margin=0.0)
    flagged = cells.reason == "cell_reaches_boundary"
    assert flagged.any() and not (cells.reason == "near_boundary").any()
    # A cell whose centre is farther from the wall than the largest cell size cannot reach.
    size = 3 * (cells.volume.max()) ** (1 / 3)
    assert not flagged[dom.distance_to_boundary(pts) > size].any()


def test_wall_beads_tessellated_but_never_used():
    rng = np.random.default_rng(4)
    L = 8.0
    pts = rng.random((500, 3)) * L
    wall = np.zeros(500, bool)
    wall[:50] = True
    cells = cell_volumes(Packing(pts, 0.1, PeriodicBox((L,) * 3), wall=wall), diameter=0.5)
    assert (cells.reason[:50] == "wall").all() and cells.used[50:].all()
    assert cells.volume.sum() == pytest.approx(L**3, rel=1e-9)


def test_bad_inputs():
    dom = Box((0, 0, 0), (1, 1, 1))
    with pytest.raises(InputError, match="outside"):
        cell_volumes(Packing([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]], 0.1, dom))
    with pytest.raises(InputError, match="margin"):
        cell_volumes(Packing([[0.2, 0.5, 0.5], [0.7, 0.5, 0.5]], 0.1, dom), margin=-1)


@pytest.mark.parametrize("laguerre", [False, True])
def test_parallel_slabs_equal_serial(reference, laguerre):
    # porespy habit: the chunked result must equal the serial one.
    L = reference.domain.lengths[0]
    pos = np.mod(reference.positions, L)
    dom = Cylinder((L / 2, L / 2), L / 2 - 0.2, 0.2, L - 0.2)
    inside = dom.distance_to_boundary(pos) > 0
    rng = np.random.default_rng(0)
    cut = Packing(pos[inside], 0.5 * rng.uniform(0.97, 1.0, inside.sum()), dom, diameter=1.0)
    from xct2kg.voronoi import _bounded_slabs

    serial = cell_volumes(cut, laguerre=laguerre, workers=1)
    slabs = cell_volumes(cut, laguerre=laguerre, workers=2)
    # voro++ cuts planes in a block-dependent order: up to 3.1e-10 relative round-off in
    # this near-jammed packing (measured), inside the 1e-9 that DESIGN.md asks of volumes.
    np.testing.assert_allclose(slabs.volume, serial.volume, rtol=1e-9, atol=0)
    assert np.array_equal(slabs.reason, serial.reason)
    # the slabs did run: no fall-back to the serial path hides in the above
    assert _bounded_slabs(cut.positions, cut.radii if laguerre else None, dom, 1.0, 2) \
        is not None


def _voro_vertex_extents(pts, rr, bounds, dom):
    """Per cell, from voro++'s own vertex lists: the smallest distance of a vertex to
    ``dom``'s boundary and the lowest and highest vertex z (``inf``/``-inf``: empty cell)."""
    from xct2kg._voro_adapter import tessellate

    ref = tessellate(pts, rr, bounds, (False,) * 3, with_vertices=True)
    n = len(pts)
    mind = np.full(n, np.inf)
    zlo = np.full(n, np.inf)
    zhi = np.full(n, -np.inf)
    has = ref.block_counts > 0
    ids, starts = ref.block_ids[has], ref.block_starts[has]
    mind[ids] = np.minimum.reduceat(dom.distance_to_boundary(ref.vertices), starts)
    zlo[ids] = np.minimum.reduceat(ref.vertices[:, 2], starts)
    zhi[ids] = np.maximum.reduceat(ref.vertices[:, 2], starts)
    return ref.volume, mind, zlo, zhi


@pytest.fixture(scope="module", params=[("cylinder", False), ("cylinder", True),
                                        ("box", False), ("box", True)],
                ids=["cylinder-voronoi", "cylinder-laguerre", "box-voronoi", "box-laguerre"])
def random_sample(request):
    """Random points in a cylinder or a box (large empty regions: the hard case for the
    boundary reach) and which cells reach the boundary by voro++'s own vertex lists."""
    domain_kind, laguerre = request.param
    rng = np.random.default_rng(7)
    L = 14.0
    pts = rng.random((2600, 3)) * L
    radii = 0.5 * rng.lognormal(0, 0.1, len(pts))
    dom = (Cylinder((L / 2, L / 2), L / 2, 0.0, L) if domain_kind == "cylinder"
           else Box((0.0, 0.0, 0.0), (L, L, L)))
    keep = dom.distance_to_boundary(pts) > 0
    pts, radii = pts[keep], radii[keep]
    rr = radii if laguerre else None
    volume, mind, _, _ = _voro_vertex_extents(pts, rr, dom.bounds(), dom)
    return SimpleNamespace(pts=pts, radii=radii, rr=rr, dom=dom, L=L, laguerre=laguerre,
                           volume=volume, reaches=mind <= 1e-9 * L)


def test_boundary_reach_equals_voro_vertex_lists(random_sample):
    # The numba cell rebuild (with its early decisions and the empty-ball prefilter) must flag
    # exactly the cells whose voro++ vertices reach the boundary, serial and in slabs.
    from xct2kg._cell_kernels import boundary_reach
    from xct2kg.voronoi import _bounded_slabs

    s = random_sample
    assert 0.2 < s.reaches.mean() < 0.8
    pk = Packing(s.pts, s.radii, s.dom, diameter=1.0)
    for workers in (1, 2):
        cells = cell_volumes(pk, laguerre=s.laguerre, margin=0.0, workers=workers)
        np.testing.assert_array_equal(cells.reason == "cell_reaches_boundary", s.reaches)
        np.testing.assert_allclose(cells.volume, s.volume, rtol=1e-12, atol=0)
    # ... and the slabs did run (no fall-back to the serial path hides in the above)
    out = _bounded_slabs(s.pts, s.rr, s.dom, 1.0, 2)
    assert out is not None
    np.testing.assert_array_equal(np.isfinite(out[1]) & (out[1] <= 1e-9 * s.L), s.reaches)
    # without nogil the reach thread would wait for voro++ and run after it
    assert boundary_reach.targetoptions.get("nogil") is True


#: Share of cells the sampled-boundary prefilter must settle on random points (measured
#: 0.82-0.85 for 2049-2600 points; below 0.7 it would no longer pay for itself).
MIN_SETTLED = 0.7


def test_reach_prefilter_is_sound_against_voro_vertex_lists(random_sample):
    # The cells the reach kernel settles without building one (the prefilter's certain "no"
    # and "yes") are checked against the vertex lists of voro++ itself, and must be most.
    from xct2kg._cell_kernels import boundary_reach
    from xct2kg.voronoi import _kernel_domain, _reach_args, _reach_scales, _surface_samples

    s = random_sample
    pts = np.ascontiguousarray(s.pts)
    rr = s.radii if s.laguerre else np.empty(0)
    h, tol, eps = _reach_scales(s.dom.bounds(), len(pts))
    mind, built = boundary_reach(*_reach_args(
        pts, rr, s.dom.bounds(), *_kernel_domain(s.dom), _surface_samples(s.dom, h),
        s.dom.distance_to_boundary(pts), h, tol, eps))
    settled = built == 0
    np.testing.assert_array_equal((mind <= tol)[settled], s.reaches[settled])
    assert settled.mean() >= MIN_SETTLED
    assert (settled & s.reaches).any() and (settled & ~s.reaches).any()


def _slab_near_wall_by_voro(pts, rr, dom, job):
    """Which core cells of one slab reach within ``tau`` of its artificial walls and which
    touch them, by voro++'s vertex lists of the slab's own tessellation (and its volumes and
    boundary distances)."""
    take, core, blo, bhi, tau = job
    b = dom.bounds()
    tol = 1e-9 * max(x1 - x0 for x0, x1 in b)
    v, mind, zlo, zhi = _voro_vertex_extents(pts[take], None if rr is None else rr[take],
                                             (b[0], b[1], (blo, bhi)), dom)
    inner_lo, inner_hi = blo > b[2][0], bhi < b[2][1]
    near = (inner_lo & (zlo <= blo + tau + tol)) | (inner_hi & (zhi >= bhi - tau - tol))
    touch = (inner_lo & (zlo <= blo + tol)) | (inner_hi & (zhi >= bhi - tol))
    return v[core], mind[core], near[core], touch[core]


def _hollow_sample(domain_kind):
    """Random points with an empty region (radius 6.5, height 6.3) just below the middle z
    cut: the cells above it span the halo and touch the upper slab's artificial wall, with
    centres 4-6 from the domain's boundary (settled "no" for it without being built)."""
    rng = np.random.default_rng(11)
    L, H = 14.0, 24.0
    pts = rng.random((4400, 3)) * [L, L, H]
    radii = 0.5 * rng.lognormal(0, 0.1, len(pts))
    dom = (Cylinder((L / 2, L / 2), L / 2, 0.0, H) if domain_kind == "cylinder"
           else Box((0.0, 0.0, 0.0), (L, L, H)))
    inside = dom.distance_to_boundary(pts) > 0
    r = np.hypot(pts[:, 0] - L / 2, pts[:, 1] - L / 2)

    def keep(c):
        return inside & ~((r < 6.5) & (pts[:, 2] > c - 6.0) & (pts[:, 2] < c + 0.3))

    a, b = H / 2 - 4.0, H / 2 + 4.0     # the hole's top just above the median z (the cut)
    for _ in range(40):
        c = 0.5 * (a + b)
        a, b = (c, b) if np.median(pts[keep(c), 2]) > c else (a, c)
    return pts[keep(a)], radii[keep(a)], dom


@pytest.mark.parametrize("laguerre", [False, True])
@pytest.mark.parametrize("case", ["random-cylinder", "random-box", "hollow-cylinder",
                                  "hollow-box"])
def test_slab_wall_reach_equals_voro_vertex_lists(case, laguerre):
    # The slab processes refuse (fall back to the serial path) when a core cell reaches
    # within tau (half the halo) of an artificial slab wall; touching it, the wall would
    # clip the cell. Which core cells do is asked of the reach kernel (the planes tau inside
    # the walls as the boundary, also for core cells that the boundary question settles
    # unbuilt); it must be exactly what voro++'s vertex lists of the slab say, and so must
    # the slab's volumes and boundary flags.
    from xct2kg.voronoi import _bounded_slabs, _slab_cells, _slab_jobs

    kind, domain_kind = case.split("-")
    if kind == "random":
        rng = np.random.default_rng(7)
        pts = rng.random((2600, 3)) * 14.0
        radii = 0.5 * rng.lognormal(0, 0.1, len(pts))
        dom = (Cylinder((7.0, 7.0), 7.0, 0.0, 14.0) if domain_kind == "cylinder"
               else Box((0.0, 0.0, 0.0), (14.0, 14.0, 14.0)))
        keep = dom.distance_to_boundary(pts) > 0
        pts, radii = pts[keep], radii[keep]
    else:
        pts, radii, dom = _hollow_sample(domain_kind)
    rr = radii if laguerre else None
    tol = 1e-9 * max(x1 - x0 for x0, x1 in dom.bounds())
    n_near = n_far_touch = 0
    for job in _slab_jobs(pts, dom, 1.0, 2):
        take, core, blo, bhi, tau = job
        v, md, near = _slab_cells(pts[take], None if rr is None else rr[take], dom, blo, bhi,
                                  core, tau)
        v_ref, md_ref, near_ref, touch_ref = _slab_near_wall_by_voro(pts, rr, dom, job)
        np.testing.assert_array_equal(near, near_ref)
        np.testing.assert_array_equal(md <= tol, md_ref <= tol)
        np.testing.assert_allclose(v, v_ref, rtol=1e-12, atol=0)
        n_near += near.sum()
        # cells touching the wall whose centre is far from the domain boundary
        n_far_touch += (touch_ref & (dom.distance_to_boundary(pts[take][core]) > 4.0)).sum()
    assert (n_near == 0) == (kind == "random")
    assert (n_far_touch >= 3) == (kind == "hollow")
    # refused slabs fall back to the serial path
    assert (_bounded_slabs(pts, rr, dom, 1.0, 2) is None) == (kind == "hollow")
    pk = Packing(pts, radii, dom, diameter=1.0)
    serial = cell_volumes(pk, laguerre=laguerre, workers=1)
    slabs = cell_volumes(pk, laguerre=laguerre, workers=2)
    np.testing.assert_allclose(slabs.volume, serial.volume, rtol=1e-12, atol=0)
    assert np.array_equal(slabs.reason, serial.reason)


def _bubble_sample():
    """Random points in a box with an empty ball (radius ~4, about half the halo) across the
    upper slab's artificial wall: a core centre on its top, a ring of halo centres above its
    equator, and beyond the wall a centre just inside it. The core cell's lowest vertex is
    the ball's centre, 0.3 above the wall: it touches no wall, yet the centre beyond it
    cuts it."""
    L, H, n = 14.0, 24.0, 4400
    dom = Box((0.0, 0.0, 0.0), (L, L, H))
    rng = np.random.default_rng(3)
    base = rng.random((n, 3)) * [L, L, H]
    sph = rng.normal(size=(60, 3))
    sph /= np.linalg.norm(sph, axis=1)[:, None]

    def build(blo, halo):
        rho = halo - 0.3 + 0.15
        c = np.array([L / 2, L / 2, blo + 0.3])
        return np.vstack([base[np.linalg.norm(base - c, axis=1) > rho + 0.3],
                          c + rho * sph[(sph[:, 2] > 0.0) & (sph[:, 2] < 0.6)],
                          c + [0, 0, rho], c - [0, 0, rho - 0.2],
                          c + rho * sph[sph[:, 2] < -0.75]])

    blo, halo = 8.0, 4.0
    for _ in range(50):     # where the slabs' cut and halo fall for these very points
        pts = build(blo, halo)
        halo = max(3.0, 4.0 * (L * L * H / len(pts)) ** (1 / 3))
        blo, old = float(np.median(pts[:, 2])) - halo, blo
        if abs(blo - old) < 1e-9:
            break
    return pts, dom


def test_slabs_refuse_a_core_cell_cut_from_beyond_the_wall():
    # The case touching alone misses (the slabs' rule before): by voro++ itself, a core cell
    # of the slab touches no wall and yet differs from the whole sample's cell. The empty-
    # ball bound on the plane tau inside the wall (_slab_secure) refuses it.
    from xct2kg._voro_adapter import tessellate
    from xct2kg.voronoi import _bounded_slabs, _slab_jobs, _slab_secure

    pts, dom = _bubble_sample()
    b = dom.bounds()
    whole = tessellate(pts, None, b, (False,) * 3).volume
    jobs = _slab_jobs(pts, dom, 1.0, 2)
    take, core, blo, bhi, tau = jobs[1]
    v, _, _, touch = _slab_near_wall_by_voro(pts, None, dom, jobs[1])
    assert not touch.any()
    wrong = np.abs(v / whole[take][core] - 1) > 1e-9
    assert wrong.sum() == 1
    assert not _slab_secure(pts[take], None, dom, blo, bhi, tau, 0.0)
    assert _bounded_slabs(pts, None, dom, 1.0, 2) is None
    serial = cell_volumes(Packing(pts, 0.0, dom, diameter=1.0), workers=1)
    slabs = cell_volumes(Packing(pts, 0.0, dom, diameter=1.0), workers=2)
    assert np.array_equal(slabs.volume, serial.volume)
    np.testing.assert_allclose(serial.volume, whole, rtol=1e-12, atol=0)


@pytest.mark.parametrize("laguerre", [False, True])
@pytest.mark.parametrize("n", [2, 5, 12, 30])
def test_few_beads_in_a_box_tile_the_box(n, laguerre):
    """Fewer beads than the reach kernel's neighbour count: every other bead is a neighbour,
    the cells are complete and tile the box (found by the CLI fuzzer: it used to raise)."""
    rng = np.random.default_rng(n)
    pos = rng.uniform(0.0, 6.0, (n, 3))
    radii = rng.uniform(0.25, 0.35, n) if laguerre else np.full(n, 0.3)
    cells = cell_volumes(Packing(pos, radii, Box((0, 0, 0), (6, 6, 6)), diameter=0.6),
                         laguerre=laguerre, margin=0.0, diameter=0.6)
    assert cells.volume.sum() == pytest.approx(216.0, rel=1e-9)  # DESIGN.md: 1e-9
    assert (cells.reason == "cell_reaches_boundary").sum() >= 1


@pytest.mark.parametrize("n,k", [(1, 1), (7, 12), (400, 4), (3000, 25)])
def test_grid_knn_equals_kdtree(n, k):
    # The reach pass's bucket-grid neighbour search: the same neighbours in the same order
    # and the same distances (to the bit) as scipy's k-d tree, also for queries outside
    # the points' bounding box and for k above the point count (padded with -1 / inf).
    from scipy.spatial import cKDTree

    from xct2kg._cell_kernels import knn
    from xct2kg._close_pairs import _grid

    rng = np.random.default_rng(n)
    pts = rng.random((n, 3)) * [10.0, 4.0, 7.0]
    queries = np.vstack([pts[: min(n, 50)], rng.uniform(-3.0, 13.0, (200, 3))])
    glo, gside, gdims = _grid(pts, (2.0 * 280.0 / n) ** (1.0 / 3.0))
    nj, nd2 = knn(pts, queries, k, glo, gside, gdims)
    kk = min(k, n)
    d, i = cKDTree(pts).query(queries, k=kk)
    d, i = d.reshape(len(queries), kk), i.reshape(len(queries), kk)
    np.testing.assert_array_equal(nj[:, :kk], i)
    assert np.array_equal(np.sqrt(nd2[:, :kk]).view(np.int64), d.view(np.int64))
    assert (nj[:, kk:] == -1).all() and np.isinf(nd2[:, kk:]).all()
