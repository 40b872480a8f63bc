"""The container of a poured packing from the image: tube axis and inner radius, floor, and
the free surface of the pile.

A scan of beads in a tube shows the tube as a third grey phase between void and grain (PMMA
~0.4 of the glass contrast). Along z every voxel column inside the tube passes through some
void, and every column within the tube wall passes through wall material only (beads are
brighter), so a low percentile over z of the normalised image is ~void inside the cavity,
~wall in the wall ring and ~void again outside: the inner edge of that ring is the inner
surface of the tube, found along rays from the axis at the half level and fitted by a
circle. The floor is the same idea along z: a low percentile of each slice inside the
cavity is ~wall in the floor slab and ~void in the pile. The free surface is where the
grain fraction of the slices falls to half of the bulk value (the pile, not its highest
bead). Axis parallel to z (a tilted tube is not modelled). Lengths in voxels, arrays
``(z, y, x)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..stack import read_block

__all__ = ["Container", "find_container"]

_PCT = 1.0       # percentile over z (and per slice) that sees the void between beads
_N_RAYS = 180
_CHUNK_BYTES = 1 << 27  # float32 working set per block (the volume is read block by block)


@dataclass(frozen=True)
class Container:
    """A tube found in the image (voxels of the volume, axis parallel to z).

    Attributes
    ----------
    center_yx : (float, float)
        Axis position (y, x).
    radius : float
        Inner radius of the tube.
    outer_radius : float
        Outer radius of the tube wall (NaN where the wall's outer edge is not in view).
    z_min : float
        Top of the floor (or the bottom face of the volume, -0.5, if no floor is in view).
    z_max : float
        Free surface of the pile (or the top face, ``nz - 0.5``, if the pile fills it).
    floor_found : bool
    radius_rms : float
        RMS distance of the edge points from the fitted circle.
    n_edge_points : int
    """

    center_yx: tuple
    radius: float
    outer_radius: float
    z_min: float
    z_max: float
    floor_found: bool
    radius_rms: float
    n_edge_points: int

    def to_cylinder(self):
        """:class:`~xct2kg.packing.Cylinder` in the packing's x, y, z voxel coordinates."""
        from ..packing import Cylinder

        return Cylinder((self.center_yx[1], self.center_yx[0]), self.radius, self.z_min,
                        self.z_max)

    def to_dict(self) -> dict:
        return {"center_yx": [float(v) for v in self.center_yx], "radius": self.radius,
                "outer_radius": self.outer_radius, "z_min": self.z_min, "z_max": self.z_max,
                "floor_found": self.floor_found, "radius_rms": self.radius_rms,
                "n_edge_points": self.n_edge_points}


def _threads() -> int:
    """Threads of the block loops: as many as numba's (``NUMBA_NUM_THREADS``)."""
    import numba

    return max(1, numba.get_num_threads())


def _block_len(n, bytes_per_item):
    """Items (rows or slices, of ``bytes_per_item`` float32 bytes each) per block: at most
    :data:`_CHUNK_BYTES` per block and thread, and at least one block per thread."""
    nt = _threads()
    per = max(1, _CHUNK_BYTES // (nt * bytes_per_item))
    return max(1, min(per, -(-n // nt)))


def _each(fn, starts):
    """``fn(start)`` for every block start, on :func:`_threads` threads (numpy's partition,
    percentile and array loops release the GIL; each block writes its own rows of the
    output, and every statistic is per row or per column: the same bits as one thread)."""
    starts = list(starts)
    nt = min(len(starts), _threads())
    if nt > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(nt) as ex:
            list(ex.map(fn, starts))
    else:
        for v in starts:
            fn(v)


def _fit_circle(y, x):
    """Least-squares circle (cy, cx, r) through points: algebraic start, geometric polish."""
    from scipy.optimize import least_squares

    A = np.c_[2 * y, 2 * x, np.ones_like(y)]
    sol, *_ = np.linalg.lstsq(A, y * y + x * x, rcond=None)
    cy, cx = sol[0], sol[1]
    r = math.sqrt(max(sol[2] + cy * cy + cx * cx, 1e-9))

    def res(p):
        return np.hypot(y - p[0], x - p[1]) - p[2]

    p = least_squares(res, [cy, cx, r], loss="soft_l1", f_scale=0.5).x
    return float(p[0]), float(p[1]), float(p[2])


def _ray_edges(proj, cy, cx, rmax, mid):
    """First up-crossing of ``mid`` beyond ``0.3 rmax`` (inner edge of the ring), the
    following down-crossing (outer edge) and the ring's peak value between them, along rays
    from (cy, cx); NaN where absent."""
    from scipy.ndimage import map_coordinates

    step = 0.25
    r = np.arange(0.0, rmax, step)
    th = np.linspace(0, 2 * np.pi, _N_RAYS, endpoint=False)
    yy = cy + np.sin(th)[:, None] * r
    xx = cx + np.cos(th)[:, None] * r
    prof = map_coordinates(proj, [yy, xx], order=1, mode="nearest")
    inner = np.full(_N_RAYS, np.nan)
    outer = np.full(_N_RAYS, np.nan)
    peak = np.full(_N_RAYS, np.nan)
    i0 = int(0.3 * rmax / step)
    for a in range(_N_RAYS):
        p = prof[a]
        up = np.nonzero((p[i0:-1] < mid) & (p[i0 + 1:] >= mid))[0]
        if not up.size:
            continue
        k = i0 + up[0]
        inner[a] = r[k] + step * (mid - p[k]) / (p[k + 1] - p[k])
        dn = np.nonzero((p[k + 1:-1] >= mid) & (p[k + 2:] < mid))[0]
        if dn.size:
            j = k + 1 + dn[0]
            outer[a] = r[j] + step * (p[j] - mid) / (p[j] - p[j + 1])
            peak[a] = float(p[k:j + 1].max())
    return th, inner, outer, peak


def find_container(volume, centres, diameter, levels, *, wall_level=None):
    """Find the tube, the floor and the free surface of a poured packing.

    Parameters
    ----------
    volume : (nz, ny, nx) array
        The scan (any numeric dtype).
    centres : (N, 3) array
        Detected grain centres z, y, x (voxels): the first guess of the axis and radius.
    diameter : float
        Bead diameter, voxels.
    levels : (void, grain)
        Grey levels of void and grain in the volume's units.
    wall_level : float, optional
        Normalised grey of the tube material (0 void, 1 grain); default measured from the
        ring.

    Returns
    -------
    Container or None
        None where no tube wall is seen (fewer than half of the rays find the ring, or the
        circle does not fit the edge points to within 1.5 voxels RMS).
    """
    vol = volume if hasattr(volume, "shape") and hasattr(volume, "__getitem__") else \
        np.asarray(volume)
    nz, ny, nx = vol.shape
    b, a = (float(v) for v in levels)
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    c = c[np.all(np.isfinite(c), axis=1)]
    if len(c) < 10 or not (math.isfinite(a - b) and a - b > 0) or not diameter > 0:
        return None
    d = float(diameter)
    zlo = int(max(0, math.floor(np.percentile(c[:, 0], 5))))
    zhi = int(min(nz, math.ceil(np.percentile(c[:, 0], 95)) + 1))
    if zhi - zlo < 3:
        return None
    k = max(0, int(round(_PCT / 100 * (zhi - zlo))) - 1)
    proj = np.empty((ny, nx), np.float32)
    by = _block_len(ny, 4 * (zhi - zlo) * nx)

    def one_rows(y0):  # blocks of rows: bounded memory on a memory-mapped stack
        blk = read_block(vol, np.s_[zlo:zhi, y0:y0 + by], np.float32)
        proj[y0:y0 + by] = np.partition(blk, k, axis=0)[k]

    _each(one_rows, range(0, ny, by))
    proj = np.nan_to_num((proj - np.float32(b)) * np.float32(1.0 / (a - b)))
    cy, cx = np.median(c[:, 1]), np.median(c[:, 2])
    rho = np.hypot(c[:, 1] - cy, c[:, 2] - cx)
    r_guess = float(np.percentile(rho, 99)) + 0.5 * d
    rmax = min(1.6 * r_guess, math.hypot(ny, nx))
    inside = proj[np.hypot(*np.meshgrid(np.arange(ny) - cy, np.arange(nx) - cx,
                                       indexing="ij")) < 0.5 * r_guess]
    low = float(np.median(inside)) if inside.size else 0.0
    result = None
    for _ in range(3):
        if wall_level is None:
            # the wall level: the peak of the ring on each ray (a thin wall, blurred, has no
            # plateau: a value taken at a fixed depth into it halves the edge's level)
            th, inner, outer, peak = _ray_edges(proj, cy, cx, rmax, low + 0.15)
            ok = np.isfinite(peak)
            if ok.sum() < _N_RAYS // 2:
                return None
            wl = float(np.median(peak[ok]))
        else:
            wl = float(wall_level)
        if wl - low < 0.08:
            return None
        th, inner, outer, _ = _ray_edges(proj, cy, cx, rmax, 0.5 * (low + wl))
        ok = np.isfinite(inner)
        if ok.sum() < max(_N_RAYS // 2, 10):
            return None
        py, px = cy + np.sin(th[ok]) * inner[ok], cx + np.cos(th[ok]) * inner[ok]
        ncy, ncx, r = _fit_circle(py, px)
        resid = np.hypot(py - ncy, px - ncx) - r
        good = np.abs(resid) < max(3 * 1.4826 * np.median(np.abs(resid)), 0.5)
        ncy, ncx, r = _fit_circle(py[good], px[good])
        rms = float(np.sqrt(np.mean((np.hypot(py[good] - ncy, px[good] - ncx) - r) ** 2)))
        moved = math.hypot(ncy - cy, ncx - cx)
        cy, cx = ncy, ncx
        okout = np.isfinite(outer)
        r_out = float(np.median(outer[okout])) if okout.sum() > _N_RAYS // 2 else float("nan")
        result = (cy, cx, r, rms, int(good.sum()), r_out, wl)
        if moved < 0.05:
            break
    cy, cx, r, rms, npts, r_out, wl = result
    if rms > 1.5:
        return None
    z_min, floor = _floor(vol, cy, cx, r, b, a, low, wl)
    z_max = _free_surface(vol, cy, cx, r, b, a, d, z_min)
    return Container(center_yx=(cy, cx), radius=r, outer_radius=r_out, z_min=z_min,
                     z_max=z_max, floor_found=floor, radius_rms=rms, n_edge_points=npts)


def _slice_stat(vol, cy, cx, r, b, a, fn):
    """``fn`` of the normalised voxels of every slice within radius ``r`` of the axis,
    (nz,) array; read in z blocks (bounded memory); NaN for an empty disc."""
    nz, ny, nx = vol.shape
    y0, y1 = max(0, int(cy - r) - 1), min(ny, int(cy + r) + 2)
    x0, x1 = max(0, int(cx - r) - 1), min(nx, int(cx + r) + 2)
    yy, xx = np.meshgrid(np.arange(y0, y1) - cy, np.arange(x0, x1) - cx, indexing="ij")
    m = np.hypot(yy, xx) < r
    out = np.full(nz, np.nan)
    if not m.any():
        return out
    bz = _block_len(nz, 4 * m.size)

    def one_slab(z0):
        blk = read_block(vol, np.s_[z0:z0 + bz, y0:y1, x0:x1], np.float32)[:, m]
        out[z0:z0 + bz] = fn((blk - np.float32(b)) * np.float32(1.0 / (a - b)))

    _each(one_slab, range(0, nz, bz))
    return out


def _floor(vol, cy, cx, r, b, a, low, wl):
    """Top of the floor slab: the highest z of the lowest run of slices whose low
    percentile inside the cavity is at the wall level; (-0.5, False) if none."""
    prof = _slice_stat(vol, cy, cx, r - 1.0, b, a,
                       lambda v: np.percentile(v, _PCT, axis=1))
    if not np.isfinite(prof).all():
        return -0.5, False
    mid = 0.5 * (low + wl)
    above = prof >= mid
    if not above.any():
        return -0.5, False
    k = int(np.nonzero(above)[0][0])
    while k + 1 < len(prof) and above[k + 1]:
        k += 1
    if k + 1 >= len(prof):
        return -0.5, False
    # down-crossing between slice k and k + 1
    z = k + (prof[k] - mid) / max(prof[k] - prof[k + 1], 1e-9)
    return float(z), True


def _free_surface(vol, cy, cx, r, b, a, d, z_min):
    """Height where the grain fraction of the slices inside the cavity falls to half of its
    bulk value (scanning down from the top); ``nz - 0.5`` if it never does."""
    nz = vol.shape[0]
    frac = _slice_stat(vol, cy, cx, r - 0.5 * d, b, a, lambda v: (v > 0.5).mean(axis=1))
    if not np.isfinite(frac).all():
        return float(nz - 0.5)
    z0 = max(0, int(math.ceil(z_min)) + int(2 * d))
    body = frac[z0:]
    if body.size < 3:
        return float(nz - 0.5)
    bulk = float(np.median(body[: max(3, body.size // 2)]))
    half = 0.5 * bulk
    k = nz - 1
    if frac[k] >= half:
        return float(nz - 0.5)
    while k > z0 and frac[k] < half:
        k -= 1
    # crossing between slice k (>= half) and k + 1 (< half)
    return float(k + (frac[k] - half) / max(frac[k] - frac[k + 1], 1e-9))
