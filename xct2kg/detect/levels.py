"""Input validation, grey levels, and the mask of what the sphere model cannot explain.

:func:`validate_volume` refuses volumes and diameters detection cannot use;
:func:`normalise` maps the volume to void 0, grain 1 from the two main peaks of its histogram
(a third, smaller phase such as a container wall is ignored); :func:`unmodelled_mask` marks
the voxels a fitted model leaves unexplained (a wall, a floor, debris). Arrays ``(z, y, x)``,
lengths in voxels.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from .model import render_model
from .sample_stats import SampleStats

__all__ = ["validate_volume", "field_of_view", "normalise", "unmodelled_mask", "level_field",
           "apply_level_field", "RADIUS_SHELLS", "SHELL_FIT"]

#: :func:`unmodelled_mask`: the largest radius change, over the radius, that a grain's own
#: shell of residual is taken out with before the threshold (a radius CV of 3 % puts 1 in
#: 20 grains beyond 6 %; 10 % leaves a wall, floor or debris next to a grain in the mask).
RADIUS_SHELLS = 0.1

#: :func:`unmodelled_mask`: a grain's radius shell is taken out only where it explains at
#: least this fraction (squared correlation) of the smoothed residual on the shell. A radius
#: mismatch does: 0.53-0.79 (10-90 %) for the grains off by more than 3 % at d = 20, blur 1,
#: SNR 15, CV 3 %. A point spread the model lacks does not: 0.24-0.34 on a CT scan blurred
#: 1.6 / 0.8 voxels along z / in-plane, 0.18-0.25 at the tube wall of an isotropic one, whose
#: masks stay as they were.
SHELL_FIT = 0.45


def _slabs(n0, n1, n2, target=4_000_000):
    """z ranges of about ``target`` voxels each (bounded temporaries)."""
    step = max(1, int(target // max(1, n1 * n2)))
    return [(z0, min(n0, z0 + step)) for z0 in range(0, n0, step)]


def validate_volume(volume, diameter=None) -> None:
    """Raise :class:`InputError` for volumes and diameters detection cannot use.

    Checks: 3-D, at least 8 voxels along every axis, a real numeric dtype, every voxel
    finite, not constant; ``3 <= diameter <= min(shape) / 3`` voxels. The value checks read
    the whole volume once, ``_SCAN_BYTES`` at a time (a memmap is not loaded whole);
    integer volumes skip the finiteness scan, and a strided sample with contrast ends the
    constancy check early. Near-constant volumes (contrast in fewer than 0.2 % of the
    voxels) are refused by :func:`normalise`.
    """
    vol = volume
    if vol.ndim != 3:
        raise InputError(f"need a 3-D volume, got {vol.ndim}-D with shape {vol.shape}")
    if min(vol.shape) < 8:
        raise InputError(f"volume {vol.shape} is too small (need at least 8 voxels per axis)")
    if vol.dtype.kind not in "iufb":
        raise InputError(f"volume dtype {vol.dtype} is not numeric")
    if diameter is not None and diameter != "auto":
        try:
            d = float(diameter)
        except (TypeError, ValueError):
            raise InputError(f"diameter {diameter!r} is not a number of voxels") from None
        if not np.isfinite(d) or d < 3.0:
            raise InputError(f"diameter {diameter} voxels is below 3: too few voxels per bead")
        if d > min(vol.shape) / 3.0:
            raise InputError(f"diameter {d:g} voxels exceeds a third of the smallest volume "
                             f"dimension {min(vol.shape)}")
    _check_values(vol)


_SCAN_BYTES = 64 << 20


def _check_values(vol) -> None:
    """Every voxel finite (float dtypes) and the volume not constant, slab by slab."""
    nz = vol.shape[0]
    plane = max(1, int(np.prod(vol.shape[1:])) * vol.dtype.itemsize)
    step = max(1, _SCAN_BYTES // plane)
    floating = vol.dtype.kind == "f"
    probe = np.asarray(vol[::max(1, nz // 8), ::4, ::4])
    contrast = probe.size > 0 and probe.min() != probe.max() and (
        not floating or bool(np.isfinite(probe).all()))
    if contrast and not floating:
        return
    lo = hi = None
    for z0 in range(0, nz, step):
        blk = np.asarray(vol[z0:z0 + step])
        if floating and not np.isfinite(blk).all():
            bad = np.argwhere(~np.isfinite(blk))[0]
            raise InputError(f"the volume contains NaN or infinite values (first at z, y, x = "
                             f"{z0 + bad[0]}, {bad[1]}, {bad[2]})")
        if not contrast:
            bmin, bmax = blk.min(), blk.max()
            lo = bmin if lo is None else min(lo, bmin)
            hi = bmax if hi is None else max(hi, bmax)
    if not contrast and lo == hi:
        raise InputError(f"the volume is constant (every voxel is {lo}): no contrast between "
                         f"grains and void")


def field_of_view(volume, *, min_fraction: float = 0.002, max_fraction: float = 0.95):
    """The constant region outside the reconstruction circle (or any constant padding).

    A CT reconstruction is 0 (or another constant) outside the circle the detector saw;
    that region is no grey phase. It is found as the voxels exactly equal to the most
    frequent value on the volume's faces, in 6-connected components that touch a face.

    Parameters
    ----------
    volume : (nz, ny, nx) array
    min_fraction : float
        Below this fraction of the voxels no region is reported (returns None).
    max_fraction : float
        Above it the volume holds almost no data: :class:`InputError`.

    Returns
    -------
    outside : (nz, ny, nx) bool or None
        True outside the field of view; None when there is no such region.
    """
    from ._kernels import _face_flood

    vol = volume
    faces = np.concatenate([np.asarray(f).ravel() for f in (
        vol[0], vol[-1], vol[:, 0], vol[:, -1], vol[:, :, 0], vol[:, :, -1])])
    vals, counts = np.unique(faces, return_counts=True)
    v0 = vals[np.argmax(counts)]
    if counts.max() < min_fraction * faces.size:
        return None
    const = np.empty(vol.shape, bool)
    for z0, z1 in _slabs(*vol.shape):
        np.equal(vol[z0:z1], v0, out=const[z0:z1])
    if const.mean() < min_fraction:
        return None
    # the components of label(const) that touch a face, by a flood fill from the faces
    outside = _face_flood(const)
    del const
    frac = float(outside.mean())
    if frac < min_fraction:
        return None
    if frac > max_fraction:
        raise InputError(f"{100 * frac:.1f} % of the volume is one constant value "
                         f"({v0}) connected to its faces: no field of view to detect in")
    return outside


def normalise(volume, *, levels=None, sample: int = 2_000_000, outside=None):
    """Map the volume to void 0, grain 1 from the two main peaks of its histogram.

    Each level is the mode of its side of the Otsu threshold; when the two modes lie
    closer than a fifth of the 0.1-99.9 percentile range (small beads, whose partial-volume
    voxels fill the histogram between the phases), the medians of the two Otsu classes.

    Parameters
    ----------
    volume : (nz, ny, nx) array, any integer or float dtype
    levels : (void, grain), optional
        Known grey levels; skip the histogram.
    sample : int
        Number of voxels (strided) used for the histogram.
    outside : (nz, ny, nx) bool, optional
        Voxels outside the field of view (:func:`field_of_view`): left out of the
        histogram and set to the mean normalised grey of the field of view, a neutral value
        for the correlation (the fit must leave them out: ``refine(exclude=outside)``).

    Returns
    -------
    norm : (nz, ny, nx) float32
        ``(volume - void) / (grain - void)``.
    void, grain : float
        The grey levels found, in the volume's units.

    Raises
    ------
    InputError
        Constant or non-finite image (every voxel is checked, with or without ``levels``),
        non-finite levels, or no two-phase histogram.
    """
    from scipy.ndimage import gaussian_filter1d

    vol = np.asarray(volume)
    if vol.dtype.kind == "f":  # every voxel, also when the levels are given
        for z0, z1 in _slabs(*vol.shape):
            if not np.isfinite(vol[z0:z1]).all():
                raise InputError("the volume contains NaN or infinite values")
    if levels is None:
        inside = None if outside is None else ~outside
        step = max(1, int(((vol.size if inside is None else inside.sum()) / sample) ** (1 / 3)))
        sub = vol[::step, ::step, ::step]
        if inside is not None:
            sub = sub[inside[::step, ::step, ::step]]
        # the sample's statistics as numpy gives them on it as float64 (integer volumes:
        # from the counts of its values, without the float64 copy)
        st = SampleStats(sub)
        del sub
        if st.size < 64:
            raise InputError("too few voxels inside the field of view for a histogram")
        lo, hi = st.percentile([0.1, 99.9])
        if not hi > lo:
            raise InputError("the volume is constant (no contrast between grains and void)")
        from skimage.filters import threshold_otsu

        nb = 256
        hist, edges = st.histogram(nb, (lo, hi))
        if np.count_nonzero(hist) < 2:  # e.g. a handful of voxels: nothing for Otsu to split
            raise InputError("no two-phase histogram: cannot tell grains from void")
        centres_h = 0.5 * (edges[1:] + edges[:-1])
        sm = gaussian_filter1d(hist.astype(np.float64), 1.5)
        # Otsu splits void from grain; each level is the mode of its side (a third, smaller
        # phase such as a container wall does not move the modes)
        t = threshold_otsu(hist=(hist, centres_h))
        below = centres_h < t
        if below.sum() < 2 or (~below).sum() < 2:
            raise InputError("no two-phase histogram: cannot tell grains from void")
        out = []
        for n_side, side in enumerate((below, ~below)):
            idx = np.flatnonzero(side)
            i = int(idx[np.argmax(sm[idx])])
            if n_side == 0 and i == idx[-1]:
                # no void peak (small, blurred pores): the 1st percentile, refined later by
                # the fit of the grey levels
                out.append(float(st.percentile(1.0)))
                continue
            off = 0.0
            if 0 < i < nb - 1:  # parabolic refinement of the mode
                y0, y1, y2 = sm[i - 1], sm[i], sm[i + 1]
                den = y0 - 2 * y1 + y2
                if den < 0:
                    off = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
            out.append(centres_h[i] + off * (edges[1] - edges[0]))
        void, grain = (float(v) for v in out)
        if not grain - void > 0.2 * (hi - lo):
            # the modes do not stand apart (small beads: partial volume fills the histogram
            # between them): the medians of the two Otsu classes, refined by the fit
            void = st.median_where(t)
            grain = st.median_where(t, above=True)
        if not grain > void:
            raise InputError("no two-phase histogram: cannot tell grains from void")
    else:
        void, grain = (float(v) for v in levels)
        if not (np.isfinite(void) and np.isfinite(grain)):
            raise InputError(f"grey levels must be finite, got void {void}, grain {grain}")
        if grain == void:
            raise InputError("grain and void levels are equal")
    norm = np.empty(vol.shape, np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # non-finite results raise below
        np.subtract(vol, void, out=norm, casting="unsafe")
        norm *= np.float32(1.0 / (grain - void))
    if vol.dtype.kind not in "iub" and not np.isfinite(norm).all():
        # the whole volume, also when the levels are given (the chunked path) or the
        # sample missed the bad voxels; float64 values beyond float32's range land here too
        raise InputError("the volume contains NaN or infinite values (or values beyond "
                         "float32's range)")
    if outside is not None and outside.any():
        fill = float(norm[~outside].mean(dtype=np.float64))
        norm[outside] = np.float32(fill)
    return norm, void, grain


def _gauss_weights(sigma: float, truncate: float = 4.0):
    """Half weights (centre first) of ``scipy.ndimage.gaussian_filter``'s kernel for
    ``sigma`` (its own formula: the same bits), or None when scipy would not take the
    symmetric path (never for a Gaussian)."""
    radius = int(truncate * float(sigma) + 0.5)
    x = np.arange(-radius, radius + 1)
    phi = np.exp(-0.5 / (float(sigma) * float(sigma)) * x ** 2)
    phi = (phi / phi.sum())[::-1]
    if not np.array_equal(phi[radius:], phi[radius::-1]):
        return None
    return np.ascontiguousarray(phi[radius:])


def _gaussian_nearest(r, sigma: float):
    """In place ``gaussian_filter(r, sigma, output=r, mode="nearest")`` of a float32 array:
    numba, parallel, the same bits (tests/test_detect_serial_kernels.py)."""
    fw = _gauss_weights(sigma)
    if fw is None or r.dtype != np.float32 or not r.flags.c_contiguous or float(sigma) <= 0:
        from scipy.ndimage import gaussian_filter

        return gaussian_filter(r, sigma, output=r, mode="nearest")
    from ._kernels import _gauss_nearest_f32

    return _gauss_nearest_f32(r, fw)


def _grow(mask, grow: int):
    """``binary_dilation(mask, iterations=grow)`` (numba for ``grow >= 1``: the cost of the
    True voxels instead of ``grow`` passes over the volume; scipy's repeat-until-stable for
    ``grow < 1``)."""
    if grow >= 1:
        from ._kernels import _dilate_cross

        return _dilate_cross(np.ascontiguousarray(mask, dtype=bool), int(grow))
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask, iterations=grow)


def unmodelled_mask(norm, fit, *, level: float = 0.12, smooth: float = 1.5, grow: int = 2,
                    min_fraction: float = 0.02, min_grains: float = 1.0, outside=None,
                    model=None, radius_shells: float = RADIUS_SHELLS,
                    shell_fit: float = SHELL_FIT):
    """Voxels the sphere model cannot explain (a container wall or floor, debris).

    The residual of the fit, in units of the contrast, smoothed by a Gaussian of ``smooth``
    voxels (noise drops ~20x), above ``level`` in magnitude, dilated by ``grow`` voxels.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume (:func:`normalise`).
    fit : :class:`~xct2kg.detect.fit.Fit`
        The fit whose model is subtracted.
    outside : (nz, ny, nx) bool, optional
        Outside the field of view: residual taken as 0 (the caller excludes it anyway).
    model : (nz, ny, nx) float32, optional
        The fit's sphere sum ``S`` of its live grains (levels 0 and 1), as
        :func:`~xct2kg.detect.model.render_model` draws it: used instead of drawing the model
        slab by slab (the same bits; the detector draws it once for this mask and for
        :func:`level_field`).
    min_fraction : float
        At least this fraction of bad voxels: all of them are masked.
    min_grains : float
        Under ``min_fraction``: a connected structure (6-connected bad voxels) is masked
        when it holds at least ``min_grains`` grain volumes ``4/3 pi R^3`` of voxels and a
        quarter of one deeper than ``R + 2 smooth + 1`` inside the field of view and the
        volume's faces.
    radius_shells : float
        Before the threshold, each grain's own radius mismatch is taken out of the residual:
        the least-squares radius change ``dR`` of the grain alone on its shell
        ``|r - R| < 3 s`` (neighbours ignored), at most ``radius_shells R`` either way, and
        ``dR dP/dR`` subtracted. A polydisperse packing fitted with one common radius leaves
        a shell of residual at each grain's edge, ``dR`` times the edge's slope (``1 / (s
        sqrt(2 pi))``); at d = 20, blur 1 and a radius CV of 3 % that is over ``level`` at
        the larger and smaller grains, and 8.4 % of the voxels of a packing with no
        container were masked (the final fit, its grains cut by the mask, did not converge).
        A wall, floor or debris is not a grain's shell and stays. 0 turns it off.
    shell_fit : float
        Only the shells that explain at least this fraction of the grain's smoothed residual
        on the shell (the squared correlation of ``dP/dR`` with it) are taken out: a residual
        of another shape (a point spread the model lacks, long in z; a wall next to the
        grain) is left to the mask.

    Returns
    -------
    unmodelled : (nz, ny, nx) bool
        True for a voxel the model leaves unexplained, dilated by ``grow``. With at least
        ``min_fraction`` bad voxels, all of them (as always). Under it, only the deep
        structures of ``min_grains``: a tube wall is under 2 % of a large cross-section (a
        paper-size scan, or a y-x tile of it that holds the wall's arc); it went unmasked
        there and biased the common radius by -0.26 %. What is left in are the caps of
        grains cut by the faces or the edge of the field of view, too thin to detect (within
        about R of them): masking them lowers the RMS centre error near the faces (e.g.
        0.0013 -> 0.0009 d at d = 20) but, being chosen from the residual, biases the radii
        by +0.1 to +0.4 %.
    """
    from scipy.ndimage import binary_erosion, label

    nz = norm.shape[0]
    cen = fit.centres[fit.alive]
    rad = fit.radii[fit.alive]
    halo = int(math.ceil(4 * smooth)) + 1
    step = max(16, int(4e6 // max(1, norm.shape[1] * norm.shape[2])))  # ~16 MB slabs
    bad = np.zeros(norm.shape, bool)
    inv = np.float32(1.0 / (fit.grain - fit.void))

    def residual(a0, a1):
        """The fit's residual on rows a0..a1-1, in units of the contrast (0 outside)."""
        if model is None:
            near = (cen[:, 0] > a0 - rad - 6 * fit.s) & (cen[:, 0] < a1 + rad + 6 * fit.s)
            shifted = cen[near] - np.array([a0, 0.0, 0.0])
            r = render_model((a1 - a0,) + norm.shape[1:], shifted, rad[near], fit.s,
                             levels=(fit.void, fit.grain))
        else:  # render_model's levels, in its float32 operations
            r = model[a0:a1] * np.float32(fit.grain - fit.void)
            r += np.float32(fit.void)
        np.subtract(norm[a0:a1], r, out=r)
        r *= inv
        if outside is not None:
            r[outside[a0:a1]] = 0.0
        return r

    dR = None
    if radius_shells > 0 and len(cen):
        from ._kernels import _shell_subtract, _shell_sums

        c64 = np.ascontiguousarray(cen, dtype=np.float64)
        r64 = np.ascontiguousarray(rad, dtype=np.float64)
        num, den, gs, ss = (np.zeros(len(cen)) for _ in range(4))
        for z0 in range(0, nz, step):
            z1 = min(nz, z0 + step)
            a0, a1 = max(0, z0 - halo), min(nz, z1 + halo)
            r = residual(a0, a1)
            rs = r.copy()
            _gaussian_nearest(rs, smooth)
            skip = np.zeros(r.shape, bool) if outside is None else \
                np.ascontiguousarray(outside[a0:a1])
            _shell_sums(r, rs, a0, z0, z1, c64, r64, float(fit.s), skip, num, den, gs, ss)
            del r, rs, skip
        ok = den > 0
        dR = np.where(ok, num / np.where(ok, den, 1.0), 0.0)
        np.clip(dR, -radius_shells * r64, radius_shells * r64, out=dR)
        fits = ok & (ss > 0)
        corr2 = np.zeros(len(cen))
        corr2[fits] = gs[fits] ** 2 / (den[fits] * ss[fits])
        dR[corr2 < shell_fit] = 0.0
    for z0 in range(0, nz, step):          # slab by slab: no full-volume temporaries
        z1 = min(nz, z0 + step)
        a0, a1 = max(0, z0 - halo), min(nz, z1 + halo)
        r = residual(a0, a1)
        if dR is not None:
            _shell_subtract(r, a0, c64, r64, float(fit.s), dR)
            if outside is not None:
                r[outside[a0:a1]] = 0.0
        _gaussian_nearest(r, smooth)
        bad[z0:z1] = np.abs(r[z0 - a0:z1 - a0]) > level
        del r
    if bad.mean() >= min_fraction:
        return _grow(bad, grow)
    if not bad.any():
        return bad
    lab, n = label(bad)
    r_med = float(np.median(rad)) if len(rad) else 1.0
    v_grain = 4.0 / 3.0 * math.pi * r_med ** 3
    big = np.bincount(lab.ravel()) >= min_grains * v_grain
    big[0] = False
    if big.any():
        inside = np.ones(norm.shape, bool) if outside is None else ~np.asarray(outside, bool)
        depth = int(math.ceil(r_med + 2.0 * smooth)) + 1
        deep = binary_erosion(inside, iterations=depth, border_value=0)
        big &= np.bincount(lab[deep], minlength=n + 1) >= 0.25 * v_grain
        del deep, inside
    if not big.any():
        bad[...] = False
        return bad
    keep = big[lab]
    del lab
    return _grow(keep, grow)



def _block_edges(n, block):
    """Start indices of blocks of about ``block`` voxels covering ``range(n)``."""
    nb = max(1, int(round(n / block)))
    return np.linspace(0, n, nb + 1).round().astype(int)


def _interp_matrix(n, edges):
    """(n, nb) linear interpolation weights from block centres to voxel centres."""
    cen = 0.5 * (edges[1:] + edges[:-1]) - 0.5
    nb = cen.size
    W = np.zeros((n, nb))
    if nb == 1:
        W[:, 0] = 1.0
        return W
    x = np.clip(np.arange(n, dtype=np.float64), cen[0], cen[-1])
    k = np.clip(np.searchsorted(cen, x, side="right") - 1, 0, nb - 2)
    f = (x - cen[k]) / (cen[k + 1] - cen[k])
    W[np.arange(n), k] = 1.0 - f
    W[np.arange(n), k + 1] = f
    return W


#: z blocks of :func:`level_field` summed at once (parallel; each holds 6 float64 planes)
_LEVEL_GROUP = 4


def _level_block_sums(norm, model, exclude, suspect, edges):
    """(6, nbz, nby, nbx) block sums of :func:`level_field`: ``w``, ``w S``, ``w S^2``,
    ``w I``, ``w I S`` (``w`` = not ``exclude``) and the ``suspect`` count, float64, in the
    order (and bits) of numpy's sums of the float64 slabs (z, then y, then x)."""
    from ._kernels import _level_row_sums

    iz, iy, ix = (e[:-1] for e in edges)
    sums = np.zeros((6, iz.size, iy.size, ix.size))
    none = np.zeros((0, 0, 0), np.bool_)
    keep = none if exclude is None else ~np.asarray(exclude, bool)
    sus = none if suspect is None else np.ascontiguousarray(suspect, dtype=bool)
    # the z sums of w, w S, w S^2, w I, w I S and the suspect count per z block (one pass,
    # _LEVEL_GROUP z blocks at a time: bounded memory), then the blocks in y and x
    norm32 = np.ascontiguousarray(norm, dtype=np.float32)
    model32 = np.ascontiguousarray(model, dtype=np.float32)
    ez = np.ascontiguousarray(edges[0], dtype=np.int64)
    for g0 in range(0, iz.size, _LEVEL_GROUP):
        rows = _level_row_sums(norm32, model32, keep, sus, ez[g0:g0 + _LEVEL_GROUP + 1])
        for kz in range(rows.shape[0]):
            for q in range(6 if suspect is not None else 5):
                sums[q, g0 + kz] = np.add.reduceat(np.add.reduceat(rows[kz, q], iy, 0), ix, 1)
        del rows
    return sums


def level_field(norm, model, exclude=None, *, suspect=None, block: float = 24.0,
                smooth: float = 0.6, min_spread: float = 0.02, max_suspect: float = 0.03):
    """Slowly varying grey levels (cupping, radial and z drifts) on a coarse grid.

    In each block of about ``block`` voxels the normalised volume is regressed on the
    fitted model's sphere sum ``S`` (0 void, 1 grain): ``norm ~ b + (a - b) S``, a linear
    least-squares fit per block over the voxels not excluded. Blocks with too few voxels or
    too little spread of ``S`` are filled by weighted Gaussian smoothing (``smooth``
    blocks), which also regularises the others.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume.
    model : (nz, ny, nx) float32
        The fitted sphere sum ``S`` (:func:`~xct2kg.detect.model.render_model` with levels
        (0, 1)).
    exclude : (nz, ny, nx) bool, optional
        Voxels to leave out (outside the field of view, an unmodelled phase).
    suspect : (nz, ny, nx) bool, optional
        Voxels of an unmodelled phase (:func:`unmodelled_mask`, a container wall): blocks
        where more than ``max_suspect`` of the voxels are suspect get no levels of their own
        (the blur tail of a wall reaches beyond its mask and would lift the void level);
        the smoothing fills them from their neighbours.
    block : float
        Block size, voxels (about two bead diameters is a good choice).

    Returns
    -------
    field : dict
        ``void`` and ``grain`` coarse grids (float64, shape of the block grid), ``edges``
        (three arrays of block boundaries, voxels), ``weight`` (per block), ``mean`` (the
        weighted mean void and grain levels) and ``spread`` (max - min of the grain level,
        the void level and the contrast, normalised units, over the full blocks clear of
        the volume faces when there are at least 8, else over all).
    """
    from scipy.ndimage import gaussian_filter

    edges = [_block_edges(n, block) for n in norm.shape]
    sums = _level_block_sums(norm, model, exclude, suspect, edges)
    n, sS, sSS, sI, sIS, nsus = sums
    var = sSS - sS**2 / np.maximum(n, 1)
    ok = (n > 0.05 * block**3) & (var > min_spread * np.maximum(n, 1)) & \
        (nsus <= max_suspect * _block_volumes(edges))
    D = np.where(ok, (sIS - sS * sI / np.maximum(n, 1)) / np.where(ok, var, 1.0), 0.0)
    b = np.where(ok, (sI - D * sS) / np.maximum(n, 1), 0.0)
    a = b + D
    wgt = np.where(ok, var, 0.0)
    if not ok.any():
        return None
    sm = lambda x: gaussian_filter(x, smooth, mode="nearest")  # noqa: E731
    ws = sm(wgt)
    good = ws > 1e-12 * wgt.max()
    if not good.all():
        ws = np.where(good, ws, 1.0)
    a_s = np.where(good, sm(wgt * a) / ws, np.nan)
    b_s = np.where(good, sm(wgt * b) / ws, np.nan)
    # blocks no smoothing reached (a large hole): the weighted mean
    a_s[~good] = float((wgt * a).sum() / wgt.sum())
    b_s[~good] = float((wgt * b).sum() / wgt.sum())
    # the spread over full blocks clear of the volume faces (caps of grains cut by a face,
    # too thin to detect, shift the levels of face blocks: no drift), else over all
    full = ok & (n >= 0.9 * _block_volumes(edges))
    inner = np.zeros_like(full)
    inner[tuple(slice(1, -1) if m > 2 else slice(None) for m in full.shape)] = True
    sel = full & inner if (full & inner).sum() >= 8 else ok
    aa, bb = a_s[sel], b_s[sel]
    spread = {"grain": float(aa.max() - aa.min()), "void": float(bb.max() - bb.min()),
              "contrast": float((aa - bb).max() - (aa - bb).min()), "n_blocks": int(sel.sum())}
    wm = wgt / wgt.sum()
    return {"void": b_s, "grain": a_s, "edges": edges, "weight": wgt, "spread": spread,
            "mean": (float((wm * b_s).sum()), float((wm * a_s).sum()))}


def _block_volumes(edges):
    """Voxel count of every block of a grid given its edges."""
    dz, dy, dx = (np.diff(e).astype(np.float64) for e in edges)
    return dz[:, None, None] * dy[None, :, None] * dx[None, None, :]


def apply_level_field(norm, field, outside=None, *, shift: bool = True):
    """Flatten ``norm`` in place by a :func:`level_field`: ``(norm - b(x)) / (a(x) - b(x))``.

    With ``shift=False`` only the scale, ``norm / (a(x) - b(x))``: an image of differences
    in the volume's grey units (a correction subtracted from it) brought to the flattened
    volume's units, so that adding it back to the flattened volume gives the flattened
    uncorrected one.

    The coarse grids are interpolated linearly between block centres (constant beyond the
    outer ones), slab by slab. Voxels ``outside`` the field of view are reset to the new
    mean of the field of view (neutral for the correlation).
    """
    nz, ny, nx = norm.shape
    Wz, Wy, Wx = (_interp_matrix(n, e) for n, e in zip(norm.shape, field["edges"]))
    # contract y and x first: (Bz, ny, nx)
    tb = np.einsum("yj,xk,ijk->iyx", Wy, Wx, field["void"])
    ta = np.einsum("yj,xk,ijk->iyx", Wy, Wx, field["grain"])
    # per z: linear interpolation, at most two blocks weigh in (numba, parallel over z)
    if norm.dtype == np.float32 and norm.flags.c_contiguous:
        from ._kernels import _apply_levels

        _apply_levels(norm, np.ascontiguousarray(Wz), np.ascontiguousarray(tb),
                      np.ascontiguousarray(ta), bool(shift))
    else:
        for z in range(nz):
            nzw = np.flatnonzero(Wz[z])
            bz = sum(Wz[z, j] * tb[j] for j in nzw)
            az = sum(Wz[z, j] * ta[j] for j in nzw)
            inv = (1.0 / np.maximum(az - bz, 1e-3)).astype(np.float32)
            if shift:
                norm[z] -= bz.astype(np.float32)
            norm[z] *= inv
    if shift and outside is not None and outside.any():
        norm[outside] = np.float32(norm[~outside].mean(dtype=np.float64))
    return norm
