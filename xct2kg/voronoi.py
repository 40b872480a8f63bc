"""Voronoi and Laguerre (radical) cell volumes with boundary flags.

Backend: voro++ through the ``pyvoro2`` binding (double precision; periodic boxes, walled
boxes and power/Laguerre diagrams in one library). We call its compiled ``_core`` functions
directly after doing our own input validation: the public ``pyvoro2.compute`` spends about
three quarters of its time in a pure-Python near-duplicate scan that
:meth:`xct2kg.packing.Packing.check` already does with a k-d tree (measured: 150,000 periodic
cells, 13.6 s of 21.9 s). ``tests/test_voronoi.py`` checks this path against the public
``pyvoro2.compute`` on the same points, so a binding change that breaks it cannot pass
silently; ``pyproject.toml`` pins ``pyvoro2<0.9``.

Bounded samples (box or cylinder) are tessellated inside the domain's bounding box with plain
walls. A cell enters the statistics only if its bead is not a wall bead, its centre is at
least ``margin`` (in bead diameters) from the domain boundary, and no vertex of its cell lies
on or beyond the boundary -- such interior cells are exactly the cells of the unbounded
tessellation, whatever the walls. Every other cell keeps its (clipped) volume and a reason.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .packing import Box, Cylinder, Packing, PeriodicBox

__all__ = ["CellVolumes", "cell_volumes", "REASONS"]

#: Why a cell is left out of the statistics, in order of precedence ("" = used).
REASONS = ("wall", "empty_cell", "cell_reaches_boundary", "near_boundary")

_PARTICLES_PER_BLOCK = 5.0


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


def _core():
    try:
        from pyvoro2 import api
        return api._require_core()
    except Exception as exc:  # pragma: no cover - install problem
        raise ImportError(f"the voro++ backend (pyvoro2) is unavailable: {exc}") from exc


def _blocks(lengths, n) -> tuple[int, int, int]:
    spacing = (float(np.prod(lengths)) * _PARTICLES_PER_BLOCK / max(n, 1)) ** (1.0 / 3.0)
    return tuple(max(1, int(round(L / spacing))) for L in lengths)


def _run_voro(points, radii, bounds, periodic, with_vertices):
    """Call voro++; returns the list of per-cell dicts (sorted by id is not guaranteed)."""
    core = _core()
    n = points.shape[0]
    lengths = [b[1] - b[0] for b in bounds]
    blocks = _blocks(lengths, n)
    ids = np.arange(n, dtype=np.int32)
    opts = (bool(with_vertices), False, False)
    pts = np.ascontiguousarray(points, dtype=np.float64)
    bnds = tuple((float(a), float(b)) for a, b in bounds)
    if radii is None:
        return core.compute_box_standard(pts, ids, bnds, blocks, periodic, 8, opts)
    rr = np.ascontiguousarray(radii, dtype=np.float64)
    return core.compute_box_power(pts, ids, rr, bnds, blocks, periodic, 8, opts)


def _wrap(points, lengths):
    lengths = np.asarray(lengths, dtype=np.float64)
    w = np.mod(points, lengths)
    # np.mod of a tiny negative number can return exactly L: map it back to 0.
    return np.where(w >= lengths, w - lengths, w)


def cell_volumes(packing: Packing, *, laguerre: bool = False, margin: float = 2.0,
                 diameter: float | None = None) -> CellVolumes:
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
    volume = np.zeros(n)
    present = np.zeros(n, bool)
    reach = np.zeros(n, bool)
    if isinstance(dom, PeriodicBox):
        bounds = tuple((0.0, L) for L in dom.lengths)
        cells = _run_voro(_wrap(packing.positions, dom.lengths), radii, bounds,
                          (True, True, True), with_vertices=False)
        ids = np.fromiter((c["id"] for c in cells), np.int64, len(cells))
        volume[ids] = np.fromiter((c["volume"] for c in cells), np.float64, len(cells))
        present[ids] = True
        near = np.zeros(n, bool)
        margin = 0.0
        total = dom.volume
    elif isinstance(dom, (Box, Cylinder)):
        bounds = dom.bounds()
        cells = _run_voro(packing.positions, radii, bounds, (False, False, False),
                          with_vertices=True)
        ids = np.fromiter((c["id"] for c in cells), np.int64, len(cells))
        volume[ids] = np.fromiter((c["volume"] for c in cells), np.float64, len(cells))
        present[ids] = True
        nvert = np.fromiter((len(c["vertices"]) for c in cells), np.int64, len(cells))
        verts = np.fromiter(itertools.chain.from_iterable(
            itertools.chain.from_iterable(c["vertices"] for c in cells)), np.float64,
            3 * int(nvert.sum())).reshape(-1, 3)
        vdist = dom.distance_to_boundary(verts)
        starts = np.concatenate([[0], np.cumsum(nvert)[:-1]])
        has = nvert > 0
        mind = np.full(len(cells), np.inf)
        mind[has] = np.minimum.reduceat(vdist, starts[has])
        scale = max(b[1] - b[0] for b in bounds)
        reach[ids] = mind <= 1e-9 * scale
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
