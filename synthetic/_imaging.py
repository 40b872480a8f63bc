"""The imaging model of :mod:`synthetic.render`: PSF blur, noise, cupping, rings, quantisation.

One function per effect (:func:`blur`, :func:`gaussian_noise`, :func:`poisson_noise`,
:func:`cupping_map`, :func:`ring_map`, :func:`quantise`), their parameters
(:class:`Imaging`), and :func:`apply_imaging` -- all of it on a field held in memory.
Lengths in voxels, arrays ``(z, y, x)``; every random effect draws from a per-slice stream
of its seed. The public names are re-exported by :mod:`synthetic.render`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from xct2kg.errors import InputError

from ._render_kernels import quantise_into

DTYPES = ("uint8", "uint16", "float32")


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


# ============================================================================ applying it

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
