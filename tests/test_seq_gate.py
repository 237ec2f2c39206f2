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


def test_a_backlog_after_a_stalled_link_is_answered_at_once_not_after_a_resync():
    """A link cut for 2 s at 200 Hz, then back: its 400 queued states arrive within a few ms. Their send times
    (the plant's clock) still spread at the plant's pace, so the newest of them is admitted at once."""
    g = SeqGate(RunMode.REALTIME, 200.0, steps=10**6)
    _feed(g, 100, t=0)
    g.answered(100, 0, 0, send_ns=1_000 * MS)
    burst_arrival = 2_010 * MS                       # everything sent during the cut arrives now
    newest_sent = 1_000 * MS + 400 * 5 * MS          # seq 500, sent 2 s after seq 100
    assert g.check(500, 0, burst_arrival, send_ns=newest_sent) is Verdict.ANSWER
    # without the send time (a plant that does not stamp it) the arrival times alone decide, as before
    g2 = SeqGate(RunMode.REALTIME, 200.0, steps=10**6)
    _feed(g2, 100, t=0)
    assert g2.check(500, 0, 10 * MS) is Verdict.FUTURE
    # a forged send time cannot stretch the window beyond BURST_SPAN_NS past the arrival times
    from controller.seq_gate import BURST_SPAN_NS
    g3 = SeqGate(RunMode.REALTIME, 200.0, steps=10**9)
    _feed(g3, 100, t=0)
    g3.answered(100, 0, 0, send_ns=1)
    limit = 100 + int((BURST_SPAN_NS + 10 * MS) * 1e-9 * 200 * 1.5) + AHEAD_MARGIN + 1
    assert g3.check(limit + 10, 0, 10 * MS, send_ns=10**18) is Verdict.FUTURE
