"""How a node decides which events to publish: a rate limit per kind that keeps every reason.

A node under attack or on a loaded machine can produce thousands of events of one kind per
second (rejected states, missed deadlines). :class:`EventBook` publishes at most ``burst``
events of a kind at once and ``rate`` per second after that (a token bucket per kind), and
counts every event, published or not, per ``(kind, reason)`` with the first and the latest
text. The summary a node sends at its end therefore names every reason that occurred, however
many events were suppressed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

#: events of one kind published at once, then per second (defaults of :class:`EventBook`)
DEFAULT_BURST = 20
DEFAULT_RATE_PER_S = 2.0
#: distinct reasons kept per kind; further ones are counted under OTHER_REASON
MAX_REASONS_PER_KIND = 64
OTHER_REASON = "(other reasons)"
#: longest text kept per reason [characters]
MAX_TEXT = 300


@dataclass
class ReasonRecord:
    """What happened for one ``(kind, reason)``: how often, and the first and latest text."""

    count: int = 0
    published: int = 0
    first: str = ""
    latest: str = ""


class EventBook:
    """Per-kind token bucket and per-reason counts (thread-safe).

    Parameters
    ----------
    burst : int
        Events of one kind that may be published back to back.
    rate_per_s : float
        Sustained events per second of one kind once the burst is used.
    clock : callable
        Monotonic clock in ns (injected in tests).
    """

    def __init__(self, burst: int = DEFAULT_BURST, rate_per_s: float = DEFAULT_RATE_PER_S,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.burst = int(burst)
        self.rate_per_s = float(rate_per_s)
        self.clock = clock
        self._lock = threading.Lock()
        self._tokens: dict[str, tuple[float, int]] = {}     # kind -> (tokens, last refill ns)
        self._reasons: dict[str, dict[str, ReasonRecord]] = {}

    def admit(self, kind: str, reason: str, text: str, *, always: bool = False) -> bool:
        """Count one event; return True if it should be published now.

        Parameters
        ----------
        kind : str
            Event kind (``rejected_state``, ``fallback_hold``, ...).
        reason : str
            Stable short category within the kind (``"stale seq"``), not the full text.
        text : str
            The full one-line text (kept as first / latest of its reason).
        always : bool
            Publish regardless of the rate (state transitions that must never be lost); still
            consumes a token.
        """
        now = self.clock()
        with self._lock:
            reasons = self._reasons.setdefault(kind, {})
            rec = reasons.get(reason)
            if rec is None:
                if len(reasons) >= MAX_REASONS_PER_KIND:
                    reason = OTHER_REASON
                    rec = reasons.get(reason)
                if rec is None:
                    rec = reasons[reason] = ReasonRecord(first=text[:MAX_TEXT])
            rec.count += 1
            rec.latest = text[:MAX_TEXT]
            tokens, last = self._tokens.get(kind, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - last) * 1e-9 * self.rate_per_s)
            ok = always or tokens >= 1.0
            if tokens >= 1.0:
                tokens -= 1.0
            self._tokens[kind] = (tokens, now)
            if ok:
                rec.published += 1
            return ok

    def count(self, kind: str, reason: str | None = None) -> int:
        """Events counted of a kind (and reason)."""
        with self._lock:
            reasons = self._reasons.get(kind, {})
            if reason is not None:
                rec = reasons.get(reason)
                return rec.count if rec else 0
            return sum(r.count for r in reasons.values())

    def summary(self) -> dict:
        """``{kind: {"count", "published", "suppressed", "reasons": {reason: {"count", "first", "latest"}}}}``."""
        with self._lock:
            out = {}
            for kind, reasons in sorted(self._reasons.items()):
                count = sum(r.count for r in reasons.values())
                published = sum(r.published for r in reasons.values())
                out[kind] = {
                    "count": count, "published": published, "suppressed": count - published,
                    "reasons": {name: {"count": r.count, "first": r.first, "latest": r.latest}
                                for name, r in sorted(reasons.items())},
                }
            return out


#: event lines a node logs at once, then per second, whatever the kind and run (:class:`LineBudget`)
DEFAULT_LINE_BURST = 50
DEFAULT_LINE_RATE_PER_S = 10.0


class LineBudget:
    """One token bucket for the log lines of a node's events, over all kinds and runs (thread-safe).

    A fleet of 100 plants starting together, or a flood, would otherwise write thousands of lines a second
    (each run's events are rate-limited by its own :class:`EventBook`, the node's log by nothing). Lines
    over the budget are only counted: the events themselves are still counted in their books and published
    on the bus as those books allow. The next line logged says how many were left out before it.

    Parameters
    ----------
    burst : int
        Lines that may be logged back to back.
    rate_per_s : float
        Sustained lines per second once the burst is used.
    clock : callable
        Monotonic clock in ns (injected in tests).
    """

    def __init__(self, burst: int = DEFAULT_LINE_BURST, rate_per_s: float = DEFAULT_LINE_RATE_PER_S,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.burst = int(burst)
        self.rate_per_s = float(rate_per_s)
        self.clock = clock
        self._lock = threading.Lock()
        self._tokens = float(burst)
        self._last: int | None = None
        self.suppressed_total = 0
        self._suppressed = 0

    def admit(self) -> tuple[bool, int]:
        """Whether to log one line now, and how many lines were left out since the last one logged."""
        now = self.clock()
        with self._lock:
            if self._last is not None:
                self._tokens = min(float(self.burst), self._tokens + (now - self._last) * 1e-9 * self.rate_per_s)
            self._last = now
            if self._tokens < 1.0:
                self._suppressed += 1
                self.suppressed_total += 1
                return False, 0
            self._tokens -= 1.0
            left_out, self._suppressed = self._suppressed, 0
            return True, left_out

