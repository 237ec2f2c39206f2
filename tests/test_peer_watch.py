"""services.peer_watch: the one rule for "peer lost", with an injected clock (no session)."""

import pytest

from pide_cli.router import RunWatch
from services.peer_watch import PEER_GRACE_S, PeerWatch


class Clock:
    def __init__(self):
        self.ns = 1_000_000_000

    def __call__(self):
        return self.ns


def test_a_peer_is_lost_only_after_it_stayed_away_past_the_grace_period():
    clock = Clock()
    w = PeerWatch(0.5, clock)
    w.gone()                                   # never seen: waiting for it is a timeout, not a loss
    assert not w.away and not w.lost() and w.deadline() is None
    w.back()
    clock.ns += 10**9
    w.gone()
    gone_at = clock.ns
    assert w.away and w.gone_at == gone_at and w.deadline() == gone_at + 500_000_000
    clock.ns += 500_000_000
    assert not w.lost()                        # exactly the grace period: not yet
    assert w.away_s() == pytest.approx(0.5)
    clock.ns += 1
    assert w.lost()
    w.gone()                                   # a second "gone" keeps the first time
    assert w.gone_at == gone_at
    w.back()                                   # back in time (e.g. a router restart): not lost any more
    assert not w.away and not w.lost(clock.ns + 10**12) and w.away_s() == 0.0


def test_an_explicit_now_wins_and_forget_clears_the_absence():
    w = PeerWatch(2.0, Clock())
    w.back()
    w.gone(now=5_000_000_000)
    assert not w.lost(7_000_000_000) and w.lost(7_000_000_001)
    w.forget()
    assert not w.lost(10**15) and w.seen


def test_the_grace_period_must_not_be_negative_and_the_nodes_share_one():
    with pytest.raises(ValueError, match="grace"):
        PeerWatch(-1.0, Clock())
    with pytest.raises(ValueError, match="grace"):
        PeerWatch(float("nan"), Clock())
    assert PEER_GRACE_S == 0.5


def test_the_routers_run_watch_uses_the_rule_for_the_plant():
    w = RunWatch("r", wait_s=1.0, now=0.0)
    w.on_alive("controller", True, 0.1)
    w.on_alive("plant", False, 0.2)            # a plant never seen does not go
    assert w.plant_gone_at is None
    w.on_alive("plant", True, 0.3)
    w.on_alive("plant", False, 0.4)
    assert w.plant_gone_at == pytest.approx(0.4)
    assert w.timed_out(1.4) is None and w.timed_out(1.41) is not None
