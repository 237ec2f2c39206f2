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

    The same numbers as HdrHistogram's ``get_value_at_percentile`` and ``get_mean_value`` (tested against them),
    found from one cumulative sum of the counts instead of their pure-Python walks over every bucket: those take
    about 0.1 s a histogram (some 50 000 buckets for 1 ns .. 60 s at 3 digits), and a fleet's end-of-run summaries
    made dozens of them per run one after the other (seconds for 10 plants). Returns ``{"count": 0}`` for an empty
    histogram.
    """
    total = h.get_total_count()
    if total == 0:
        return {"count": 0}
    counts = np.frombuffer(h.counts, dtype=np.int64)[:h.counts_len]
    cumulative = np.cumsum(counts)

    def at_percentile(pct: float) -> int:
        # the first bucket whose running count reaches the target, as get_value_at_percentile walks to it
        index = int(np.searchsorted(cumulative, h.get_target_count_at_percentile(pct), side="left"))
        if index >= h.counts_len:
            return 0
        return h.get_highest_equivalent_value(h.get_value_from_index(index))

    # get_mean_value: each recorded bucket's count times the middle of its range (sums of exact integers)
    index = np.flatnonzero(counts)
    middle = _middle_of_range(h, _highest_equivalent(h, _value_from_index(h, index)))
    n = counts[index]
    if int(n.sum()) * int(middle.max()) < 2**62:
        weighted = int(np.dot(n, middle))
    else:                                   # past int64: Python integers
        weighted = sum(int(c) * int(m) for c, m in zip(n.tolist(), middle.tolist(), strict=True))
    return {
        "count": int(total),
        "p50": at_percentile(50) * scale,
        "p90": at_percentile(90) * scale,
        "p99": at_percentile(99) * scale,
        "p99.9": at_percentile(99.9) * scale,
        "max": h.get_max_value() * scale,
        "mean": float(weighted) / total * scale,
    }


def _bucket_of(h: HdrHistogram, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """HdrHistogram's ``_get_bucket_index`` and ``_get_sub_bucket_index``, vectorised (int64 values < 2^53)."""
    pow2ceiling = np.frexp((value | h.sub_bucket_mask).astype(np.float64))[1]     # 64 - clz
    bucket = pow2ceiling.astype(np.int64) - h.unit_magnitude - (h.sub_bucket_half_count_magnitude + 1)
    return bucket, value >> (bucket + h.unit_magnitude)


def _value_from_index(h: HdrHistogram, index: np.ndarray) -> np.ndarray:
    """HdrHistogram's ``get_value_from_index``, vectorised: the lowest value counted at each index."""
    bucket = (index >> h.sub_bucket_half_count_magnitude) - 1
    sub = (index & (h.sub_bucket_half_count - 1)) + h.sub_bucket_half_count
    first = bucket < 0
    sub = np.where(first, sub - h.sub_bucket_half_count, sub)
    bucket = np.where(first, 0, bucket)
    return sub << (bucket + h.unit_magnitude)


def _range_of(h: HdrHistogram, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lowest equivalent value of each value and the size of its range (HdrHistogram's rules)."""
    bucket, sub = _bucket_of(h, value)
    lowest = sub << (bucket + h.unit_magnitude)
    size = np.left_shift(1, h.unit_magnitude + bucket + (sub >= h.sub_bucket_count))
    return lowest, size


def _highest_equivalent(h: HdrHistogram, value: np.ndarray) -> np.ndarray:
    """HdrHistogram's ``get_highest_equivalent_value``, vectorised."""
    lowest, size = _range_of(h, value)
    return lowest + size - 1


def _middle_of_range(h: HdrHistogram, value: np.ndarray) -> np.ndarray:
    """HdrHistogram's ``_hdr_median_equiv_value``, vectorised."""
    lowest, size = _range_of(h, value)
    return lowest + (size >> 1)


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
