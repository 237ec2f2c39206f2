"""Event rate limits keep every reason: per-kind token bucket with an injected clock."""

from __future__ import annotations

from services.events import MAX_REASONS_PER_KIND, OTHER_REASON, EventBook, LineBudget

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


def test_a_node_logs_at_most_its_line_budget_and_says_how_many_it_left_out():
    clk = Clock()
    lines = LineBudget(burst=3, rate_per_s=1.0, clock=clk)
    got = [lines.admit() for _ in range(10)]
    assert got[:3] == [(True, 0)] * 3 and got[3:] == [(False, 0)] * 7
    clk.t += 2 * S                                            # 2 s later: 2 tokens
    assert lines.admit() == (True, 7) and lines.admit() == (True, 0) and lines.admit() == (False, 0)
    assert lines.suppressed_total == 8


def test_many_runs_of_one_node_share_the_line_budget_but_every_event_is_counted_and_published(caplog):
    """100 runs each with their own book (a fleet): 100 'always' events are published, 50 lines logged."""
    import logging

    from svc_util import peer

    from services.enums import LogLevel, NodeName
    from services.node import Node

    s = peer()
    try:
        node = Node(s, NodeName.PLANT, log=logging.getLogger("fleet-test"), clock=Clock())
        books = [EventBook(clock=node.clock) for _ in range(100)]
        with caplog.at_level(logging.WARNING, logger="fleet-test"):
            published = [node.note(f"f/p{i:03d}", LogLevel.WARNING, "fallback_zero", "U = 0", always=True,
                                   book=books[i]) for i in range(100)]
        assert all(published) and sum(b.count("fallback_zero") for b in books) == 100
        assert len(caplog.records) == 50 and node.lines.suppressed_total == 50
    finally:
        s.close()
