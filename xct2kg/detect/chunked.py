"""Out-of-core detection: z slabs with halos, scheduled by dask.

A volume too large for memory (a 2048^3 uint16 stack is 16 GiB; the detector needs about
18 bytes per voxel, 4.5x the float32 volume) is cut into z slabs, and where the memory needs
it y-x tiles of them (:func:`plan_tasks` chooses them for the least work within the
memory limit). Each task reads its slab plus a halo of
``halo`` slices on both sides straight from the (memory-mapped) stack, runs
:func:`xct2kg.detect.detect` on it with the grey levels measured once for the whole volume,
and keeps the grains whose centres fall in its core slices. The halo holds every neighbour of
a core grain and its blur footprint, so each core grain is fitted in the same context as in
the whole volume; what differs is the slab's own fit of the common radius, blur and grey
levels, and where the fit stops (5e-3 voxel step tolerance): measured, centres differ from
the whole-volume fit by 0.006 voxel RMS (0.017 max) where their 3-D error against the
truth is 0.08 voxel RMS (d = 12, blur 1, SNR 10), and the diameter by 2e-4
(``tests/test_chunked.py``).

Scheduling goes through dask; every scheduler gives bit-identical tables (issue 14). The
threaded scheduler is the default: it was a race until :mod:`xct2kg.fft` locked each pyFFTW
plan's shared buffers (two slabs of one shape swapped spectra and lost grains), and, measured
on 2 cores (96^3, 768 grains, 4 slabs, scipy FFT, 5 interleaved repeats on a loaded machine),
it is the fastest: wall time 0.55-0.70x the synchronous scheduler's, a 2-worker
``dask.distributed.LocalCluster`` 1.28-1.4x, ``"processes"`` 1.85-2.1x. The numba kernels
are themselves parallel (``prange``) and FFTs threaded, so one slab already uses both cores;
threads overlap the GIL-free numpy/FFT parts of two slabs, while processes pay start-up
(imports, loading the cached kernels) and oversubscribe the cores. A
``dask.distributed.Client`` is what scales past one machine. A path is sent to the workers,
or else each task's own rows, never the whole array.

Resume: with ``cache`` each finished slab is written to its own file (atomically) beside a
manifest of the job; ``resume=True`` reuses them, so a killed run redoes only the slabs that
had not finished, and the result is the uninterrupted run's, bit for bit.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import InputError, NoGrainsError
from ..stack import read_block
from .levels import normalise, validate_volume
from .pipeline import FLAG_CUT, FLAG_OUTSIDE, Detection, detect, face_flags

__all__ = ["detect_chunked", "plan_slabs", "plan_tasks", "TaskPlan", "DETECT_BYTES_PER_VOXEL",
           "DETECT_FIXED_BYTES", "DETECT_SHARED_BYTES", "MEMORY_LIMIT", "TASKS_AT_ONCE_GAIN",
           "TASK_COST_VOXELS"]


#: Working memory of :func:`~xct2kg.detect.detect` per voxel it reads, bytes, beyond
#: :data:`DETECT_FIXED_BYTES`: measured (issue 15) as the peak RSS increase of ``detect``
#: with the chunked path's arguments (given levels, d = 20, blur 1) on blocks of the d = 20
#: LS-proxy tube (15,000 beads, SNR 10, uint16), each in its own process with the kernels
#: loaded first: 200^3 (8.0 Mvoxel) 306 MiB, 154 x 461^2 (32.7) 644, 310^3 (29.8) 521,
#: 390^3 (59.3) 948, 461^3 (98.0) 1526, 708 x 461^2 (150.5) 2312 MiB; least squares
#: 146 MiB + 14.9 B/voxel. The constants are rounded up: every measurement lies 5-20 %
#: under the estimate, 7-10 % at 100-150 Mvoxel (the earlier 56 B/voxel came from one small
#: slab, its fixed cost counted per voxel: 1.6-fold too much for a paper-size task).
DETECT_BYTES_PER_VOXEL = 16

#: Fixed part of one task's working memory, bytes (see :data:`DETECT_BYTES_PER_VOXEL`).
DETECT_FIXED_BYTES = 200 << 20

#: The task's own copy of its block (uint16 stacks), bytes per voxel.
BLOCK_BYTES_PER_VOXEL = 2

#: Memory of the process the tasks share, bytes, kept out of their share of the limit (so
#: that ``memory_limit`` bounds the whole run's peak RSS): the interpreter and libraries
#: (191 MiB after ``analyse``'s imports) and what the first task loads once, the numba
#: kernels and FFT plans (measured as a fresh process's increase over one with them loaded:
#: 98 MiB on 200^3 voxels, 95 MiB on 390^3): 289 MiB, rounded up with room for the mapped
#: file pages of a block being copied (2 B a voxel of it, until released).
DETECT_SHARED_BYTES = 512 << 20

#: Speed gained by each further task running at once (threads scheduler), as a fraction
#: of one task's: a conservative 0.2. The one-task runs keep 1.6 cores busy (the
#: paper-size run: 2267 CPU-s in 1401 s wall, 80-slice slabs of 2 x 2 tiles, one at a time),
#: so two at once gain at most 2 / 1.6 = 1.25x there; on small slabs threads took 0.55-0.70x
#: the synchronous wall time (module notes).
TASKS_AT_ONCE_GAIN = 0.2

#: Fixed cost of a task in voxels read that cost as much, from the CPU time of ``detect``
#: on the blocks of :data:`DETECT_BYTES_PER_VOXEL`: 9.0 CPU-s + 0.63 CPU-s per Mvoxel
#: (least squares, 8-150 Mvoxel), i.e. about 14 Mvoxel a task.
TASK_COST_VOXELS = 14_000_000

#: Default memory budget of the chunked detection's tasks together (and what they load
#: once, :data:`DETECT_SHARED_BYTES`), bytes.
MEMORY_LIMIT = 4 << 30


#: Working memory of ``detect(..., "auto")`` per voxel, bytes: measured 152 (peak RSS
#: increase 0.9 GiB on a 128 x 222 x 222 uint16 probe, d = 20), rounded up. The zero-padded
#: autocorrelation makes it three times :data:`DETECT_BYTES_PER_VOXEL`.
AUTO_BYTES_PER_VOXEL = 160


#: Largest y and x side of the automatic diameter's probe, voxels (128 x 256 x 256: about
#: 600 beads at d = 20, 1.3 GiB; a fixed size, so the peak memory does not grow with the
#: cross-section).
PROBE_SIDE = 256


def _probe_window(shape, memory_limit):
    """The sub-volume the automatic diameter is measured on: the middle 128 slices, cropped
    about the axis in y and x (square) to :data:`PROBE_SIDE` and to fit ``memory_limit``
    less the process's share :data:`DETECT_SHARED_BYTES` at :data:`AUTO_BYTES_PER_VOXEL`
    (at least 64 voxels a side)."""
    nz, ny, nx = shape
    mid = nz // 2
    z = slice(max(0, mid - 64), min(nz, mid + 64))
    side = PROBE_SIDE
    if memory_limit is not None:
        avail = max(float(memory_limit) - DETECT_SHARED_BYTES, 0.0)
        side = min(side, int(math.sqrt(avail / (AUTO_BYTES_PER_VOXEL * (z.stop - z.start)))))
    side = max(side, 64)
    y0 = max(0, (ny - side) // 2)
    x0 = max(0, (nx - side) // 2)
    return z, slice(y0, min(ny, y0 + side)), slice(x0, min(nx, x0 + side))


def _task_bytes(nz: int, ny: int, nx: int) -> float:
    """Estimated peak memory of one task reading ``nz x ny x nx`` voxels, bytes: the fixed
    cost plus the working memory per voxel and the task's own uint16 copy of its block."""
    return float(DETECT_FIXED_BYTES) + float(DETECT_BYTES_PER_VOXEL + BLOCK_BYTES_PER_VOXEL) \
        * nz * ny * nx


def plan_slabs(nz: int, chunk_slices: int, halo: int,
               min_read: int = 1) -> list[tuple[int, int, int, int]]:
    """Core and read ranges of the z slabs.

    ``min_read`` is the fewest slices a task may read (detection needs at least three
    diameters); short end slabs read further into their neighbour.

    Returns
    -------
    list of (core0, core1, read0, read1)
        Core slices ``[core0, core1)`` own the grains centred in ``[core0 - 0.5, core1 - 0.5)``
        (first and last slabs also own those centred outside the volume); the task reads
        ``[read0, read1)``.
    """
    if chunk_slices < 1:
        raise InputError(f"chunk_slices must be >= 1, got {chunk_slices}")
    out = []
    for c0 in range(0, nz, chunk_slices):
        c1 = min(nz, c0 + chunk_slices)
        r0, r1 = max(0, c0 - halo), min(nz, c1 + halo)
        if r1 - r0 < min_read:
            r0 = max(0, min(r0, r1 - min_read))
            r1 = min(nz, max(r1, r0 + min_read))
        out.append((c0, c1, r0, r1))
    return out


class TaskPlan(NamedTuple):
    """What :func:`plan_tasks` decided (see there)."""

    slabs: list
    plan: list
    tile: int | None
    task_bytes: float
    workers: int
    halo: int
    chunk_slices: int


def _sizes(n: int, smallest: int) -> list[int]:
    """The core lengths that cut ``n`` voxels into 1, 2, ... equal pieces (the last one no
    longer), at least ``smallest``; largest first."""
    out = sorted({int(math.ceil(n / k)) for k in range(1, n + 1)}, reverse=True)
    return [c for c in out if c >= smallest] or out[:1]


def plan_tasks(shape, diameter: float, chunk_slices, halo: int, tile: int | None = None,
               memory_limit: float | None = MEMORY_LIMIT, tile_halo: int | None = None,
               cpus: int | None = None) -> TaskPlan:
    """The tasks of :func:`detect_chunked`: z slabs, or y-x tiles of them.

    Among the plans whose tasks fit the memory, the one with the least work -- the voxels
    read (the halos are read, and detected, twice or more) plus :data:`TASK_COST_VOXELS` a
    task -- per unit of speed, ``w`` tasks at once counting ``1 + TASKS_AT_ONCE_GAIN
    (w - 1)``:

    - for ``w`` = ``cpus``, ..., 1 tasks at once, the candidates are every z core
      (``chunk_slices`` given: that one; ``"auto"``: each length that cuts the volume into
      1, 2, 3, ... equal slabs) with whole cross-sections (the slab ``halo``), and with every
      square y-x tile (``tile`` given: that one; else each length that cuts y or x into
      2, 3, ... equal tiles, at least ``2 d``; the ``tile_halo`` on every axis);
    - a candidate fits when its largest task's estimate (:func:`_task_bytes`:
      :data:`DETECT_FIXED_BYTES` + :data:`DETECT_BYTES_PER_VOXEL` and the block's own copy
      per voxel read) is at most ``(memory_limit - DETECT_SHARED_BYTES) / w``; each
      ``w``'s best is its fit with the least work (then the fewest tasks), and the plan is
      the ``w`` whose best has the least work per unit of speed;
    - nothing fits even alone: the candidate with the smallest estimate, one at a time.

    Threads overlap one task's serial stages with the other's (module notes), so two tasks
    at once beat one of twice the size unless their extra halos and fixed costs cost more
    (at the paper's size they do: one task of 474 slices x 489^2 at a time). The plan
    depends on the volume, the diameter, these arguments and ``cpus`` only -- never on the
    scheduler, so every scheduler gives the same bits.

    Parameters
    ----------
    shape : (nz, ny, nx)
    diameter : float
        Voxels; every task reads at least ``3 d + 1`` voxels along each cut axis.
    chunk_slices : int or "auto"
        Core slices per slab (kept as given), or ``"auto"``: chosen with the tile.
    halo : int
        Voxels read beyond the core on each side of a cut axis (z slabs).
    tile : int, optional
        Core voxels of a tile in y and x (kept as given); default whole slabs or tiles as
        the memory needs.
    memory_limit : float or None
        Bytes for all running tasks together and the process they share
        (:data:`DETECT_SHARED_BYTES`); None: no limit (the least work: one task for
        ``"auto"``).
    tile_halo : int, optional
        The halo (every axis) when the slabs are tiled; default ``halo``.
    cpus : int, optional
        Most tasks at once; default the CPU count.

    Returns
    -------
    TaskPlan
        ``slabs``: :func:`plan_slabs` along z (core0, core1, read0, read1); ``plan``: per task
        the core and read ranges, ``((z0, z1),)`` or ``((z0, z1), (y0, y1), (x0, x1))``;
        ``tile`` (None: whole slabs); ``task_bytes``: the largest task's estimate;
        ``workers``: tasks to run at once (``DETECT_SHARED_BYTES + workers * task_bytes
        <= memory_limit`` whenever one task fits); ``halo``: the halo used;
        ``chunk_slices``: the z core used.
    """
    nz, ny, nx = (int(v) for v in shape)
    d = float(diameter)
    min_read = int(math.ceil(3 * d)) + 1
    auto = isinstance(chunk_slices, str)
    if auto and chunk_slices != "auto":
        raise InputError(f"chunk_slices must be a number of slices or 'auto', got "
                         f"{chunk_slices!r}")
    if not auto and int(chunk_slices) < 1:
        raise InputError(f"chunk_slices must be >= 1, got {chunk_slices}")
    if tile is not None and int(tile) < 1:
        raise InputError(f"tile must be >= 1, got {tile}")
    cpus = max(1, int(cpus or os.cpu_count() or 1))
    t_halo = halo if tile_halo is None else int(tile_halo)
    z_cores = _sizes(nz, 1) if auto else [int(chunk_slices)]
    smallest_tile = max(int(math.ceil(2 * d)), 1)
    if tile is not None:
        tiles = [int(tile)]
    elif memory_limit is None:
        tiles = []
    else:
        # each y and x piece count's smallest tile (a larger one reads as much, in larger
        # tasks)
        tiles = sorted({t for n in (ny, nx) for t in _sizes(n, smallest_tile)
                        if t < max(ny, nx)}, reverse=True)

    def axis(n, core, h):
        ranges = plan_slabs(n, core, h, min_read=min_read)
        reads = [r1 - r0 for _, _, r0, r1 in ranges]
        return ranges, sum(reads), max(reads)

    # (voxels read, tasks, estimate of the largest, z core, tile)
    cands = []
    if tile is None:
        for cz in z_cores:
            _, zsum, zmax = axis(nz, cz, halo)
            n = len(range(0, nz, cz))
            cands.append((zsum * ny * nx, n, _task_bytes(zmax, ny, nx), cz, None))
    yx = {}
    for t in tiles:
        _, ysum, ymax = axis(ny, t, t_halo)
        _, xsum, xmax = axis(nx, t, t_halo)
        yx[t] = (ysum * xsum, ymax, xmax, len(range(0, ny, t)) * len(range(0, nx, t)))
    for cz in z_cores if tiles else ():
        _, zsum, zmax = axis(nz, cz, t_halo)
        nzs = len(range(0, nz, cz))
        for t, (area, ymax, xmax, nyx) in yx.items():
            cands.append((zsum * area, nzs * nyx, _task_bytes(zmax, ymax, xmax), cz, t))
    best, workers, score = None, 1, math.inf
    limit = math.inf if memory_limit is None else float(memory_limit) - DETECT_SHARED_BYTES

    def work(c):  # voxels read, and each task's fixed cost in voxels
        return c[0] + TASK_COST_VOXELS * c[1]

    for w in range(cpus, 0, -1):
        fits = [c for c in cands if c[2] <= limit / w]
        if not fits:
            continue
        pick = min(fits, key=lambda c: (work(c), c[1], c[4] is not None, -c[3]))
        at_once = max(1, min(w, pick[1]))
        # work per unit of speed: more tasks at once only where they pay for the smaller
        # tasks' extra halos and fixed costs
        s = work(pick) / (1.0 + TASKS_AT_ONCE_GAIN * (at_once - 1))
        if s < score:
            best, workers, score = pick, at_once, s
    if best is None:  # not even one task fits: the smallest, alone
        best = min(cands, key=lambda c: (c[2], c[0]))
    _, _, per_task, cz, tile = best
    h = halo if tile is None else t_halo
    slabs = plan_slabs(nz, cz, h, min_read=min_read)
    if tile is None:
        plan = [(((z[0], z[1]),), ((z[2], z[3]),)) for z in slabs]
    else:
        ys = plan_slabs(ny, tile, h, min_read=min_read)
        xs = plan_slabs(nx, tile, h, min_read=min_read)
        plan = [(((z[0], z[1]), (y[0], y[1]), (x[0], x[1])),
                 ((z[2], z[3]), (y[2], y[3]), (x[2], x[3])))
                for z in slabs for y in ys for x in xs]
    return TaskPlan(slabs, plan, tile, per_task, workers, h, cz)


def _open(source):
    if isinstance(source, (str, Path)):
        from ..stack import open_volume

        return open_volume(source).data
    return source


_PART_ARRAYS = ("centres", "radii", "score", "residual", "flag", "centre_std")
_PART_SCALARS = ("diameter", "diameter_std", "blur", "void", "grain", "noise")


def _empty_part(core, read):
    return {"centres": np.empty((0, 3)), "radii": np.empty(0), "score": np.empty(0),
            "residual": np.empty(0), "flag": np.empty(0, np.int64),
            "centre_std": np.empty((0, 3)), **{k: float("nan") for k in _PART_SCALARS},
            "info": _part_info(core, read, 0, 0.0)}


def _part_info(core, read, n, seconds, warnings=()) -> dict:
    """``slab``/``read``: the z ranges; ``tile``/``tile_read``: the y, x ranges of a tile."""
    info = {"slab": list(core[0]), "read": list(read[0]), "n": n, "seconds": seconds}
    if len(core) == 3:
        info["tile"] = [list(core[1]), list(core[2])]
        info["tile_read"] = [list(read[1]), list(read[2])]
    if warnings:
        info["warnings"] = list(warnings)
    return info


def _slab_file(cache, core) -> Path:
    name = "-".join(f"{a:06d}-{b:06d}" for a, b in core)
    return Path(cache) / f"slab-{name}.npz"


def _save_part(path: Path, part: dict) -> None:
    import json

    from ..io import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **{k: part[k] for k in _PART_ARRAYS},
                 scalars=np.array([part[k] for k in _PART_SCALARS], float),
                 info=json.dumps(part["info"]))


def _load_part(path: Path):
    """A finished slab from the cache, or None if the file is missing or unreadable."""
    import json

    try:
        with np.load(path, allow_pickle=False) as z:
            part = {k: z[k].copy() for k in _PART_ARRAYS}
            part.update(zip(_PART_SCALARS, (float(v) for v in z["scalars"])))
            part["info"] = json.loads(str(z["info"]))
    except (OSError, ValueError, KeyError, EOFError):
        return None
    return part


def _detect_slab(source, core, read, shape, diameter, kwargs, cache=None):
    """Detect in one slab (or tile); keep the grains whose centres its core voxels own.

    ``core`` and ``read`` are ``((z0, z1),)`` for a z slab of the whole cross-section or
    ``((z0, z1), (y0, y1), (x0, x1))`` for a tile; ``shape`` is the whole volume's.
    ``source`` is the stack path (the task reads its voxels) or the task's voxels
    themselves. With ``cache`` (a folder) a finished slab is read from / written to its own
    file, so a killed run redoes only the slabs that had not finished.
    """
    if cache is not None:
        done = _load_part(_slab_file(cache, core))
        if done is not None:
            done["info"]["cached"] = True
            return done
    sl = tuple(slice(a, b) for a, b in read)
    # a copy, and the file's pages released: a long-lived memmap would otherwise keep every
    # slab it was read through resident (RSS grew by the whole stack over a paper-size run)
    if isinstance(source, np.ndarray):  # the task's own voxels
        block = read_block(source)
    else:
        block = read_block(_open(source), sl)
    try:
        if tuple(block.shape[1:]) != tuple(shape[1:]) and kwargs.get("rings", "auto") != "off":
            # a tile's field of view is not the slice's: its centre is not the rotation
            # axis the rings are about
            kwargs = dict(kwargs, rings="off")
        det = detect(block, diameter, **kwargs)
    except NoGrainsError:  # an empty slab (e.g. above a poured bed): nothing to own
        part = _empty_part(core, read)
    else:
        cen = det.centres.copy()
        own = np.ones(len(cen), bool)
        for ax, ((c0, c1), (r0, _)) in enumerate(zip(core, read)):
            cen[:, ax] += r0
            lo = -np.inf if c0 == 0 else c0 - 0.5
            hi = np.inf if c1 == shape[ax] else c1 - 0.5
            own &= (cen[:, ax] >= lo) & (cen[:, ax] < hi)
        part = {"centres": cen[own], "radii": det.radii[own], "score": det.score[own],
                "residual": det.residual[own], "flag": det.flag[own],
                "centre_std": det.centre_std[own], "diameter": det.diameter,
                "diameter_std": det.diameter_std, "blur": det.blur, "void": det.void_level,
                "grain": det.grain_level, "noise": det.noise,
                "info": _part_info(core, read, int(own.sum()), det.info.get("seconds"),
                                   det.info.get("quality", {}).get("warnings", ()))}
    if cache is not None:
        _save_part(_slab_file(cache, core), part)
    return part


class _SlabReport:
    """Per-slab progress lines on stderr: slab count, its z range, grains, seconds, and the
    process's peak RSS so far (what an out-of-core run must keep bounded)."""

    def __init__(self, n_slabs: int, t_start: float):
        self.n, self.done, self.t0 = n_slabs, 0, t_start

    def __call__(self, part: dict) -> None:
        import sys
        import time

        self.done += 1
        info = part["info"]
        z0, z1 = info["slab"]
        where = f"z {z0}-{z1}"
        if "tile" in info:
            (y0, y1), (x0, x1) = info["tile"]
            where += f", y {y0}-{y1}, x {x0}-{x1}"
        sec = info.get("seconds")
        cached = " (cached)" if info.get("cached") else ""
        print(f"detect: slab {self.done}/{self.n} {where}: {info['n']} grains"
              f"{cached}, {sec or 0.0:.1f} s; {time.perf_counter() - self.t0:.0f} s elapsed, "
              f"peak RSS {_peak_rss_mib():.0f} MiB", file=sys.stderr, flush=True)


def _peak_rss_mib() -> float:
    """Peak resident set of this process in MiB (NaN where ``resource`` is unavailable)."""
    try:
        import resource
    except ImportError:  # pragma: no cover - Windows
        return float("nan")
    import sys

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (2**20 if sys.platform == "darwin" else 2**10)


def _check_cache(cache: Path, key: dict, resume: bool) -> None:
    """Prepare the slab cache: keep it when resuming the same job, else start it empty."""
    import shutil

    from ..io import read_json, write_json

    manifest = cache / "manifest.json"
    if resume and manifest.exists():
        try:
            old = read_json(manifest)
        except InputError:
            old = None
        if old != key:
            raise InputError(f"{cache} holds slabs of another detection (other stack or "
                             f"parameters); remove it or run without --resume")
        return
    if cache.exists():
        shutil.rmtree(cache)
    cache.mkdir(parents=True)
    write_json(manifest, key)


def _source_identity(source, vol) -> dict:
    """What the slab cache must match: the file (path, size, mtime) or the array's bytes."""
    import hashlib

    if isinstance(source, (str, Path)):
        from ..stack import parse_volume_path

        src = parse_volume_path(source)
        st = Path(src.path).stat()
        return {"path": str(Path(src.path).resolve()), "key": getattr(src, "key", None),
                "bytes": st.st_size, "mtime_ns": st.st_mtime_ns}
    h = hashlib.sha1()
    for z0 in range(0, vol.shape[0], 16):
        h.update(read_block(vol, np.s_[z0:z0 + 16]).tobytes())
    return {"sha1": h.hexdigest()}


def _threads_are_safe() -> bool:
    """Whether numba's threading layer accepts parallel kernels launched from several
    threads at once (``omp`` and ``tbb`` do; ``workqueue`` aborts the process)."""
    import numba

    from ._kernels import _divide_visible

    one = np.ones(1, np.float32)
    _divide_visible(np.ones((1, 1, 1), np.float32), one, one, one, np.float32(0.0))
    return numba.threading_layer() != "workqueue"


def _connect(address):
    """A dask.distributed Client for a scheduler address; one clear error if unreachable."""
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - distributed is a dependency of dask here
        raise InputError("a scheduler address needs dask.distributed: "
                         "pip install 'xct2kg[distributed]'") from exc
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"cannot reach the dask scheduler at {address}: {exc}") from exc


def detect_chunked(source, diameter, *, chunk_slices: int | str | None = None,
                   halo: int | None = None,
                   tile: int | None = None, memory_limit: float | None = MEMORY_LIMIT,
                   scheduler="threads", blur: float = 1.0, fit_radius: bool = False,
                   levels=None, progress: bool = False, cache=None, resume: bool = False,
                   cpus: int | None = None, **detect_kwargs) -> Detection:
    """Detect grains slab by slab (dask), for volumes larger than memory.

    Parameters
    ----------
    source : path-like or (nz, ny, nx) array
        A volume path as :func:`xct2kg.stack.open_volume` takes it (TIFF, ``FILE.h5:/data``,
        Zarr; each task opens it and reads its slab) or an array: a numpy array or memmap
        (each task is given its own rows, so a process or distributed scheduler receives
        one slab per task, never the whole array) or a :class:`xct2kg.stack.LazyVolume`
        (each task reads its rows).
    diameter : float or "auto"
        Bead diameter in voxels; ``"auto"`` is estimated once on the middle 128 slices,
        cropped about the axis to at most 256 x 256 voxels (and to fit ``memory_limit``).
    chunk_slices : int or "auto", optional
        Core slices per slab (kept as given); default about four diameters; ``"auto"``:
        chosen with the tiles by :func:`plan_tasks` (the least work -- voxels read, halos
        twice, and a fixed cost per task -- within ``memory_limit``).
    halo : int, optional
        Extra slices read on each side (and, with tiles, voxels in y and x); default
        ``ceil(d + 4 blur + 3)``, with tiles ``ceil(1.5 d + 4 blur + 3)`` (every axis).
    tile : int, optional
        Also cut each slab into tiles of ``tile`` x ``tile`` core voxels in y and x (each
        read with the halo): the memory of a task no longer grows with the cross-section.
        Default: whole slabs or tiles, whichever has the least work with tasks whose
        estimated memory (:func:`plan_tasks`) fits ``memory_limit``.
    memory_limit : float or None
        Bytes the detection tasks may use together (default :data:`MEMORY_LIMIT`, 4 GiB):
        sets the default tile and how many tasks the ``threads`` / ``processes``
        schedulers run at once (at most the CPU count). None: no limit.
    scheduler : str or dask.distributed.Client
        ``"threads"`` (default: measured fastest on one machine, see the module notes),
        ``"processes"``, ``"synchronous"``, a Client, or the address of a running
        dask.distributed scheduler (``"tcp://host:8786"``: connected for this call, closed
        after). Every scheduler gives bit-identical
        results. ``"threads"`` falls back to ``"synchronous"`` under numba's ``workqueue``
        threading layer, which is not thread-safe.
    blur, fit_radius, levels, **detect_kwargs
        Passed to :func:`xct2kg.detect.detect`. ``levels`` default: measured once on a
        strided sample of the whole volume, so every slab uses the same grey scale.
    progress : bool
        One line per finished slab on stderr (its z range, grains, seconds and the
        process's peak RSS so far), under every scheduler.
    cache : path-like, optional
        Folder for one file per finished slab (and a manifest of the job); the caller
        removes it once the result is safely written.
    resume : bool
        Reuse the finished slabs in ``cache`` (the manifest must match this job: same
        stack and parameters); otherwise the cache is emptied first.
    cpus : int, optional
        Most tasks at once, for the plan and the local schedulers (default the CPU count).

    Returns
    -------
    Detection
        As :func:`~xct2kg.detect.detect` for the whole volume: centres z, y, x in voxels of
        the full stack; ``diameter``, ``blur``, levels and noise are grain-weighted means over
        the slabs, ``info["slabs"]`` has the per-slab figures.
    """
    import json
    import time

    import dask

    t_start = time.perf_counter()
    vol = _open(source)
    nz, ny, nx = vol.shape
    # every voxel checked before anything is fitted (the slabs only see given levels)
    validate_volume(vol, None if diameter == "auto" else diameter)
    if levels is None:
        step = max(1, nz // 64)
        _, void, grain = normalise(read_block(vol, np.s_[::step]))
        levels = (void, grain)
    if diameter == "auto":
        probe = read_block(vol, _probe_window((nz, ny, nx), memory_limit))
        if progress:
            import sys

            print(f"detect: diameter auto on a {'x'.join(map(str, probe.shape))} probe",
                  file=sys.stderr, flush=True)
        diameter = detect(probe, "auto", blur=blur, levels=levels).diameter
    d = float(diameter)
    tile_halo = None
    if halo is None:
        halo = int(math.ceil(d + 4.0 * blur + 3.0))
        # tiles: also the neighbours' far halves (a whole grain at a tile corner moved 0.11
        # voxel with the slab halo, 0.011 with this one; d = 12, tests/test_chunked.py)
        tile_halo = int(math.ceil(1.5 * d + 4.0 * blur + 3.0))
    if chunk_slices is None:
        chunk_slices = max(int(round(4 * d)), 1)
    slabs, plan, tile, per_task, workers, halo, chunk_slices = plan_tasks(
        (nz, ny, nx), d, chunk_slices, halo, tile, memory_limit, tile_halo, cpus)
    read_ratio = sum(math.prod(b - a for a, b in read) * (1 if len(read) == 3 else ny * nx)
                     for _, read in plan) / float(nz * ny * nx)
    if progress:
        import sys

        what = f"{len(slabs)} slabs of {chunk_slices} slices" if tile is None else \
            f"{len(plan)} tiles ({len(slabs)} slabs of {chunk_slices} slices, " \
            f"{tile}x{tile}-voxel tiles)"
        print(f"detect: diameter {d:.3f} voxels, {what}, halo {halo}; reads "
              f"{read_ratio:.2f}x the volume's voxels; about {per_task / 2**30:.2f} GiB per "
              f"task, {workers} at a time", file=sys.stderr, flush=True)
    kwargs = dict(detect_kwargs, blur=blur, fit_radius=fit_radius, levels=levels)
    if cache is not None:
        from ..io import jsonable

        cache = Path(cache)
        # the manifest as it reads back from JSON (tuples become lists), to compare with it
        key = json.loads(json.dumps(jsonable({
            "job": "xct2kg.detect_chunked/1", "source": _source_identity(source, vol),
            "shape": [nz, ny, nx], "dtype": str(vol.dtype), "diameter": d,
            "chunk_slices": chunk_slices, "halo": halo, "kwargs": dict(sorted(kwargs.items())),
            **({} if tile is None else {"tile": tile})})))
        _check_cache(cache, key, resume)
    # numpy arrays: each task its own rows (a view; a process worker gets only those rows);
    # paths and lazy volumes: each task reads its rows itself
    own_rows = isinstance(source, np.ndarray)
    tasks = [dask.delayed(_detect_slab)(
        vol[tuple(slice(a, b) for a, b in read)] if own_rows else source, core, read,
        (nz, ny, nx), d, kwargs, None if cache is None else str(cache))
        for core, read in plan]
    own_client = isinstance(scheduler, str) and "://" in scheduler
    client = _connect(scheduler) if own_client else (
        None if isinstance(scheduler, str) else scheduler)
    used = scheduler if client is None else "distributed"
    if used == "threads" and not _threads_are_safe():
        used = scheduler = "synchronous"
    report = _SlabReport(len(plan), t_start) if progress else None
    local = {} if scheduler == "synchronous" else {"num_workers": workers}
    if client is not None:
        try:
            futures = client.compute(tasks)
            if report is not None:
                from distributed import as_completed

                for fut in as_completed(futures):
                    report(fut.result())
            parts = client.gather(futures)
        finally:
            if own_client:
                client.close()
    elif report is not None:
        from dask.callbacks import Callback

        def posttask(key, result, dsk, state, worker_id):
            if isinstance(result, dict) and "info" in result:
                report(result)

        with Callback(posttask=posttask):
            parts = dask.compute(*tasks, scheduler=scheduler, **local)
    else:
        parts = dask.compute(*tasks, scheduler=scheduler, **local)
    from_cache = sum(bool(p["info"].get("cached")) for p in parts)
    parts = [p for p in parts if len(p["radii"])]
    if not parts:
        raise NoGrainsError("no grains found in any slab; check the diameter")
    cat = {k: np.concatenate([p[k] for p in parts]) for k in _PART_ARRAYS}
    w = np.array([p["info"]["n"] for p in parts], float)
    mean = {k: float(np.average([p[k] for p in parts], weights=w))
            for k in ("diameter", "blur", "void", "grain", "noise")}
    # face flags refer to the whole volume, not to the slabs
    c, r = cat["centres"], cat["radii"]
    flag = ((cat["flag"].astype(np.int64) & ~(FLAG_CUT | FLAG_OUTSIDE))
            | face_flags(c, r, (nz, ny, nx)))
    dstd = float(np.sqrt(np.sum((w * np.array([p["diameter_std"] for p in parts])) ** 2))
                 / w.sum())
    # the slabs' warnings (e.g. beam hardening left in), once, with how many slabs gave one
    warned = [p["info"]["warnings"] for p in parts if p["info"].get("warnings")]
    warnings = [] if not warned else \
        [f"{len(warned)} of {len(parts)} slabs: {w_}" for w_ in warned[0]]
    return Detection(centres=c, radii=r, score=cat["score"], residual=cat["residual"],
                     flag=flag, centre_std=cat["centre_std"], diameter=mean["diameter"],
                     diameter_std=dstd, blur=mean["blur"], void_level=mean["void"],
                     grain_level=mean["grain"], noise=mean["noise"], shape=(nz, ny, nx),
                     info={"chunked": True, "chunk_slices": chunk_slices, "halo": halo,
                           "tile": tile, "task_bytes": per_task, "workers": workers,
                           "read_ratio": read_ratio,
                           "scheduler": used, "seconds": time.perf_counter() - t_start,
                           "slabs": [p["info"] for p in parts],
                           "slabs_from_cache": from_cache,
                           "n_inside": int(np.sum((flag & FLAG_OUTSIDE) == 0)),
                           **({"quality": {"warnings": warnings}} if warnings else {})})
