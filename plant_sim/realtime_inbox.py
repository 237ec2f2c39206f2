"""Which control a realtime plant applies at a tick: the routing of arriving controls, pure and clock-free.

A realtime plant publishes state k at tick k and, at tick k + 1, applies the control answering
state k if it arrived (``fresh``), else what :class:`plant_sim.fallback.Fallback` chooses from the
newest valid control (``newest``). This module decides what each arriving control is:

- an answer to a seq not published yet: refused (``future``), never applied;
- an answer to a seq answered before, or to one older than the :data:`SEND_TIMES_KEEP` newest
  states: ignored (``stale``), never applied;
- an answer that arrives later than its deadline after its state was published (``deadline_ns``,
  one control period: :mod:`services.deadline`): shed (``expired``), never applied, not even held;
  counted in :attr:`RealtimeInbox.expired`;
- an answer to an older published seq that arrives late but within its deadline: it updates
  ``newest`` (the hold may use it) and the round trip, but it is never the fresh control of a later tick;
- the answer to the newest published seq: the fresh control of the next tick.

Time (``recv_ns``, ``sent_ns``) comes in as arguments; callers hold their own lock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from services.deadline import expired

__all__ = ["ControlRoute", "RealtimeInbox", "SEND_TIMES_KEEP"]

#: realtime: send times kept for controls that answer late, in seqs
SEND_TIMES_KEEP = 256


class ControlRoute(Enum):
    """What became of one arriving control."""

    FRESH = "fresh"     # answers the newest published state: applied at the next tick
    LATE = "late"       # answers an older published state: only the hold may use it
    STALE = "stale"     # answered twice, or older than the states kept: ignored
    EXPIRED = "expired"  # arrived past its deadline (one period after its state): shed, never applied
    FUTURE = "future"   # answers a state not published yet: refused


@dataclass
class RealtimeInbox:
    """The controls of a realtime run, between the Zenoh callback and the tick loop.

    Attributes
    ----------
    published : int
        Highest seq published so far (-1 before the first).
    fresh : dict of int to float
        seq -> U of the valid control answering that seq (only the newest published seq is kept).
    newest : (recv_ns, seq, u) or None
        The valid control with the highest seq so far (what the fallback holds).
    send_times : dict of int to int
        seq -> monotonic send time of the recent states [ns] (round trips of late answers too).
    last_rtt_ns : int
        Round trip of the latest answered state [ns] (-1 before the first).
    deadline_ns : int
        A control arriving later than this after its state's publication is shed [ns] (0: no deadline).
    expired : int
        Controls shed for arriving past their deadline.
    """

    published: int = -1
    fresh: dict[int, float] = field(default_factory=dict)
    newest: tuple[int, int, float] | None = None
    send_times: dict[int, int] = field(default_factory=dict)
    last_rtt_ns: int = -1
    deadline_ns: int = 0
    expired: int = 0

    def on_published(self, seq: int, sent_ns: int, final: bool = False) -> None:
        """State ``seq`` went out at ``sent_ns``: answers to it are awaited (none after the final one)."""
        self.published = seq
        self.fresh.clear()
        if not final:
            self.send_times[seq] = sent_ns
            if len(self.send_times) > SEND_TIMES_KEEP:
                for old in [q for q in self.send_times if q < seq - SEND_TIMES_KEEP]:
                    del self.send_times[old]

    def on_control(self, seq: int, u: float, recv_ns: int) -> tuple[ControlRoute, int]:
        """Route a valid control answering ``seq`` that arrived at ``recv_ns``; return the route and its round trip.

        The round trip [ns] is -1 for a refused or ignored control.
        """
        if seq > self.published:
            return ControlRoute.FUTURE, -1
        sent = self.send_times.pop(seq, None)
        if sent is None:
            return ControlRoute.STALE, -1
        rtt = recv_ns - sent
        self.last_rtt_ns = rtt
        if self.deadline_ns > 0 and expired(sent, recv_ns, self.deadline_ns):
            self.expired += 1
            return ControlRoute.EXPIRED, rtt
        if self.newest is None or seq > self.newest[1]:
            self.newest = (recv_ns, seq, u)
        if seq == self.published:
            self.fresh[seq] = u
            return ControlRoute.FRESH, rtt
        return ControlRoute.LATE, rtt

    def take_fresh(self, seq: int) -> float | None:
        """The fresh control answering ``seq`` (the state published at the previous tick), if it arrived."""
        return self.fresh.pop(seq, None)
