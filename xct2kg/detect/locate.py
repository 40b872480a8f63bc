"""Template correlation -> candidate peaks.

:func:`template_score` correlates the mean-free volume (FFT, :mod:`xct2kg.fft`) with a
zero-mean "Mexican hat" sphere template ``P(r; R) - (R/R_out)^3 P(r; R_out)``, pre-blurred,
applied analytically in Fourier space; :func:`find_peaks` takes its local maxima; :func:`locate`
does both slab by slab to bound memory. The template's parameters live in one
:class:`Template`. Arrays ``(z, y, x)``, lengths in voxels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._kernels import _apply_template, _divide_visible, _local_max_mask
from .model import model_width, sphere_profile

__all__ = ["Template", "template_score", "find_peaks", "locate", "visible_fraction_axes",
           "suppress_close"]


@dataclass(frozen=True)
class Template:
    """Model parameters of the correlation template for one diameter and blur (voxels).

    Attributes
    ----------
    R : float
        Inner (bead) radius, ``diameter / 2``.
    R_out : float
        Outer radius of the negative shell, ``R + max(2, 0.35 R)``.
    alpha : float
        Weight of the outer ball, ``(R / R_out)^3``, so the template has zero mean.
    s : float
        Gaussian width, :func:`~xct2kg.detect.model.model_width` of the blur.
    pad : int
        ``ceil(R_out)``: centres up to ``pad`` outside the volume get a score.
    """

    R: float
    R_out: float
    alpha: float
    s: float
    pad: int

    @classmethod
    def for_diameter(cls, diameter, blur=1.0) -> "Template":
        """The template of a bead of ``diameter`` voxels seen through a PSF of ``blur``."""
        R = 0.5 * float(diameter)
        R_out = R + max(2.0, 0.35 * R)
        return cls(R=R, R_out=R_out, alpha=(R / R_out) ** 3, s=model_width(blur),
                   pad=int(math.ceil(R_out)))

    @property
    def support(self) -> int:
        """Half-width (voxels) beyond which the template is negligible, ``ceil(R_out + 3 s)``."""
        return int(math.ceil(self.R_out + 3.0 * self.s))

    def apply(self, spec, shape) -> None:
        """Multiply the ``rfftn`` spectrum of an array of ``shape`` in place by the template."""
        _apply_template(spec, shape[0], shape[1], shape[2], self.R, self.R_out, self.alpha,
                        self.s)

    def peak(self) -> float:
        """Raw score of an ideal isolated sphere at its centre: ``sum_x t(x) P(x)``."""
        R, Rout, alpha, s = self.R, self.R_out, self.alpha, self.s
        h = int(math.ceil(Rout + 4 * s)) + 1
        ax = np.arange(-h, h + 1, dtype=np.float64)
        r = np.sqrt(ax[:, None, None] ** 2 + ax[None, :, None] ** 2 + ax[None, None, :] ** 2)
        # template in real space: ball(R) - alpha ball(Rout), both blurred by s; correlated with
        # a blurred ideal sphere ~ ball(R) blurred by sqrt(2) s in total.
        t = sphere_profile(r, R, s) - alpha * sphere_profile(r, Rout, s)
        img = sphere_profile(r, R, s)
        return float((t * img).sum())


def _outside_cap(t, R):
    """Fraction of a ball of radius R beyond a plane at signed distance t from its centre."""
    t = np.clip(t, -R, R)
    return (R - t) ** 2 * (2 * R + t) / (4 * R**3)


def visible_fraction_axes(shape, pad, radius):
    """Per-axis visible fractions of a ball centred at each padded grid position.

    Returns three 1-D arrays whose outer product approximates the fraction of a ball of
    ``radius`` (voxels) centred at padded index ``(k, j, i)`` that lies inside the volume
    ``[-0.5, n - 0.5]^3`` (exact away from edges and corners).
    """
    out = []
    for n in shape:
        x = np.arange(n + 2 * pad, dtype=np.float64) - pad
        f = 1.0 - _outside_cap(x + 0.5, radius) - _outside_cap(n - 0.5 - x, radius)
        out.append(np.clip(f, 0.0, 1.0).astype(np.float32))
    return out


def template_score(norm, diameter, *, blur: float = 1.0, backend=None, threads=None,
                   visible: bool = True, min_visible: float = 0.08):
    """FFT correlation of a normalised volume with a zero-mean sphere template.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        From :func:`normalise` (void 0, grain 1).
    diameter : float
        Sphere diameter, voxels.
    blur : float
        Gaussian width of the template, voxels (the PSF of the image; pre-blurs the template).
    backend, threads :
        FFT backend (:mod:`xct2kg.fft`).
    visible : bool
        Divide the score by the fraction of the sphere inside the volume, so spheres cut by
        a face score like whole ones; positions where that fraction is below
        ``min_visible`` score 0.

    Returns
    -------
    score : float32 array of shape ``norm.shape + 2 * pad``
        Normalised correlation (an isolated ideal sphere scores 1), on the padded grid.
    pad : int
        Padding, voxels: ``score[k + pad, j + pad, i + pad]`` is the score at voxel
        ``(k, j, i)``; centres up to ``pad`` outside the volume have a score.
    """
    from .. import fft

    tpl = Template.for_diameter(diameter, blur)
    pad = tpl.pad
    mean = float(norm.mean(dtype=np.float64))
    shape = fft.fast_shape(tuple(n + 2 * pad for n in norm.shape))
    work = np.zeros(shape, np.float32)
    work[pad:pad + norm.shape[0], pad:pad + norm.shape[1], pad:pad + norm.shape[2]] = norm
    work[pad:pad + norm.shape[0], pad:pad + norm.shape[1], pad:pad + norm.shape[2]] -= mean
    spec = fft.rfftn(work, backend=backend, threads=threads)
    del work
    tpl.apply(spec, shape)
    out = fft.irfftn(spec, shape, backend=backend, threads=threads)
    del spec
    out *= np.float32(1.0 / tpl.peak())
    full = tuple(n + 2 * pad for n in norm.shape)
    if full != shape:
        out = np.ascontiguousarray(out[:full[0], :full[1], :full[2]])
    if visible:
        fz, fy, fx = visible_fraction_axes(norm.shape, pad, tpl.R)
        _divide_visible(out, fz, fy, fx, np.float32(min_visible))
    return out, pad



def _local_maxima(score, size, floor):
    """Indices and values of the local maxima (cube ``size``) of ``score`` above ``floor``,
    with parabolic sub-voxel positions (index units of ``score``)."""
    # the maxima of a cube of odd side ``size``, as maximum_filter(mode="constant",
    # cval=-inf) finds them, from a kernel that checks only the voxels above the floor
    cand = np.argwhere(_local_max_mask(np.ascontiguousarray(score, dtype=np.float32),
                                       size // 2, np.float32(floor)))
    vals = score[tuple(cand.T)].astype(np.float64)
    pos = cand.astype(np.float64)
    n = np.array(score.shape)
    for ax in range(3):
        lo = cand.copy()
        hi = cand.copy()
        lo[:, ax] = np.maximum(cand[:, ax] - 1, 0)
        hi[:, ax] = np.minimum(cand[:, ax] + 1, n[ax] - 1)
        y0 = score[tuple(lo.T)].astype(np.float64)
        y2 = score[tuple(hi.T)].astype(np.float64)
        den = y0 - 2 * vals + y2
        off = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
        pos[:, ax] += np.clip(off, -0.5, 0.5)
    return pos, vals


def suppress_close(points, distance, *, order=None, box=None) -> np.ndarray:
    """Greedy suppression of close points: the keep-mask of the strongest-first rule.

    Points are visited strongest first; each kept point suppresses every weaker point
    closer than ``distance``; a suppressed point suppresses nothing. (The same rule as
    non-maximum suppression of peaks.)

    Parameters
    ----------
    points : (N, k) array
    distance : float
        Suppression distance, in the units of ``points``.
    order : (N,) int array, optional
        Indices of the points strongest first (e.g. ``np.argsort(-score, kind="stable")``);
        default: the points are already in that order.
    box : (k,) array, optional
        Periodic box lengths (minimum-image distances); points must lie in ``[0, L)``.

    Returns
    -------
    (N,) bool
        True for the points kept, in the order of ``points``.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    keep = np.ones(n, bool)
    if n < 2:
        return keep
    order = np.arange(n) if order is None else np.asarray(order)
    pairs = cKDTree(pts[order], boxsize=box).query_pairs(distance, output_type="ndarray")
    if len(pairs):
        dead = np.zeros(n, bool)
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        for i, j in pairs:  # pairs (i < j) in priority order: j is weaker
            if not dead[i]:
                dead[j] = True
        keep[order[dead]] = False
    return keep


def _select_peaks(pos, vals, diameter, shape, *, threshold=None, min_separation=None,
                  max_outside=None, floor=0.15):
    """Adaptive threshold, centres allowed outside the volume, minimum separation."""
    d = float(diameter)
    sep = 0.7 * d if min_separation is None else float(min_separation)
    if max_outside is None:
        max_outside = max(0.0, 0.5 * d - 2.0)
    if threshold is None:
        if vals.size:
            top = np.sort(vals)[::-1][: max(1, vals.size // 2)]
            threshold = max(floor, 0.5 * float(np.median(top)))
        else:
            threshold = floor
    keep = vals > threshold
    pos, vals = pos[keep], vals[keep]
    lim_lo = -max_outside - 0.5
    lim_hi = np.array(shape) - 0.5 + max_outside
    inside = np.all((pos >= lim_lo) & (pos <= lim_hi), axis=1)
    pos, vals = pos[inside], vals[inside]
    if len(pos) > 1:
        order = np.argsort(vals)[::-1]
        pos, vals = pos[order], vals[order]
        keep = suppress_close(pos, sep)
        pos, vals = pos[keep], vals[keep]
    return pos, vals, float(threshold)


def _peak_size(diameter, min_separation=None):
    sep = 0.7 * float(diameter) if min_separation is None else float(min_separation)
    return max(3, 2 * int(0.5 * sep) + 1)


def find_peaks(score, pad, diameter, *, threshold=None, min_separation=None, shape=None,
               max_outside=None):
    """Local maxima of a correlation score, with an adaptive threshold.

    Parameters
    ----------
    score : float32 array (padded grid from :func:`template_score`)
    pad : int
    diameter : float
        Voxels.
    threshold : float, optional
        Minimum normalised score. Default: adaptive, half the median score of the strongest
        peaks (the top half of candidates above 0.15), at least 0.15.
    min_separation : float, optional
        Minimum peak distance (voxels); default ``0.7 * diameter``.
    shape : tuple, optional
        The unpadded volume shape (default ``score.shape - 2 pad``).
    max_outside : float, optional
        Keep peaks whose centre lies at most this far outside the volume (voxels); default
        ``diameter / 2 - 2``.

    Returns
    -------
    centres : (M, 3) float64
        Sub-voxel (parabolic) peak positions, z, y, x, in unpadded voxel coordinates.
    scores : (M,) float64
    threshold : float
    """
    if shape is None:
        shape = tuple(n - 2 * pad for n in score.shape)
    pos, vals = _local_maxima(score, _peak_size(diameter, min_separation), 0.15)
    pos -= pad
    return _select_peaks(pos, vals, diameter, shape, threshold=threshold,
                         min_separation=min_separation, max_outside=max_outside)


def locate(norm, diameter, *, blur: float = 1.0, threshold=None, chunk_slices=None,
           mean=None, backend=None, threads=None):
    """Correlation peaks of a whole volume, computed in z slabs to bound memory.

    Equivalent to :func:`template_score` + :func:`find_peaks` on the whole volume, but each
    slab of ``chunk_slices`` z rows is correlated on its own (with a halo of the template
    support plus the peak neighbourhood, zero padded only at the true volume faces), so the
    FFT buffers hold a slab, not the volume.

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume (or a residual: pass its neutral ``mean``, e.g. 0).
    diameter, blur, threshold :
        As in :func:`template_score` and :func:`find_peaks`.
    chunk_slices : int, optional
        Core slab thickness; default such that a slab's FFT buffer is about half the
        volume's float32 size, and at least twice the halo (whole volume in one piece if
        that is smaller).
    mean : float, optional
        Value subtracted before correlating (default the volume mean).

    Returns
    -------
    centres (M, 3), scores (M,), threshold
    """
    from .. import fft

    nz, ny, nx = norm.shape
    d = float(diameter)
    tpl = Template.for_diameter(d, blur)
    pad = tpl.pad                                # centres scored up to pad outside
    sup = tpl.support                            # template support
    size = _peak_size(d)
    m = size // 2 + 1                            # peak neighbourhood halo (+ parabola)
    if mean is None:
        mean = float(norm.mean(dtype=np.float64))
    tnorm = 1.0 / tpl.peak()
    fz_all, fy_all, fx_all = visible_fraction_axes(norm.shape, pad, tpl.R)
    plane = (ny + 2 * sup) * (nx + 2 * sup) * 4
    total = nz + 2 * pad
    if chunk_slices is None:
        # a slab's FFT buffer about half the volume's size, the halo at most half the work
        budget = norm.nbytes / 2.0
        chunk_slices = max(2 * (sup + m), int(budget / plane) - 2 * (sup + m))
    chunk_slices = int(min(max(chunk_slices, 1), total))
    all_pos, all_val = [], []
    for c0 in range(-pad, nz + pad, chunk_slices):
        c1 = min(c0 + chunk_slices, nz + pad)
        s0, s1 = c0 - m, c1 + m                  # score rows needed
        w0, w1 = s0 - sup, s1 + sup              # image rows needed (zero outside)
        shape = fft.fast_shape((w1 - w0, ny + 2 * sup, nx + 2 * sup))
        work = np.zeros(shape, np.float32)
        r0, r1 = max(w0, 0), min(w1, nz)
        if r1 > r0:
            blk = work[r0 - w0:r1 - w0, sup:sup + ny, sup:sup + nx]
            blk[...] = norm[r0:r1]
            blk -= np.float32(mean)
        spec = fft.rfftn(work, backend=backend, threads=threads)
        del work
        tpl.apply(spec, shape)
        out = fft.irfftn(spec, shape, backend=backend, threads=threads)
        del spec
        # score rows s0..s1 and y, x from -pad .. n + pad
        sc = np.ascontiguousarray(out[s0 - w0:s1 - w0, sup - pad:sup + ny + pad,
                                      sup - pad:sup + nx + pad])
        del out
        sc *= np.float32(tnorm)
        zi = np.arange(s0, s1) + pad             # rows in the padded-z index of fz_all
        fz = np.where((zi >= 0) & (zi < fz_all.size), fz_all[np.clip(zi, 0, fz_all.size - 1)],
                      0.0).astype(np.float32)
        _divide_visible(sc, fz, fy_all, fx_all, np.float32(0.08))
        pos, vals = _local_maxima(sc, size, 0.15)
        pos[:, 0] += s0
        pos[:, 1:] -= pad
        core = (pos[:, 0] >= c0 - 0.5) & (pos[:, 0] < c1 - 0.5)
        all_pos.append(pos[core])
        all_val.append(vals[core])
        del sc
    pos = np.concatenate(all_pos) if all_pos else np.empty((0, 3))
    vals = np.concatenate(all_val) if all_val else np.empty(0)
    return _select_peaks(pos, vals, d, norm.shape, threshold=threshold)
