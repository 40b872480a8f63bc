"""Voronoi and Laguerre (radical) cell volumes with boundary flags.

Backend: voro++ through the ``pyvoro2`` binding (double precision; periodic boxes, walled
boxes and power/Laguerre diagrams in one library), called through
:mod:`xct2kg._voro_adapter` -- the one module that uses pyvoro2's private compiled core (for
speed; its version pin and its equality test against the public ``pyvoro2.compute`` live
with it) -- after our own input validation (:meth:`xct2kg.packing.Packing.check`).

Bounded samples (box or cylinder) are tessellated inside the domain's bounding box with
plain walls (voro++: volumes only); whether a cell reaches the boundary is decided from its
vertices, rebuilt in numba (:mod:`xct2kg._cell_kernels`) for the cells close enough to the
boundary to possibly reach it -- the same planes, the same tolerance, and no Python vertex
lists; a cell whose nearest boundary point is certainly in it is settled without building
it. The serial path runs this whole reach pass as one numba call that holds no GIL
(:func:`xct2kg._cell_kernels.boundary_reach`, with its own bucket-grid neighbour search) on
a second thread while voro++, which holds the GIL for its whole call, computes the volumes:
the wall time is voro++'s alone (117,661 cells: reach pass 0.19 CPU-s beside voro++'s ~3).
The slab processes (``workers > 1``) and the reference sequence :func:`_bounded_cells` use
one k-d tree for the prefilter and the neighbour lists instead; both give the same flags, to
the bit (``tests/test_voronoi.py``). The prefilter samples the boundary: a sample's nearest
centre certainly reaches it, and a cell whose centre is farther (in power distance) than the
sample's nearest centre from every sample near it, by more than the sample spacing allows,
certainly does not; only the rest are built (117,661 random points in a cylinder: 5,432
cells built instead of 26,154). A cell enters the statistics only if its bead is not a wall
bead, its centre is at least ``margin`` (in bead diameters) from the domain boundary, and no
vertex of its cell lies on or beyond the boundary -- such interior cells are exactly the
cells of the unbounded tessellation, whatever the walls. Every other cell keeps its
(clipped) volume and a reason.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._voro_adapter import tessellate
from .errors import InputError
from .packing import Box, Cylinder, Packing, PeriodicBox

__all__ = ["CellVolumes", "cell_volumes", "REASONS"]

#: Why a cell is left out of the statistics, in order of precedence ("" = used).
REASONS = ("wall", "empty_cell", "cell_reaches_boundary", "near_boundary")

#: A cell reaches the boundary when a vertex lies within this fraction of the sample's
#: largest extent of it (or beyond).
_REACH_TOL = 1e-9

#: Centres queried per boundary sample (Laguerre, Voronoi cells): the power-nearest one
#: and the planes of the prefilter (4 / 2 measured as good as 8 / 4 and cheaper).
_SAMPLE_K = 4
_SAMPLE_K_VORONOI = 2

#: Boundary sample spacing of the reach prefilter, in mean centre spacings.
_SAMPLE_SPACING = 0.5

#: Mean centres per grid cell of the reach pass's nearest-neighbour searches.
_KNN_PER_CELL = 2.0

@dataclass(frozen=True, eq=False)
class CellVolumes:
    """Result of :func:`cell_volumes`: one entry per bead, in the packing's order.

    Attributes
    ----------
    volume : (N,) float64
        Cell volume in packing units cubed (clipped by the walls for boundary cells).
    used : (N,) bool
        True where the cell enters the statistics.
    reason : (N,) str
        ``""`` for used cells, else one of :data:`REASONS` (the first that applies).
    tessellation : {"voronoi", "laguerre"}
    diameter : float
        Bead diameter in packing units used for the margin.
    margin : float
        Boundary margin in bead diameters (0 for periodic boxes).
    total_volume : float
        Volume of the tessellated region (box or bounding box), packing units cubed.
    """

    volume: np.ndarray
    used: np.ndarray
    reason: np.ndarray
    tessellation: str
    diameter: float
    margin: float
    total_volume: float

    @property
    def n_used(self) -> int:
        return int(self.used.sum())

    def counts(self) -> dict[str, int]:
        """Number of cells per reason (``"used"`` for the used ones)."""
        out = {"used": self.n_used}
        for r in REASONS:
            out[r] = int(np.count_nonzero(self.reason == r))
        return out


def _wrap(points, lengths):
    lengths = np.asarray(lengths, dtype=np.float64)
    w = np.mod(points, lengths)
    # np.mod of a tiny negative number can return exactly L: map it back to 0.
    return np.where(w >= lengths, w - lengths, w)


def _kdtree(points):
    """The k-d tree of the centres for the prefilter's and the cell rebuild's queries
    (unbalanced, not compacted: at 117,661 points build plus queries 73 ms instead of 86;
    the queries are exact either way)."""
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _bounded_cells(points, radii, bounds, domain, exact=True):
    """Cells of ``points`` in the walled box ``bounds``, one step after the other (the slab
    processes' path, and the reference that :func:`_bounded_serial` equals).

    Returns
    -------
    volume : (n,) float64
    mind : (n,) float64
        Smallest distance of a cell vertex to ``domain``'s boundary (``inf`` for an empty
        cell): ``<= 0`` means the cell reaches it.
    zlo, zhi : (n,) float64
        Lowest and highest z of the cell's vertices.
    """
    cells = tessellate(points, radii, bounds, (False, False, False))
    n = points.shape[0]
    mind = np.full(n, np.inf)
    zlo = np.full(n, np.inf)
    zhi = np.full(n, -np.inf)
    idx = np.flatnonzero(cells.present)
    tol = _REACH_TOL * max(b[1] - b[0] for b in bounds)
    tree = None
    if idx.size:
        tree = _kdtree(points)
    if not exact and idx.size:
        # only cells whose centre lies within the largest empty-ball reach of the boundary
        # can reach it; the others keep their centre distance (> tol) as a stand-in
        far, sure = _cannot_reach(points, radii, domain, tol, tree)
        mind[idx[far[idx]]] = domain.distance_to_boundary(points[idx[far[idx]]])
        mind[idx[sure[idx] & ~far[idx]]] = 0.0     # certainly reaches it
        idx = idx[~(far[idx] | sure[idx])]
    if idx.size:
        mind[idx], zlo[idx], zhi[idx] = _vertex_extents(points, radii, bounds, domain, idx,
                                                        tol, exact, tree=tree)
    volume = cells.volume
    return volume, mind, zlo, zhi


def _surface_samples(domain, h):
    """Points on ``domain``'s boundary with every boundary point within ``h / sqrt(2)``."""
    def grid(a0, a1, b0, b1):
        na = int(np.ceil((a1 - a0) / h)) + 1
        nb = int(np.ceil((b1 - b0) / h)) + 1
        return np.meshgrid(np.linspace(a0, a1, na), np.linspace(b0, b1, nb), indexing="ij")

    out = []
    if isinstance(domain, Cylinder):
        cx, cy = domain.center
        R, z0, z1 = domain.radius, domain.z_min, domain.z_max
        nt = int(np.ceil(2 * np.pi * R / h)) + 1
        th = np.linspace(0, 2 * np.pi, nt, endpoint=False)
        z = np.linspace(z0, z1, int(np.ceil((z1 - z0) / h)) + 1)
        T, Z = np.meshgrid(th, z, indexing="ij")
        out.append(np.column_stack([cx + R * np.cos(T).ravel(), cy + R * np.sin(T).ravel(),
                                    Z.ravel()]))
        X, Y = grid(cx - R, cx + R, cy - R, cy + R)
        keep = np.hypot(X - cx, Y - cy) <= R + h
        for zc in (z0, z1):
            out.append(np.column_stack([X[keep], Y[keep], np.full(keep.sum(), zc)]))
    else:
        lo, hi = np.asarray(domain.lower, float), np.asarray(domain.upper, float)
        for ax in range(3):
            b, c = (ax + 1) % 3, (ax + 2) % 3
            B, C = grid(lo[b], hi[b], lo[c], hi[c])
            for v in (lo[ax], hi[ax]):
                pts = np.empty((B.size, 3))
                pts[:, ax], pts[:, b], pts[:, c] = v, B.ravel(), C.ravel()
                out.append(pts)
    return np.concatenate(out)


def _cannot_reach(points, radii, domain, tol, tree=None):
    """Cells that certainly do not reach ``domain``'s boundary, and (Voronoi) some that do.

    Returns ``(far, sure)``: boolean masks over ``points``. ``sure`` marks the nearest
    centre (in power distance) of each boundary sample: its cell holds the sample, a point
    of the boundary (or beyond it, on a cap's sampling grid), so a convex cell in a convex
    domain has a vertex on or beyond the boundary.

    A cell that reaches it and holds its own centre contains a boundary point ``u``, so
    ``dist(x_i) <= |u - x_i| <= H(u)`` with ``H(u) = min_j sqrt(|u - x_j|^2 - r_j^2 +
    rmax^2)`` (``r = 0`` for Voronoi cells: the distance to the nearest centre). ``H`` is
    1-Lipschitz, so its largest value over boundary samples plus the sample spacing bounds it
    on the whole boundary; any ``j`` (here the nearest centre) bounds ``H`` from above. A
    Laguerre cell may miss its own centre (``|x_i - x_j|^2 < r_j^2 - r_i^2`` for some j):
    such cells are never ruled out here. The cells within that bound are then tested
    sample by sample (:func:`xct2kg._cell_kernels.may_reach`): a point of the cell within
    ``tol`` of the boundary lies within ``h / sqrt(2) + tol`` of a sample, which puts the
    sample within that distance of each half-space where the cell's centre is nearer (in
    power distance) than one of the sample's nearest centres. At 117,661 random points in
    a cylinder, of the 26,154 cells within the global bound (11,814 of which reach the
    boundary) 5,432 are left to build (Laguerre: 6,469 of 27,957).
    """

    n = points.shape[0]
    lengths = [b[1] - b[0] for b in domain.bounds()]
    h = _SAMPLE_SPACING * (float(np.prod(lengths)) / max(n, 1)) ** (1.0 / 3.0)
    samples = _surface_samples(domain, h)
    if tree is None:
        tree = _kdtree(points)
    kq = min(_SAMPLE_K_VORONOI if radii is None else _SAMPLE_K, n)
    dist, nn = tree.query(samples, k=kq)
    dist = dist.reshape(len(samples), kq)
    nn = nn.reshape(len(samples), kq)
    sure = np.zeros(n, bool)
    if radii is None:
        H = dist[:, 0]
        sure[nn[:, 0]] = True
    else:
        # the power-nearest of each sample's kq nearest centres (moved to the front); it
        # is the nearest of all where no later centre can beat it (power >= dist_kq^2 -
        # rmax^2)
        r2max = float(np.max(radii)) ** 2
        pw = dist ** 2 - radii[nn] ** 2
        b = np.argmin(pw, axis=1)
        rows = np.arange(len(samples))
        pmin = pw[rows, b]
        first = nn[rows, b]
        nn[rows, b] = nn[:, 0]
        nn[:, 0] = first
        H = np.sqrt(pmin + r2max)
        sure[first[(pmin < dist[:, -1] ** 2 - r2max) | (kq == n)]] = True
    F = float(H.max()) + h / np.sqrt(2.0)
    far = domain.distance_to_boundary(points) > F + 4.0 * tol
    cand = np.flatnonzero(~far)
    if cand.size:
        # the same bound sample by sample, through the bisector (radical) plane of the
        # sample's nearest seed: most of the shell within F is ruled out here
        from ._cell_kernels import may_reach

        pts = np.ascontiguousarray(points, dtype=np.float64)
        rr = (np.ascontiguousarray(radii, dtype=np.float64) if radii is not None
              else np.empty(0))
        near = may_reach(pts, rr, cand.astype(np.int64), np.ascontiguousarray(samples),
                         np.ascontiguousarray(nn, np.int64), np.ascontiguousarray(H, np.float64),
                         h / np.sqrt(2.0) + 4.0 * tol)
        far[cand[~near]] = True
    if radii is not None:
        from ._close_pairs import centre_outside_cell

        far[centre_outside_cell(points, radii)] = False   # the centre may miss its cell
    return far, sure


def _vertex_extents(points, radii, bounds, domain, idx, tol, exact, k=24, tree=None):
    """Smallest boundary distance and z range of the vertices of cells ``idx`` (numba).

    The cells are rebuilt one by one from their ``k`` nearest neighbours (voro++'s planes,
    see :mod:`xct2kg._cell_kernels`); cells that need more neighbours are redone with 2k.
    With ``exact=False`` a cell is settled as soon as whether it reaches the boundary
    (``mind <= tol``) is certain; only that comparison is then meaningful.
    """
    from ._cell_kernels import cell_extents

    pts = np.ascontiguousarray(points, dtype=np.float64)
    n = pts.shape[0]
    lo = np.array([b[0] for b in bounds], float)
    hi = np.array([b[1] for b in bounds], float)
    eps = 1e-12 * float(np.max(hi - lo))
    if isinstance(domain, Cylinder):
        kind, par = 1, np.array([*domain.center, domain.radius, domain.z_min, domain.z_max])
    else:
        kind, par = 0, np.array([*domain.lower, *domain.upper], float)
    rr = (np.ascontiguousarray(radii, dtype=np.float64) if radii is not None
          else np.empty(0))
    if tree is None:
        tree = _kdtree(pts)
    cdist = np.ascontiguousarray(domain.distance_to_boundary(pts[idx]), dtype=np.float64)
    mind = np.full(idx.size, np.inf)
    zlo = np.full(idx.size, np.inf)
    zhi = np.full(idx.size, -np.inf)
    todo = np.arange(idx.size)
    while todo.size:
        kk = min(k + 1, n)
        _, nb = tree.query(pts[idx[todo]], k=kk)
        nb = np.asarray(nb, np.int64).reshape(todo.size, kk)[:, 1:].copy()
        nb[nb >= n] = -1
        if kk >= n:  # every other point is a neighbour: mark the list exhaustive
            nb = np.hstack([nb, np.full((todo.size, 1), -1, np.int64)])
        cells = idx[todo].astype(np.int64)
        md, z0, z1, status = cell_extents(pts, rr, cells, cdist[todo], nb, lo, hi, eps, kind,
                                          par, float(tol), bool(exact))
        ok = status > 0
        mind[todo[ok]], zlo[todo[ok]], zhi[todo[ok]] = md[ok], z0[ok], z1[ok]
        todo = todo[~ok]
        if kk >= n and todo.size:  # pragma: no cover - every point was a neighbour
            raise RuntimeError("cell construction failed for bounded Voronoi cells")
        k *= 2
    return mind, zlo, zhi


def _bounded(points, radii, domain, d, workers):
    """Volumes and boundary distances of a bounded sample, serial or in z slabs."""
    if workers is None:
        workers = 1
    if workers > 1:
        out = _bounded_slabs(points, radii, domain, d, int(workers))
        if out is not None:
            return out
    return _bounded_serial(points, radii, domain)


def _reach_args(pts, rr, domain, bounds, tol):
    """The arguments of :func:`xct2kg._cell_kernels.boundary_reach` (numpy set-up, under
    the GIL): boundary samples, centre distances, the k-nearest-neighbour grid and the
    domain, as :func:`_cannot_reach` and :func:`_vertex_extents` use them."""
    from ._close_pairs import _grid

    n = pts.shape[0]
    lengths = [b[1] - b[0] for b in bounds]
    vol = float(np.prod(lengths))
    h = _SAMPLE_SPACING * (vol / max(n, 1)) ** (1.0 / 3.0)
    samples = np.ascontiguousarray(_surface_samples(domain, h), dtype=np.float64)
    kq = min(_SAMPLE_K_VORONOI if rr.size == 0 else _SAMPLE_K, n)
    cdist = np.ascontiguousarray(domain.distance_to_boundary(pts), dtype=np.float64)
    # ~2 centres per grid cell for the neighbour searches
    glo, gside, gdims = _grid(pts, (_KNN_PER_CELL * vol / max(n, 1)) ** (1.0 / 3.0))
    olo, oc, odims = np.zeros(3), np.ones(3), np.zeros(3, np.int64)
    if rr.size and n >= 2:
        # cells that may miss their own centre: |x_i - x_j| < sqrt(rmax^2 - rmin^2)
        reach = float(np.sqrt(max(float(rr.max()) ** 2 - float(rr.min()) ** 2, 0.0)))
        if reach > 0.0:
            olo, oc, odims = _grid(pts, reach)
    lo = np.array([b[0] for b in bounds], float)
    hi = np.array([b[1] for b in bounds], float)
    eps = 1e-12 * float(np.max(hi - lo))
    if isinstance(domain, Cylinder):
        kind, par = 1, np.array([*domain.center, domain.radius, domain.z_min, domain.z_max],
                                float)
    else:
        kind, par = 0, np.array([*domain.lower, *domain.upper], float)
    rho = h / np.sqrt(2.0)
    return (pts, rr, cdist, samples, int(kq), float(rho), float(rho + 4.0 * tol),
            float(4.0 * tol), glo, gside, gdims, olo, oc, odims, lo, hi, eps, kind, par,
            float(tol), 24)


def _bounded_serial(points, radii, domain):
    """Volumes (voro++) and boundary distances (numba) of a bounded sample, at once.

    voro++ holds the GIL for its whole call, so the reach pass
    (:func:`xct2kg._cell_kernels.boundary_reach`, which holds none) runs on a second thread
    meanwhile; it equals :func:`_bounded_cells` with ``exact=False`` (the same prefilter,
    the same neighbours in the same order, the same cell kernel), volumes to the bit and
    ``mind <= tol`` exactly.
    """
    import threading

    from ._cell_kernels import boundary_reach

    bounds = domain.bounds()
    pts = np.ascontiguousarray(points, dtype=np.float64)
    rr = (np.ascontiguousarray(radii, dtype=np.float64) if radii is not None
          else np.empty(0))
    tol = _REACH_TOL * max(b[1] - b[0] for b in bounds)
    args = _reach_args(pts, rr, domain, bounds, tol)
    # load (or compile) the kernel here: on the worker it would hold the GIL while voro++
    # starts, and then wait for it
    from numba import typeof

    boundary_reach.compile(tuple(typeof(a) for a in args))
    out = {}
    entered = threading.Event()

    def reach():
        try:
            entered.set()        # the GIL goes back to voro++ once the kernel is entered
            out["reach"] = boundary_reach(*args)
        except BaseException as exc:  # pragma: no cover - re-raised below
            out["error"] = exc

    worker = threading.Thread(target=reach, name="xct2kg-boundary-reach", daemon=True)
    worker.start()
    entered.wait()
    try:
        cells = tessellate(pts, radii, bounds, (False, False, False))
    finally:
        worker.join()
    if "error" in out:  # pragma: no cover - a kernel failure
        raise out["error"]
    mind, built = out["reach"]
    mind[~cells.present] = np.inf
    if np.any(cells.present & (built < 0)):  # pragma: no cover - every point was a neighbour
        raise RuntimeError("cell construction failed for bounded Voronoi cells")
    return cells.volume, mind


def _bounded_slabs(points, radii, domain, d, workers):
    """Tessellate z slabs (with halos) in parallel processes; None if a halo was too thin."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    bounds = domain.bounds()
    z = points[:, 2]
    n = points.shape[0]
    spacing = (float(np.prod([b[1] - b[0] for b in bounds])) / n) ** (1.0 / 3.0)
    halo = max(3.0 * d, 4.0 * spacing)
    cuts = np.quantile(z, np.linspace(0, 1, workers + 1))
    cuts[0], cuts[-1] = bounds[2]
    jobs = []
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        blo, bhi = max(lo - halo, bounds[2][0]), min(hi + halo, bounds[2][1])
        take = np.flatnonzero((z >= blo) & (z <= bhi))
        core = (z[take] >= lo) & ((z[take] < hi) | (hi == cuts[-1]))
        sub_bounds = (bounds[0], bounds[1], (blo, bhi))
        jobs.append((take, core, blo, bhi, sub_bounds))
    if any(b[4][2][1] - b[4][2][0] <= 0 for b in jobs):
        return None
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
        futures = [ex.submit(_bounded_cells, points[take],
                             None if radii is None else radii[take], sb, domain)
                   for take, _, _, _, sb in jobs]
        results = [f.result() for f in futures]
    volume = np.full(n, np.nan)
    mind = np.full(n, np.nan)
    tol = 1e-9 * (bounds[2][1] - bounds[2][0])
    for (take, core, blo, bhi, _), (v, md, zlo, zhi) in zip(jobs, results):
        c = take[core]
        # A core cell touching an artificial slab wall would be clipped by it: refuse.
        inner_lo = blo > bounds[2][0]
        inner_hi = bhi < bounds[2][1]
        if (inner_lo and np.any(zlo[core] <= blo + tol)) or \
                (inner_hi and np.any(zhi[core] >= bhi - tol)):
            return None
        volume[c] = v[core]
        mind[c] = md[core]
    if np.isnan(volume).any():
        return None
    return volume, mind


def cell_volumes(packing: Packing, *, laguerre: bool = False, margin: float = 2.0,
                 diameter: float | None = None, workers: int | None = None) -> CellVolumes:
    """Voronoi (or Laguerre) cell volume of every bead, with flags for boundary cells.

    Parameters
    ----------
    packing : Packing
        Bead centres and radii in packing units. Wall beads take part in the tessellation
        (they bound their neighbours' cells) but are never used.
    laguerre : bool
        Radical (power) tessellation from the per-bead radii, for polydisperse packings.
        With equal radii it equals the plain Voronoi tessellation.
    margin : float
        Bounded domains only: cells whose bead centre lies closer than ``margin`` bead
        diameters to the boundary (wall, floor, top) are flagged ``near_boundary``.
    diameter : float, optional
        Bead diameter in packing units for the margin; default ``packing.diameter``, else
        the minimum pair distance.
    workers : int, optional
        Bounded domains only: processes for the tessellation (slabs along z with a halo;
        the result equals the serial one, and the code falls back to serial if a halo is
        ever too thin; each slab builds its cells completely, which costs more CPU than the
        serial path). Default 1.

    Returns
    -------
    CellVolumes

    Raises
    ------
    InputError
        Fewer than two beads, beads outside a bounded domain, duplicate centres, or a
        negative margin.
    """
    packing.check()
    if not np.isfinite(margin) or margin < 0:
        raise InputError(f"margin must be >= 0 bead diameters, got {margin}")
    d = float(diameter or packing.diameter or packing.min_pair_distance())
    n = packing.n
    dom = packing.domain
    radii = packing.radii if laguerre else None
    reach = np.zeros(n, bool)
    if isinstance(dom, PeriodicBox):
        bounds = tuple((0.0, L) for L in dom.lengths)
        cells = tessellate(_wrap(packing.positions, dom.lengths), radii, bounds,
                           (True, True, True))
        volume, present = cells.volume, cells.present
        near = np.zeros(n, bool)
        margin = 0.0
        total = dom.volume
    elif isinstance(dom, (Box, Cylinder)):
        bounds = dom.bounds()
        volume, mind = _bounded(packing.positions, radii, dom, d, workers)
        present = np.isfinite(mind)
        scale = max(b[1] - b[0] for b in bounds)
        reach = present & (mind <= _REACH_TOL * scale)
        near = dom.distance_to_boundary(packing.positions) < margin * d
        total = float(np.prod([b[1] - b[0] for b in bounds]))
    else:  # pragma: no cover - Packing validates the domain type
        raise InputError(f"unsupported domain {dom!r}")

    reason = np.full(n, "", dtype="<U21")
    # Assign in reverse precedence so the first applicable reason wins.
    for name, mask in (("near_boundary", near), ("cell_reaches_boundary", reach),
                       ("empty_cell", ~present | (volume <= 0)), ("wall", packing.wall)):
        reason[mask] = name
    used = reason == ""
    for a in (volume, used, reason):
        a.setflags(write=False)
    return CellVolumes(volume=volume, used=used, reason=reason,
                       tessellation="laguerre" if laguerre else "voronoi",
                       diameter=d, margin=float(margin), total_volume=total)
