"""SampleStats gives numpy's percentiles, medians and histograms of the sample as float64 bit
for bit, from the counts of an integer sample's values (issue 15: normalise's float64 copy of
a 15.8 Mvoxel scan cost 2.1 CPU-s); normalise's grey levels do not change."""

from __future__ import annotations

import numpy as np
import pytest

from xct2kg.detect.levels import normalise
from xct2kg.detect.sample_stats import SampleStats

QS = [0.0, 0.1, 1.0, 25.0, 50.0, 99.9, 100.0, 33.3333]


def _samples():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 7, 64, 1000, 100_001):
        yield rng.integers(0, 65535, n).astype(np.uint16)
        yield rng.integers(100, 140, n).astype(np.uint16)  # few values, many ties
        yield rng.integers(-3000, 3000, n).astype(np.int16)
        yield rng.integers(0, 255, n).astype(np.uint8)
        yield (rng.normal(20000, 3000, n)).astype(np.int32)


@pytest.mark.parametrize("k", range(35))
def test_counted_statistics_equal_numpy_on_float64(k):
    a = list(_samples())[k]
    f = a.astype(np.float64)
    st = SampleStats(a)
    assert st._arr is None and st.size == a.size  # the counted path
    # exact equality: the same bits as numpy on the float64 array
    np.testing.assert_array_equal(st.percentile(QS), np.percentile(f, QS))
    for q in QS:
        assert st.percentile(q) == np.percentile(f, q)
    lo, hi = np.percentile(f, [0.1, 99.9])
    if hi > lo:
        h, e = st.histogram(256, (lo, hi))
        h0, e0 = np.histogram(f, bins=256, range=(lo, hi))
        assert h.dtype == h0.dtype
        np.testing.assert_array_equal(h, h0)
        np.testing.assert_array_equal(e, e0)
    for t in (float(f.min()), float(np.median(f)) + 0.5, float(f.max()) + 1.0):
        for above in (False, True):
            sel = f[f >= t] if above else f[f < t]
            got = st.median_where(t, above=above)
            if sel.size:
                assert got == float(np.median(sel))
            else:
                assert np.isnan(got)


def test_float_sample_is_numpy():
    rng = np.random.default_rng(4)
    f = rng.normal(size=999).astype(np.float32)
    st = SampleStats(f)
    np.testing.assert_array_equal(st.percentile(QS), np.percentile(f.astype(np.float64), QS))
    assert st.median_where(0.1) == float(np.median(f.astype(np.float64)[f < 0.1]))


@pytest.mark.parametrize("contrast", ["modes", "medians"])
def test_normalise_levels_unchanged(contrast):
    """The integer volume's levels equal those of the same volume as float64 (the numpy path,
    as normalise computed them before), with and without a field-of-view mask."""
    rng = np.random.default_rng(7)
    shape = (40, 48, 52)
    z, y, x = np.meshgrid(*[np.arange(n) for n in shape], indexing="ij")
    if contrast == "modes":  # two clear peaks
        ph = (np.sin(0.4 * x) * np.cos(0.3 * y) + np.sin(0.35 * z)) > 0.2
        vol = np.where(ph, 40000, 10000) + rng.normal(0, 2500, shape)
    else:  # partial volume fills the histogram: the medians of the Otsu classes
        vol = 10000 + 30000 * (0.5 + 0.5 * np.sin(0.2 * x + 0.1 * y)) + rng.normal(0, 500, shape)
    vol = np.clip(vol, 0, 65535).astype(np.uint16)
    outside = np.zeros(shape, bool)
    outside[:, :5] = True
    for out in (None, outside):
        n1, v1, g1 = normalise(vol, outside=out)
        n2, v2, g2 = normalise(vol.astype(np.float64), outside=out)
        assert (v1, g1) == (v2, g2)
        np.testing.assert_array_equal(n1, n2)
