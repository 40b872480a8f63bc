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

This module drives the render; its parts live in :mod:`synthetic._phantom` (geometry and
partial volume), :mod:`synthetic._imaging` (the imaging model) and
:mod:`synthetic._stack_writer` (the files), and every public name is importable from here.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from xct2kg import __version__
from xct2kg.errors import InputError

from ._imaging import DTYPES  # noqa: F401  (public constant, kept here)
from ._imaging import (Imaging, _after_blur, apply_imaging, blur, blur_halo,
                       cupping_map, default_grey_levels, gaussian_noise, poisson_noise,
                       quantise, ring_map)
from ._phantom import (RenderPlan, _occupancy, plan_render, sphere_field, sphere_template,
                       truth_packing)
from ._stack_writer import STACK_FORMAT, stack_paths, write_stack_files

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

DEFAULT_MEMORY_BUDGET = 1 << 30  # bytes


# ============================================================================ rendering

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
