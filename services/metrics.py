"""Latency histograms shared by the nodes and the benchmarks (HdrHistogram, nanoseconds)."""

from __future__ import annotations

from hdrh.histogram import HdrHistogram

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
