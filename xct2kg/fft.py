"""One seam for FFT convolution: :mod:`scipy.fft` (``workers``) or planned pyFFTW.

Every FFT in xct2kg goes through this module, so the backend is chosen in one place.

Backends
--------
``"scipy"``
    :func:`scipy.fft.rfftn` / :func:`scipy.fft.irfftn` in float32/complex64 with
    ``workers = threads``.
``"pyfftw"``
    :class:`pyfftw.FFTW` plans on aligned float32/complex64 buffers, planned with
    ``FFTW_ESTIMATE`` and kept in memory per (shape, threads). Not ``FFTW_MEASURE``: a
    measured plan depends on timings, two processes (dask workers, a CLI run and its
    ``--resume``) may pick different algorithms, and different algorithms round
    differently (up to 1.6e-2 absolute on a 60 x 76 x 76 transform of values in [0, 1)),
    which broke the bit-identical results across schedulers under load. The estimated plan
    is deterministic and measured 1.1-2.2x the measured plan's time (detection spends ~8 %
    of its time in FFTs).
``"auto"`` (default)
    Whichever of the two a one-off measurement on this machine found faster (one forward +
    inverse real transform of a 160^3 float32 volume, best of 3). The choice is cached in
    ``<cache>/fft_backend.json`` keyed by host name, CPU count and thread count; the
    environment variable ``XCT2KG_FFT_BACKEND`` overrides it.

The cache directory is ``$XCT2KG_CACHE_DIR`` or ``~/.cache/xct2kg``.

Thread safety
-------------
A pyFFTW plan owns its input and output buffers, and the forward and inverse plans of one
shape share the real buffer. Every use of a plan (copy in, execute, copy out) therefore holds
that shape's lock: without it two threads transforming arrays of the same shape (the slabs of
:func:`xct2kg.chunked.detect_chunked` on the threaded scheduler) overwrite each other's
buffers and silently get each other's spectra (issue 14: grains lost at random). The
backend choice is measured under a lock too, once per process.

All lengths are voxels; arrays are ``(z, y, x)``. Convolutions here are *linear* (the inputs
are zero padded to a fast length), not circular.
"""

from __future__ import annotations

import json
import os
import platform
import threading
import time
from pathlib import Path

import numpy as np
import scipy.fft as sfft

from .errors import InputError

__all__ = ["BACKENDS", "rfftn", "irfftn", "fftconvolve", "correlate", "fast_shape",
           "default_backend", "measure_backends", "cache_dir", "default_threads"]

BACKENDS = ("scipy", "pyfftw")
_LOCK = threading.Lock()          # guards _PLANS and planning (FFTW's planner is not reentrant)
_CHOICE_LOCK = threading.Lock()   # guards the one-off measurement behind default_backend()
_PLANS: dict = {}  # (shape, threads) -> (forward, inverse, lock held while using their buffers)
# Bytes of plan buffers kept between uses. The newest plan is always kept; older ones are
# dropped first so that the rest fit in this budget: one plan of a paper-size detection task
# holds ~1.4 GB of buffers, and a cache of a few such shapes (edge tiles differ) grew the
# out-of-core run's memory by ~2 GB over its tasks.
PLAN_CACHE_BYTES = 256 << 20
_DEFAULT: str | None = None


def cache_dir() -> Path:
    """Directory for per-machine caches (the FFT backend choice)."""
    return Path(os.environ.get("XCT2KG_CACHE_DIR", Path.home() / ".cache" / "xct2kg"))


def default_threads() -> int:
    """Threads for FFTs: ``$XCT2KG_THREADS`` or the CPUs this process may use."""
    env = os.environ.get("XCT2KG_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise InputError(f"XCT2KG_THREADS={env!r}: expected a whole number") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def fast_shape(shape) -> tuple[int, ...]:
    """Smallest shape >= ``shape`` whose sizes factor into 2, 3, 5 and 7 (fast for both)."""
    shape = tuple(int(s) for s in shape)
    out = [sfft.next_fast_len(s, real=False) for s in shape[:-1]]
    out.append(sfft.next_fast_len(shape[-1], real=True))
    return tuple(out)


# --------------------------------------------------------------------------- pyfftw plans

def _plan_bytes(key) -> int:
    """Bytes of the float32 and complex64 buffers of the cached plan ``key``."""
    shape = key[0]
    return 4 * int(np.prod(shape)) + 8 * int(np.prod(shape[:-1])) * (shape[-1] // 2 + 1)


def _plans(shape, threads):
    """(forward, inverse, lock) pyFFTW plans for a real float32 array of ``shape``.

    The plans share buffers: hold ``lock`` from filling the input to copying the output.
    """
    key = (tuple(shape), threads)
    with _LOCK:
        if key in _PLANS:
            return _PLANS[key]
        import pyfftw

        cshape = tuple(shape[:-1]) + (shape[-1] // 2 + 1,)
        new_bytes = _plan_bytes(key)
        while _PLANS and new_bytes + sum(_plan_bytes(k) for k in _PLANS) > PLAN_CACHE_BYTES:
            _PLANS.pop(next(iter(_PLANS)))  # oldest first; a thread using it keeps its own
        a = pyfftw.empty_aligned(shape, dtype="float32")
        c = pyfftw.empty_aligned(cshape, dtype="complex64")
        axes = tuple(range(len(shape)))
        # FFTW_ESTIMATE: a deterministic plan (see the module docstring); no wisdom is
        # loaded, as wisdom from a measured plan would be used in its place
        fwd = pyfftw.FFTW(a, c, axes=axes, direction="FFTW_FORWARD", threads=threads,
                          flags=("FFTW_ESTIMATE", "FFTW_DESTROY_INPUT"))
        inv = pyfftw.FFTW(c, a, axes=axes, direction="FFTW_BACKWARD", threads=threads,
                          flags=("FFTW_ESTIMATE", "FFTW_DESTROY_INPUT"))
        _PLANS[key] = (fwd, inv, threading.Lock())
        return _PLANS[key]


# --------------------------------------------------------------------------- transforms

def _resolve(backend):
    if backend in (None, "auto"):
        return default_backend()
    if backend not in BACKENDS:
        raise InputError(f"unknown FFT backend {backend!r} (expected one of {BACKENDS} or 'auto')")
    return backend


def rfftn(a: np.ndarray, shape=None, *, backend: str | None = None,
          threads: int | None = None) -> np.ndarray:
    """Real forward FFT of ``a`` zero padded to ``shape``, as complex64.

    Parameters
    ----------
    a : ndarray
        Real array (any float or integer dtype; computed in float32).
    shape : tuple of int, optional
        Transform shape (>= ``a.shape``); default ``a.shape``.
    backend : {"auto", "scipy", "pyfftw"}, optional
    threads : int, optional
        Default :func:`default_threads`.

    Returns
    -------
    ndarray of complex64, shape ``shape[:-1] + (shape[-1] // 2 + 1,)``
    """
    backend = _resolve(backend)
    threads = threads or default_threads()
    shape = tuple(a.shape) if shape is None else tuple(int(s) for s in shape)
    if backend == "scipy":
        a32 = np.asarray(a, dtype=np.float32)
        return sfft.rfftn(a32, s=shape, workers=threads)
    fwd, _, lock = _plans(shape, threads)
    with lock:
        buf = fwd.input_array
        if tuple(a.shape) == shape:
            np.copyto(buf, a, casting="unsafe")
        else:
            buf[...] = 0
            buf[tuple(slice(0, s) for s in a.shape)] = a
        fwd.execute()
        return fwd.output_array.copy()


def irfftn(c: np.ndarray, shape, *, backend: str | None = None,
           threads: int | None = None) -> np.ndarray:
    """Inverse of :func:`rfftn`: real float32 array of ``shape`` (normalised by 1/N)."""
    backend = _resolve(backend)
    threads = threads or default_threads()
    shape = tuple(int(s) for s in shape)
    if backend == "scipy":
        return sfft.irfftn(np.asarray(c, dtype=np.complex64), s=shape, workers=threads)
    _, inv, lock = _plans(shape, threads)
    with lock:
        np.copyto(inv.input_array, c, casting="unsafe")
        inv.execute()  # execute() does not normalise: scale by 1/N here
        out = inv.output_array.copy()
    out *= np.float32(1.0 / np.prod(shape))
    return out


def fftconvolve(volume: np.ndarray, kernel: np.ndarray, *, mode: str = "same",
                correlate: bool = False, backend: str | None = None,
                threads: int | None = None) -> np.ndarray:
    """Linear convolution (or correlation) of ``volume`` with a small ``kernel``, float32.

    Parameters
    ----------
    volume : (nz, ny, nx) ndarray
    kernel : ndarray of the same ndim
        Its centre is element ``k // 2`` along each axis (odd sizes recommended).
    mode : {"same", "full"}
        ``"same"``: output aligned with ``volume`` (out[i] sums ``volume[i + j - k//2] *
        kernel[j]`` for correlation). ``"full"``: the full linear result, shape
        ``volume.shape + kernel.shape - 1``; element ``k // 2`` along each axis is aligned
        with ``volume[0]``.
    correlate : bool
        Correlate instead of convolve (the kernel is flipped).
    backend, threads :
        See :func:`rfftn`.

    Returns
    -------
    ndarray of float32
    """
    if volume.ndim != kernel.ndim:
        raise ValueError(f"volume ndim {volume.ndim} != kernel ndim {kernel.ndim}")
    k = np.asarray(kernel, dtype=np.float32)
    if correlate:
        k = k[(slice(None, None, -1),) * k.ndim]
    full = tuple(v + w - 1 for v, w in zip(volume.shape, k.shape))
    shape = fast_shape(full)
    fv = rfftn(volume, shape, backend=backend, threads=threads)
    fk = rfftn(k, shape, backend=backend, threads=threads)
    fv *= fk
    del fk
    out = irfftn(fv, shape, backend=backend, threads=threads)
    if mode == "full":
        return np.ascontiguousarray(out[tuple(slice(0, s) for s in full)])
    if mode != "same":
        raise ValueError(f"mode must be 'same' or 'full', got {mode!r}")
    if correlate:
        # flipped kernel of size m: centre index of the flip is m - 1 - m//2
        off = [s - 1 - s // 2 for s in kernel.shape]
    else:
        off = [s // 2 for s in kernel.shape]
    return np.ascontiguousarray(out[tuple(slice(o, o + v) for o, v in zip(off, volume.shape))])


def correlate(volume: np.ndarray, kernel: np.ndarray, **kw) -> np.ndarray:
    """``fftconvolve(volume, kernel, correlate=True, **kw)``."""
    return fftconvolve(volume, kernel, correlate=True, **kw)


# --------------------------------------------------------------------------- backend choice

def measure_backends(shape=(160, 160, 160), threads: int | None = None, repeat: int = 3) -> dict:
    """Time one forward + inverse real FFT per backend (best of ``repeat``), seconds.

    Planning (pyFFTW) is done before timing, as it is cached in use.
    """
    threads = threads or default_threads()
    rng = np.random.default_rng(0)
    a = rng.random(shape, dtype=np.float32)
    out = {}
    for name in BACKENDS:
        try:
            c = rfftn(a, backend=name, threads=threads)  # warm-up / plan
            irfftn(c, shape, backend=name, threads=threads)
        except ImportError:
            continue
        best = np.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            c = rfftn(a, backend=name, threads=threads)
            irfftn(c, shape, backend=name, threads=threads)
            best = min(best, time.perf_counter() - t0)
        out[name] = best
    return out


def _machine_key(threads):
    return f"{platform.node()}|{os.cpu_count()}|{threads}"


def default_backend() -> str:
    """The backend used for ``backend="auto"`` (see the module docstring)."""
    env = os.environ.get("XCT2KG_FFT_BACKEND")
    if env:
        if env not in BACKENDS:
            raise InputError(f"XCT2KG_FFT_BACKEND={env!r}: expected one of {BACKENDS}")
        return env
    if _DEFAULT is not None:
        return _DEFAULT
    with _CHOICE_LOCK:  # threads arriving together measure once, not concurrently
        return _choose_backend()


def _choose_backend() -> str:
    global _DEFAULT
    if _DEFAULT is not None:
        return _DEFAULT
    threads = default_threads()
    path = cache_dir() / "fft_backend.json"
    key = _machine_key(threads)
    try:
        table = json.loads(path.read_text())
    except (OSError, ValueError):
        table = {}
    entry = table.get(key) if isinstance(table, dict) else None
    if isinstance(entry, dict) and entry.get("backend") in BACKENDS:
        _DEFAULT = entry["backend"]
        return _DEFAULT
    times = measure_backends(threads=threads)
    _DEFAULT = min(times, key=times.get) if times else "scipy"
    if not isinstance(table, dict):
        table = {}
    table[key] = {"backend": _DEFAULT, "seconds_160cube": times}
    try:
        from .io import write_json

        write_json(path, table)
    except OSError:
        pass
    return _DEFAULT
