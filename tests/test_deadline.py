"""The deadline rules (services.deadline) and the realtime inbox's shedding of expired controls."""

import pytest

from plant_sim.realtime_inbox import ControlRoute, RealtimeInbox
from services.deadline import ShedCounts, deadline_ns, expired, hops_ns, overloaded, shares_clock, state_age_ns

MS = 1_000_000


def test_deadline_is_one_period_by_default():
    assert deadline_ns(100.0) == 10 * MS
    assert deadline_ns(1000.0) == MS
    assert deadline_ns(100.0, periods=2.5) == 25 * MS
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="positive rate"):
            deadline_ns(bad)


def test_expired_is_strictly_later_than_the_deadline():
    assert not expired(0, 10 * MS, 10 * MS)
    assert expired(0, 10 * MS + 1, 10 * MS)
    assert not expired(5 * MS, 14 * MS, 10 * MS)


def test_shares_clock_compares_the_two_clock_offsets():
    # one host: both pairs have wall - mono = 1e18 (up to the time between the reads)
    assert shares_clock(2_000, 10**18 + 2_000, 9_000_000, 10**18 + 9_000_500)
    # another host: its monotonic clock started 3 h earlier
    assert not shares_clock(3 * 3600 * 10**9, 10**18 + 5_000, 5_000, 10**18 + 5_000)
    assert not shares_clock(0, 0, 5, 10**18)          # a sender that does not stamp
    assert not shares_clock(2_000, 10**18 + 2_000 + 2 * MS, 9_000_000, 10**18 + 9_000_000)


def test_overloaded_past_the_budget_only():
    assert not overloaded(1, 100, 1.0)
    assert overloaded(2, 100, 1.0)
    assert not overloaded(5, 0, 1.0)
    assert overloaded(1, 100, 0.0)
    assert not overloaded(100, 100, 100.0)


def test_shed_counts_total():
    s = ShedCounts(states_expired=3, states_replaced=4, controls_expired=5)
    assert s.total == 12
    assert s.as_dict() == {"states_expired": 3, "states_replaced": 4, "controls_expired": 5, "total": 12}


def test_a_control_older_than_its_deadline_is_shed_not_held():
    inbox = RealtimeInbox(deadline_ns=10 * MS)
    inbox.on_published(0, sent_ns=0)
    # the answer to state 0 arrives 25 ms after it was published: shed, never the newest for the hold
    route, rtt = inbox.on_control(0, 1.5, recv_ns=25 * MS)
    assert route is ControlRoute.EXPIRED and rtt == 25 * MS
    assert inbox.newest is None and inbox.take_fresh(0) is None
    assert inbox.expired == 1
    # a second copy of it is stale (already seen), not counted twice
    assert inbox.on_control(0, 1.5, recv_ns=26 * MS)[0] is ControlRoute.STALE
    assert inbox.expired == 1


def test_a_control_within_its_deadline_is_fresh():
    inbox = RealtimeInbox(deadline_ns=10 * MS)
    inbox.on_published(0, sent_ns=100 * MS)
    route, rtt = inbox.on_control(0, -2.0, recv_ns=110 * MS)      # exactly one period: still in time
    assert route is ControlRoute.FRESH and rtt == 10 * MS
    assert inbox.take_fresh(0) == -2.0
    assert inbox.expired == 0


def test_a_late_answer_to_an_older_state_within_its_deadline_may_be_held():
    inbox = RealtimeInbox(deadline_ns=10 * MS)
    inbox.on_published(0, sent_ns=0)
    inbox.on_published(1, sent_ns=4 * MS)         # the plant ticked early (a catch-up)
    route, _ = inbox.on_control(0, 0.5, recv_ns=9 * MS)
    assert route is ControlRoute.LATE
    assert inbox.newest == (9 * MS, 0, 0.5)


def test_without_a_deadline_the_inbox_keeps_its_old_routes():
    inbox = RealtimeInbox()
    inbox.on_published(0, sent_ns=0)
    inbox.on_published(1, sent_ns=10 * MS)
    assert inbox.on_control(0, 0.5, recv_ns=10**10)[0] is ControlRoute.LATE


def test_hops_split_a_round_trip_on_one_clock_only():
    # state sent at 100, at the controller at 400, control sent at 900, back at 1500: 300 + 500 + 600
    assert hops_ns(100, 400, 900, 1400) == (300, 500, 600)
    assert hops_ns(0, 400, 900, 1400) is None                      # a stamp missing
    assert hops_ns(10**12, 400, 900, 1400) is None                 # another host's clock: negative uplink
    assert hops_ns(100, 400, 10**9, 1400) is None                  # hops longer than the round trip


def test_a_state_is_aged_from_its_publication_only_on_a_shared_clock():
    wall0 = 10**18
    # same host: published at mono 1 000 000 (wall0 + 1 000 000), now mono 9 000 000: 8 ms old, whatever its arrival
    assert state_age_ns(1_000_000, wall0 + 1_000_000, 8_500_000, 9_000_000, wall0 + 9_000_000) == 8_000_000
    # another host (its monotonic clock hours ahead): only the time since its arrival counts
    assert state_age_ns(5 * 3600 * 10**9, wall0 + 1_000_000, 8_500_000, 9_000_000, wall0 + 9_000_000) == 500_000
