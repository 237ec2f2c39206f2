"""Latency histograms shared by the nodes and the benchmarks (HdrHistogram, nanoseconds).

HdrHistogram's ``record_value`` is pure Python (about 8 us a value on the project's VM, on the hot
path of every step). :class:`BatchRecorder` records into a small NumPy buffer instead and adds a
full buffer to the histogram at once, computing the histogram's own bucket indexes vectorised
(the same formula as ``HdrHistogram._counts_index_for``), so every value lands in exactly the
count it would have had (tested against ``record_value``).
"""

from __future__ import annotations

import numpy as np
from hdrh.histogram import HdrHistogram

__all__ = ["HIST_MAX_NS", "HIST_DIGITS", "new_histogram", "hist_stats", "BatchRecorder"]

#: largest value a histogram holds [ns] (one minute) and its significant digits
HIST_MAX_NS = 60 * 10**9
HIST_DIGITS = 3


def new_histogram() -> HdrHistogram:
    """An empty histogram of durations in ns, 1 ns .. 60 s, 3 significant digits."""
    return HdrHistogram(1, HIST_MAX_NS, HIST_DIGITS)


def hist_stats(h: HdrHistogram, scale: float = 1e-3) -> dict:
    """p50/p90/p99/p99.9/max/mean/count of a histogram in ``scale`` units (default ns -> us).

    Returns ``{"count": 0}`` for an empty histogram.
    """
    if h.get_total_count() == 0:
        return {"count": 0}
    return {
        "count": int(h.get_total_count()),
        "p50": h.get_value_at_percentile(50) * scale,
        "p90": h.get_value_at_percentile(90) * scale,
        "p99": h.get_value_at_percentile(99) * scale,
        "p99.9": h.get_value_at_percentile(99.9) * scale,
        "max": h.get_max_value() * scale,
        "mean": h.get_mean_value() * scale,
    }


class BatchRecorder:
    """Values buffered, then recorded into an :class:`HdrHistogram` a buffer at a time (not thread-safe alone).

    Parameters
    ----------
    histogram : HdrHistogram
        Where the values go (its counts are its ctypes array, updated in place).
    size : int
        Values buffered before they are added.
    """

    def __init__(self, histogram: HdrHistogram, size: int = 512):
        self.h = histogram
        self._buf = np.empty(size, dtype=np.int64)
        self._n = 0
        self._counts = np.frombuffer(histogram.counts, dtype=np.int64)
        self._lowest = np.int64(histogram.lowest_trackable_value)
        self._highest = int(histogram.highest_trackable_value)

    def record(self, value: int) -> None:
        """Buffer one value (>= 1, an int)."""
        self._buf[self._n] = value
        self._n += 1
        if self._n == self._buf.size:
            self.flush()

    def flush(self) -> None:
        """Add the buffered values to the histogram (what its statistics read)."""
        n, self._n = self._n, 0
        if not n:
            return
        v = self._buf[:n]
        v = v[(v >= 0) & (v <= self._highest)]      # what record_value would refuse
        if not v.size:
            return
        h = self.h
        # HdrHistogram._get_bucket_index / _get_sub_bucket_index / _counts_index, vectorised
        pow2ceiling = np.frexp((v | h.sub_bucket_mask).astype(np.float64))[1]   # 64 - clz, for values < 2^53
        bucket = pow2ceiling - h.unit_magnitude - (h.sub_bucket_half_count_magnitude + 1)
        sub = v >> (bucket + h.unit_magnitude)
        idx = ((bucket + 1) << h.sub_bucket_half_count_magnitude) + (sub - h.sub_bucket_half_count)
        ok = (idx >= 0) & (idx < h.counts_len)
        idx, v = idx[ok], v[ok]
        np.add.at(self._counts, idx, 1)
        h.total_count += int(v.size)
        h.min_value = min(h.min_value, int(v.min()))
        h.max_value = max(h.max_value, int(v.max()))
