"""The phantom of :mod:`synthetic.render`: render geometry and exact partial-volume fields.

:func:`sphere_field` (spheres in voxel units in a block), :func:`plan_render` ->
:class:`RenderPlan` (the affine map from a packing to voxels, the volume's shape, the
container), :func:`truth_packing` (the truth in voxel units), the grain and container
fields of any z range, and :func:`sphere_template`. Arrays are ``(z, y, x)``; voxel ``i``
covers ``[i - 0.5, i + 0.5)``. The public names are re-exported by :mod:`synthetic.render`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from xct2kg import __version__
from xct2kg.errors import InputError
from xct2kg.packing import Box, Cylinder, Packing, PeriodicBox

from ._imaging import _sigma3, blur
from ._render_kernels import add_cylinder_shell, add_spheres, sphere_box_fraction


# ============================================================================ forward model

def sphere_field(centres_zyx, radii, shape, offset=(0, 0, 0), out=None, dtype=np.float32,
                 clip=True) -> np.ndarray:
    """Exact partial-volume field of a set of spheres on a voxel block.

    Each voxel's value is the fraction of its volume inside the spheres, computed in closed
    form (no sampling); overlapping spheres are summed and the sum clipped to 1.

    Parameters
    ----------
    centres_zyx : (N, 3) array_like
        Sphere centres, columns **z, y, x**, in global voxel coordinates (voxel ``i`` covers
        ``[i - 0.5, i + 0.5)``).
    radii : (N,) array_like or float
        Radii in voxels.
    shape : (nz, ny, nx)
        Block shape.
    offset : (3,) int
        Global voxel index of the block's ``[0, 0, 0]`` (render any sub-block of a larger
        volume; the values equal those of the whole volume exactly).
    out : ndarray, optional
        C-contiguous float32/float64 array of ``shape`` to add into (not zeroed).
    dtype : float32 or float64
        Dtype of a newly allocated result.
    clip : bool
        Clip the summed field to 1.

    Returns
    -------
    ndarray of ``shape``, values in [0, 1].
    """
    shape = tuple(int(v) for v in shape)
    if out is None:
        out = np.zeros(shape, dtype=dtype)
    elif out.shape != shape or not out.flags.c_contiguous or out.dtype not in (np.float32,
                                                                               np.float64):
        raise ValueError("out must be a C-contiguous float32/float64 array of the block shape")
    centres = np.asarray(centres_zyx, dtype=np.float64).reshape(-1, 3)
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (centres.shape[0],))
    return add_spheres(out, offset, centres, radii, clip=clip)


# ============================================================================ geometry

@dataclass(frozen=True, eq=False)
class RenderPlan:
    """Geometry of a render: volume shape, affine map, spheres and container in voxels.

    Attributes
    ----------
    shape : (nz, ny, nx)
    voxel_size : float
        Isotropic voxel edge in packing units.
    origin_xyz : (3,) float
        Packing-unit position of the centre of voxel (0, 0, 0):
        ``voxel_xyz = (position_xyz - origin_xyz) / voxel_size``.
    centres_zyx, radii : arrays
        Every sphere drawn, periodic images included (voxels, global coordinates).
    source_index : (M,) int
        For each drawn sphere, the row of the packing it comes from.
    truth_xyz, truth_radii : arrays
        One row per packing bead, in its order (voxels): the bead's centre (wrapped into
        the box for periodic packings) and radius.
    container : dict or None
        Container in voxels: ``{"kind": "cylinder", center_yx, r_in, r_out, z_floor, z_in,
        z_top}`` or ``{"kind": "box", lower_xyz, upper_xyz, thickness}``.
    packing : Packing
    crop : tuple or None
    """

    shape: tuple[int, int, int]
    voxel_size: float
    origin_xyz: tuple[float, float, float]
    centres_zyx: np.ndarray
    radii: np.ndarray
    source_index: np.ndarray
    truth_xyz: np.ndarray
    truth_radii: np.ndarray
    container: dict | None
    packing: Packing
    crop: tuple | None = None
    periodic_images: bool = True

    @property
    def voxels_per_diameter(self) -> float:
        return _diameter(self.packing) / self.voxel_size

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    def affine(self) -> dict:
        return {"voxel_size": self.voxel_size, "origin_xyz": list(self.origin_xyz),
                "map": "voxel_xyz = (position_xyz - origin_xyz) / voxel_size; "
                       "voxel i covers [i - 0.5, i + 0.5), arrays (z, y, x)"}

    def to_json(self) -> dict:
        return {"shape_zyx": list(self.shape), "affine": self.affine(),
                "voxels_per_diameter": self.voxels_per_diameter,
                "n_beads": int(self.packing.n), "n_spheres_drawn": int(self.radii.size),
                "periodic": bool(self.packing.periodic),
                "periodic_images": bool(self.periodic_images),
                "crop": None if self.crop is None else [list(self.crop[0]), list(self.crop[1])],
                "container": self.container}


def _diameter(packing: Packing) -> float:
    if packing.diameter:
        return float(packing.diameter)
    r = packing.radii[~packing.wall] if (~packing.wall).any() else packing.radii
    d = 2.0 * float(np.mean(r)) if r.size else 0.0
    if not d > 0:
        raise InputError("the packing has no diameter and no positive radii")
    return d


def plan_render(packing: Packing, voxels_per_diameter: float | None = None,
                voxel_size: float | None = None, *, crop=None, periodic_images: bool = True,
                snap_periodic: bool = True, margin: float = 2.0,
                container: bool = True, box_walls: bool = False,
                wall_thickness: float | None = None) -> RenderPlan:
    """Place a packing in a voxel volume.

    Parameters
    ----------
    packing : Packing
        Any domain, any units.
    voxels_per_diameter : float, optional
        Voxels across the nominal diameter (``packing.diameter``, else twice the mean
        radius); must be >= 2. Exactly one of this and ``voxel_size``.
    voxel_size : float, optional
        Voxel edge in packing units.
    crop : ((x0, y0, z0), (x1, y1, z1)), optional
        Render only this sub-box (packing units); spheres (and their periodic images)
        crossing its faces are cut by it.
    periodic_images : bool
        Periodic packings: draw the images of beads that cross the box faces (default), so
        the volume is a seamless tile of the periodic packing.
    snap_periodic : bool
        Periodic packings without ``crop``: adjust the voxel size (by < 1/(2n)) so that an
        integer number of voxels spans the box along x exactly (all axes for a cube).
    margin : float
        Bounded packings: empty voxels added around the domain (and container), per side.
    container : bool
        Cylinder domains: render the container (side wall and floor) as its own phase. The
        domain bounds the bead centres, so the container's inner surface is drawn one
        largest bead radius beyond it (radius ``domain.radius + max(r)``, floor top at
        ``domain.z_min - max(r)``): beads touch it but never overlap it.
    box_walls : bool
        Box domains: render four side walls and a floor (open top) around the box, of
        thickness ``wall_thickness``, as the container phase (default off: a box is often
        a cut-out of a larger sample). As for a cylinder, the box bounds the centres and
        the walls' inner faces lie one largest bead radius beyond it (the top stays at the
        box's top).
    wall_thickness : float, optional
        Container wall and floor thickness in packing units (default 0.25 diameter).

    Returns
    -------
    RenderPlan

    Raises
    ------
    InputError
        Voxels per diameter < 2, beads outside the volume, empty crop.
    """
    if (voxels_per_diameter is None) == (voxel_size is None):
        raise InputError("give exactly one of voxels_per_diameter and voxel_size")
    d = _diameter(packing)
    if voxel_size is None:
        vpd = float(voxels_per_diameter)
        if not np.isfinite(vpd) or vpd < 2:
            raise InputError(f"voxels per diameter must be >= 2, got {voxels_per_diameter}")
        s = d / vpd
    else:
        s = float(voxel_size)
        if not np.isfinite(s) or s <= 0:
            raise InputError(f"voxel size must be positive, got {voxel_size}")
        if d / s < 2:
            raise InputError(f"voxel size {s} gives {d / s:.3g} voxels per diameter (< 2)")
    if margin < 0:
        raise InputError(f"margin must be >= 0, got {margin}")
    dom = packing.domain
    pos = np.asarray(packing.positions, dtype=np.float64)
    rad = np.asarray(packing.radii, dtype=np.float64)
    cont = None
    if crop is not None:
        lo = np.asarray(crop[0], dtype=np.float64).reshape(3)
        hi = np.asarray(crop[1], dtype=np.float64).reshape(3)
        if np.any(hi <= lo) or not np.all(np.isfinite(np.r_[lo, hi])):
            raise InputError(f"crop upper {hi.tolist()} must exceed lower {lo.tolist()}")
        n = np.maximum(1, np.round((hi - lo) / s)).astype(np.int64)
        origin = lo + 0.5 * s
    elif isinstance(dom, PeriodicBox):
        L = np.asarray(dom.lengths)
        if snap_periodic:
            s = L[0] / max(1, round(L[0] / s))
        n = np.maximum(1, np.round(L / s)).astype(np.int64)
        origin = np.full(3, 0.5 * s)
    else:
        if isinstance(dom, Cylinder):
            t = 0.25 * d if wall_thickness is None else float(wall_thickness)
            if not t >= 0:
                raise InputError(f"wall thickness must be >= 0, got {wall_thickness}")
            t = t if container else 0.0
            cx, cy = dom.center
            # the domain bounds the bead centres; the container's inner surface lies one
            # (largest) bead radius beyond it, where the beads touch it (the DEM's backstop)
            r_in = dom.radius + (float(rad.max()) if rad.size else 0.0)
            z_in = dom.z_min - (float(rad.max()) if rad.size else 0.0)
            lo = np.array([cx - r_in - t, cy - r_in - t, z_in - t])
            hi = np.array([cx + r_in + t, cy + r_in + t, dom.z_max])
        else:
            t = 0.25 * d if wall_thickness is None else float(wall_thickness)
            if not t >= 0:
                raise InputError(f"wall thickness must be >= 0, got {wall_thickness}")
            t = t if box_walls else 0.0
            # walls as for a cylinder: a bead radius beyond the box that bounds the centres
            rb = float(rad.max()) if (rad.size and t > 0) else 0.0
            b_lo = np.asarray(dom.lower, dtype=np.float64) - rb
            b_hi = np.asarray(dom.upper, dtype=np.float64) + np.array([rb, rb, 0.0])
            lo = b_lo - np.array([t, t, t])
            hi = b_hi + np.array([t, t, 0.0])
        if packing.n:
            dist = dom.distance_to_boundary(pos)
            if np.any(dist < -1e-9 * d):
                b = int(np.argmin(dist))
                raise InputError(f"bead {b} at {pos[b].tolist()} lies outside the {dom.kind} "
                                 f"domain by {-dist[b]:.4g} {packing.units}, so outside the "
                                 f"volume (crop to render a part)")
            # the volume also holds every bead whole (beads may poke into the wall)
            lo = np.minimum(lo, (pos - rad[:, None]).min(axis=0))
            hi = np.maximum(hi, (pos + rad[:, None]).max(axis=0))
        lo = lo - margin * s
        hi = hi + margin * s
        n = np.maximum(1, np.ceil((hi - lo) / s - 1e-9)).astype(np.int64)
        origin = lo + 0.5 * s
        if isinstance(dom, Box) and box_walls and t > 0:
            bl = (b_lo - origin) / s
            bu = (b_hi - origin) / s
            cont = {"kind": "box", "lower_xyz": [float(v) for v in bl],
                    "upper_xyz": [float(v) for v in bu], "thickness": float(t / s)}
        if isinstance(dom, Cylinder) and container and t > 0:
            cont = {"kind": "cylinder",
                    "center_yx": [float((cy - origin[1]) / s), float((cx - origin[0]) / s)],
                    "r_in": float(r_in / s), "r_out": float((r_in + t) / s),
                    "z_floor": float((z_in - t - origin[2]) / s),
                    "z_in": float((z_in - origin[2]) / s),
                    "z_top": float((dom.z_max - origin[2]) / s)}
    shape_xyz = n
    # --- spheres in voxels (x, y, z columns first)
    vox = (pos - origin) / s
    rv = rad / s
    idx = np.arange(packing.n)
    truth = vox.copy()
    if isinstance(dom, PeriodicBox):
        L = np.asarray(dom.lengths)
        wrapped = np.mod(pos, L)
        truth = (wrapped - origin) / s
        if periodic_images:
            # region in packing units: [origin - s/2, origin + (n - 1/2) s)
            rlo = origin - 0.5 * s
            rhi = origin + (n - 0.5) * s
            rmax = float(rad.max()) if rad.size else 0.0
            mlo = np.floor((rlo - rmax - L) / L).astype(int)
            mhi = np.ceil((rhi + rmax) / L).astype(int)
            parts, src = [], []
            for mx in range(mlo[0], mhi[0] + 1):
                for my in range(mlo[1], mhi[1] + 1):
                    for mz in range(mlo[2], mhi[2] + 1):
                        p = wrapped + np.array([mx, my, mz]) * L
                        keep = np.all((p + rad[:, None] > rlo) & (p - rad[:, None] < rhi), axis=1)
                        if keep.any():
                            parts.append(p[keep])
                            src.append(idx[keep])
            if parts:
                allp = np.concatenate(parts)
                idx = np.concatenate(src)
                vox = (allp - origin) / s
                rv = rad[idx] / s
            else:
                vox = np.empty((0, 3))
                idx = np.empty(0, np.int64)
                rv = np.empty(0)
        else:
            vox = truth.copy()
    elif crop is None and packing.n:
        out_lo = (vox - rv[:, None]) < -0.5 - 1e-9
        out_hi = (vox + rv[:, None]) > (n - 0.5) + 1e-9
        bad = np.flatnonzero((out_lo | out_hi).any(axis=1))
        if bad.size:  # pragma: no cover - the volume is grown to hold every bead
            b = int(bad[0])
            raise InputError(f"bead {b} at {pos[b].tolist()} extends outside the volume")
    # keep only spheres meeting the volume
    if vox.shape[0]:
        meet = np.all((vox + rv[:, None] > -0.5) & (vox - rv[:, None] < n - 0.5), axis=1)
        vox, rv, idx = vox[meet], rv[meet], idx[meet]
    return RenderPlan(
        shape=(int(shape_xyz[2]), int(shape_xyz[1]), int(shape_xyz[0])), voxel_size=float(s),
        origin_xyz=tuple(float(v) for v in origin),
        centres_zyx=np.ascontiguousarray(vox[:, ::-1]), radii=np.ascontiguousarray(rv),
        source_index=np.asarray(idx, np.int64), truth_xyz=truth, truth_radii=rad / s,
        container=cont, packing=packing,
        crop=None if crop is None else (tuple(map(float, crop[0])), tuple(map(float, crop[1]))),
        periodic_images=bool(periodic_images))


def truth_packing(plan: RenderPlan) -> Packing:
    """The packing in voxel units of the stack: one row per input bead, in input order.

    Columns x, y, z are the stack's x (fastest axis), y and z voxel coordinates of the true
    centres; radii in voxels; ``wall`` and extras carried, plus ``in_volume``: the exact
    fraction of the sphere at that centre inside the rendered volume (periodic packings:
    the rest of a bead cut by a face is drawn as its image across the box). Domain: a
    periodic box in voxels when the whole periodic box is rendered exactly, else the domain
    mapped to voxels (a crop becomes the cropped box).
    """
    p = plan.packing
    s = plan.voxel_size
    o = np.asarray(plan.origin_xyz)
    dom = p.domain
    n_xyz = np.array(plan.shape[::-1], dtype=np.float64)
    if plan.crop is not None:
        domain = Box(-0.5 * np.ones(3), n_xyz - 0.5)
    elif isinstance(dom, PeriodicBox):
        L = np.asarray(dom.lengths) / s
        if np.allclose(L, n_xyz, rtol=1e-9, atol=1e-9):
            domain = PeriodicBox(L)
        else:
            domain = Box(-0.5 * np.ones(3), n_xyz - 0.5)
    elif isinstance(dom, Cylinder):
        c = (np.asarray(dom.center) - o[:2]) / s
        domain = Cylinder(c, dom.radius / s, (dom.z_min - o[2]) / s, (dom.z_max - o[2]) / s)
    else:
        domain = Box((np.asarray(dom.lower) - o) / s, (np.asarray(dom.upper) - o) / s)
    extras = dict(p.extras)
    # fraction of each bead (at its truth centre) inside the rendered volume
    extras["in_volume"] = sphere_box_fraction(
        np.ascontiguousarray(plan.truth_xyz, dtype=np.float64),
        np.ascontiguousarray(plan.truth_radii, dtype=np.float64),
        -0.5 * np.ones(3), n_xyz - 0.5)
    meta = {"source": {"kind": "render_truth", "units_in": p.units},
            "affine": plan.affine(), "version": __version__}
    if "seed" in p.metadata:
        meta["packing_seed"] = p.metadata["seed"]
    if isinstance(dom, PeriodicBox):
        # rows hold the primary (wrapped) copy; in a crop a bead may show as its images,
        # at the row's position plus integer multiples of these lengths (voxels, x, y, z)
        meta["periodic_lengths"] = [float(v) for v in np.asarray(dom.lengths) / s]
    return Packing(positions=plan.truth_xyz, radii=plan.truth_radii, domain=domain,
                   units="voxel", diameter=plan.voxels_per_diameter, wall=p.wall,
                   extras=extras, metadata=meta)


# ============================================================================ fields

def _box_shell(za, shape, lower_xyz, upper_xyz, t) -> np.ndarray:
    """Exact partial volume of an open-top box container (walls and floor of thickness t)."""
    from ._render_kernels import _interval_overlap

    nz, ny, nx = shape
    (x0, y0, z0), (x1, y1, z1) = lower_xyz, upper_xyz
    fo = [_interval_overlap(za, nz, z0 - t, z1), _interval_overlap(0, ny, y0 - t, y1 + t),
          _interval_overlap(0, nx, x0 - t, x1 + t)]
    fi = [_interval_overlap(za, nz, z0, z1), _interval_overlap(0, ny, y0, y1),
          _interval_overlap(0, nx, x0, x1)]
    outer = fo[0][:, None, None] * fo[1][None, :, None] * fo[2][None, None, :]
    inner = fi[0][:, None, None] * fi[1][None, :, None] * fi[2][None, None, :]
    return np.clip(outer - inner, 0.0, 1.0).astype(np.float32)


def _occupancy(plan: RenderPlan, za: int, zb: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Grain field and container field (float32) for global slices [za, zb)."""
    _, ny, nx = plan.shape
    shape = (zb - za, ny, nx)
    c = plan.centres_zyx
    r = plan.radii
    if c.shape[0]:
        keep = (c[:, 0] + r + 0.5 > za) & (c[:, 0] - r - 0.5 < zb)
        c, r = c[keep], r[keep]
    f = np.zeros(shape, np.float32)
    add_spheres(f, (za, 0, 0), c, r, clip=True)
    w = None
    if plan.container is not None:
        k = plan.container
        w = np.zeros(shape, np.float32)
        if k["kind"] == "box":
            w += _box_shell(za, shape, k["lower_xyz"], k["upper_xyz"], k["thickness"])
        else:
            add_cylinder_shell(w, (za, 0, 0), k["center_yx"], k["r_in"], k["r_out"],
                               k["z_floor"], k["z_in"], k["z_top"])
        # union with the beads: the container takes what the beads leave, clipped to 1
        np.minimum(w, 1.0 - f, out=w)
        np.maximum(w, 0.0, out=w)
    return f, w


def sphere_template(radius: float, sigma=0.0, offset=(0.0, 0.0, 0.0), size: int | None = None,
                    dtype=np.float32) -> np.ndarray:
    """A cube holding one sphere, optionally blurred: a detection template.

    Parameters
    ----------
    radius : float
        Sphere radius in voxels.
    sigma : float or (sz, sy, sx)
        Gaussian PSF in voxels (0: the exact partial-volume field).
    offset : (dz, dy, dx)
        Sub-voxel shift of the centre from the cube's central voxel.
    size : int, optional
        Cube edge in voxels (odd); default ``2 ceil(radius + 4 max(sigma)) + 3``.

    Returns
    -------
    (size, size, size) array; the sphere's centre is at ``size // 2 + offset`` per axis.
    """
    s = _sigma3(sigma)
    if size is None:
        size = 2 * int(math.ceil(radius + 4 * max(s))) + 3
    c = np.asarray([size // 2] * 3, dtype=np.float64) + np.asarray(offset, dtype=np.float64)
    f = sphere_field(c[None], [float(radius)], (size,) * 3, dtype=np.float32)
    if any(s):
        f = blur(f, s)
    return f.astype(dtype, copy=False)
