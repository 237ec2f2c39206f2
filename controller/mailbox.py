"""Where states wait for the controller: the newest one per run, nothing older.

Two kinds of slots, both "newest wins":

- raw payloads per key (run patterns): the Zenoh callback only stores the newest payload of each
  run, so a backlog never builds up in Zenoh's delivery thread; the worker decodes them;
- admitted :class:`~controller.work.WorkItem` per run: a state that arrives while another is being
  computed waits here, replacing (and counting) an older waiting state of its run — never a newer one.

One computation at a time: :meth:`Mailbox.claim` makes the calling thread the computing one
(inline mode: the Zenoh callback that got the state computes it, no thread hand-off), and
:meth:`Mailbox.take` hands it everything that arrived meanwhile.
"""

from __future__ import annotations

import threading
from typing import NamedTuple

from controller.work import WorkItem

__all__ = ["Mailbox", "RawState"]


class RawState(NamedTuple):
    """The newest undecoded state of a key.

    Attributes
    ----------
    payload : bytes
    recv_ns : int
        Monotonic arrival time [ns].
    replaced : int
        How many older states of the key it replaced before the worker took it.
    """

    payload: bytes
    recv_ns: int
    replaced: int


class Mailbox:
    """The waiting states of every run (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.wake = threading.Condition(self._lock)
        self._raw: dict[str, RawState] = {}
        self._items: dict[str, WorkItem] = {}
        self._busy = False
        self.closed = False

    def offer_raw(self, key: str, payload: bytes, recv_ns: int, replaced: int = 0) -> None:
        """Keep ``payload`` as the newest raw state of ``key`` (the one it replaces is counted, and ``replaced``
        older ones its caller dropped unseen)."""
        with self._lock:
            prev = self._raw.get(key)
            self._raw[key] = RawState(payload, recv_ns, replaced + (0 if prev is None else prev.replaced + 1))
            self.wake.notify_all()

    def offer_raw_many(self, offers: list[tuple[str, bytes, int]], recv_ns: int) -> None:
        """:meth:`offer_raw` of several ``(key, payload, replaced)`` that arrived together, with one wake-up."""
        with self._lock:
            for key, payload, replaced in offers:
                prev = self._raw.get(key)
                self._raw[key] = RawState(payload, recv_ns, replaced + (0 if prev is None else prev.replaced + 1))
            self.wake.notify_all()

    def put(self, item: WorkItem) -> bool:
        """File an admitted state; return whether it replaced an older waiting state of its run.

        A state older than the one waiting is dropped instead (and also reported as a replacement:
        one of the two is never computed).
        """
        run = item.ctx.run
        with self._lock:
            prev = self._items.get(run)
            if prev is None or item.newer_than(prev):
                self._items[run] = item
            self.wake.notify_all()
            return prev is not None

    def claim(self) -> bool:
        """Become the computing thread unless another one is (then what was put will be taken by it)."""
        with self._lock:
            if self._busy:
                return False
            self._busy = True
            return True

    def take(self) -> list[WorkItem]:
        """The admitted states waiting now (emptied); an empty list releases the claim."""
        with self._lock:
            items = list(self._items.values())
            self._items.clear()
            if not items:
                self._busy = False
            return items

    def release(self) -> None:
        """Give the claim up (after an exception)."""
        with self._lock:
            self._busy = False

    def drain(self, compute) -> None:
        """With the claim held: hand what waits to ``compute(items)`` until nothing does (which lets the claim go;
        an exception lets it go too, and is raised)."""
        try:
            while True:
                items = self.take()
                if not items:
                    return
                compute(items)
        except BaseException:
            self.release()
            raise

    def take_all(self, timeout: float) -> tuple[dict[str, RawState], list[WorkItem]] | None:
        """Worker: wait up to ``timeout`` s for anything, then take the raw states and the admitted ones.

        Returns None once :meth:`close` was called.
        """
        with self._lock:
            if not self._raw and not self._items and not self.closed:
                self.wake.wait(timeout)
            if self.closed:
                return None
            raw, self._raw = self._raw, {}
            items = list(self._items.values())
            self._items.clear()
            return raw, items

    def close(self) -> None:
        """Wake and stop the worker."""
        with self._lock:
            self.closed = True
            self.wake.notify_all()
