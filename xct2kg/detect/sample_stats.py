"""Order statistics and histograms of a grey-level sample, as numpy computes them on the
sample as a float64 array, without building that array for integer volumes.

:func:`~.levels.normalise` needs percentiles, a histogram and two class medians of a strided
sample of the volume (at 12-20 voxels per bead every voxel: the sample size rounds the stride
down to 1). As float64 that sample is 8 bytes per voxel, and converting and masking it cost
more than the rest of the grey-level search (2.1 of 2.4 CPU-s on a 15.8 Mvoxel scan). An
integer sample has few distinct values: :class:`SampleStats` keeps their counts
(``np.bincount``) and gives the same numbers numpy's ``percentile`` (method ``linear``),
``median`` and ``histogram`` give on the float64 array, bit for bit (tests/test_sample_stats.py
checks them against numpy). Float samples are kept as the float64 array and handed to numpy.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SampleStats"]

#: integer samples spanning more distinct values than this are kept as float64 arrays
MAX_COUNT_RANGE = 1 << 22
#: values counted at a time (bounded temporaries)
_CHUNK = 1 << 20


class SampleStats:
    """A 1-D sample of grey values (any real dtype) for percentiles, medians and histograms.

    Parameters
    ----------
    sample : array
        The values (any shape: flattened).
    """

    def __init__(self, sample):
        a = np.asarray(sample).ravel()
        self._arr = None
        self.vals = self.counts = self._cum = None
        if a.dtype.kind in "iub" and a.size:
            lo, hi = int(a.min()), int(a.max())
            if hi - lo < MAX_COUNT_RANGE:
                if a.dtype.kind == "b":
                    off = a.view(np.uint8)
                elif a.dtype.kind == "u" and a.dtype.itemsize < 8:
                    off = a - a.dtype.type(lo) if lo else a  # stays in [0, hi - lo]
                else:
                    off = a.astype(np.int64) - lo
                # bincount converts to intp (slow inside numpy): explicitly, in chunks
                # (a volume-size intp copy cost its page faults)
                c = np.zeros(hi - lo + 1, np.int64)
                for i0 in range(0, off.size, _CHUNK):
                    c += np.bincount(off[i0:i0 + _CHUNK].astype(np.intp, copy=False),
                                     minlength=hi - lo + 1)
                keep = np.flatnonzero(c)
                self.vals = (keep + lo).astype(np.float64)
                self.counts = c[keep].astype(np.int64)
                self._cum = np.cumsum(self.counts)
                self.size = int(self._cum[-1])
                return
        self._arr = np.asarray(a, dtype=np.float64)
        self.size = int(self._arr.size)

    # ------------------------------------------------------------------ order statistics
    def _kth(self, k):
        """The k-th smallest values (0-based integer array k) of the counted sample."""
        return self.vals[np.searchsorted(self._cum, k, side="right")]

    def percentile(self, q):
        """``np.percentile(sample_as_float64, q)`` (method ``linear``)."""
        if self._arr is not None:
            return np.percentile(self._arr, q)
        scalar = np.ndim(q) == 0
        quant = np.true_divide(np.asanyarray(q, dtype=np.float64), 100)
        n = self.size
        vi = np.atleast_1d((n - 1) * quant)
        prev = np.floor(vi)
        # numpy: an index at or past the last takes the last value, below 0 the first
        ip = np.clip(prev, 0, n - 1).astype(np.int64)
        inx = np.clip(prev + 1, 0, n - 1).astype(np.int64)
        ip[vi >= n - 1] = n - 1
        a = self._kth(ip)
        b = self._kth(inx)
        # numpy's gamma: the index minus the previous index (-1 past the end: a == b there)
        pidx = np.where(vi >= n - 1, -1.0, np.where(vi < 0, 0.0, prev))
        gamma = vi - pidx
        diff = b - a
        out = a + diff * gamma
        hi = gamma >= 0.5
        out[hi] = (b - diff * (1 - gamma))[hi]
        return float(out[0]) if scalar else out

    def median_where(self, below: float, *, above: bool = False) -> float:
        """``np.median`` of the values ``< below`` (``above``: ``>= below``); NaN if none."""
        if self._arr is not None:
            sel = self._arr >= below if above else self._arr < below
            return float(np.median(self._arr[sel]))
        keep = self.vals >= below if above else self.vals < below
        cum = np.cumsum(self.counts[keep])
        n = int(cum[-1]) if cum.size else 0
        if n == 0:
            return float("nan")
        vals = self.vals[keep]
        m = n // 2
        hi = vals[np.searchsorted(cum, m, side="right")]
        if n % 2:
            return float(hi)
        lo = vals[np.searchsorted(cum, m - 1, side="right")]
        return float(np.mean(np.array([lo, hi])))

    def histogram(self, bins: int, range):
        """``np.histogram(sample_as_float64, bins, range)``: (int64 counts, edges)."""
        if self._arr is not None:
            return np.histogram(self._arr, bins=bins, range=range)
        # numpy bins each value on its own: binning the distinct values with their counts
        # as weights puts every voxel in the same bin (float sums of integers < 2^53: exact)
        h, edges = np.histogram(self.vals, bins=bins, range=range, weights=self.counts)
        return h.astype(np.int64), edges
