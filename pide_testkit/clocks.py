"""Injected clocks for the tests and the benchmarks: time that moves only when it is read."""

from __future__ import annotations

__all__ = ["Ticks"]


class Ticks:
    """A monotonic clock [ns] that moves ``step_ns`` forward at each reading (from ``start_ns``).

    Two nodes given a ``Ticks`` each read the same times when they read their clocks the same number of times;
    setting :attr:`ns` puts a clock back in step with another.
    """

    def __init__(self, start_ns: int = 10**12, step_ns: int = 1_000_000):
        self.ns = start_ns
        self.step_ns = step_ns

    def __call__(self) -> int:
        self.ns += self.step_ns
        return self.ns
