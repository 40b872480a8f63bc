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
it. This whole reach pass is one numba call that holds no GIL
(:func:`xct2kg._cell_kernels.boundary_reach`, with its own bucket-grid neighbour search),
run on a second thread while voro++, which holds the GIL for its whole call, computes the
volumes: the wall time is voro++'s alone (117,661 cells: reach pass 0.19 CPU-s beside
voro++'s ~3). The slab processes (``workers > 1``) run the same call beside their own
voro++, twice: for the domain's boundary within the slab, and for planes half a halo inside
the slab's artificial walls; a core cell reaching one, or an empty ball on it wider than
half a halo (through which a centre beyond the wall could cut a core cell that touches no
wall, :func:`_slab_secure`), refuses the slabs and the serial path runs. The prefilter
samples the boundary: a sample's nearest centre certainly reaches it, and a cell whose
centre is farther (in power distance) than the sample's nearest centre from every sample
near it, by more than the sample spacing allows, certainly does not; only the rest are built
(117,661 random points in a cylinder: 5,432 cells built instead of 26,154). A cell enters
the statistics only if its bead is not a wall bead, its centre is at least ``margin`` (in
bead diameters) from the domain boundary, and no vertex of its cell lies on or beyond the
boundary -- such interior cells are exactly the cells of the unbounded tessellation,
whatever the walls. Every other cell keeps its (clipped) volume and a reason.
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


def _grid2(a0, a1, b0, b1, h):
    """A grid over ``[a0, a1] x [b0, b1]`` (edges included) with spacing at most ``h``."""
    na = int(np.ceil((a1 - a0) / h)) + 1
    nb = int(np.ceil((b1 - b0) / h)) + 1
    return np.meshgrid(np.linspace(a0, a1, na), np.linspace(b0, b1, nb), indexing="ij")


def _footprint(domain, z, h):
    """Points of the plane ``z`` with every point of the domain's cross-section (x, y)
    within ``h / sqrt(2)`` of one (a cylinder: a grid over its disk and a margin ``h``)."""
    if isinstance(domain, Cylinder):
        cx, cy = domain.center
        R = domain.radius
        X, Y = _grid2(cx - R, cx + R, cy - R, cy + R, h)
        keep = np.hypot(X - cx, Y - cy) <= R + h
        X, Y = X[keep], Y[keep]
    else:
        X, Y = _grid2(domain.lower[0], domain.upper[0], domain.lower[1], domain.upper[1], h)
    return np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, float(z))])


def _surface_samples(domain, h, z_range=None):
    """Points on ``domain``'s boundary with every boundary point within ``h / sqrt(2)``.

    ``z_range = (za, zb)``: only the part of the boundary with ``za <= z <= zb`` (a z slab's:
    the floor and the top only where they lie in it); default the whole boundary.
    """
    out = []
    if isinstance(domain, Cylinder):
        cx, cy = domain.center
        R, z0, z1 = domain.radius, domain.z_min, domain.z_max
        za, zb = (z0, z1) if z_range is None else z_range
        nt = int(np.ceil(2 * np.pi * R / h)) + 1
        th = np.linspace(0, 2 * np.pi, nt, endpoint=False)
        z = np.linspace(za, zb, int(np.ceil((zb - za) / h)) + 1)
        T, Z = np.meshgrid(th, z, indexing="ij")
        out.append(np.column_stack([cx + R * np.cos(T).ravel(), cy + R * np.sin(T).ravel(),
                                    Z.ravel()]))
        for zc in (z0, z1):
            if za <= zc <= zb:
                out.append(_footprint(domain, zc, h))
    else:
        lo, hi = np.asarray(domain.lower, float), np.asarray(domain.upper, float)
        slo, shi = lo.copy(), hi.copy()
        if z_range is not None:
            slo[2], shi[2] = z_range
        for ax in range(3):
            b, c = (ax + 1) % 3, (ax + 2) % 3
            B, C = _grid2(slo[b], shi[b], slo[c], shi[c], h)
            for v in (lo[ax], hi[ax]):
                if not slo[ax] <= v <= shi[ax]:
                    continue            # the floor or top of a slab that does not hold it
                pts = np.empty((B.size, 3))
                pts[:, ax], pts[:, b], pts[:, c] = v, B.ravel(), C.ravel()
                out.append(pts)
    return np.concatenate(out)


def _bounded(points, radii, domain, d, workers):
    """Volumes and boundary distances of a bounded sample, serial or in z slabs."""
    if workers is None:
        workers = 1
    if workers > 1:
        out = _bounded_slabs(points, radii, domain, d, int(workers))
        if out is not None:
            return out
    return _bounded_serial(points, radii, domain)


def _kernel_domain(domain):
    """``(dist_kind, dpar)`` of a box or cylinder, as :mod:`xct2kg._cell_kernels` takes
    it."""
    if isinstance(domain, Cylinder):
        return 1, np.array([*domain.center, domain.radius, domain.z_min, domain.z_max], float)
    return 0, np.array([*domain.lower, *domain.upper], float)


def _reach_scales(bounds, n):
    """Boundary sample spacing, reach tolerance and plane-test tolerance of a sample of
    ``n`` centres in the walled box ``bounds``."""
    lo = np.array([b[0] for b in bounds], float)
    hi = np.array([b[1] for b in bounds], float)
    h = _SAMPLE_SPACING * (float(np.prod(hi - lo)) / max(n, 1)) ** (1.0 / 3.0)
    return h, _REACH_TOL * float(np.max(hi - lo)), 1e-12 * float(np.max(hi - lo))


def _reach_args(pts, rr, bounds, dist_kind, dpar, samples, cdist, h, tol, eps):
    """The arguments of :func:`xct2kg._cell_kernels.boundary_reach` (numpy set-up, under
    the GIL): the cells of ``pts`` (radii ``rr``, empty for Voronoi cells) in the walled box
    ``bounds``, against the boundary ``(dist_kind, dpar)`` sampled by ``samples`` at
    spacing ``h``; ``cdist``: the centres' distances to that boundary (``inf`` for a cell
    whose answer is not needed: it is settled "no" unbuilt)."""
    from ._close_pairs import _grid

    n = pts.shape[0]
    vol = float(np.prod([b[1] - b[0] for b in bounds]))
    kq = min(_SAMPLE_K_VORONOI if rr.size == 0 else _SAMPLE_K, n)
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
    rho = h / np.sqrt(2.0)
    return (pts, rr, np.ascontiguousarray(cdist, dtype=np.float64),
            np.ascontiguousarray(samples, dtype=np.float64), int(kq), float(rho),
            float(rho + 4.0 * tol), float(4.0 * tol), glo, gside, gdims, olo, oc, odims, lo, hi,
            float(eps), int(dist_kind), np.ascontiguousarray(dpar, dtype=np.float64),
            float(tol), 24)


def _tessellate_and_reach(pts, radii, bounds, passes):
    """voro++'s cells of ``pts`` in the walled box ``bounds`` and, meanwhile, one
    :func:`xct2kg._cell_kernels.boundary_reach` call per argument tuple of ``passes``,
    each on a thread of its own (voro++ holds the GIL for its whole call, the kernel holds
    none). Returns the cells and each pass's ``mind``."""
    import threading

    from numba import typeof

    from ._cell_kernels import boundary_reach

    # load (or compile) the kernel here: on a thread it would hold the GIL while voro++
    # starts, and then wait for it
    for args in passes:
        boundary_reach.compile(tuple(typeof(a) for a in args))
    out = [None] * len(passes)
    errors = []
    entered = [threading.Event() for _ in passes]

    def reach(q):
        try:
            entered[q].set()     # the GIL goes back to voro++ once the kernel is entered
            out[q] = boundary_reach(*passes[q])
        except BaseException as exc:  # pragma: no cover - re-raised below
            errors.append(exc)

    threads = [threading.Thread(target=reach, args=(q,), name="xct2kg-boundary-reach",
                                daemon=True) for q in range(len(passes))]
    for t in threads:
        t.start()
    for e in entered:
        e.wait()
    try:
        cells = tessellate(pts, radii, bounds, (False, False, False))
    finally:
        for t in threads:
            t.join()
    if errors:  # pragma: no cover - a kernel failure
        raise errors[0]
    for _, built in out:
        if np.any(cells.present & (built < 0)):  # pragma: no cover - all points neighbours
            raise RuntimeError("cell construction failed for bounded Voronoi cells")
    return cells, [mind for mind, _ in out]


def _bounded_serial(points, radii, domain):
    """Volumes (voro++) and boundary distances (numba, on a thread beside it) of a bounded
    sample; ``mind <= tol`` exactly where the cell reaches the boundary (``inf``: empty)."""
    bounds = domain.bounds()
    pts = np.ascontiguousarray(points, dtype=np.float64)
    rr = (np.ascontiguousarray(radii, dtype=np.float64) if radii is not None
          else np.empty(0))
    h, tol, eps = _reach_scales(bounds, pts.shape[0])
    args = _reach_args(pts, rr, bounds, *_kernel_domain(domain), _surface_samples(domain, h),
                       domain.distance_to_boundary(pts), h, tol, eps)
    cells, (mind,) = _tessellate_and_reach(pts, radii, bounds, [args])
    mind[~cells.present] = np.inf
    return cells.volume, mind


def _slab_cells(points, radii, domain, blo, bhi, core, tau):
    """One z slab of :func:`_bounded_slabs` (a process): the cells of ``points`` in the
    domain's bounding box cut to ``blo <= z <= bhi``, and for the ``core`` ones (the others
    are the halo) the volume, the boundary distance as :func:`_bounded_serial` gives it, and
    whether the cell reaches within ``tau`` of an artificial slab wall (a cut ``blo`` or
    ``bhi`` inside the domain; see :func:`_slab_secure` for why ``tau``).

    Both questions are :func:`xct2kg._cell_kernels.boundary_reach` passes, on threads beside
    voro++: the domain's boundary as far as it lies in the slab, and the planes ``tau``
    inside the artificial walls as the boundary of the infinite slab between them (a box
    with infinite x and y sides; its samples cover the bounding box's whole cross-section,
    where clipped cells may reach). The halo cells' centre distances are set to ``inf``, so
    neither pass builds one. A core cell settled "no" unbuilt in the first pass is still
    asked the second question.
    """
    bounds = domain.bounds()
    sub = (bounds[0], bounds[1], (blo, bhi))
    pts = np.ascontiguousarray(points, dtype=np.float64)
    rr = (np.ascontiguousarray(radii, dtype=np.float64) if radii is not None
          else np.empty(0))
    _, tol, eps = _reach_scales(bounds, pts.shape[0])   # the serial path's tolerances
    h = _reach_scales(sub, pts.shape[0])[0]
    cdist = domain.distance_to_boundary(pts)
    cdist[~core] = np.inf
    real = _reach_args(pts, rr, sub, *_kernel_domain(domain),
                       _surface_samples(domain, h, (blo, bhi)), cdist, h, tol, eps)
    wlo = blo + tau if blo > bounds[2][0] else -np.inf
    whi = bhi - tau if bhi < bounds[2][1] else np.inf
    X, Y = _grid2(*bounds[0], *bounds[1], h)
    planes = np.concatenate([np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, zw)])
                             for zw in (wlo, whi) if np.isfinite(zw)])
    wdist = np.minimum(pts[:, 2] - wlo, whi - pts[:, 2])
    wdist[~core] = np.inf
    walls = _reach_args(pts, rr, sub, 0, [-np.inf, -np.inf, wlo, np.inf, np.inf, whi],
                        planes, wdist, h, tol, eps)
    cells, (mind, wmind) = _tessellate_and_reach(pts, radii, sub, [real, walls])
    mind[~cells.present] = np.inf
    return cells.volume[core], mind[core], wmind[core] <= tol


def _slab_jobs(points, domain, d, workers):
    """The z slabs of :func:`_bounded_slabs`: per slab ``(take, core, blo, bhi, tau)``, the
    indices of its centres (core and halo), which of them are its core, its z range, and
    half its halo; None if a slab would be empty."""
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
        jobs.append((take, core, blo, bhi, 0.5 * halo))
    if any(bhi - blo <= 2.0 * tau for _, _, blo, bhi, tau in jobs):
        return None
    return jobs


def _slab_secure(points, radii, domain, blo, bhi, tau, rmax):
    """Whether the empty (power) balls of the slab's centres ``points`` stay below ``tau``
    on the planes ``tau`` inside its artificial walls, over the domain's cross-section.

    A core cell of the slab equals the cell of the whole sample unless a centre ``q`` beyond
    a wall, say below ``blo``, is nearer (in power distance) to one of its vertices ``v``
    than its own centre: ``pi_q(v) >= (z_v - blo)^2 - rmax^2`` and ``pi_i(v)`` is the
    slab's power function there, so that needs ``H(v) > z_v - blo`` with ``H(u) =
    min_j sqrt(|u - x_j|^2 - r_j^2 + rmax^2)`` over the slab's centres (``rmax``: the
    largest radius of all). ``H`` is 1-Lipschitz: if ``v`` lies above ``blo + tau``,
    ``H > tau`` at the point of that plane below it. So when no core cell reaches within
    ``tau`` of the wall (the second pass of :func:`_slab_cells`) and ``H <= tau`` on the
    plane, no centre beyond the wall cuts a core cell, and the slab's cells are the
    sample's: a core cell may touch no wall and still be cut by a centre beyond it (an
    empty bubble across the cut), which touching alone would miss. ``H`` is bounded on the
    plane by its values at samples (``kq`` nearest centres, the power-nearest of them) plus
    the sample spacing. Only the domain's cross-section is sampled: in a cylinder's
    bounding-box corners, which no centre fills, ``H`` is large; cells with a vertex there
    (cells that reach the boundary) are held to the second pass alone.
    """
    from ._cell_kernels import knn
    from ._close_pairs import _grid

    bounds = domain.bounds()
    pts = np.ascontiguousarray(points, dtype=np.float64)
    n = pts.shape[0]
    sub = (bounds[0], bounds[1], (blo, bhi))
    h = _reach_scales(sub, n)[0]
    walls = [z for z, inner in ((blo + tau, blo > bounds[2][0]),
                                (bhi - tau, bhi < bounds[2][1])) if inner]
    if not walls:
        return True
    samples = np.concatenate([_footprint(domain, z, h) for z in walls])
    vol = float(np.prod([b[1] - b[0] for b in sub]))
    glo, gside, gdims = _grid(pts, (_KNN_PER_CELL * vol / max(n, 1)) ** (1.0 / 3.0))
    k = min(1 if radii is None else _SAMPLE_K, n)
    nj, nd2 = knn(pts, samples, k, glo, gside, gdims)
    if radii is None:
        H = np.sqrt(nd2[:, 0])
    else:
        H = np.sqrt(np.min(nd2 - np.asarray(radii, float)[nj] ** 2, axis=1) + rmax ** 2)
    return bool(H.max() + h / np.sqrt(2.0) < tau)


def _bounded_slabs(points, radii, domain, d, workers):
    """Tessellate z slabs (with halos) in parallel processes; None if a halo was too thin
    for the slabs' cells to be certainly the sample's (:func:`_slab_secure`)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    n = points.shape[0]
    jobs = _slab_jobs(points, domain, d, workers)
    if jobs is None:
        return None
    rmax = 0.0 if radii is None else float(np.max(radii))
    for take, _, blo, bhi, tau in jobs:
        if not _slab_secure(points[take], None if radii is None else radii[take], domain,
                            blo, bhi, tau, rmax):
            return None
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
        futures = [ex.submit(_slab_cells, points[take],
                             None if radii is None else radii[take], domain, blo, bhi, core,
                             tau)
                   for take, core, blo, bhi, tau in jobs]
        results = [f.result() for f in futures]
    volume = np.full(n, np.nan)
    mind = np.full(n, np.nan)
    for (take, core, _, _, _), (v, md, near) in zip(jobs, results):
        if near.any():
            return None
        volume[take[core]] = v
        mind[take[core]] = md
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
        ever too thin; the halos and the processes cost ~25 % more CPU than the serial
        path). Default 1.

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
