"""The deadline of a realtime round trip and the shedding past it: pure, clock-free rules.

A realtime plant publishes state k at its tick k and applies, at tick k + 1 (one control period
later), the control answering state k. A control that reaches the plant later than one period
after its state was published cannot be the answer of its tick any more: it is **shed** (never
applied, not even held by the fallback) and counted. The same rule, applied earlier, saves work:
a controller that can tell a state's age drops a state already past its deadline instead of
answering it (the answer would be shed at the plant anyway).

The controller can tell a state's age only when the plant's monotonic clock is its own (the same
host): :func:`shares_clock` compares the offsets between the two clocks that each side stamps
(``send_mono_ns`` / ``send_wall_ns`` in the State, the controller's own pair). On another host the
monotonic clocks differ by the hosts' boot times and the controller only counts the time a state
spent with it (arrival to answer).

A run that sheds more than its miss budget (``--miss-budget``) of its ticks is **overloaded**
(:func:`overloaded`): its misses come from states and controls dropped for being too old, not from
a silent controller.

Times are integers in nanoseconds; callers read the clocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["deadline_ns", "expired", "shares_clock", "state_age_ns", "hops_ns", "HOPS", "overloaded", "ShedCounts",
           "SAME_CLOCK_TOLERANCE_NS", "DEADLINE_PERIODS"]

#: the round-trip deadline, in control periods: the control answering state k is applied at tick k + 1
DEADLINE_PERIODS = 1.0
#: two (monotonic, wall) pairs read on one host differ in their offset by the time between the two reads (µs)
#: and by any wall-clock step in between; across hosts by the hosts' boot times (seconds to years)
SAME_CLOCK_TOLERANCE_NS = 1_000_000


def deadline_ns(rate_hz: float, periods: float = DEADLINE_PERIODS) -> int:
    """The round-trip deadline [ns] at ``rate_hz`` [Hz]: ``periods`` control periods (rounded to the ns).

    Raises
    ------
    ValueError
        When the rate or the number of periods is not a positive finite number.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0 and math.isfinite(periods) and periods > 0):
        raise ValueError(f"a deadline needs a positive rate and number of periods, got {rate_hz} Hz, {periods}")
    return int(round(periods * 1e9 / rate_hz))


def expired(sent_ns: int, now_ns: int, limit_ns: int) -> bool:
    """Whether something sent at ``sent_ns`` is past its deadline at ``now_ns`` (older than ``limit_ns``)."""
    return now_ns - sent_ns > limit_ns


def shares_clock(their_mono_ns: int, their_wall_ns: int, my_mono_ns: int, my_wall_ns: int,
                 tolerance_ns: int = SAME_CLOCK_TOLERANCE_NS) -> bool:
    """Whether a peer's monotonic clock is this process's (same host), from one (monotonic, wall) pair of each.

    On one host ``wall - mono`` is the same for every process (up to the time between the two reads);
    0 stamps (a sender that does not stamp) never share.
    """
    if their_mono_ns <= 0 or their_wall_ns <= 0:
        return False
    return abs((their_wall_ns - their_mono_ns) - (my_wall_ns - my_mono_ns)) <= tolerance_ns


#: the three hops of a round trip, in order: plant to controller, in the controller, controller to plant
HOPS = ("uplink", "controller", "downlink")


def hops_ns(state_send_ns: int, state_recv_ns: int, control_send_ns: int, rtt_ns: int) -> tuple[int, int, int] | None:
    """Where a round trip's ``rtt_ns`` went, from the stamps a Control echoes (one host's monotonic clock) [ns].

    Returns ``(uplink, controller, downlink)``: the state's publication to its arrival at the controller,
    its arrival to the control's publication, and the rest (the control's way back and the plant's callback);
    None when a stamp is missing or the controller's stamps cannot be on the plant's clock (another host: a hop
    negative or longer than the round trip).
    """
    if state_send_ns <= 0 or state_recv_ns <= 0 or control_send_ns <= 0:
        return None
    up = state_recv_ns - state_send_ns
    ctl = control_send_ns - state_recv_ns
    if up < 0 or ctl < 0 or up + ctl > rtt_ns:
        return None
    return up, ctl, rtt_ns - up - ctl


def state_age_ns(send_mono_ns: int, send_wall_ns: int, recv_ns: int, now_mono_ns: int, now_wall_ns: int) -> int:
    """How old a state is for its deadline, as well as a receiver can tell [ns].

    Since its publication when the sender's monotonic clock is the receiver's (:func:`shares_clock`),
    else since its arrival ``recv_ns`` (what the receiver itself added to its wait).
    """
    if shares_clock(send_mono_ns, send_wall_ns, now_mono_ns, now_wall_ns):
        return now_mono_ns - send_mono_ns
    return now_mono_ns - recv_ns


def overloaded(shed: int, ticks: int, budget_pct: float) -> bool:
    """Whether ``shed`` of ``ticks`` is more than ``budget_pct`` % (the run's miss budget) of them."""
    return ticks > 0 and shed * 100 > budget_pct * ticks


@dataclass
class ShedCounts:
    """What one run shed for being too old, by where it was dropped.

    Attributes
    ----------
    states_expired : int
        States the controller dropped because they were past their deadline before it answered.
    states_replaced : int
        States the controller never answered because a newer one of the run arrived first.
    controls_expired : int
        Controls the plant received and did not apply for being too old: past their deadline, or replaced by a
        newer control of the run before it read them.
    """

    states_expired: int = 0
    states_replaced: int = 0
    controls_expired: int = 0

    @property
    def total(self) -> int:
        """Everything shed (each one is a tick without its control)."""
        return self.states_expired + self.states_replaced + self.controls_expired

    def as_dict(self) -> dict[str, int]:
        """The counts by name, and their total (for summaries)."""
        return {"states_expired": self.states_expired, "states_replaced": self.states_replaced,
                "controls_expired": self.controls_expired, "total": self.total}
