"""Scanner mode: what a CT scanner records and reconstructs, slice by slice.

From the exact partial-volume phantom of :mod:`synthetic.render` (grain fraction ``f`` and
container fraction ``w`` of every voxel), each z slice goes through::

    line integrals P_f, P_w (parallel beam, or fan beam over 360 deg)
    -> polychromatic transmission  I = sum_e s_e exp(-(mu_grain[e] P_f + mu_wall[e] P_w))
    -> Poisson photon counts at the open-beam flux, n ~ Poisson(flux I)   (noise)
    -> detector blur (Gaussian across detector columns and rows, i.e. z: the scintillator
       spreads each quantum's light, so the noise is blurred too)
    -> per-pixel gain errors left after flat-fielding, (1 + g) n          (rings)
    -> flat field + log:  p = -ln(counts / flux)  (0 counts are logged as 0.5)
    -> (fan beam: rebinned to parallel rays)
    -> filtered back projection (ramp, Shepp-Logan or Hann filter)
    -> reconstruction circle (voxels outside it are exactly 0)
    -> optional point spread in the image (Gaussian, per axis: long in z as in confocal stacks)
    -> grey levels: void -> ``grey["void"]``, ``mu_grain_eff`` -> ``grey["grain"]``; quantise

Units: lengths in **voxels** (detector pixels are one voxel wide at the rotation axis),
attenuation coefficients in **1/voxel**, the flux in photons per detector pixel per
projection of the open beam. The void (between beads and around the tube) is air (``mu = 0``).
Beam hardening comes from the spectrum: the grain's attenuation differs between energies
more than the wall's, so long paths through the sample harden the beam, and the
reconstruction is cupped (darker on the axis than near the tube).

The projector is astra-toolbox on the CPU (``linear`` parallel / ``line_fanflat`` projectors,
``FBP`` algorithm); scikit-image's ``radon``/``iradon`` is the fallback (parallel beam only,
about 2.3x slower). astra's CPU FBP is parallel-beam only, so fan-beam sinograms are rebinned
to parallel rays (linear interpolation) before the FBP; cone beam needs astra's 3-D (CUDA)
algorithms and is not offered.

Every random effect (Poisson counts, gain errors) draws from a per-slice stream of ``seed``,
so a volume scanned in chunks equals, exactly, a volume scanned in one piece.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from collections.abc import Callable, Iterator

import numpy as np

from xct2kg import __version__
from xct2kg.errors import InputError

from ._ct_projectors import _Fan, _Parallel, astra_available, reconstruction_circle
from ._beam import Beam, beam_for_transmission
from ._imaging import DTYPES, _sigma3, _slice_rng, blur_halo, default_grey_levels, quantise
from ._phantom import RenderPlan, _occupancy
from ._render_kernels import add_cylinder_shell
from ._stack_writer import STACK_FORMAT, stack_paths, write_stack_files
from .render import DEFAULT_MEMORY_BUDGET

__all__ = ["Beam", "Scanner", "beam_for_transmission", "scan_fields", "scan_block", "scan",
           "iter_scan_chunks", "write_ct_stack", "reconstruction_circle", "cylinder_phantom",
           "astra_available",
           "GEOMETRIES", "FILTERS", "BACKENDS"]

GEOMETRIES = ("parallel", "fan")
FILTERS = ("ramp", "shepp-logan", "hann")
BACKENDS = ("auto", "astra", "skimage")
_STREAM_CT_POISSON, _STREAM_CT_GAIN = 11, 12
MIN_COUNTS = 0.5  # a pixel that counts 0 photons is logged as 0.5 (finite projection)
DEFAULT_CHUNK = 16  # slices per chunk (progress granularity; memory is checked too)


# ============================================================================ parameters

@dataclass(frozen=True)
class Scanner:
    """Parameters of the simulated scan (see the module docstring for the order).

    Attributes
    ----------
    beam : Beam
        Spectrum and attenuation (1/voxel).
    geometry : {"parallel", "fan"}
        Parallel beam over 180 deg, or a flat-detector fan beam over 360 deg.
    n_angles : int, optional
        Projections over the scan arc; default ``ceil(pi/2 * n_det)`` for parallel beam
        (twice that for fan beam), rounded up to even.
    source_distance, detector_distance : float
        Fan beam: source-to-axis and axis-to-detector distances in units of the field of
        view's diameter (defaults 3 and 1: a fan angle of about 19 deg, magnification 1.33).
    flux : float or None
        Open-beam photons per detector pixel per projection (Poisson noise); ``None``: no
        photon noise (the expected intensity is logged).
    gain_error : float
        Standard deviation of the relative gain error of each detector pixel left after
        flat-fielding (0.001-0.01 gives visible rings); one value per pixel and z row.
    detector_blur : float
        Gaussian blur of the detector, sigma in detector pixels, across columns and rows.
    filter : {"ramp", "shepp-logan", "hann"}
        FBP filter.
    psf : float or (sz, sy, sx)
        Gaussian point spread applied to the reconstruction (voxels, per axis).
    backend : {"auto", "astra", "skimage"}
        Projector and FBP; ``auto`` is astra-toolbox when it imports, else scikit-image.
    dtype : {"uint8", "uint16", "float32"}
        Output dtype.
    grey : dict, optional
        ``{"void", "grain"}`` output grey levels of the void (mu = 0) and of
        ``beam.mu_grain_eff``; default by dtype (:func:`synthetic.render.default_grey_levels`).
        Voxels outside the reconstruction circle are 0 whatever the levels.
    """

    beam: Beam
    geometry: str = "parallel"
    n_angles: int | None = None
    source_distance: float = 3.0
    detector_distance: float = 1.0
    flux: float | None = 1e4
    gain_error: float = 0.0
    detector_blur: float = 0.0
    filter: str = "ramp"
    psf: float | tuple = 0.0
    backend: str = "auto"
    dtype: str = "float32"
    grey: dict | None = None

    def __post_init__(self):
        if not isinstance(self.beam, Beam):
            raise InputError("scanner: beam must be a Beam")
        if self.geometry not in GEOMETRIES:
            raise InputError(f"geometry must be one of {GEOMETRIES}, got {self.geometry!r}")
        if self.n_angles is not None and not (int(self.n_angles) == self.n_angles
                                              and self.n_angles >= 8):
            raise InputError(f"number of angles must be an integer >= 8, got {self.n_angles}")
        if self.geometry == "fan" and not (np.isfinite(self.source_distance)
                                           and self.source_distance > 0.5):
            raise InputError(f"fan beam: source distance must exceed 0.5 field-of-view "
                             f"diameters, got {self.source_distance}")
        if not (np.isfinite(self.detector_distance) and self.detector_distance >= 0):
            raise InputError(f"detector distance must be >= 0, got {self.detector_distance}")
        if self.flux is not None and not (np.isfinite(self.flux) and self.flux > 0):
            raise InputError(f"flux must be > 0 photons per pixel, got {self.flux}")
        if not (np.isfinite(self.gain_error) and 0 <= self.gain_error < 0.3):
            raise InputError(f"gain error must be in [0, 0.3), got {self.gain_error}")
        if not (np.isfinite(self.detector_blur) and self.detector_blur >= 0):
            raise InputError(f"detector blur must be >= 0, got {self.detector_blur}")
        if self.filter not in FILTERS:
            raise InputError(f"FBP filter must be one of {FILTERS}, got {self.filter!r}")
        object.__setattr__(self, "psf", _sigma3(self.psf))
        if self.backend not in BACKENDS:
            raise InputError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if str(self.dtype) not in DTYPES:
            raise InputError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        object.__setattr__(self, "dtype", str(self.dtype))
        base = default_grey_levels(self.dtype)
        grey = {"void": base["void"], "grain": base["grain"]}
        if self.grey is not None:
            unknown = set(self.grey) - set(grey)
            if unknown:
                raise InputError(f"unknown grey level(s) {sorted(unknown)} (void, grain)")
            grey.update({k: float(v) for k, v in self.grey.items()})
        if grey["grain"] == grey["void"]:
            raise InputError("grain and void grey levels must differ")
        object.__setattr__(self, "grey", grey)

    @property
    def resolved_backend(self) -> str:
        """The backend that runs: ``astra`` or ``skimage``."""
        if self.backend == "auto":
            return "astra" if astra_available() else "skimage"
        return self.backend

    def grey_of(self, mu) -> np.ndarray:
        """Grey level of an attenuation coefficient (1/voxel) inside the circle."""
        g = self.grey
        return g["void"] + (g["grain"] - g["void"]) * np.asarray(mu) / self.beam.mu_grain_eff

    @classmethod
    def from_json(cls, d: dict) -> Scanner:
        """The scanner of a ``STACK.json`` ``imaging`` block written by :func:`write_ct_stack`
        (rescan slices of a stack, or the same scan with an effect switched off)."""
        names = {f.name for f in dataclasses.fields(cls)} - {"beam"}
        b = d["beam"]
        kw = {k: d[k] for k in names if k in d}
        if isinstance(kw.get("psf"), list):
            kw["psf"] = tuple(kw["psf"])
        return cls(Beam(b["weights"], b["mu_grain"], b["mu_wall"]), **kw)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["beam"] = self.beam.to_json()
        d["psf"] = list(self.psf)
        d["resolved_backend"] = self.resolved_backend
        d["wall_grey_thin"] = float(self.grey_of(self.beam.mu_wall_eff))
        d["outside_circle"] = 0.0
        d["order"] = ["partial_volume", "projection", "polychromatic_transmission",
                      "poisson", "detector_blur", "gain_error", "flat_field_log",
                      "fan_rebin" if self.geometry == "fan" else None, "fbp", "circle",
                      "psf", "grey", "quantise"]
        d["order"] = [v for v in d["order"] if v]
        return d


# ============================================================================ geometry

def _n_angles(sc: Scanner, n: int) -> int:
    """Projections over the arc: ``sc.n_angles`` or ``ceil(pi/2 n)`` rounded up to even
    (twice that over the 360 deg of a fan-beam scan)."""
    if sc.n_angles is not None:
        return int(sc.n_angles)
    k = math.ceil(math.pi / 2 * n)
    k += k % 2
    return 2 * k if sc.geometry == "fan" else k


def _make_projector(sc: Scanner, ny: int, nx: int):
    backend = sc.resolved_backend
    if backend == "astra" and not astra_available():
        raise InputError("the astra backend needs astra-toolbox (pip install astra-toolbox); "
                         "use the skimage backend")
    n = max(ny, nx)
    n_ang = _n_angles(sc, n)
    if sc.geometry == "fan":
        if backend != "astra":
            raise InputError("fan beam needs the astra backend (astra-toolbox); scikit-image "
                             "has parallel beam only")
        if n_ang % 2:
            raise InputError(f"fan beam over 360 deg needs an even number of angles, got {n_ang}")
        if sc.source_distance * n <= n / 2.0 + 2:
            raise InputError("fan beam: the source sits inside the field of view")
        return _Fan(ny, nx, n_ang, sc.filter, sc.source_distance, sc.detector_distance)
    return _Parallel(ny, nx, n_ang, sc.filter, backend)


# ============================================================================ the scan

class _Rolling:
    """Slices ``[a, b)`` of a z-ordered computation, each slice computed once while the
    requested windows move up monotonically (halos of neighbouring chunks are reused)."""

    def __init__(self, compute: Callable[[int, int], np.ndarray], nz: int):
        self.compute, self.nz = compute, nz
        self.z0, self.block = 0, None

    def get(self, a: int, b: int) -> np.ndarray:
        a, b = max(0, a), min(self.nz, b)
        c1 = self.z0 + (0 if self.block is None else self.block.shape[0])
        if self.block is None or a < self.z0 or a > c1:
            self.z0, self.block = a, self.compute(a, b)
        else:
            keep = self.block[a - self.z0:]
            if b > c1:
                keep = np.concatenate([keep, self.compute(c1, b)])
            self.z0, self.block = a, keep
        return self.block[:b - a]


class _Scan:
    """One scan of a phantom given as ``fields(za, zb) -> (grain, wall or None)``."""

    def __init__(self, fields, shape, sc: Scanner, seed: int, progress=None):
        self.fields, self.shape, self.sc, self.seed = fields, tuple(shape), sc, int(seed)
        nz, ny, nx = self.shape
        self.proj = _make_projector(sc, ny, nx)
        self.mask = reconstruction_circle(ny, nx)
        self.hd = blur_halo(sc.detector_blur)[0]
        self.hp = blur_halo(sc.psf)[0]
        self.progress = progress
        self._counts = _Rolling(self._compute_counts, nz)
        self._recon = _Rolling(self._compute_recon, nz)

    def close(self):
        self.proj.close()

    def _compute_counts(self, za, zb) -> np.ndarray:
        """Detected X-ray quanta of slices [za, zb), relative to the open-beam flux: the
        polychromatic transmission, with Poisson noise when a flux is set."""
        grain, wall = self.fields(za, zb)
        sc = self.sc
        n_ang, n_det = len(self.proj.angles), self.proj.n_det
        out = np.empty((zb - za, n_ang, n_det), np.float32)
        for k in range(zb - za):
            pf = self.proj.project(grain[k])
            pw = self.proj.project(wall[k]) if wall is not None and wall[k].any() else 0.0
            t = sc.beam.transmission(pf, pw)
            if sc.flux is not None:
                rng = _slice_rng(self.seed, _STREAM_CT_POISSON, za + k)
                t = rng.poisson(t * sc.flux) / sc.flux
            out[k] = t
        return out

    def _compute_log(self, za, zb) -> np.ndarray:
        """Flat-fielded log projections (line integrals) of slices [za, zb): detector blur
        (spreads the quanta and their noise over columns and rows), gain errors, log."""
        sc = self.sc
        counts = self._counts.get(za - self.hd, zb + self.hd)
        lo = max(0, za - self.hd)
        if sc.detector_blur > 0:
            from scipy import ndimage
            counts = ndimage.gaussian_filter(counts, (sc.detector_blur, 0.0, sc.detector_blur),
                                             mode="reflect", truncate=4.0)
        counts = counts[za - lo:zb - lo]
        out = np.empty(counts.shape, np.float64)
        floor = MIN_COUNTS / sc.flux if sc.flux is not None else 1e-12
        for k in range(zb - za):
            c = counts[k].astype(np.float64)
            if sc.gain_error > 0:
                g = _slice_rng(self.seed, _STREAM_CT_GAIN, za + k).standard_normal(c.shape[1])
                c *= np.maximum(1.0 + sc.gain_error * g, 1e-3)[None, :]
            out[k] = -np.log(np.maximum(c, floor))
        return out

    def _compute_recon(self, za, zb) -> np.ndarray:
        """FBP of slices [za, zb), in 1/voxel, 0 outside the circle."""
        logp = self._compute_log(za, zb)
        out = np.empty((zb - za,) + self.shape[1:], np.float32)
        for k in range(zb - za):
            out[k] = self.proj.reconstruct(logp[k])
            out[k][~self.mask] = 0.0
            if self.progress is not None:
                self.progress.update(1)
        return out

    def block(self, z0, z1) -> np.ndarray:
        """Final image of slices [z0, z1) (grey levels, dtype)."""
        sc = self.sc
        rec = self._recon.get(z0 - self.hp, z1 + self.hp)
        lo = max(0, z0 - self.hp)
        if any(sc.psf):
            from scipy import ndimage
            rec = ndimage.gaussian_filter(rec, sc.psf, mode="reflect", truncate=4.0)
        rec = rec[z0 - lo:z1 - lo]
        grey = sc.grey_of(rec).astype(np.float32)
        grey[:, ~self.mask] = 0.0
        return quantise(grey, sc.dtype)


def _check_shape(shape):
    nz, ny, nx = (int(v) for v in shape)
    if min(ny, nx) < 8:
        raise InputError(f"scanner mode needs slices of at least 8 x 8 voxels, got {ny} x {nx}")
    return nz, ny, nx


def scan_fields(grain: np.ndarray, scanner: Scanner, seed: int = 0,
                wall: np.ndarray | None = None) -> np.ndarray:
    """Scan a phantom held in memory.

    Parameters
    ----------
    grain : (nz, ny, nx) array
        Grain fraction of each voxel (a 2-D slice is taken as one slice).
    scanner : Scanner
    seed : int
        Seed of the Poisson counts and the gain errors.
    wall : (nz, ny, nx) array, optional
        Container fraction.

    Returns
    -------
    ``(nz, ny, nx)`` array of ``scanner.dtype``: the reconstruction in grey levels, 0 outside
    the reconstruction circle.
    """
    g = np.asarray(grain, dtype=np.float32)
    g = g[None] if g.ndim == 2 else g
    w = None if wall is None else np.asarray(wall, dtype=np.float32).reshape(g.shape)
    nz = _check_shape(g.shape)[0]
    s = _Scan(lambda a, b: (g[a:b], None if w is None else w[a:b]), g.shape, scanner, seed)
    try:
        return s.block(0, nz)
    finally:
        s.close()


def _plan_fields(plan: RenderPlan):
    return lambda za, zb: _occupancy(plan, za, zb)


def _bytes_per_slice(plan: RenderPlan, sc: Scanner) -> int:
    _, ny, nx = plan.shape
    n = max(ny, nx)
    n_ang = _n_angles(sc, n)
    n_det = 1.5 * n if sc.geometry == "fan" else n  # the fan's detector is wider
    # fields 8, reconstruction cache + psf + grey + quantised ~14 per voxel;
    # intensity cache 4 + float64 log projections 8 per detector sample
    return int(22 * ny * nx + 12 * n_ang * n_det)


def iter_scan_chunks(plan: RenderPlan, scanner: Scanner, seed: int = 0,
                     chunk_slices: int = DEFAULT_CHUNK, progress: bool = False
                     ) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(z0, block)`` for consecutive chunks of the scanned volume (grey levels)."""
    from tqdm.auto import tqdm

    nz = _check_shape(plan.shape)[0]
    bar = tqdm(total=nz, desc="ct scan", unit="slice", disable=not progress)
    s = _Scan(_plan_fields(plan), plan.shape, scanner, seed, progress=bar)
    try:
        step = max(1, int(chunk_slices))
        for z0 in range(0, nz, step):
            yield z0, s.block(z0, min(nz, z0 + step))
    finally:
        s.close()
        bar.close()


def scan_block(plan: RenderPlan, scanner: Scanner, seed: int = 0, z0: int = 0,
               z1: int | None = None) -> np.ndarray:
    """Scanned slices ``[z0, z1)`` of a render plan; equal, exactly, to the same slices of a
    whole-volume scan (the detector blur and the point spread read halos of slices)."""
    nz = plan.shape[0]
    z1 = nz if z1 is None else int(z1)
    if not 0 <= z0 < z1 <= nz:
        raise ValueError(f"slice range [{z0}, {z1}) outside [0, {nz})")
    _check_shape(plan.shape)
    s = _Scan(_plan_fields(plan), plan.shape, scanner, seed)
    try:
        return s.block(int(z0), z1)
    finally:
        s.close()


def scan(plan: RenderPlan, scanner: Scanner, seed: int = 0,
         memory_budget: int = DEFAULT_MEMORY_BUDGET) -> np.ndarray:
    """Scan a whole render plan in memory (see :func:`write_ct_stack` for large volumes)."""
    need = _bytes_per_slice(plan, scanner) * plan.shape[0]
    if need > memory_budget:
        raise InputError(f"a {'x'.join(map(str, plan.shape))} scan needs about "
                         f"{need / 2**20:.0f} MiB, over the memory budget of "
                         f"{memory_budget / 2**20:.0f} MiB; write it chunk by chunk")
    return scan_block(plan, scanner, seed)


def write_ct_stack(plan: RenderPlan, path, scanner: Scanner, *, seed: int = 0,
                   chunk_slices: int | None = None, memory_budget: int = DEFAULT_MEMORY_BUDGET,
                   progress: bool = True, source: dict | None = None) -> dict:
    """Scan a render plan chunk by chunk into ``STACK.tif`` with truth and metadata.

    Writes (atomically) the files of :func:`synthetic.render.write_stack`: ``STACK.tif``,
    ``STACK.truth.csv`` + ``.json`` (the beads in voxel coordinates of the stack) and
    ``STACK.json``, whose ``imaging`` block is ``{"kind": "ct", ...}`` with every scanner
    parameter (the beam's coefficients in 1/voxel).

    Returns
    -------
    dict
        The ``STACK.json`` content.
    """
    paths = stack_paths(path)
    if paths["tif"].suffix.lower() not in (".tif", ".tiff"):
        raise InputError(f"output must end in .tif or .tiff, got {paths['tif'].name}")
    nz, ny, nx = _check_shape(plan.shape)
    per = _bytes_per_slice(plan, scanner)
    fit = int(memory_budget // per) - 2 * (blur_halo(scanner.psf)[0]
                                           + blur_halo(scanner.detector_blur)[0])
    if fit < 1:
        raise InputError(f"one scanned slice needs about {per / 2**20:.1f} MiB with its halos, "
                         f"over the memory budget of {memory_budget / 2**20:.0f} MiB")
    if chunk_slices is None:
        chunk = min(DEFAULT_CHUNK, fit, nz)
    else:
        chunk = int(chunk_slices)
        if chunk < 1:
            raise InputError(f"chunk slices must be >= 1, got {chunk_slices}")
        if chunk > fit:
            raise InputError(f"{chunk} slices per chunk need about {chunk * per / 2**20:.0f} MiB, "
                             f"over the memory budget of {memory_budget / 2**20:.0f} MiB")
    s = plan.voxel_size
    imaging = {"kind": "ct", **scanner.to_json()}
    sc_probe = _make_projector(scanner, ny, nx)
    try:
        imaging["n_angles_used"] = int(len(sc_probe.angles))
        imaging["n_det"] = int(sc_probe.n_det)
        if scanner.geometry == "fan":
            imaging["fan"] = sc_probe.info
    finally:
        sc_probe.close()
    grey = dict(scanner.grey)
    grey["wall"] = float(scanner.grey_of(scanner.beam.mu_wall_eff))
    grey["outside"] = 0.0
    meta = {"format": STACK_FORMAT, "shape_zyx": [nz, ny, nx], "dtype": scanner.dtype,
            "voxel_size": [s, s, s], "units": plan.packing.units, "grey_levels": grey,
            "seed": int(seed), "imaging": imaging, "geometry": plan.to_json(),
            "chunk_slices": chunk, "truth": paths["truth_csv"].name,
            "source": source or {}, "version": __version__}
    blocks = (b for _, b in iter_scan_chunks(plan, scanner, seed, chunk, progress))
    lo, hi = min(grey.values()), max(grey.values())
    write_stack_files(plan, paths, meta, blocks, (lo, hi))
    return meta


# --------------------------------------------------------------------------- phantoms

def cylinder_phantom(nz: int, n: int, radius: float, wall: float = 0.0,
                     center_yx=None) -> tuple[np.ndarray, np.ndarray | None]:
    """A uniform grain cylinder (axis along z) of ``radius`` voxels in ``n x n`` slices, with
    an optional container shell of thickness ``wall`` around it: exact partial areas.

    Returns
    -------
    grain, wall : (nz, n, n) float32 arrays (``wall`` None when its thickness is 0).
    """
    c = ((n - 1) / 2.0, (n - 1) / 2.0) if center_yx is None else center_yx
    g = np.zeros((nz, n, n), np.float32)
    add_cylinder_shell(g, (0, 0, 0), c, 0.0, float(radius), -1.0, -1.0, nz + 1.0)
    w = None
    if wall > 0:
        w = np.zeros((nz, n, n), np.float32)
        add_cylinder_shell(w, (0, 0, 0), c, float(radius), float(radius + wall), -1.0, -1.0,
                           nz + 1.0)
    return g, w
