"""The CPU a node spends per state: from the process's own CPU clock, split into named parts on request.

The figure to drive down on a small machine is CPU time per state, not wall time: wall time on a
loaded machine is mostly waiting, while the process's CPU time (all its threads, Zenoh's included)
holds whatever else runs. :class:`CpuBudget` reads ``time.process_time_ns()`` at the start and
at the end of a node's work. With ``PIDE_CPU_PARTS=1`` the hot paths also read the calling
thread's CPU clock around their parts (decode and validation, the law, the plant step, encode,
the Zenoh ``put``), about 0.3 us per reading, so the split costs a little and is off by default;
what no part covers (Zenoh's own threads, the callbacks' dispatch) is reported as ``other``.
Each part includes about one reading of that clock (a system call on some VMs, about 1 us): the
report gives its cost, measured when the parts are switched on, as ``clock_read_us``.
"""

from __future__ import annotations

import os
import threading
import time

__all__ = ["CpuBudget", "PARTS_ENV"]

#: set to "1" to time the parts of the hot paths
PARTS_ENV = "PIDE_CPU_PARTS"


class CpuBudget:
    """CPU time per state of one node (thread-safe counters).

    Parameters
    ----------
    parts : bool, optional
        Time the parts (default: ``PIDE_CPU_PARTS=1`` in the environment).
    """

    def __init__(self, parts: bool | None = None):
        self.parts_on = os.environ.get(PARTS_ENV) == "1" if parts is None else bool(parts)
        self._lock = threading.Lock()
        self._part_ns: dict[str, int] = {}
        self.states = 0
        self._t0 = time.process_time_ns()
        self._t1: int | None = None
        self.clock_read_ns = _clock_read_ns() if self.parts_on else 0

    def restart(self) -> None:
        """Start counting now (a node calls it when its work starts, after its set-up)."""
        with self._lock:
            self._t0, self._t1, self.states = time.process_time_ns(), None, 0
            self._part_ns.clear()

    def stop(self) -> None:
        """Stop the process clock (the report then covers start to stop)."""
        self._t1 = time.process_time_ns()

    def mark(self) -> int:
        """The calling thread's CPU clock [ns] when parts are timed, else 0 (then :meth:`lap` does nothing)."""
        return time.thread_time_ns() if self.parts_on else 0

    def lap(self, part: str, since: int) -> int:
        """Add the thread CPU time since ``since`` to ``part``; return the clock now (the next part's start)."""
        if not self.parts_on:
            return 0
        now = time.thread_time_ns()
        with self._lock:
            self._part_ns[part] = self._part_ns.get(part, 0) + now - since
        return now

    def count(self, states: int = 1) -> None:
        """``states`` more states handled."""
        with self._lock:
            self.states += states

    def report(self) -> dict:
        """``{"states", "process_cpu_s", "us_per_state", "parts_us_per_state", "clock_read_us"}`` (the last two
        only when the parts are timed)."""
        t1 = self._t1 if self._t1 is not None else time.process_time_ns()
        with self._lock:
            total = t1 - self._t0
            k = self.states
            parts = dict(self._part_ns)
        out: dict[str, object] = {"states": k, "process_cpu_s": total / 1e9,
                                  "us_per_state": total / k / 1e3 if k else None}
        if self.parts_on and k:
            per = {name: ns / k / 1e3 for name, ns in sorted(parts.items())}
            per["other"] = max(0.0, total / k / 1e3 - sum(per.values()))
            out["parts_us_per_state"] = per
            out["clock_read_us"] = self.clock_read_ns / 1e3
        return out


def _clock_read_ns(reads: int = 2001) -> float:
    """The median cost of one reading of the thread CPU clock [ns] (back-to-back readings, after a warm-up)."""
    clock = time.thread_time_ns
    for _ in range(100):
        clock()
    stamps = [clock() for _ in range(reads)]
    gaps = sorted(b - a for a, b in zip(stamps, stamps[1:], strict=False))
    return float(gaps[len(gaps) // 2])
