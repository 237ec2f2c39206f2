"""A subscriber that never queues: Zenoh's ring channel, drained by one thread that keeps the newest per key.

A callback subscriber runs Python on Zenoh's delivery thread: when the process is busy (the GIL
taken by its own work), that thread waits, the link's receive side stops, and samples wait in the
socket buffers and in the sender's transmission queue — seconds at a fleet's rates (issue 24). A
:class:`LatestSubscriber` instead declares the subscriber with a
``zenoh.handlers.RingChannel(capacity)``: the delivery thread pushes into a bounded ring without
Python and the ring drops its oldest sample when full. One drain thread takes everything that
waits, keeps only the newest sample of each key (an older state or control of a run is worthless
once a newer one came) and calls ``fn(sample, replaced)`` for each, ``replaced`` being how many
older samples of that key it dropped; the samples the ring itself dropped are not seen (they are
the ones a newer sample of the run replaced, or counted by whoever misses them).

At most ``capacity`` samples wait, and none waits longer than the drain thread takes to come round.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import zenoh

__all__ = ["LatestSubscriber", "DEFAULT_CAPACITY"]

#: samples the ring holds by default (a fleet's subscriber sizes it to its runs)
DEFAULT_CAPACITY = 256


class LatestSubscriber:
    """A ring-channel subscriber of ``key_expr`` and the thread that hands ``fn`` the newest sample per key.

    Parameters
    ----------
    session : zenoh.Session
    key_expr : str
    fn : callable
        ``fn(sample, replaced)`` on the drain thread; exceptions go to ``on_error(exc)``.
    capacity : int
        Samples the ring holds (the oldest is dropped past it).
    name : str
        The drain thread's name.
    on_error : callable, optional
        Called with an exception ``fn`` raised (default: re-raised, ending the thread).
    batch : bool
        Call ``fn(pairs)`` once per round with the list of ``(sample, replaced)`` instead (one hand-off, one
        wake-up of whoever waits for them).
    """

    def __init__(self, session, key_expr: str, fn: Callable[..., None], *,
                 capacity: int = DEFAULT_CAPACITY, name: str = "latest", on_error=None, batch: bool = False):
        if capacity < 1:
            raise ValueError(f"a ring channel needs a capacity >= 1, got {capacity}")
        self.fn = fn
        self.batch = batch
        self.on_error = on_error
        self.capacity = capacity
        self.drained = 0          # samples taken from the ring
        self.replaced = 0         # of those, older samples of a key a newer one replaced before fn saw them
        self._closed = False
        self.subscriber = session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(capacity))
        self._thread = threading.Thread(target=self._drain, name=name, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        sub = self.subscriber.handler     # (the subscriber itself stays free to be undeclared while this waits)
        while not self._closed:
            try:
                first = sub.recv()          # blocks without the GIL until a sample waits
            except Exception:  # noqa: BLE001 - the subscriber was undeclared (close): nothing more comes
                return
            newest: dict[str, tuple[zenoh.Sample, int]] = {str(first.key_expr): (first, 0)}
            taken = 1
            while taken < self.capacity:
                smp = sub.try_recv()
                if smp is None:
                    break
                taken += 1
                key = str(smp.key_expr)
                prev = newest.get(key)
                newest[key] = (smp, 0 if prev is None else prev[1] + 1)
            self.drained += taken
            if self.batch:
                pairs = list(newest.values())
                self.replaced += sum(r for _, r in pairs)
                try:
                    self.fn(pairs)
                except Exception as exc:  # noqa: BLE001 - handed to on_error
                    if self.on_error is None:
                        raise
                    self.on_error(exc)
                continue
            for smp, replaced in newest.values():
                self.replaced += replaced
                if self._closed:
                    return
                try:
                    self.fn(smp, replaced)
                except Exception as exc:  # noqa: BLE001 - handed to on_error
                    if self.on_error is None:
                        raise
                    self.on_error(exc)

    def undeclare(self) -> None:
        """Undeclare the subscriber and let the drain thread end (what it holds is dropped)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.subscriber.undeclare()
        except Exception:  # noqa: BLE001 - already gone with its session
            pass
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
