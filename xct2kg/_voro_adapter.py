"""The one place that calls pyvoro2's private compiled core (voro++).

Why private: the public ``pyvoro2.compute`` spends about three quarters of its time in a
pure-Python near-duplicate scan that :meth:`xct2kg.packing.Packing.check` already does with a
k-d tree (measured: 150,000 periodic cells, 13.6 s of 21.9 s). The price is a dependency on
an internal signature, so it is confined here:

- :data:`PYVORO2_REQUIREMENT` is the range this adapter is written for; it must match the pin
  in ``pyproject.toml`` (``tests/test_voro_adapter.py`` checks both, and checks every call
  path here against the public ``pyvoro2.compute`` on the same points).
- :func:`tessellate` is the only function that touches ``pyvoro2.api._require_core`` and the
  per-cell dicts it returns; everything else in xct2kg gets numpy arrays.
"""

from __future__ import annotations

import gc
import itertools
from operator import itemgetter

import numpy as np

__all__ = ["PYVORO2_REQUIREMENT", "Cells", "tessellate"]

#: pyvoro2 versions whose ``_core.compute_box_{standard,power}`` signature this adapter uses.
PYVORO2_REQUIREMENT = ">=0.8,<0.9"
_MIN, _BELOW = (0, 8), (0, 9)

#: Particles per voro++ computational block (its own recommendation is ~5-8).
PARTICLES_PER_BLOCK = 5.0


class Cells:
    """Per-point output of :func:`tessellate` (numpy arrays in the input order).

    Attributes
    ----------
    volume : (n,) float64
        Cell volume (0 where voro++ returned no cell).
    present : (n,) bool
        Whether voro++ returned a cell for the point.
    vertices : (m, 3) float64 or None
        When requested: all cell vertices, one block per cell, blocks in voro++'s order.
    block_ids, block_starts, block_counts : (k,) int64 or None
        Per vertex block: the point it belongs to, where it starts in ``vertices`` and how
        many vertices it has (reduce per cell with ``np.minimum.reduceat(x, block_starts)``
        over blocks with ``block_counts > 0``).
    """

    __slots__ = ("volume", "present", "vertices", "block_ids", "block_starts",
                 "block_counts")

    def __init__(self, volume, present, vertices=None, block_ids=None, block_starts=None,
                 block_counts=None):
        self.volume = volume
        self.present = present
        self.vertices = vertices
        self.block_ids = block_ids
        self.block_starts = block_starts
        self.block_counts = block_counts


def _version_tuple(text: str) -> tuple[int, ...]:
    out = []
    for part in text.split(".")[:3]:
        digits = "".join(itertools.takewhile(str.isdigit, part))
        out.append(int(digits or 0))
    return tuple(out)


def _core():
    try:
        import pyvoro2
        from pyvoro2 import api
    except Exception as exc:  # pragma: no cover - install problem
        raise ImportError(f"the voro++ backend (pyvoro2) is unavailable: {exc}") from exc
    v = _version_tuple(getattr(pyvoro2, "__version__", "0"))
    if not (_MIN <= v[:2] < _BELOW):  # pragma: no cover - guarded by the pin
        raise ImportError(f"pyvoro2 {pyvoro2.__version__} is installed; xct2kg's voro++ "
                          f"adapter needs pyvoro2{PYVORO2_REQUIREMENT}")
    return api._require_core()


def blocks_for(lengths, n) -> tuple[int, int, int]:
    """voro++ block grid for ``n`` points in a box of side ``lengths``."""
    spacing = (float(np.prod(lengths)) * PARTICLES_PER_BLOCK / max(n, 1)) ** (1.0 / 3.0)
    return tuple(max(1, int(round(L / spacing))) for L in lengths)


def tessellate(points, radii, bounds, periodic, *, with_vertices=False) -> Cells:
    """Voronoi (``radii is None``) or Laguerre cells of ``points`` in the box ``bounds``.

    Parameters
    ----------
    points : (n, 3) float64
        Inside ``bounds`` (periodic axes: wrapped into them by the caller).
    radii : (n,) float64 or None
        Laguerre (power) weights as radii, or None for the plain Voronoi tessellation.
    bounds : ((x0, x1), (y0, y1), (z0, z1))
    periodic : (bool, bool, bool)
        Per axis; non-periodic axes are plain walls that clip the cells.
    with_vertices : bool
        Also return the vertices of every cell (slow: voro++ hands them over as Python lists).

    Returns
    -------
    Cells
    """
    core = _core()
    pts = np.ascontiguousarray(points, dtype=np.float64)
    n = pts.shape[0]
    bnds = tuple((float(a), float(b)) for a, b in bounds)
    blocks = blocks_for([b - a for a, b in bnds], n)
    ids = np.arange(n, dtype=np.int32)
    opts = (bool(with_vertices), False, False)
    per = tuple(bool(p) for p in periodic)
    rr = None if radii is None else np.ascontiguousarray(radii, dtype=np.float64)
    # voro++ hands back one dict per cell: with the cyclic garbage collector on, those
    # allocations trigger full collections of the whole heap (117,661 cells: 0.3 of 2.6
    # CPU-s). The dicts hold no cycles and are freed here by reference counting.
    gc_was_on = gc.isenabled()
    gc.disable()
    cells = None
    try:
        if rr is None:
            cells = core.compute_box_standard(pts, ids, bnds, blocks, per, 8, opts)
        else:
            cells = core.compute_box_power(pts, ids, rr, bnds, blocks, per, 8, opts)
        return _arrays(cells, n, with_vertices)
    finally:
        del cells
        if gc_was_on:
            gc.enable()


def _arrays(cells, n, with_vertices) -> Cells:
    """:class:`Cells` from voro++'s per-cell dicts."""
    m = len(cells)
    cid = np.fromiter(map(itemgetter("id"), cells), np.int64, m)
    volume = np.zeros(n)
    present = np.zeros(n, bool)
    volume[cid] = np.fromiter(map(itemgetter("volume"), cells), np.float64, m)
    present[cid] = True
    if not with_vertices:
        return Cells(volume, present)
    counts = np.fromiter((len(c["vertices"]) for c in cells), np.int64, m)
    vertices = np.fromiter(itertools.chain.from_iterable(
        itertools.chain.from_iterable(c["vertices"] for c in cells)), np.float64,
        3 * int(counts.sum())).reshape(-1, 3)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    return Cells(volume, present, vertices, cid, starts, counts)
