"""Which states a controller answers, with an injected clock: newest seq only, paced, resynchronising."""

from __future__ import annotations

from controller.seq_gate import AHEAD_MARGIN, RESYNC_AFTER_NS, SeqGate, Verdict
from services.enums import RunMode

MS = 1_000_000


def _feed(gate, seq, attempt=0, t=0):
    v = gate.check(seq, attempt, t)
    if v is Verdict.ANSWER:
        gate.answered(seq, attempt, t)
    return v


def test_lockstep_answers_each_seq_once_and_a_republication_again():
    g = SeqGate(RunMode.LOCKSTEP, 0.0, steps=100)
    assert [_feed(g, k, t=k * MS) for k in range(5)] == [Verdict.ANSWER] * 5
    assert _feed(g, 4, t=6 * MS) is Verdict.DUPLICATE            # the same state again
    assert _feed(g, 4, attempt=1, t=7 * MS) is Verdict.ANSWER    # the plant republished it (attempt 1)
    assert _feed(g, 3, t=8 * MS) is Verdict.STALE
    assert _feed(g, 5, t=9 * MS) is Verdict.ANSWER


def test_far_future_and_past_the_end_are_dropped():
    g = SeqGate(RunMode.LOCKSTEP, 0.0, steps=100)
    _feed(g, 10)
    assert _feed(g, 10 + AHEAD_MARGIN + 1, t=MS) is Verdict.FUTURE
    assert _feed(g, 10 + AHEAD_MARGIN, t=MS) is Verdict.ANSWER
    assert _feed(g, 101, t=2 * MS) is Verdict.FUTURE              # beyond the run's steps
    # the first state of a fresh controller can be anywhere within the run
    assert _feed(SeqGate(RunMode.LOCKSTEP, 0.0, steps=100), 57) is Verdict.ANSWER


def test_realtime_allows_what_the_rate_and_the_elapsed_time_explain():
    g = SeqGate(RunMode.REALTIME, 1000.0, steps=10**6)
    _feed(g, 100, t=0)
    # 50 ms at 1 kHz: 50 seqs are explained, with slack 1.5 and a margin of 8: up to 83
    assert _feed(g, 184, t=50 * MS) is Verdict.FUTURE
    assert _feed(g, 183, t=50 * MS) is Verdict.ANSWER
    assert _feed(g, 10**5, t=60 * MS) is Verdict.FUTURE           # an injected far-future seq
    assert _feed(g, 190, t=61 * MS) is Verdict.ANSWER              # ... did not lock the real plant out


def test_a_forged_huge_seq_answered_first_is_undone_by_resynchronising():
    g = SeqGate(RunMode.LOCKSTEP, 0.0, steps=10**6)
    _feed(g, 999_999)                                            # forged, arrived before the real plant's state
    verdicts = [_feed(g, 7, attempt=a, t=a * 300 * MS) for a in range(12)]   # the plant republishing seq 7
    assert verdicts[0] is Verdict.STALE
    first = verdicts.index(Verdict.ANSWER)
    assert first * 300 * MS >= RESYNC_AFTER_NS and g.resyncs == 1
    assert _feed(g, 8, t=5000 * MS) is Verdict.ANSWER


def test_replay_accepts_any_increasing_seq():
    g = SeqGate(RunMode.REPLAY, 0.0, steps=10**6)
    _feed(g, 0)
    assert _feed(g, 50_000, t=1) is Verdict.ANSWER and _feed(g, 49_999, t=2) is Verdict.STALE
