"""The realtime fallback state machine with an injected clock: hold, zero, recovered, without sleeping."""

from __future__ import annotations

import pytest

from plant_sim.fallback import Fallback, FallbackMode

MS = 1_000_000  # ns


def test_fresh_controls_are_applied_and_nothing_happens():
    fb = Fallback(hold_ns=250 * MS)
    for k in range(10):
        U, tr = fb.tick(k * 5 * MS, fresh_u=0.1 * k, newest=(k * 5 * MS, k, 0.1 * k))
        assert U == pytest.approx(0.1 * k) and tr is None
    assert fb.mode is FallbackMode.NORMAL and fb.total_misses == 0 and fb.episodes == 0


def test_hold_for_the_hold_window_after_the_held_control_arrived_then_zero_then_recovered():
    hold = 250 * MS
    fb = Fallback(hold_ns=hold)
    newest = (1000 * MS, 41, 2.5)        # the answer to seq 41 arrived at t = 1 s
    fb.tick(1000 * MS, 2.5, newest)
    # ticks every 5 ms without the awaited answer: hold while now - 1 s <= 0.25 s, then U = 0
    seen = []
    for j in range(1, 80):
        now = 1000 * MS + j * 5 * MS
        U, tr = fb.tick(now, None, newest)
        seen.append((now, U, tr))
    holds = [s for s in seen if s[1] == 2.5]
    zeros = [s for s in seen if s[1] == 0.0]
    assert len(holds) == 50 and all(now - 1000 * MS <= hold for now, _, _ in holds)   # 5 ms .. 250 ms
    assert len(zeros) == 29 and all(now - 1000 * MS > hold for now, _, _ in zeros)
    transitions = [tr for _, _, tr in seen if tr is not None]
    assert [t.to for t in transitions] == [FallbackMode.HOLD, FallbackMode.ZERO]
    assert transitions[0].held_seq == 41 and transitions[0].misses == 1 and transitions[1].misses == 51
    U, tr = fb.tick(2000 * MS, -1.0, (2000 * MS, 120, -1.0))
    assert U == -1.0 and tr.to is FallbackMode.NORMAL and tr.misses == 79
    assert fb.total_misses == 79 and fb.episodes == 1 and fb.misses == 0


def test_zero_hold_applies_zero_at_the_first_miss_and_no_control_ever_means_zero():
    fb = Fallback(hold_ns=0)
    U, tr = fb.tick(10 * MS, None, (9 * MS, 3, 7.0))
    assert U == 0.0 and tr.to is FallbackMode.ZERO
    fb2 = Fallback(hold_ns=250 * MS)
    U, tr = fb2.tick(0, None, None)      # start-up: nothing ever arrived
    assert U == 0.0 and tr.to is FallbackMode.ZERO


def test_a_late_answer_during_zero_is_held_without_starting_a_new_episode():
    fb = Fallback(hold_ns=100 * MS)
    fb.tick(0, 1.0, (0, 0, 1.0))
    fb.tick(200 * MS, None, (0, 0, 1.0))                       # -> ZERO (episode 1)
    U, tr = fb.tick(205 * MS, None, (204 * MS, 30, 3.0))       # a late answer to seq 30
    assert U == 3.0 and tr is None and fb.mode is FallbackMode.ZERO
    U, tr = fb.tick(210 * MS, 4.0, (209 * MS, 42, 4.0))
    assert tr.to is FallbackMode.NORMAL and fb.episodes == 1


def test_negative_hold_is_refused():
    with pytest.raises(ValueError, match="hold must be >= 0"):
        Fallback(hold_ns=-1)
