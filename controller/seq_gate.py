"""Which states of a run a controller answers: the newest seq of the current plant, nothing else.

The gate compares every state with the newest one *answered* (not merely admitted): a state
that is admitted but then refused by the backend moves nothing, so a forged state the backend
refuses cannot make the genuine next states look stale.

Stale states (older than one already answered), duplicates (the same seq and attempt again) and
states too far ahead of the plant's pace are dropped and counted, so injected states can neither
make the controller answer out of order nor push the real ones out of its mailbox. A lockstep
plant publishes seq k + 1 only after the control for k, so a few steps ahead is the limit; a
realtime plant advances ``rate`` seqs per second, so the limit grows with the time since the last
answered state. A lockstep republication of the awaited state carries a higher ``attempt`` and is answered
again (the first answer may have been lost with a restarting controller).

If a run's states are all rejected for a while (the plant restarted the run, or a forged state
with a huge seq was answered first), the gate resynchronises on the next state.
Pure logic: time comes in as an argument.
"""

from __future__ import annotations

import math
from enum import Enum

from services.enums import RunMode

#: reject streak after which the gate resynchronises [ns] and its minimum length
RESYNC_AFTER_NS = 2_000_000_000
RESYNC_MIN_REJECTS = 8
#: realtime: seqs allowed ahead = rate * elapsed * PACE_SLACK + AHEAD_MARGIN
PACE_SLACK = 1.5
AHEAD_MARGIN = 8
#: realtime: how far the plant's own send times may explain more seqs than the arrival times do [ns]: the
#: backlog of a link that stalled (cut, then back) arrives as a burst whose send times still spread at the
#: plant's pace
BURST_SPAN_NS = 5_000_000_000


class Verdict(Enum):
    """What the gate says about one state."""

    ANSWER = "answer"
    STALE = "stale"           # older than the newest answered seq
    DUPLICATE = "duplicate"   # the same seq and attempt as one already answered
    FUTURE = "future"         # further ahead than the plant's pace allows, or past the run's end


class SeqGate:
    """Newest-seq-only admission of one run's states.

    Parameters
    ----------
    mode : RunMode
        The run's mode (from its RunMeta).
    rate_hz : float
        Realtime rate [Hz] (ignored otherwise).
    steps : int
        Control periods of the run: seqs beyond it are refused.
    """

    def __init__(self, mode: RunMode, rate_hz: float, steps: int):
        self.mode = RunMode(mode)
        self.rate_hz = float(rate_hz)
        self.steps = int(steps)
        self.last_seq: int | None = None
        self.last_attempt = 0
        self.last_ns = 0
        self.last_send_ns = 0
        self.resyncs = 0
        self._reject_since: int | None = None
        self._rejects = 0

    def check(self, seq: int, attempt: int, recv_ns: int, send_ns: int = 0) -> Verdict:
        """The verdict for a state received at ``recv_ns`` and sent at ``send_ns`` (the plant's monotonic clock,
        0 if unknown) [ns]; updates the resync streak."""
        v = self._verdict(seq, attempt, recv_ns, send_ns)
        if v is Verdict.ANSWER or v is Verdict.DUPLICATE:
            self._reject_since, self._rejects = None, 0
            return v
        if self._reject_since is None:
            self._reject_since = recv_ns
        self._rejects += 1
        if self._rejects >= RESYNC_MIN_REJECTS and recv_ns - self._reject_since >= RESYNC_AFTER_NS \
                and seq <= self.steps:
            self.resyncs += 1
            self.last_seq = None
            self._reject_since, self._rejects = None, 0
            return Verdict.ANSWER
        return v

    def _verdict(self, seq: int, attempt: int, recv_ns: int, send_ns: int = 0) -> Verdict:
        if seq > self.steps:
            return Verdict.FUTURE
        last = self.last_seq
        if last is None:
            return Verdict.ANSWER
        if seq < last:
            return Verdict.STALE
        if seq == last:
            return Verdict.ANSWER if attempt > self.last_attempt else Verdict.DUPLICATE
        if self.mode is RunMode.LOCKSTEP:
            ahead = AHEAD_MARGIN
        elif self.mode is RunMode.REALTIME and self.rate_hz > 0:
            elapsed = max(0, recv_ns - self.last_ns)
            if send_ns and self.last_send_ns:
                # a burst after a stall: the plant's send times spread at its pace (bounded by BURST_SPAN_NS)
                elapsed = max(elapsed, min(send_ns - self.last_send_ns, elapsed + BURST_SPAN_NS))
            ahead = math.ceil(elapsed * 1e-9 * self.rate_hz * PACE_SLACK) + AHEAD_MARGIN
        else:
            return Verdict.ANSWER  # replay paces itself (original timing, max or a rate)
        return Verdict.ANSWER if seq - last <= ahead else Verdict.FUTURE

    def superseded(self, seq: int, attempt: int) -> bool:
        """Whether ``(seq, attempt)`` was answered already, or an newer state was (admitted twice while waiting)."""
        return self.last_seq is not None and (seq, attempt) <= (self.last_seq, self.last_attempt)

    def answered(self, seq: int, attempt: int, recv_ns: int, send_ns: int = 0) -> None:
        """Record that the state ``(seq, attempt)`` received at ``recv_ns`` (sent at ``send_ns``) was answered."""
        self.last_seq, self.last_attempt, self.last_ns = int(seq), int(attempt), int(recv_ns)
        self.last_send_ns = int(send_ns)
