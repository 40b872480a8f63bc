"""Which cells of a bounded sample to analyse: boundary distances, free surface, margin.

Cells near a container wall, the floor or a free surface are not like the bulk: beads layer
against a wall, and the loose top of a pile has large cells. :func:`select_sample` picks the
boundary margin from the data:

- :func:`boundary_distances`: distance of every bead centre (in bead diameters ``d``) to each
  boundary group -- ``side`` (cylinder wall or the four lateral box faces), ``floor`` (lowest
  z) and ``top`` (the lower of the domain's top and the free surface);
- :func:`free_surface_height`: the pile's free surface, where the horizontally averaged solid
  fraction of the beads (exact sphere slices, central region only, smoothed over 0.5 d)
  drops to half its bulk value -- not the highest bead, which may be a lone bead on top;
- :func:`phi_profiles`: the local packing fraction ``sum Vs / sum V`` of the cells in bins of
  distance to each boundary group (cells at least :data:`GUARD_D` from the other groups);
- :func:`margin_scan`: ``k`` of the cells at least ``m`` from every boundary, for ``m`` on a
  grid, with a paired Poisson bootstrap (the same resampling weights at every margin, so the
  spread of ``k(m) - k(m')`` is known, not only each interval);
- :func:`choose_margin`: the smallest margin beyond which ``k(m)`` agrees with ``k`` at the
  deepest margin within :data:`Z_FLAT` standard deviations of their paired difference, *and*
  every boundary's phi profile agrees with its plateau within :data:`Z_FLAT` standard errors.

Periodic boxes have no boundary: margin 0, every cell used.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import kgamma as kg
from .packing import Cylinder, Packing
from .voronoi import CellVolumes

__all__ = [
    "GUARD_D",
    "STEP_D",
    "Z_FLAT",
    "apply_margin",
    "boundary_distances",
    "choose_margin",
    "free_surface_height",
    "margin_scan",
    "phi_profiles",
    "select_sample",
]

#: Distance from the other boundary groups of the cells in a boundary's phi profile (d).
GUARD_D = 3.0
#: Agreement criterion, in standard deviations, for "flat within noise". Three, not two:
#: a scan makes some 25 correlated k comparisons and ~30 phi bins, and at 2 sigma one of
#: them fails by chance in most samples (seen on cuts of periodic LS packings).
Z_FLAT = 3.0
#: Margin grid step and phi-profile bin width for the flatness test (d).
STEP_D = 0.25
PROFILE_BIN_D = 0.5
#: Deepest margin considered: the largest grid margin keeping this many cells (and a fifth).
MIN_CELLS = 300
MAX_MARGIN_D = 6.0
#: Depth beyond the deepest boundary-reaching cell where cells may still be cut by a
#: neighbour outside the sample (d).
SHADOW_D = 0.5
#: Margin used when a sample is too small for a scan (fewer than MIN_CELLS cells).
FALLBACK_MARGIN_D = 2.0


def _lateral(packing: Packing, pos: np.ndarray) -> np.ndarray:
    dom = packing.domain
    if isinstance(dom, Cylinder):
        return dom.radius - np.hypot(pos[:, 0] - dom.center[0], pos[:, 1] - dom.center[1])
    lo, hi = np.asarray(dom.lower), np.asarray(dom.upper)
    return np.minimum(pos[:, :2] - lo[:2], hi[:2] - pos[:, :2]).min(axis=1)


def _z_range(packing: Packing) -> tuple[float, float]:
    dom = packing.domain
    if isinstance(dom, Cylinder):
        return dom.z_min, dom.z_max
    return dom.lower[2], dom.upper[2]


def free_surface_height(packing: Packing, diameter: float, *, bin_d: float = 0.05):
    """Height of the free surface of the pile (packing units), or None if not found.

    The solid fraction ``phi(z)`` of horizontal slabs is computed from exact sphere slices of
    the non-wall beads whose centres lie at least 2 d inside the lateral boundary, per unit
    area of that central region, and smoothed over 0.5 d. Its bulk value is the median over
    the middle of the pile (centre heights between the 25th and 60th percentile); the
    surface is the highest ``z`` where the smoothed ``phi(z)`` is still half the bulk value
    (linear interpolation). For a sample cut flat at the top, this is the top bead centres.

    Returns
    -------
    dict or None
        ``z`` (packing units), ``bulk_phi``, ``z_grid`` and ``phi`` (the smoothed profile),
        ``highest_bead_top``; None for periodic boxes or too few beads.
    """
    if packing.periodic:
        return None
    d = float(diameter)
    loose = ~np.asarray(packing.wall, bool)
    pos = packing.positions[loose]
    r = np.asarray(packing.radii)[loose]
    if not np.any(r > 0):
        r = np.full(pos.shape[0], 0.5 * d)
    lat = _lateral(packing, pos)
    inner = lat >= 2.0 * d
    if inner.sum() < 20:
        return None
    dom = packing.domain
    if isinstance(dom, Cylinder):
        area = np.pi * max(dom.radius - 2.0 * d, 0.0) ** 2
    else:
        area = float(np.prod(np.maximum(np.subtract(dom.upper[:2], dom.lower[:2]) - 4 * d, 0)))
    if not area > 0:
        return None
    zc, rr = pos[inner, 2], r[inner]
    width = bin_d * d
    edges = np.arange(zc.min() - rr.max() - width, zc.max() + rr.max() + 2 * width, width)
    # each sphere adds to the ~2 r / width bins it spans only (a dense beads x bins table was
    # 4.5 GB for the 150,000-bead run); exact volume between consecutive edges, summed per bin
    span = int(np.ceil(2.0 * rr.max() / width)) + 2
    first = np.floor((zc - rr - edges[0]) / width).astype(np.int64)
    idx = np.minimum(first[:, None] + np.arange(span + 1), len(edges) - 1)
    t = np.clip(edges[idx] - zc[:, None], -rr[:, None], rr[:, None])
    cum = np.pi * (rr[:, None] ** 2 * t - t**3 / 3.0)
    solid = np.bincount(idx[:, :-1].ravel(), weights=np.diff(cum, axis=1).ravel(),
                        minlength=len(edges))[:len(edges) - 1]
    phi = solid / (area * width)
    nk = max(1, round(0.5 / bin_d))
    phi_s = np.convolve(phi, np.ones(nk) / nk, mode="same")
    z = 0.5 * (edges[1:] + edges[:-1])
    lo_q, hi_q = np.quantile(zc, [0.25, 0.60])
    mid = (z >= lo_q) & (z <= hi_q)
    if not mid.any():
        return None
    bulk = float(np.median(phi_s[mid]))
    above = np.flatnonzero(phi_s >= 0.5 * bulk)
    if not above.size or bulk <= 0:
        return None
    i = int(above[-1])
    zs = float(z[i])
    if i + 1 < z.size and phi_s[i] != phi_s[i + 1]:
        zs = float(z[i] + (phi_s[i] - 0.5 * bulk) / (phi_s[i] - phi_s[i + 1]) * width)
    return {"z": zs, "bulk_phi": bulk, "z_grid": z, "phi": phi_s,
            "highest_bead_top": float((pos[:, 2] + r).max())}


def boundary_distances(packing: Packing, diameter: float, surface_z: float | None = None):
    """Distance of every bead centre to each boundary group, in bead diameters.

    Parameters
    ----------
    packing : Packing
        Box or cylinder domain (periodic: an empty dict).
    diameter : float
        Bead diameter in packing units.
    surface_z : float, optional
        Free-surface height (packing units); the top boundary is the lower of it and the
        domain's top.

    Returns
    -------
    dict of str to (N,) float64
        ``side``, ``floor``, ``top`` (negative above the free surface).
    """
    if packing.periodic:
        return {}
    pos = packing.positions
    z0, z1 = _z_range(packing)
    top = z1 if surface_z is None else min(z1, float(surface_z))
    d = float(diameter)
    return {"side": _lateral(packing, pos) / d, "floor": (pos[:, 2] - z0) / d,
            "top": (top - pos[:, 2]) / d}


def _ratio_phi(vs, v):
    sv = v.sum()
    phi = vs.sum() / sv
    se = np.sqrt(np.sum((vs - phi * v) ** 2)) / sv
    return float(phi), float(se)


def phi_profiles(dist: dict, eligible: np.ndarray, vs: np.ndarray, volume: np.ndarray, *,
                 bin_d: float = PROFILE_BIN_D, guard: float = GUARD_D, max_d: float = 12.0):
    """Local packing fraction against distance to each boundary group.

    For boundary group ``b`` the profile uses the eligible cells at least ``guard`` d from
    every other group, in bins of ``bin_d`` of the distance to ``b`` (from 0 to ``max_d``).
    Per bin: ``phi = sum Vs / sum V``, its standard error (delta method), the cell count.

    Returns
    -------
    dict of str to dict
        Per group: ``edges`` (d), ``phi``, ``se``, ``n`` (arrays, one per bin; ``nan`` for
        bins with fewer than 30 cells).
    """
    out = {}
    for b, db in dist.items():
        others = [dist[o] for o in dist if o != b]
        sel = eligible & np.all([o >= guard for o in others], axis=0) if others else eligible
        edges = np.arange(0.0, max_d + 1e-9, bin_d)
        phi = np.full(edges.size - 1, np.nan)
        se = np.full(edges.size - 1, np.nan)
        n = np.zeros(edges.size - 1, np.int64)
        idx = np.digitize(db[sel], edges) - 1
        vs_s, v_s = vs[sel], volume[sel]
        for i in range(edges.size - 1):
            m = idx == i
            n[i] = int(m.sum())
            if n[i] >= 30:
                phi[i], se[i] = _ratio_phi(vs_s[m], v_s[m])
        out[b] = {"edges": edges, "phi": phi, "se": se, "n": n}
    return out


def margin_scan(volume, vmin, dist_min, eligible, *, step: float = STEP_D,
                n_boot: int = 200, seed: int = 0, min_cells: int = MIN_CELLS,
                max_margin: float = MAX_MARGIN_D):
    """``k`` of the cells at least ``m`` d from every boundary, for ``m = 0, step, ...``.

    The grid stops at the largest margin keeping ``max(min_cells, n0/5)`` cells (``n0`` at
    margin 0) or at ``max_margin``. Intervals come from a Poisson bootstrap whose weights are
    shared by all margins, so ``boot[:, i] - boot[:, j]`` is the bootstrap distribution of
    ``k(m_i) - k(m_j)``.

    Returns
    -------
    dict
        ``margins`` (d), ``k``, ``k_lo``, ``k_hi`` (95 % percentile interval), ``n``, and
        ``boot`` (n_boot, n_margins).
    """
    y_all = np.asarray(volume, np.float64) - np.asarray(vmin, np.float64)
    sel = eligible & np.isfinite(dist_min)
    y = y_all[sel]
    dd = dist_min[sel]
    order = np.argsort(-dd, kind="stable")
    y, dd = y[order], dd[order]
    n0 = int((dd >= 0).sum())
    margins = []
    m = 0.0
    floor_n = max(min_cells, n0 // 5)
    while m <= max_margin + 1e-9:
        if int((dd >= m).sum()) < floor_n:
            break
        margins.append(round(m, 6))
        m += step
    margins = np.array(margins)
    if margins.size == 0:
        return {"margins": margins, "k": np.array([]), "k_lo": np.array([]),
                "k_hi": np.array([]), "n": np.array([], np.int64),
                "boot": np.empty((n_boot, 0))}
    counts = np.array([int((dd >= mm).sum()) for mm in margins])
    ks = np.array([kg.k_moment(y[:c], 0.0) for c in counts])
    rng = np.random.default_rng(seed)
    boot = np.empty((n_boot, margins.size))
    per = max(1, int(2e6 // max(y.size, 1)))
    for s in range(0, n_boot, per):
        b = min(per, n_boot - s)
        w = rng.poisson(1.0, size=(b, y.size)).astype(np.float64)
        s0 = np.cumsum(w, axis=1)[:, counts - 1]
        s1 = np.cumsum(w * y, axis=1)[:, counts - 1]
        s2 = np.cumsum(w * y * y, axis=1)[:, counts - 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            mean = s1 / s0
            var = s2 / s0 - mean**2
            boot[s:s + b] = np.where(var > 0, mean**2 / var, np.inf)
    lo, hi = np.quantile(boot, [0.025, 0.975], axis=0)
    return {"margins": margins, "k": ks, "k_lo": lo, "k_hi": hi, "n": counts, "boot": boot}


def _first_flat(ok: np.ndarray) -> int:
    """Index of the first entry from which every later entry is True (len if none)."""
    bad = np.flatnonzero(~ok)
    return 0 if bad.size == 0 else int(bad[-1]) + 1


def choose_margin(scan: dict, profiles: dict, *, clipped_to: float | None = None,
                  z: float = Z_FLAT) -> dict:
    """Smallest margin beyond which ``k(m)`` and the phi profiles are flat within noise.

    ``k``: margin ``m_i`` passes if ``|k(m_i) - k(m_j)| <= z * sd(k_b(m_i) - k_b(m_j))`` for
    every deeper grid margin ``m_j`` (paired bootstrap: nearby margins share most cells, so
    their difference is tight and a drift is seen wherever it starts); ``m_k`` is the first
    margin from which all deeper ones pass; ``m_ref`` is the deepest margin of the scan.
    Phi: for each boundary group the plateau is
    the cells beyond ``m_ref`` from it; a bin passes if it agrees with the plateau within
    ``z`` combined standard errors; ``m_b`` is the first bin edge from which every bin up to
    ``m_ref`` passes. The margin is the largest of ``m_k`` and the ``m_b``, on the scan grid.

    Returns
    -------
    dict
        ``margin_d``, ``converged`` (False when only the deepest margin passes), ``reason``
        (one sentence), ``k_flat_from_d``, ``phi_flat_from_d`` (per group), ``reference_d``.
    """
    m = scan["margins"]
    if m.size == 0:
        return {"margin_d": FALLBACK_MARGIN_D, "converged": False,
                "reason": f"margin {FALLBACK_MARGIN_D:g} d: too few cells (< {MIN_CELLS}) to "
                          "choose a margin from the data", "k_flat_from_d": None,
                "phi_flat_from_d": {}, "reference_d": None, "clipped_cells_to_d": None}
    ref = m[-1]
    boot = scan["boot"]
    k = scan["k"]
    ok_k = np.ones(m.size, bool)
    for i in range(m.size - 1):
        sd = np.std(boot[:, i:i + 1] - boot[:, i + 1:], axis=0)
        ok_k[i] = bool(np.all(np.abs(k[i] - k[i + 1:]) <= z * sd))
    i_k = _first_flat(ok_k)
    m_k = float(m[min(i_k, m.size - 1)])
    phi_from = {}
    for b, prof in profiles.items():
        e, phi, se = prof["edges"], prof["phi"], prof["se"]
        plateau = (e[:-1] >= ref) & np.isfinite(phi)
        if not plateau.any():
            phi_from[b] = None
            continue
        w = 1.0 / se[plateau] ** 2
        p_ref = float(np.sum(w * phi[plateau]) / w.sum())
        se_ref = float(np.sqrt(1.0 / w.sum()))
        inside = (e[:-1] < ref) & np.isfinite(phi)
        ok = np.ones(inside.size, bool)
        ok[inside] = np.abs(phi[inside] - p_ref) <= z * np.sqrt(se[inside] ** 2 + se_ref**2)
        ok = ok[e[:-1] < ref]
        i = _first_flat(ok)
        phi_from[b] = float(e[i]) if i < ok.size else float(ref)
    cands = [m_k] + [v for v in phi_from.values() if v is not None]
    if clipped_to is not None and np.isfinite(clipped_to):
        cands.append(float(clipped_to) + SHADOW_D)
    target = max(cands)
    margin = float(m[np.searchsorted(m, target - 1e-9)]) if target <= ref else float(ref)
    converged = margin < ref
    parts = [(f"k(m) is flat within {z:g} sigma (paired bootstrap, up to {ref:g} d) from "
              f"{m_k:g} d")]
    for b, v in phi_from.items():
        if v is not None:
            parts.append(f"local phi vs distance to the {_NAMES[b]} is flat from {v:g} d")
    if clipped_to is not None and np.isfinite(clipped_to):
        parts.append(f"no cell beyond {clipped_to:.2f} d reaches the boundary (+{SHADOW_D:g} d "
                     "for cells that may miss a neighbour outside)")
    reason = (f"margin {margin:g} d: " + "; ".join(parts) +
              ("" if converged else " (not converged: only the deepest margin passes; "
               "the sample may be too small)"))
    return {"margin_d": margin, "converged": bool(converged), "reason": reason,
            "k_flat_from_d": m_k, "phi_flat_from_d": phi_from, "reference_d": float(ref),
            "clipped_cells_to_d": None if clipped_to is None else float(clipped_to)}


_NAMES = {"side": "side wall", "floor": "floor", "top": "top / free surface"}


def apply_margin(cells: CellVolumes, dist_min: np.ndarray, margin: float) -> CellVolumes:
    """``cells`` with the cells closer than ``margin`` d to a boundary flagged
    ``near_boundary`` (and the others un-flagged), ``margin`` recorded."""
    reason = np.array(cells.reason, copy=True)
    near = reason == "near_boundary"
    reason[near] = ""
    free = reason == ""
    reason[free & ~(dist_min >= margin)] = "near_boundary"
    used = reason == ""
    for a in (reason, used):
        a.setflags(write=False)
    return dataclasses.replace(cells, reason=reason, used=used, margin=float(margin))


def select_sample(packing: Packing, cells: CellVolumes, vmin, vs, *,
                  margin: float | None = None, n_boot: int = 200, seed: int = 0) -> dict:
    """Free surface, distances, profiles, margin scan and the chosen margin of a sample.

    Parameters
    ----------
    packing : Packing
    cells : CellVolumes
        From :func:`xct2kg.voronoi.cell_volumes` (any margin: it is recomputed here).
    vmin, vs : (N,) arrays
        Per-cell ``Vmin`` and ``Vs`` (packing units cubed), as the statistics use them.
    margin : float, optional
        The user's margin (d); default chosen by :func:`choose_margin`.

    Returns
    -------
    dict
        ``cells`` (the re-flagged :class:`CellVolumes`), ``dist_min`` (d), ``distances``,
        ``surface`` (from :func:`free_surface_height`), ``profiles``, ``scan``, ``choice``.
    """
    if packing.periodic:
        return {"cells": cells, "dist_min": None, "distances": {}, "surface": None,
                "profiles": {}, "scan": None,
                "choice": {"margin_d": 0.0, "converged": True,
                           "reason": "periodic box: no boundary, every cell used"}}
    d = cells.diameter
    surface = free_surface_height(packing, d)
    dist = boundary_distances(packing, d, None if surface is None else surface["z"])
    dist_min = np.minimum.reduce(list(dist.values()))
    eligible = (cells.reason == "") | (cells.reason == "near_boundary")
    profiles = phi_profiles(dist, eligible, vs, cells.volume)
    scan = margin_scan(cells.volume, vmin, dist_min, eligible, n_boot=n_boot, seed=seed)
    clipped = np.isin(cells.reason, ("cell_reaches_boundary", "empty_cell")) & \
        np.isfinite(dist_min)
    clipped_to = float(dist_min[clipped].max()) if clipped.any() else None
    choice = choose_margin(scan, profiles, clipped_to=clipped_to)
    if margin is not None:
        choice = {**choice, "auto_margin_d": choice["margin_d"], "margin_d": float(margin),
                  "reason": f"margin {margin:g} d given by the user (--margin); the data "
                            f"suggest {choice['margin_d']:g} d: {choice['reason']}"}
    out_cells = apply_margin(cells, dist_min, choice["margin_d"])
    return {"cells": out_cells, "dist_min": dist_min, "distances": dist, "surface": surface,
            "profiles": profiles, "scan": scan, "choice": choice}

