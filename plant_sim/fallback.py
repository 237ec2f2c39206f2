"""What a realtime plant applies when the control for a tick is late: hold, then zero, then recover.

At each tick the plant either has the control answering the previous state (``fresh``) or not.
Without it, it holds the newest valid control for at most ``hold`` seconds after that control
arrived, then applies U = 0, and it recovers as soon as a fresh control comes back. The state
machine is pure: time comes in as an argument (monotonic ns), so it is tested without sleeping.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class FallbackMode(Enum):
    """Which law the plant applies at a tick."""

    NORMAL = "normal"   # the control answering the previous state
    HOLD = "hold"       # the newest valid control, within the hold window
    ZERO = "zero"       # U = 0: no valid control for longer than the hold window


@dataclass(frozen=True)
class Transition:
    """A change of :class:`FallbackMode`, for an event.

    Attributes
    ----------
    to : FallbackMode
    misses : int
        Deadline misses in a row when it happened (for a recovery: how long the episode lasted).
    held_seq : int
        Seq answered by the held control (HOLD), else -1.
    """

    to: FallbackMode
    misses: int
    held_seq: int = -1


class Fallback:
    """The hold / zero / recovered state machine of a realtime plant.

    Parameters
    ----------
    hold_ns : int
        Longest time a control is held after it arrived [ns]; 0 applies U = 0 at the first miss.
    """

    def __init__(self, hold_ns: int):
        if hold_ns < 0:
            raise ValueError(f"hold must be >= 0 s, got {hold_ns / 1e9}")
        self.hold_ns = int(hold_ns)
        self.mode = FallbackMode.NORMAL
        self.misses = 0          # deadline misses in a row
        self.total_misses = 0
        self.episodes = 0        # times the plant left NORMAL

    def tick(self, now_ns: int, fresh_u: float | None, newest: tuple[int, int, float] | None
             ) -> tuple[float, Transition | None]:
        """The control to apply at this tick, and the transition it caused (or None).

        Parameters
        ----------
        now_ns : int
            The tick's time (monotonic clock) [ns].
        fresh_u : float or None
            The control answering the previous state, if it arrived in time.
        newest : (recv_ns, seq, u) or None
            The newest valid control received so far (the one held).

        Returns
        -------
        U : float
            Boundary value to apply over the next period.
        transition : Transition or None
        """
        if fresh_u is not None:
            t = None
            if self.mode is not FallbackMode.NORMAL:
                t = Transition(FallbackMode.NORMAL, self.misses)
            self.mode, self.misses = FallbackMode.NORMAL, 0
            return float(fresh_u), t
        self.misses += 1
        self.total_misses += 1
        if newest is not None and now_ns - newest[0] <= self.hold_ns:
            if self.mode is FallbackMode.NORMAL:
                self.episodes += 1
                self.mode = FallbackMode.HOLD
                return float(newest[2]), Transition(FallbackMode.HOLD, self.misses, newest[1])
            # HOLD goes on; in ZERO a late answer (not the awaited seq) is held too, but the episode stays one
            # episode of the zero kind until a fresh answer ends it
            return float(newest[2]), None
        if self.mode is not FallbackMode.ZERO:
            if self.mode is FallbackMode.NORMAL:
                self.episodes += 1
            self.mode = FallbackMode.ZERO
            return 0.0, Transition(FallbackMode.ZERO, self.misses)
        return 0.0, None
