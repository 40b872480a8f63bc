"""Ring artefacts of a CT scan, measured on the fit's residual and taken out of the image.

A detector pixel whose gain the flat field does not correct adds a constant to one column
of every projection of its row; filtered back projection turns that into a ring about the
rotation axis, at the pixel's distance from it, one voxel or two wide. Over 180 deg of
parallel rays (or a fan rebinned to them) a pixel on one side of the axis draws half a
ring and its mirror pixel the other half, so a slice carries two independent half-ring
patterns, split by the line through the axis along the detector at the first angle; over
360 deg the two halves agree. Each detector row has its own gains: the pattern changes
from slice to slice.

:func:`ring_field` measures the pattern of each slice as the mean of the fit's residual
(image minus model) in thin annuli about the centre of the field of view, for each half of
the slice; the split's orientation is the one (of eight) that explains the most of it. Two
things other than rings also put a mean in an annulus: the noise of its voxels, and model
errors that line up with the axis (beads in layers about it, a centred tube). Each
annulus' mean therefore loses its average over a few voxels of radius (a ring is a pixel
wide), and is shrunk by the Wiener factor the data give, per group of radii: the ring's
variance from the slice-to-slice changes of the means of the annulus' even and odd sectors
(which share the ring but not the noise, while a model error changes slowly along z), over
the variance of the means. The halves' common part is trusted at most as much as their
difference (a 180 deg scan's two half rings are independent; a model error shared by both
halves is not). :func:`subtract_ring_field` takes the shrunk pattern, interpolated in
radius, out of the image.

What it assumes: slice-wise reconstruction about the centre of the reconstruction circle
(the field of view the detector found), as :mod:`.beamhardening` does. Arrays
``(z, y, x)``, lengths in voxels, the field in the units of the image it was measured on.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["RING_BIN", "RING_SECTORS", "MIN_RING_GAIN", "MAX_EXCLUDED", "RADIAL_SCALE",
           "ring_field", "subtract_ring_field"]

#: width of the annuli, voxels (a ring is one or two voxels wide)
RING_BIN = 0.5
#: angular sectors of the measurement: the half-ring split is looked for at each of their
#: boundaries, and the even and odd ones give the shrinkage
RING_SECTORS = 16
#: the field is subtracted when it takes at least this fraction of the residual's variance
#: in the annuli it was measured on (after the shrinkage: noise alone gives ~0)
MIN_RING_GAIN = 0.005
#: annuli where the median slice has more than this fraction of its voxels excluded (a
#: masked tube wall crosses them) are left alone, with their neighbours within a voxel.
#: Measured on the pour (d = 12, tube centred on the axis): the glued wall beads' annuli
#: (26-38 % masked) had a residual mean of their own, 0.020-0.031 of the contrast, against
#: a true ring RMS of 0.0078 there; interior annuli are under 1 % masked
MAX_EXCLUDED = 0.1
#: the annuli means less their Gaussian average over this many voxels of radius: the FBP's
#: ramp leaves a detector's gain errors mostly at short radial scales, the layers of beads
#: about the axis are a diameter apart. Chosen on the linearised centre shift that the ring
#: error left causes at the true beads (d = 12): 2 / 3 / 4 / 6 / 8 voxels gave 0.00058 /
#: 0.00054 / 0.00052 / 0.00051 / 0.00051 d on the pour in its 17 d tube (0.00066 d without
#: the correction), 0.00058 / 0.00059 / 0.00062 / 0.00066 / 0.00069 d on the small pour in
#: its 8 d tube (0.00061 d without: its annuli carry the layers' model errors)
RADIAL_SCALE = 4.0
#: radius groups (voxels) with one shrinkage factor each (noise and ring both fall with
#: the radius, roughly as 1 / radius, so the factor changes slowly)
_GROUP_EDGES = (0.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0, np.inf)
#: annuli means over fewer voxels than this are not used
_MIN_COUNT = 4


@njit(cache=True, nogil=True)
def _plane(n1, n2, cy, cx, inv_w, nsec):
    """Each voxel's radius about ``(cy, cx)`` in annulus widths, and its sector (the same
    in every slice: computed once)."""
    u = np.empty((n1, n2))
    sec = np.empty((n1, n2), np.int64)
    tw = nsec / (2.0 * math.pi)
    for j in range(n1):
        dy = j - cy
        for i in range(n2):
            dx = i - cx
            u[j, i] = math.sqrt(dy * dy + dx * dx) * inv_w
            t = int((math.atan2(dy, dx) + math.pi) * tw)
            sec[j, i] = t if t < nsec else nsec - 1
    return u, sec


@njit(cache=True, nogil=True, parallel=True)
def _ring_sums(norm, model, b, a, excl, use_excl, u, sec, nbin, nsec):
    """Per slice, sector and annulus: sum of ``norm - (b + (a - b) model)`` and count; per
    slice the sum of its squares (``u``, ``sec`` from :func:`_plane`)."""
    n0, n1, n2 = norm.shape
    sums = np.zeros((n0, nsec, nbin))
    cnt = np.zeros((n0, nsec, nbin))
    sq = np.zeros(n0)
    c = a - b
    for k in prange(n0):
        for j in range(n1):
            for i in range(n2):
                if use_excl and excl[k, j, i]:
                    continue
                q = int(u[j, i])
                if q >= nbin:
                    continue
                r = norm[k, j, i] - (b + c * model[k, j, i])
                sums[k, sec[j, i], q] += r
                cnt[k, sec[j, i], q] += 1.0
                sq[k] += r * r
    return sums, cnt, sq


@njit(cache=True, nogil=True, parallel=True)
def _ring_subtract(norm, field, skip, use_skip, u, sec, nsec, first, sign):
    """``norm -= sign * field`` interpolated linearly between annulus centres; the half of
    a voxel is that of its sector (sectors ``first .. first + nsec / 2 - 1`` are half 0)."""
    n0, n1, n2 = norm.shape
    nbin = field.shape[2]
    half = nsec // 2
    for k in prange(n0):
        for j in range(n1):
            for i in range(n2):
                if use_skip and skip[k, j, i]:
                    continue
                v = u[j, i] - 0.5
                if v < 0.0:
                    v = 0.0
                q = int(v)
                if q >= nbin - 1:
                    continue
                t = v - q
                h = 0 if (sec[j, i] - first) % nsec < half else 1
                norm[k, j, i] -= sign * ((1.0 - t) * field[k, h, q] + t * field[k, h, q + 1])


def _halves(sums, cnt, first):
    """Sums and counts of the two halves (sectors ``first .. first + n/2 - 1`` and the
    rest): ``(n0, 2, nbin)`` each."""
    nsec = sums.shape[1]
    idx = (np.arange(nsec) - first) % nsec < nsec // 2
    s = np.stack([sums[:, idx].sum(1), sums[:, ~idx].sum(1)], axis=1)
    n = np.stack([cnt[:, idx].sum(1), cnt[:, ~idx].sum(1)], axis=1)
    return s, n


def ring_field(norm, model, levels, *, centre_yx, exclude=None, radius=None,
               bin_width: float = RING_BIN, n_sectors: int = RING_SECTORS,
               outside=None, max_excluded: float = MAX_EXCLUDED,
               radial_scale: float = RADIAL_SCALE, symmetric_cap: bool = True) -> dict:
    """Measure the ring pattern of every slice on the residual of a fitted model.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        The (normalised) volume.
    model : (nz, ny, nx) float32
        The fit's occupancy (0 void, 1 grain; :func:`~.model.render_model` without levels).
    levels : (void, grain)
        The fit's grey levels: the residual is ``norm - (void + (grain - void) model)``.
    centre_yx : (float, float)
        The rotation axis, voxels (the centre of the reconstruction circle).
    exclude : (nz, ny, nx) bool, optional
        Voxels left out (outside the field of view, masked phases).
    radius : float, optional
        Largest radius measured, voxels (default: the slice's corner).
    bin_width : float
        Width of the annuli, voxels.
    n_sectors : int
        Angular sectors (a multiple of 4).
    outside : (ny, nx) bool, optional
        The slices' region outside the field of view (for :data:`MAX_EXCLUDED`).
    max_excluded : float
        Annuli whose median slice has more than this fraction of its voxels in
        ``exclude`` (a masked wall crosses them) get no field, nor do their neighbours
        within a voxel.
    radial_scale : float
        The annuli means less their Gaussian average over this many voxels of radius
        (0: none).
    symmetric_cap : bool
        Trust the halves' common part at most as much as their difference (180 deg scans).

    Returns
    -------
    dict
        ``field`` ``(nz, 2, nbin)`` float64: the shrunk annulus means of each half, in the
        units of ``norm``; ``first_sector`` (the first sector of half 0; the split line
        is at ``first_sector * 2 pi / n_sectors - pi`` from the +x axis), ``bin_width``,
        ``n_sectors``, ``centre_yx``; ``shrink`` (the factors of the halves' mean and half
        difference in each radius group, with ``group_edges``), ``gain`` (the fraction of
        the residual's sum of squares over the measured voxels that the field takes out),
        ``n_voxels``, ``rms`` (RMS of the field over the voxels it was measured on, units
        of ``norm``).
    """
    if n_sectors < 4 or n_sectors % 4:
        raise ValueError(f"n_sectors must be a multiple of 4, got {n_sectors}")
    n0, n1, n2 = norm.shape
    cy, cx = float(centre_yx[0]), float(centre_yx[1])
    if radius is None:
        radius = math.hypot(max(cy, n1 - 1 - cy), max(cx, n2 - 1 - cx))
    nbin = max(2, int(math.ceil(radius / bin_width)) + 1)
    use = exclude is not None
    ex = np.ascontiguousarray(exclude) if use else np.zeros((1, 1, 1), np.bool_)
    b, a = float(levels[0]), float(levels[1])
    u, sec = _plane(n1, n2, cy, cx, 1.0 / bin_width, int(n_sectors))
    sums, cnt, sq = _ring_sums(np.ascontiguousarray(norm, np.float32),
                               np.ascontiguousarray(model, np.float32), b, a, ex, use, u, sec,
                               nbin, int(n_sectors))
    if radial_scale:
        from scipy import ndimage
        # less what varies slowly along the radius (a ring is a detector pixel wide)
        sg = radial_scale / bin_width
        sm = ndimage.gaussian_filter1d(sums, sg, axis=2, mode="constant")
        cm = ndimage.gaussian_filter1d(cnt, sg, axis=2, mode="constant")
        sums = sums - cnt * np.where(cm > 0, sm / np.maximum(cm, 1e-300), 0.0)
    bad = np.zeros(nbin, bool)
    if exclude is not None and max_excluded < 1.0:
        # annuli that cross a masked phase (a tube wall, a floor's edge): the model there
        # is incomplete beyond the mask's edge, and an axisymmetric wall's residual is a
        # ring of its own; they and their neighbours within a voxel are left alone
        fov = np.ones((n1, n2), bool) if outside is None else ~np.asarray(outside)
        yy, xx = np.nonzero(fov)
        q = (np.hypot(yy - cy, xx - cx) / bin_width).astype(np.int64)
        tot = np.bincount(q[q < nbin], minlength=nbin)[:nbin].astype(float)
        # the median over the slices: a floor or an empty top masks whole slices
        frac = np.median(1.0 - cnt.sum(axis=1) / np.maximum(tot, 1.0), axis=0)
        bad = (frac > max_excluded) & (tot > 0)
        w = int(math.ceil(1.0 / bin_width))
        bad = np.convolve(bad.astype(float), np.ones(2 * w + 1), mode="same") > 0
    # the split: of the n_sectors / 2 lines through sector boundaries, the one whose two
    # halves' means explain the most (sum of count * mean^2)
    best, first = -1.0, 0
    for f in range(n_sectors // 2):
        s, n = _halves(sums, cnt, f)
        ok = (n >= _MIN_COUNT) & ~bad
        score = float((s[ok] ** 2 / n[ok]).sum())
        if score > best:
            best, first = score, f
    s, n = _halves(sums, cnt, first)
    # even and odd sectors of each half: the shared ring, independent noise
    sec = (np.arange(n_sectors) - first) % n_sectors
    mean = np.where(n >= _MIN_COUNT, s / np.maximum(n, 1.0), 0.0)
    parts = []
    for parity in (0, 1):
        sel = sec % 2 == parity
        ss, nn = _halves(np.where(sel[None, :, None], sums, 0.0),
                         np.where(sel[None, :, None], cnt, 0.0), first)
        parts.append((ss, nn))
    (sa, na), (sb, nb) = parts
    okab = (na >= _MIN_COUNT) & (nb >= _MIN_COUNT)
    ma = np.where(okab, sa / np.maximum(na, 1.0), 0.0)
    mb = np.where(okab, sb / np.maximum(nb, 1.0), 0.0)
    rad = (np.arange(nbin) + 0.5) * bin_width
    shrink = []
    edges = np.asarray(_GROUP_EDGES)
    # the halves' mean (a full ring) and half difference: a 180 deg scan's half rings are
    # independent, so their rings are as strong in the difference as in the mean, while a
    # model error shared by both halves (layers of beads about the axis, a centred wall)
    # is in the mean only: the mean's signal is taken at most as strong as the difference's
    # (``symmetric_cap``)
    def sym(x):
        return 0.5 * (x[:, 0] + x[:, 1]), 0.5 * (x[:, 0] - x[:, 1])

    okab2 = okab[:, 0] & okab[:, 1]
    (mA, mD), (aA, aD), (bA, bD) = sym(mean), sym(ma), sym(mb)
    fA_all, fD_all = np.zeros(nbin), np.zeros(nbin)
    for g in range(len(edges) - 1):
        inb = (rad >= edges[g]) & (rad < edges[g + 1]) & ~bad
        ok = okab2[:, inb]
        if not inb.any() or ok.sum() < 8:
            shrink.append((0.0, 0.0))
            continue
        sigs, tots = [], []
        ok2 = ok[1:] & ok[:-1]
        for xa_, xb_, xm_ in ((aA, bA, mA), (aD, bD, mD)):
            # a detector row's ring is its own: the ring's variance from the slice to slice
            # changes of the two sectors' means (the ring shared, the noise independent, a
            # model error that varies slowly along z mostly cancelled), over the variance
            # of the annulus means themselves (ring, noise and model error): the Wiener
            # factor of the means
            xa, xb = xa_[:, inb], xb_[:, inb]
            da = (xa[1:] - xa[:-1])[ok2]
            db = (xb[1:] - xb[:-1])[ok2]
            sigs.append(max(float(np.mean(da * db)) / 2.0, 0.0) if da.size >= 8 else 0.0)
            tots.append(float(np.mean(xm_[:, inb][ok] ** 2)))
        sigA, sigD = sigs
        if symmetric_cap:
            sigA = min(sigA, sigD)
        fA = min(sigA / tots[0], 1.0) if sigA > 0.0 else 0.0
        fD = min(sigD / tots[1], 1.0) if sigD > 0.0 else 0.0
        shrink.append((fA, fD))
        fA_all[inb], fD_all[inb] = fA, fD
    field = np.stack([fA_all * mA + fD_all * mD, fA_all * mA - fD_all * mD], axis=1)
    field[n < _MIN_COUNT] = 0.0
    field[:, :, bad] = 0.0
    used = n >= _MIN_COUNT
    # the residual's sum of squares the field takes out: sum of n (mean^2 - (mean - field)^2)
    taken = float((n[used] * (mean[used] ** 2 - (mean[used] - field[used]) ** 2)).sum())
    return {"field": field, "first_sector": int(first), "bin_width": float(bin_width),
            "n_sectors": int(n_sectors), "centre_yx": (cy, cx),
            "group_edges": [float(e) for e in edges], "shrink": shrink,
            "gain": taken / max(float(sq.sum()), 1e-300), "n_voxels": float(n[used].sum()),
            "rms": float(math.sqrt((n[used] * field[used] ** 2).sum() /
                                   max(1.0, n[used].sum())))}


def subtract_ring_field(norm, ring, *, skip=None, sign: float = 1.0) -> None:
    """Take ``ring`` (from :func:`ring_field`) out of ``norm`` in place (``sign=-1`` puts
    it back); voxels in ``skip`` (outside the field of view) are left as they are."""
    use = skip is not None
    sk = np.ascontiguousarray(skip) if use else np.zeros((1, 1, 1), np.bool_)
    cy, cx = ring["centre_yx"]
    u, sec = _plane(norm.shape[1], norm.shape[2], float(cy), float(cx),
                    1.0 / ring["bin_width"], int(ring["n_sectors"]))
    _ring_subtract(norm, np.ascontiguousarray(ring["field"]), sk, use, u, sec,
                   int(ring["n_sectors"]), int(ring["first_sector"]), float(sign))
