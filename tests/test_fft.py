"""The FFT seam: both backends agree with a float64 reference to 1e-5; backend choice cached."""

import json

import numpy as np
import pytest
from scipy.signal import fftconvolve as ref_convolve

from xct2kg import fft


@pytest.fixture
def data():
    rng = np.random.default_rng(3)
    return (rng.random((33, 40, 47)).astype(np.float32),
            rng.random((7, 9, 5)).astype(np.float32))


@pytest.mark.parametrize("backend", fft.BACKENDS)
@pytest.mark.parametrize("corr", [False, True])
def test_convolution_matches_reference(data, backend, corr):
    vol, ker = data
    k64 = ker.astype(np.float64)
    ref = ref_convolve(vol.astype(np.float64), k64[::-1, ::-1, ::-1] if corr else k64,
                       mode="same")
    out = fft.fftconvolve(vol, ker, correlate=corr, backend=backend)
    assert out.dtype == np.float32 and out.shape == vol.shape
    assert np.abs(out - ref).max() <= 1e-5 * np.abs(ref).max()


@pytest.mark.parametrize("backend", fft.BACKENDS)
def test_full_mode_and_roundtrip(data, backend):
    vol, ker = data
    full = fft.fftconvolve(vol, ker, mode="full", backend=backend)
    ref = ref_convolve(vol.astype(np.float64), ker.astype(np.float64), mode="full")
    assert full.shape == ref.shape
    assert np.abs(full - ref).max() <= 1e-5 * np.abs(ref).max()
    shape = (40, 48, 50)                          # zero padded
    back = fft.irfftn(fft.rfftn(vol, shape, backend=backend), shape, backend=backend)
    assert np.abs(back[:33, :40, :47] - vol).max() < 1e-5
    assert np.abs(back[33:]).max() < 1e-5 and np.abs(back[:, :, 47:]).max() < 1e-5
    assert all(s >= v for s, v in zip(fft.fast_shape(vol.shape), vol.shape))


def test_backends_agree_on_spectrum(data):
    vol, _ = data
    a = fft.rfftn(vol, backend="scipy")
    b = fft.rfftn(vol, backend="pyfftw")
    assert np.abs(a - b).max() <= 1e-5 * np.abs(a).max()


def test_default_backend_is_measured_once_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("XCT2KG_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("XCT2KG_FFT_BACKEND", raising=False)
    monkeypatch.setattr(fft, "_DEFAULT", None)
    calls = []

    def fake(*a, **k):
        calls.append(1)
        return {"scipy": 2.0, "pyfftw": 1.0}

    monkeypatch.setattr(fft, "measure_backends", fake)
    assert fft.default_backend() == "pyfftw"
    table = json.loads((tmp_path / "fft_backend.json").read_text())
    (entry,) = table.values()
    assert entry["backend"] == "pyfftw"
    monkeypatch.setattr(fft, "_DEFAULT", None)          # a new process: reads the cache
    assert fft.default_backend() == "pyfftw" and len(calls) == 1
    monkeypatch.setenv("XCT2KG_FFT_BACKEND", "scipy")   # explicit override wins
    assert fft.default_backend() == "scipy"


def test_measure_backends_small():
    times = fft.measure_backends((32, 32, 32), repeat=1)
    assert set(times) == set(fft.BACKENDS) and all(t > 0 for t in times.values())


def test_unknown_backend():
    with pytest.raises(ValueError, match="unknown FFT backend"):
        fft.rfftn(np.zeros((4, 4, 4)), backend="fftpack")


def test_bad_backend_env_is_an_input_error(monkeypatch):
    from xct2kg.errors import InputError

    monkeypatch.setenv("XCT2KG_FFT_BACKEND", "fftpack")
    with pytest.raises(InputError, match="XCT2KG_FFT_BACKEND"):
        fft.default_backend()
    monkeypatch.setenv("XCT2KG_FFT_BACKEND", "scipy")
    monkeypatch.setenv("XCT2KG_THREADS", "two")
    with pytest.raises(InputError, match="XCT2KG_THREADS"):
        fft.default_threads()


@pytest.mark.parametrize("backend", fft.BACKENDS)
def test_concurrent_transforms_of_one_shape(backend):
    """Threads transforming different arrays of the same shape each get their own result
    (issue 14: shared pyFFTW plan buffers swapped the slabs' spectra on the threaded dask
    scheduler). Bit-identical to the same transforms done one after another."""
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(7)
    arrays = [rng.random((60, 60, 60), dtype=np.float32) for _ in range(6)]
    shape = (64, 64, 64)  # padded: the zero fill is part of the shared-buffer use

    def roundtrip(a):
        return fft.irfftn(fft.rfftn(a, shape, backend=backend, threads=1), shape,
                          backend=backend, threads=1)

    serial = [roundtrip(a) for a in arrays]
    with ThreadPoolExecutor(4) as pool:
        for _ in range(5):
            got = list(pool.map(roundtrip, arrays))
            for g, s in zip(got, serial):
                np.testing.assert_array_equal(g, s)


def test_plan_cache_is_bounded_in_bytes(monkeypatch):
    """Plans of several shapes keep at most PLAN_CACHE_BYTES of buffers (plus the newest):
    the out-of-core run's memory grew ~2 GB over its tasks when the cache held every shape."""
    pytest.importorskip("pyfftw")
    monkeypatch.setattr(fft, "_PLANS", {})
    monkeypatch.setattr(fft, "PLAN_CACHE_BYTES", 3 * 4 * 16 ** 3)
    rng = np.random.default_rng(0)
    for n in (16, 18, 20, 24, 16, 32):
        a = rng.random((n, n, n), dtype=np.float32)
        back = fft.irfftn(fft.rfftn(a, backend="pyfftw"), a.shape, backend="pyfftw")
        np.testing.assert_allclose(back, a, atol=1e-5)
        sizes = [fft._plan_bytes(k) for k in fft._PLANS]
        newest = fft._plan_bytes(next(reversed(fft._PLANS)))
        assert sum(sizes) - newest <= fft.PLAN_CACHE_BYTES
        assert sum(sizes) <= max(fft.PLAN_CACHE_BYTES, newest)
    # the newest plan is kept even when it alone is over the budget
    assert len(fft._PLANS) == 1 and next(iter(fft._PLANS))[0] == (32, 32, 32)
