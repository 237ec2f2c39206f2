"""``pide bench fleet --find-capacity``: the bounded search for the largest fleet that holds the targets, and the
verdict of one point against them."""

from __future__ import annotations

import pytest

from pide_cli.bench_fleet import capacity_search, check, why_not


def _search(limit, start=5, max_plants=1000, max_points=8):
    calls = []

    def holds(n):
        calls.append(n)
        return n <= limit

    best, tried = capacity_search(holds, start, max_plants, max_points)
    assert tried == calls
    return best, tried


def test_doubles_then_bisects_to_within_ten_percent():
    best, tried = _search(37)
    assert tried[:4] == [5, 10, 20, 40]           # doubling until 40 fails
    assert best is not None and 37 * 0.9 <= best <= 37
    assert len(tried) <= 8


def test_bounded_by_points_and_plants():
    best, tried = _search(10**6, max_plants=160)
    assert tried == [5, 10, 20, 40, 80, 160] and best == 160
    best, tried = _search(10**6, max_points=3)
    assert tried == [5, 10, 20] and best == 20
    best, tried = _search(0)
    assert best is None and tried[0] == 5 and len(tried) <= 8 and all(n < 5 for n in tried[1:])


def _r(p99=800.0, miss=0.001, lost=0, status="ok"):
    return {"rtt_us": {"p99": p99}, "miss_rate": miss, "lost": lost, "status": status}


def test_why_not_names_every_target_missed():
    assert why_not(_r()) == ""
    assert why_not(_r(p99=2500.0)) == "p99 2500 us > 2000"
    assert why_not(_r(miss=0.02, lost=None)) == "misses 2 % > 1 %, lost None"
    assert why_not(_r(p99=None)) == "no round trip"
    assert why_not(_r(status="overloaded")) == "status overloaded"


def test_check_refuses_bad_process_counts():
    from types import SimpleNamespace

    base = dict(plants=4, rate=100.0, seconds=1.0, backend="exact", replicas=1, find_capacity=False,
                max_points=8, max_plants=100)
    check(SimpleNamespace(**base, procs=2))
    for procs, msg in ((0, "between 1 and 16"), (5, "more fleet processes than --plants")):
        with pytest.raises(ValueError, match=msg):
            check(SimpleNamespace(**base | {"procs": procs}))
