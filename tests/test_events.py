"""Event rate limits keep every reason: per-kind token bucket with an injected clock."""

from __future__ import annotations

from services.events import MAX_REASONS_PER_KIND, OTHER_REASON, EventBook

S = 1_000_000_000


class Clock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


def test_burst_then_rate_and_every_reason_counted_with_first_and_latest_text():
    clk = Clock()
    book = EventBook(burst=5, rate_per_s=2.0, clock=clk)
    published = [book.admit("rejected_state", "stale seq", f"seq {i} stale") for i in range(1000)]
    assert sum(published) == 5 and published[:5] == [True] * 5
    clk.t += 3 * S                                            # 3 s later: 6 more tokens, capped at the burst (5)
    published = [book.admit("rejected_state", "future seq", f"seq {i} future") for i in range(10)]
    assert sum(published) == 5
    s = book.summary()["rejected_state"]
    assert s["count"] == 1010 and s["published"] == 10 and s["suppressed"] == 1000
    assert s["reasons"]["stale seq"] == {"count": 1000, "first": "seq 0 stale", "latest": "seq 999 stale"}
    assert s["reasons"]["future seq"]["count"] == 10 and s["reasons"]["future seq"]["latest"] == "seq 9 future"


def test_kinds_have_separate_buckets_and_always_events_are_published():
    clk = Clock()
    book = EventBook(burst=1, rate_per_s=0.0, clock=clk)
    assert book.admit("a", "r", "x") and not book.admit("a", "r", "y")
    assert book.admit("b", "r", "x")                         # another kind: its own bucket
    assert book.admit("a", "r", "transition", always=True)    # never suppressed
    assert book.count("a") == 3 and book.count("a", "r") == 3


def test_distinct_reasons_are_bounded():
    book = EventBook(clock=Clock())
    for i in range(MAX_REASONS_PER_KIND + 50):
        book.admit("k", f"reason {i}", "t")
    reasons = book.summary()["k"]["reasons"]
    assert len(reasons) == MAX_REASONS_PER_KIND + 1 and reasons[OTHER_REASON]["count"] == 50
