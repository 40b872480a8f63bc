"""The container's floor as a grey phase of the forward model.

A bead scan in a tube shows the tube's material as a third grey level between void and
grain. The sphere model ``b + (a - b) S`` has no term for it, so the detector masks it
(:func:`~.levels.unmodelled_mask`); a bead that sinks into the floor (the DEM pours of
issue 12 are rendered with the floor plate's top at the frozen floor beads' centres, so the
loose beads that drop between them sink up to half a diameter into it) then loses the
voxels of its lower edge, and what is left of it carries the floor's blurred step: on the
noise-free pour_d12 rescan the 28 of 5000 scored beads sunk by more than 0.1 d carried
18 % of the summed squared centre error, z errors up to 0.018 d. Here the floor is modelled
instead: the void level becomes ``b(x) = b + L(x)``, with ``L`` the blurred floor of its own
fitted grey,

    I(x) = b + (a - b) S(x) + L(x) (1 - S(x)),

(a bead hides the container where it overlaps it, as in the render). Per slice, from the
bottom of the volume to a few voxels above the floor found by
:func:`~.container.find_container`, the floor (the disc inside the tube) gets a level fitted
by least squares against the residual of the sphere model, with the radial profile
``disc(r_in)`` blurred by the model width ``s`` (the wall under it, ``disc(r_out) -
disc(r_in)``, fitted beside it). The volume is then mapped onto the plain sphere model,

    norm' = b + (norm - b - L) (a - b) / (a - b - L),

which equals ``b + (a - b) S`` where the model above holds, so every later stage (the mask,
the beam-hardening and level-drift corrections, the fits) runs unchanged. The tube wall is
left to the mask: modelled the same way (a blurred annulus of one level per slice, or a free
radial profile per 16 slices) it made the noise-free small_d12 rescan worse (centre RMS
0.00115 -> 0.00165 and 0.00138 d): the mask then vanishes and what the wall's model misses
(its edge under the filtered back projection, the glued beads half inside it) enters the
fit. Lengths voxels, arrays ``(z, y, x)``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["container_levels", "apply_container_levels", "FLOOR_REACH", "MIN_LEVEL",
           "MIN_CONTRAST"]

#: slices above the floor's top (in units of the model width, plus one voxel) that get a
#: floor level: the floor's blurred step
FLOOR_REACH = 4.0
#: levels under this fraction of the contrast are left at 0 (no container in that slice)
MIN_LEVEL = 0.02
#: the mapped contrast ``a - b - L`` is kept above this fraction of ``a - b``
MIN_CONTRAST = 0.25


def _radial(ny, nx, cy, cx):
    yy = np.arange(ny, dtype=np.float64)[:, None] - cy
    xx = np.arange(nx, dtype=np.float64)[None, :] - cx
    return np.sqrt(yy * yy + xx * xx)


def _step(r, edge, s):
    """Disc of radius ``edge`` blurred by a Gaussian of width ``s`` (1-D across the edge)."""
    from scipy.special import erfc

    return 0.5 * erfc((r - edge) / (math.sqrt(2.0) * s))


def container_levels(norm, S, container, levels, s, outside=None):
    """Per-slice grey level of the floor over the sphere model.

    In each slice from the bottom of the volume to ``FLOOR_REACH`` model widths (plus one
    voxel) above the floor's top, two levels are fitted by linear least squares to the
    residual ``norm - b - (a - b) S``, each as a radial profile times ``1 - S`` (the beads
    hide the container): the floor, ``disc(r_in)``, and the wall under it,
    ``disc(r_out) - disc(r_in)`` (fitted so that it does not leak into the floor's level;
    it is not applied: the wall stays to the mask).

    Parameters
    ----------
    norm : (nz, ny, nx) float32
        Normalised volume.
    S : (nz, ny, nx) float32
        Sphere model of the detected grains, contrast 1 (:func:`~.model.render_model`).
    container : :class:`~.container.Container`
        Tube axis, inner and outer radius, floor.
    levels : (b, a)
        Void and grain levels of the fit.
    s : float
        Model width (voxels): the blur of the container's edges in the plane.
    outside : (nz, ny, nx) bool, optional
        Outside the field of view: left out.

    Returns
    -------
    dict or None
        ``floor`` (nz,) levels over the void level (normalised units, 0 where under
        ``MIN_LEVEL`` of the contrast or not fitted) and the geometry used; None where no
        floor was found or the wall's outer radius is not in view.
    """
    nz, ny, nx = norm.shape
    b, a = (float(v) for v in levels)
    cy, cx = container.center_yx
    r_in, r_out = float(container.radius), float(container.outer_radius)
    if not (container.floor_found and math.isfinite(r_out) and r_out > r_in and a > b):
        return None
    z_top = float(container.z_min) + FLOOR_REACH * s + 1.0
    nf = min(nz, int(math.floor(z_top)) + 1)  # slices 0 .. nf - 1
    if nf <= 0:
        return None
    rho = _radial(ny, nx, cy, cx)
    reach = r_out + 4.0 * s
    y0, y1 = max(0, int(cy - reach)), min(ny, int(math.ceil(cy + reach)) + 1)
    x0, x1 = max(0, int(cx - reach)), min(nx, int(math.ceil(cx + reach)) + 1)
    rho = rho[y0:y1, x0:x1]
    d_in = _step(rho, r_in, s)
    ann = _step(rho, r_out, s) - d_in
    y = norm[:nf, y0:y1, x0:x1].astype(np.float64) - b
    sv = S[:nf, y0:y1, x0:x1].astype(np.float64)
    y -= (a - b) * sv
    w = np.broadcast_to(rho < reach, y.shape).copy()
    if outside is not None:
        w &= ~outside[:nf, y0:y1, x0:x1]
    hid = np.clip(1.0 - sv, 0.0, 1.0) * w
    X1 = d_in[None] * hid
    X2 = ann[None] * hid
    y *= w
    s11 = (X1 * X1).sum(axis=(1, 2))
    s12 = (X1 * X2).sum(axis=(1, 2))
    s22 = (X2 * X2).sum(axis=(1, 2))
    r1 = (X1 * y).sum(axis=(1, 2))
    r2 = (X2 * y).sum(axis=(1, 2))
    det = s11 * s22 - s12 ** 2
    ok = det > 1e-9 * np.maximum(s11 * s22, 1e-300)
    floor = np.zeros(nz)
    floor[:nf][ok] = (s22 * r1 - s12 * r2)[ok] / det[ok]
    floor[floor < MIN_LEVEL * (a - b)] = 0.0
    np.minimum(floor, (a - b) * (1.0 - MIN_CONTRAST), out=floor)
    return {"floor": floor, "center_yx": (float(cy), float(cx)), "r_in": r_in,
            "r_out": r_out, "s": float(s), "z_top": z_top, "box": (y0, y1, x0, x1)}


def apply_container_levels(norm, lev, levels, outside=None, *, block: int = 16):
    """Map ``norm`` in place onto the sphere model where the container's levels ``lev``
    (:func:`container_levels`) raise the void level: ``b + (norm - b - L) (a - b) /
    (a - b - L)``; voxels outside the field of view untouched."""
    nz, ny, nx = norm.shape
    b, a = (float(v) for v in levels)
    y0, y1, x0, x1 = lev["box"]
    cy, cx = lev["center_yx"]
    rho = _radial(ny, nx, cy, cx)[y0:y1, x0:x1]
    d_in = _step(rho, lev["r_in"], lev["s"])
    for z0 in range(0, nz, block):
        z1 = min(nz, z0 + block)
        f = lev["floor"][z0:z1]
        if not f.any():
            continue
        L = f[:, None, None] * d_in[None]
        blk = norm[z0:z1, y0:y1, x0:x1]
        out = b + (blk - b - L) * ((a - b) / (a - b - L))
        if outside is not None:
            o = outside[z0:z1, y0:y1, x0:x1]
            out[o] = blk[o]
        blk[...] = out.astype(np.float32)
