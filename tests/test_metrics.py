"""The latency histograms: :class:`services.metrics.BatchRecorder` lands every value in the count HdrHistogram's own
``record_value`` gives it, and :func:`services.metrics.hist_stats` reads the numbers HdrHistogram's own walks give,
fast enough for a fleet's end-of-run summaries."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.metrics import HIST_MAX_NS, BatchRecorder, hist_stats, new_histogram

#: durations from 1 ns to the histogram's top, the edges included
DURATIONS = st.lists(st.one_of(st.integers(1, 10**4), st.integers(1, HIST_MAX_NS), st.sampled_from([1, HIST_MAX_NS])),
                     min_size=1, max_size=300)


def _walked(h, scale: float = 1e-3) -> dict:
    """HdrHistogram's own (pure-Python) statistics: the reference."""
    return {"count": int(h.get_total_count()), "p50": h.get_value_at_percentile(50) * scale,
            "p90": h.get_value_at_percentile(90) * scale, "p99": h.get_value_at_percentile(99) * scale,
            "p99.9": h.get_value_at_percentile(99.9) * scale, "max": h.get_max_value() * scale,
            "mean": h.get_mean_value() * scale}


@settings(max_examples=40, deadline=None)
@given(DURATIONS)
def test_the_batch_recorder_counts_what_record_value_counts(values):
    ref, batched = new_histogram(), new_histogram()
    for v in values:
        ref.record_value(v)
    rec = BatchRecorder(batched, size=64)
    for v in values:
        rec.record(v)
    rec.flush()
    assert list(batched.counts) == list(ref.counts)
    assert (batched.total_count, batched.min_value, batched.max_value) == (ref.total_count, ref.min_value,
                                                                           ref.max_value)


@settings(max_examples=40, deadline=None)
@given(DURATIONS, st.sampled_from([1e-3, 1.0]))
def test_the_statistics_equal_hdrhistograms_own_walks(values, scale):
    h = new_histogram()
    for v in values:
        h.record_value(v)
    assert hist_stats(h, scale) == _walked(h, scale)


def test_an_empty_histogram_has_only_its_count():
    assert hist_stats(new_histogram()) == {"count": 0}


def test_a_hundred_summaries_of_a_full_histogram_take_well_under_a_second():
    # a fleet of 10 plants made ~85 of these at its end; HdrHistogram's walks took ~0.1 s each (8.5 s in all)
    h = new_histogram()
    rec = BatchRecorder(h)
    for v in np.random.default_rng(3).lognormal(13.0, 1.0, 20_000).astype(np.int64) + 1:
        rec.record(int(v))
    rec.flush()
    hist_stats(h)                                   # warm-up
    t0 = time.perf_counter()
    for _ in range(100):
        hist_stats(h)
    assert time.perf_counter() - t0 < 1.0
