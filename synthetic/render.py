"""Synthetic tomograms: render a packing into a realistic XCT volume with known truth.

Pipeline (every step optional, every random step seeded)::

    packing --(affine map)--> spheres in voxels --(exact partial volume)--> fraction field f
        grey = void + (grain - void) f + (wall - void) w        (w: container partial volume)
        -> Gaussian PSF blur -> radial cupping -> rings about z -> Poisson photons
        -> Gaussian noise at an SNR -> quantisation (uint8 / uint16 / float32)

The scanner mode (projections, polychromatic beam, detector gain errors, photon counts,
filtered back projection of each slice of this module's exact phantom) is
:mod:`synthetic.scanner`.

Conventions (DESIGN.md): arrays are ``(z, y, x)``; voxel ``i`` covers ``[i - 0.5, i + 0.5)``
and its centre is at ``i``. The affine map from packing units to voxel coordinates is
``voxel_xyz = (position_xyz - origin_xyz) / voxel_size``, recorded in every output.

Public pieces, usable without files (the detector reuses the forward model):

- :func:`sphere_field` -- exact partial-volume field of spheres (voxel units) in a block;
  :func:`sphere_template` -- one (blurred) sphere in a cube;
- :func:`blur`, :func:`gaussian_noise`, :func:`poisson_noise`, :func:`cupping_map`,
  :func:`ring_map`, :func:`quantise` -- the imaging model, one function per effect, and
  :func:`apply_imaging` -- all of it on an in-memory field;
- :func:`plan_render` -> :class:`RenderPlan` (geometry), :class:`Imaging` (parameters),
  :func:`render_block` (any z range of the final image), :func:`render` (in memory),
  :func:`write_stack` (chunk by chunk into ``STACK.tif`` + truth + metadata).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from xct2kg import __version__
from xct2kg.errors import InputError
from xct2kg.io import atomic_path, write_json
from xct2kg.packing import Box, Cylinder, Packing, PeriodicBox, write_packing

from ._render_kernels import (add_cylinder_shell, add_spheres, quantise_into,
                              sphere_box_fraction)

__all__ = [
    "sphere_field",
    "blur",
    "blur_halo",
    "gaussian_noise",
    "poisson_noise",
    "cupping_map",
    "ring_map",
    "quantise",
    "apply_imaging",
    "sphere_template",
    "default_grey_levels",
    "Imaging",
    "RenderPlan",
    "plan_render",
    "render_block",
    "render",
    "truth_packing",
    "write_stack",
    "stack_paths",
    "write_stack_files",
    "STACK_FORMAT",
]

STACK_FORMAT = "xct2kg.stack/1"
DTYPES = ("uint8", "uint16", "float32")
DEFAULT_MEMORY_BUDGET = 1 << 30  # bytes
IMAGEJ_MAX_BYTES = (4 << 30) - (64 << 20)  # larger stacks are written as BigTIFF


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


def blur_halo(sigma, truncate: float = 4.0) -> tuple[int, int, int]:
    """Kernel radius per axis (voxels) of :func:`blur`: ``int(truncate * sigma + 0.5)``."""
    s = _sigma3(sigma)
    return tuple(int(truncate * v + 0.5) if v > 0 else 0 for v in s)


def blur(volume: np.ndarray, sigma, truncate: float = 4.0, mode: str = "reflect") -> np.ndarray:
    """Gaussian point-spread blur.

    Parameters
    ----------
    volume : (nz, ny, nx) array
        Image (float32 is kept float32; anything else becomes float32).
    sigma : float or (sz, sy, sx)
        Standard deviation of the PSF in **voxels**, per axis; 0 leaves an axis alone.
    truncate : float
        Kernel radius in sigmas (scipy's convention).
    mode : str
        Boundary mode; the default ``"reflect"`` conserves the total grey value.

    Returns
    -------
    float32 array of the same shape.
    """
    from scipy import ndimage

    s = _sigma3(sigma)
    vol = np.asarray(volume, dtype=np.float32)
    if not any(v > 0 for v in s):
        return vol.copy()
    return ndimage.gaussian_filter(vol, s, mode=mode, truncate=truncate)


def _slice_rng(seed: int, stream: int, k: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(stream), int(k)]))


_STREAM_GAUSS, _STREAM_POISSON, _STREAM_RINGS = 1, 2, 3


def gaussian_noise(block: np.ndarray, std: float, seed: int, z0: int = 0) -> np.ndarray:
    """Add zero-mean Gaussian noise of standard deviation ``std`` (grey units), in place.

    The noise of global slice ``z0 + k`` comes from its own stream of ``seed``, so a volume
    rendered in chunks gets exactly the noise of a whole-volume render.
    """
    for k in range(block.shape[0]):
        rng = _slice_rng(seed, _STREAM_GAUSS, z0 + k)
        block[k] += (std * rng.standard_normal(block.shape[1:], dtype=np.float32)).astype(
            block.dtype, copy=False)
    return block


def poisson_noise(block: np.ndarray, photons: float, reference: float, seed: int,
                  z0: int = 0) -> np.ndarray:
    """Photon (Poisson) noise, in place: ``v -> Poisson(photons * v / reference) * reference
    / photons``.

    ``photons`` is the expected count at grey level ``reference`` (the grain level), so the
    relative noise there is ``1 / sqrt(photons)``. Negative grey values count as 0. Per-slice
    streams as in :func:`gaussian_noise`.
    """
    scale = float(photons) / float(reference)
    for k in range(block.shape[0]):
        rng = _slice_rng(seed, _STREAM_POISSON, z0 + k)
        lam = np.clip(block[k].astype(np.float64) * scale, 0.0, None)
        block[k] = (rng.poisson(lam) / scale).astype(block.dtype)
    return block


def _radius_map(ny, nx, center_yx=None):
    cy, cx = ((ny - 1) / 2.0, (nx - 1) / 2.0) if center_yx is None else center_yx
    y = np.arange(ny, dtype=np.float64)[:, None] - cy
    x = np.arange(nx, dtype=np.float64)[None, :] - cx
    return np.hypot(y, x)


def cupping_map(ny, nx, amplitude, center_yx=None, radius=None) -> np.ndarray:
    """Radial beam-hardening (cupping) factor ``1 - amplitude (1 - (rho / R)^2)``.

    Parameters
    ----------
    ny, nx : int
        Slice shape.
    amplitude : float
        Fractional contrast loss on the axis (0 = none, 0.1 = 10 % darker centre).
    center_yx : (cy, cx), optional
        Rotation axis in voxels; default the slice centre.
    radius : float, optional
        ``R`` in voxels (the factor is 1 at and beyond it); default the largest distance
        from the axis to a slice corner.

    Returns
    -------
    (ny, nx) float32 factor applied to the contrast ``grey - void``.
    """
    rho = _radius_map(ny, nx, center_yx)
    R = float(rho.max()) if radius is None else float(radius)
    R = max(R, 1e-12)
    return (1.0 - amplitude * (1.0 - np.minimum(rho / R, 1.0) ** 2)).astype(np.float32)


def ring_map(ny, nx, n_rings, amplitude, seed, center_yx=None, width=0.7) -> np.ndarray:
    """Additive ring artefacts about the z axis (the same in every slice).

    ``n_rings`` rings at uniformly drawn radii (inside the largest circle of the slice),
    each a Gaussian profile in radius of ``width`` voxels with an amplitude drawn uniformly
    in ``[-amplitude, amplitude]`` (grey units).

    Returns
    -------
    (ny, nx) float32 map to add to every slice.
    """
    rho = _radius_map(ny, nx, center_yx)
    rng = _slice_rng(seed, _STREAM_RINGS, 0)
    rmax = min(ny, nx) / 2.0
    radii = rng.uniform(1.0, max(rmax, 1.5), int(n_rings))
    amps = rng.uniform(-1.0, 1.0, int(n_rings)) * float(amplitude)
    out = np.zeros((ny, nx), np.float64)
    for r, a in zip(radii, amps):  # a handful of rings, vectorised over the slice
        out += a * np.exp(-0.5 * ((rho - r) / width) ** 2)
    return out.astype(np.float32)


def quantise(block: np.ndarray, dtype) -> np.ndarray:
    """Round and clip to an integer dtype's range (uint8, uint16), or cast to float32."""
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return block.astype(dtype, copy=False)
    info = np.iinfo(dtype)
    src = np.ascontiguousarray(block)
    if src.dtype not in (np.float32, np.float64):
        src = src.astype(np.float64)
    out = np.empty(src.shape, dtype=dtype)
    quantise_into(src, out, float(info.min), float(info.max))
    return out


def default_grey_levels(dtype) -> dict:
    """Default grey levels ``{"void", "grain", "wall"}`` for an output dtype."""
    dtype = np.dtype(dtype).name
    if dtype == "uint8":
        return {"void": 40.0, "grain": 200.0, "wall": 120.0}
    if dtype == "uint16":
        return {"void": 10000.0, "grain": 40000.0, "wall": 25000.0}
    return {"void": 0.0, "grain": 1.0, "wall": 0.5}


# ============================================================================ parameters

def _sigma3(sigma) -> tuple[float, float, float]:
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64).reshape(-1), (3,)) \
        if np.ndim(sigma) == 0 or np.size(sigma) in (1, 3) else None
    if s is None:
        raise InputError(f"blur sigma must be one number or three (z, y, x), got {sigma!r}")
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InputError(f"blur sigma must be >= 0, got {sigma!r}")
    return tuple(float(v) for v in s)


@dataclass(frozen=True)
class Imaging:
    """Imaging-model parameters (all optional; the default renders the clean field).

    Attributes
    ----------
    blur : float or (sz, sy, sx)
        Gaussian PSF standard deviation in voxels.
    snr : float, optional
        Gaussian noise with std ``|grain - void| / snr`` (grey units).
    photons : float, optional
        Poisson photon noise: expected count at the grain grey level.
    cupping : float
        Radial beam-hardening contrast loss on the axis (fraction, see :func:`cupping_map`).
    rings : int
        Number of ring artefacts about the z axis.
    ring_amplitude : float
        Ring amplitude as a fraction of the grain-void contrast.
    dtype : {"uint8", "uint16", "float32"}
        Output dtype.
    grey : dict, optional
        ``{"void", "grain", "wall"}`` grey levels in output units; default by dtype
        (:func:`default_grey_levels`).
    """

    blur: float | tuple = 0.0
    snr: float | None = None
    photons: float | None = None
    cupping: float = 0.0
    rings: int = 0
    ring_amplitude: float = 0.05
    dtype: str = "float32"
    grey: dict | None = None

    def __post_init__(self):
        object.__setattr__(self, "blur", _sigma3(self.blur))
        if self.snr is not None and not (np.isfinite(self.snr) and self.snr > 0):
            raise InputError(f"SNR must be > 0, got {self.snr}")
        if self.photons is not None and not (np.isfinite(self.photons) and self.photons > 0):
            raise InputError(f"photon count must be > 0, got {self.photons}")
        if not (np.isfinite(self.cupping) and 0 <= self.cupping < 1):
            raise InputError(f"cupping must be in [0, 1), got {self.cupping}")
        if int(self.rings) < 0 or int(self.rings) != self.rings:
            raise InputError(f"rings must be a non-negative integer, got {self.rings}")
        if not (np.isfinite(self.ring_amplitude) and self.ring_amplitude >= 0):
            raise InputError(f"ring amplitude must be >= 0, got {self.ring_amplitude}")
        if str(self.dtype) not in DTYPES:
            raise InputError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        object.__setattr__(self, "dtype", str(self.dtype))
        grey = default_grey_levels(self.dtype)
        if self.grey is not None:
            unknown = set(self.grey) - set(grey)
            if unknown:
                raise InputError(f"unknown grey level(s) {sorted(unknown)} (void, grain, wall)")
            grey.update({k: float(v) for k, v in self.grey.items()})
        if grey["grain"] == grey["void"]:
            raise InputError("grain and void grey levels must differ")
        object.__setattr__(self, "grey", grey)

    @property
    def contrast(self) -> float:
        """Grain-void contrast ``|grain - void|`` in grey units."""
        return abs(self.grey["grain"] - self.grey["void"])

    @property
    def noise_std(self) -> float:
        """Std of the Gaussian noise (grey units); 0 without ``snr``."""
        return self.contrast / self.snr if self.snr else 0.0

    @property
    def clean(self) -> bool:
        return not (any(self.blur) or self.snr or self.photons or self.cupping or self.rings)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["blur"] = list(self.blur)
        d["noise_std"] = self.noise_std
        d["blur_mode"] = "reflect"
        d["blur_truncate"] = 4.0
        d["order"] = ["partial_volume", "blur", "cupping", "rings", "poisson", "gaussian",
                      "quantise"]
        return d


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
        Cylinder domains: render the container (side wall and floor) as its own phase.
    box_walls : bool
        Box domains: render four side walls and a floor (open top) around the box, of
        thickness ``wall_thickness``, as the container phase (default off: a box is often
        a cut-out of a larger sample).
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
            lo = np.array([cx - dom.radius - t, cy - dom.radius - t, dom.z_min - t])
            hi = np.array([cx + dom.radius + t, cy + dom.radius + t, dom.z_max])
        else:
            t = 0.25 * d if wall_thickness is None else float(wall_thickness)
            if not t >= 0:
                raise InputError(f"wall thickness must be >= 0, got {wall_thickness}")
            t = t if box_walls else 0.0
            lo = np.asarray(dom.lower, dtype=np.float64) - np.array([t, t, t])
            hi = np.asarray(dom.upper, dtype=np.float64) + np.array([t, t, 0.0])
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
            bl = (np.asarray(dom.lower) - origin) / s
            bu = (np.asarray(dom.upper) - origin) / s
            cont = {"kind": "box", "lower_xyz": [float(v) for v in bl],
                    "upper_xyz": [float(v) for v in bu], "thickness": float(t / s)}
        if isinstance(dom, Cylinder) and container and t > 0:
            cont = {"kind": "cylinder",
                    "center_yx": [float((cy - origin[1]) / s), float((cx - origin[0]) / s)],
                    "r_in": float(dom.radius / s), "r_out": float((dom.radius + t) / s),
                    "z_floor": float((dom.z_min - t - origin[2]) / s),
                    "z_in": float((dom.z_min - origin[2]) / s),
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


# ============================================================================ rendering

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


def render_block(plan: RenderPlan, imaging: Imaging | None = None, seed: int = 0,
                 z0: int = 0, z1: int | None = None, clean: bool = False) -> np.ndarray:
    """Render global slices ``[z0, z1)`` of the final image.

    Equal, exactly, to the same slices of a whole-volume render: the blur reads a halo of
    rendered slices, the noise of each slice has its own seeded stream.

    Parameters
    ----------
    plan : RenderPlan
    imaging : Imaging, optional
        Default: clean float32 (void 0, grain 1, wall 0.5).
    seed : int
        Seed of every random effect (noise, rings).
    z0, z1 : int
        Slice range (default the whole volume).
    clean : bool
        Return the noise-free, unblurred grey field in float32 (the partial-volume truth).

    Returns
    -------
    ``(z1 - z0, ny, nx)`` array of ``imaging.dtype`` (float32 when ``clean``).
    """
    im = imaging or Imaging()
    nz, ny, nx = plan.shape
    z1 = nz if z1 is None else int(z1)
    z0 = int(z0)
    if not 0 <= z0 < z1 <= nz:
        raise ValueError(f"slice range [{z0}, {z1}) outside [0, {nz})")
    g = im.grey
    hz = 0 if clean else blur_halo(im.blur)[0]
    za, zb = max(0, z0 - hz), min(nz, z1 + hz)
    f, w = _occupancy(plan, za, zb)
    grey = f
    if g["grain"] - g["void"] != 1.0:
        grey *= np.float32(g["grain"] - g["void"])
    if w is not None:
        grey += np.float32(g["wall"] - g["void"]) * w
        del w
    if g["void"] != 0.0:
        grey += np.float32(g["void"])
    if not clean and any(im.blur):
        grey = blur(grey, im.blur)
    grey = np.ascontiguousarray(grey[z0 - za:z1 - za])
    if clean:
        return grey
    return _after_blur(grey, im, seed, z0)


def _after_blur(grey: np.ndarray, im: Imaging, seed: int, z0: int) -> np.ndarray:
    """Cupping, rings, Poisson, Gaussian noise, quantisation (in this order), in place."""
    _, ny, nx = grey.shape
    g = im.grey
    if im.cupping:
        m = cupping_map(ny, nx, im.cupping)
        grey -= np.float32(g["void"])
        grey *= m
        grey += np.float32(g["void"])
    if im.rings:
        grey += ring_map(ny, nx, im.rings, im.ring_amplitude * im.contrast, seed)
    if im.photons:
        poisson_noise(grey, im.photons, g["grain"], seed, z0)
    if im.snr:
        gaussian_noise(grey, im.noise_std, seed, z0)
    return quantise(grey, im.dtype)


def apply_imaging(fraction: np.ndarray, imaging: Imaging | None = None, seed: int = 0,
                  z0: int = 0, wall: np.ndarray | None = None) -> np.ndarray:
    """Apply the whole imaging model to a partial-volume field held in memory.

    Parameters
    ----------
    fraction : (nz, ny, nx) array
        Grain fraction in [0, 1] (e.g. from :func:`sphere_field`).
    imaging : Imaging, optional
        Parameters (default: clean float32, void 0, grain 1).
    seed : int
        Seed of noise and rings.
    z0 : int
        Global index of slice 0 (selects the per-slice noise streams, so a block gets the
        noise it has inside a larger render). Cupping and rings are centred on this
        array's slice centre.
    wall : (nz, ny, nx) array, optional
        Container fraction (drawn at the wall grey level).

    Returns
    -------
    Array of ``imaging.dtype``: grey levels, blurred over this array (reflect boundary),
    then cupping, rings, Poisson and Gaussian noise, quantisation.
    """
    im = imaging or Imaging()
    g = im.grey
    grey = np.asarray(fraction, dtype=np.float32) * np.float32(g["grain"] - g["void"])
    if wall is not None:
        grey += np.float32(g["wall"] - g["void"]) * np.asarray(wall, dtype=np.float32)
    grey += np.float32(g["void"])
    if any(im.blur):
        grey = blur(grey, im.blur)
    return _after_blur(np.ascontiguousarray(grey), im, seed, z0)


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


def _bytes_per_slice(plan: RenderPlan) -> int:
    # grain field, container field or blur output, quantised copy: ~16 bytes per voxel
    # (noise and ring temporaries are per slice)
    return 16 * plan.shape[1] * plan.shape[2]


def chunk_slices_for(plan: RenderPlan, imaging: Imaging, memory_budget: int) -> int:
    """Largest chunk (in slices) whose working set fits ``memory_budget`` bytes."""
    h = blur_halo(imaging.blur)[0]
    k = int(memory_budget // _bytes_per_slice(plan)) - 2 * h
    if k < 1:
        raise InputError(f"one slice with its blur halo ({2 * h + 1} slices of "
                         f"{plan.shape[1]} x {plan.shape[2]}) exceeds the memory budget of "
                         f"{memory_budget / 2**20:.0f} MiB")
    return min(k, plan.shape[0])


def iter_chunks(plan: RenderPlan, imaging: Imaging | None = None, seed: int = 0,
                chunk_slices: int = 64, progress: bool = False) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(z0, block)`` for consecutive chunks of ``chunk_slices`` slices."""
    from tqdm.auto import tqdm

    im = imaging or Imaging()
    nz = plan.shape[0]
    starts = range(0, nz, max(1, int(chunk_slices)))
    for z0 in tqdm(starts, desc="render", unit="chunk", disable=not progress):
        yield z0, render_block(plan, im, seed, z0, min(nz, z0 + int(chunk_slices)))


def render(packing_or_plan, voxels_per_diameter: float | None = None, *,
           imaging: Imaging | None = None, seed: int = 0, clean: bool = False,
           memory_budget: int = DEFAULT_MEMORY_BUDGET, **plan_kwargs) -> np.ndarray:
    """Render a whole volume in memory.

    Parameters
    ----------
    packing_or_plan : Packing or RenderPlan
    voxels_per_diameter : float, optional
        Passed to :func:`plan_render` with ``plan_kwargs`` when a packing is given.
    imaging, seed, clean
        As in :func:`render_block`.
    memory_budget : int
        Bytes; a larger volume raises :class:`InputError` (use :func:`write_stack`, which
        renders chunk by chunk).

    Returns
    -------
    ``(nz, ny, nx)`` array.
    """
    plan = packing_or_plan if isinstance(packing_or_plan, RenderPlan) else \
        plan_render(packing_or_plan, voxels_per_diameter, **plan_kwargs)
    need = _bytes_per_slice(plan) * (plan.shape[0] + 2 * blur_halo((imaging or Imaging()).blur)[0])
    if need > memory_budget:
        raise InputError(f"a {'x'.join(map(str, plan.shape))} volume needs about "
                         f"{need / 2**20:.0f} MiB, over the memory budget of "
                         f"{memory_budget / 2**20:.0f} MiB; render it in chunks")
    return render_block(plan, imaging, seed, clean=clean)


# ============================================================================ files

def stack_paths(path) -> dict:
    """The files of a stack ``STACK.tif``: tif, truth csv/json, metadata json (the names
    :mod:`xct2kg.stack` reads)."""
    from xct2kg.packing import sidecar_path
    from xct2kg.stack import stack_sidecar_path, truth_path

    path = Path(path)
    return {"tif": path, "truth_csv": truth_path(path),
            "truth_json": sidecar_path(truth_path(path)), "json": stack_sidecar_path(path)}


def write_stack(packing_or_plan, path, voxels_per_diameter: float | None = None, *,
                imaging: Imaging | None = None, seed: int = 0, chunk_slices: int | None = None,
                memory_budget: int = DEFAULT_MEMORY_BUDGET, progress: bool = True,
                source: dict | None = None, **plan_kwargs) -> dict:
    """Render chunk by chunk straight into an ImageJ TIFF stack, with truth and metadata.

    Writes (each atomically): ``STACK.tif`` (ImageJ hyperstack, axes ZYX, voxel size in
    the resolution tags and ImageJ ``spacing``/``unit``), ``STACK.truth.csv`` + ``.json``
    (:func:`truth_packing`), ``STACK.json`` (format, shape, dtype, grey levels, affine,
    every imaging parameter, seed, version).

    Parameters
    ----------
    chunk_slices : int, optional
        Slices per chunk; default the largest that fits ``memory_budget``. 0 renders the
        volume in one piece (an error if it exceeds the budget).

    Returns
    -------
    dict
        The ``STACK.json`` content.
    """
    plan = packing_or_plan if isinstance(packing_or_plan, RenderPlan) else \
        plan_render(packing_or_plan, voxels_per_diameter, **plan_kwargs)
    im = imaging or Imaging()
    paths = stack_paths(path)
    if paths["tif"].suffix.lower() not in (".tif", ".tiff"):
        raise InputError(f"output must end in .tif or .tiff, got {paths['tif'].name}")
    nz, ny, nx = plan.shape
    if chunk_slices is None:
        chunk = chunk_slices_for(plan, im, memory_budget)
    elif int(chunk_slices) == 0:
        need = _bytes_per_slice(plan) * nz
        if need > memory_budget:
            raise InputError(f"the {nz}x{ny}x{nx} volume needs about {need / 2**20:.0f} MiB "
                             f"unchunked, over the memory budget of "
                             f"{memory_budget / 2**20:.0f} MiB; allow chunking")
        chunk = nz
    else:
        chunk = int(chunk_slices)
        if chunk < 0:
            raise InputError(f"chunk slices must be >= 0, got {chunk_slices}")
    s = plan.voxel_size
    units = plan.packing.units
    meta = {"format": STACK_FORMAT, "shape_zyx": [nz, ny, nx], "dtype": im.dtype,
            "voxel_size": [s, s, s], "units": units, "grey_levels": dict(im.grey),
            "seed": int(seed), "imaging": im.to_json(), "geometry": plan.to_json(),
            "chunk_slices": chunk, "truth": paths["truth_csv"].name,
            "source": source or {}, "version": __version__}
    blocks = (block for _, block in iter_chunks(plan, im, seed, chunk, progress))
    write_stack_files(plan, paths, meta, blocks, (min(im.grey.values()), max(im.grey.values())))
    return meta


def write_stack_files(plan: RenderPlan, paths: dict, meta: dict, blocks,
                      display_range: tuple[float, float]) -> None:
    """Write rendered blocks as ``STACK.tif``, then the truth table and ``STACK.json``.

    The one writer of every rendered stack (:func:`write_stack` and the scanner mode,
    :func:`synthetic.scanner.write_ct_stack`); each file is written atomically.

    Parameters
    ----------
    plan : RenderPlan
        Geometry (shape, voxel size, truth).
    paths : dict
        :func:`stack_paths` of the output.
    meta : dict
        ``STACK.json`` content; must hold ``dtype`` and ``units``. ``meta["tiff"]`` is set
        here (``"imagej"`` or ``"bigtiff"``).
    blocks : iterable of ``(k, ny, nx)`` arrays
        Consecutive slabs of the volume, in z order, of ``meta["dtype"]``.
    display_range : (min, max)
        ImageJ display range (grey units).
    """
    import tifffile

    nz, ny, nx = plan.shape
    s = plan.voxel_size
    units = meta["units"]
    dtype = np.dtype(meta["dtype"])

    def pages():
        for block in blocks:
            for k in range(block.shape[0]):
                yield block[k:k + 1]

    ij_unit = {"voxel": "pixel"}.get(units, units)
    imagej = nz * ny * nx * dtype.itemsize <= IMAGEJ_MAX_BYTES
    meta["tiff"] = "imagej" if imagej else "bigtiff"
    with atomic_path(paths["tif"]) as tmp:
        if imagej:
            with tifffile.TiffWriter(tmp, imagej=True) as tw:
                tw.write(pages(), shape=(nz, ny, nx), dtype=dtype,
                         resolution=(1.0 / s, 1.0 / s),
                         metadata={"spacing": s, "unit": ij_unit, "axes": "ZYX",
                                   "min": float(display_range[0]),
                                   "max": float(display_range[1])})
        else:  # past ImageJ's 4 GiB: BigTIFF, voxel size in the tags and the description
            with tifffile.TiffWriter(tmp, bigtiff=True) as tw:
                tw.write(pages(), shape=(nz, ny, nx), dtype=dtype,
                         resolution=(1.0 / s, 1.0 / s), contiguous=True,
                         metadata={"axes": "ZYX", "spacing": s, "unit": units})
    write_packing(truth_packing(plan), paths["truth_csv"])
    write_json(paths["json"], meta)
