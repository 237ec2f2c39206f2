"""The clocks of a node: every timestamp it sends and every deadline it keeps read one :class:`Clock`.

A node is given its clock (tests inject one and step it by hand), so the parts that decide on
time (fallback, seq gate, event rate limits, peer grace periods, the recorder's end-of-run wait)
never read the system clocks behind the node's back.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Clock", "SYSTEM", "as_clock"]


@dataclass(frozen=True)
class Clock:
    """A node's clocks.

    Attributes
    ----------
    mono_ns : callable
        Monotonic time [ns] (CLOCK_MONOTONIC: comparable between processes on one host). Every
        duration, deadline and ``*_mono_ns`` field.
    wall_ns : callable
        Unix time [ns]. Every ``*_wall_ns`` field and the recorder's log times.
    sleep : callable
        ``sleep(seconds)``: how a paced loop (the realtime plant) waits for its next tick.
    """

    mono_ns: Callable[[], int] = time.monotonic_ns
    wall_ns: Callable[[], int] = time.time_ns
    sleep: Callable[[float], None] = time.sleep

    def seconds_since(self, t0_ns: int) -> float:
        """Monotonic seconds elapsed since ``t0_ns``."""
        return (self.mono_ns() - t0_ns) / 1e9


#: the system's clocks
SYSTEM = Clock()


def as_clock(clock: "Clock | Callable[[], int] | None") -> Clock:
    """``clock`` as a :class:`Clock`: a bare callable is taken as the monotonic clock [ns]."""
    if clock is None:
        return SYSTEM
    if isinstance(clock, Clock):
        return clock
    return Clock(mono_ns=clock)
