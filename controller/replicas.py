"""Sharing runs between controller replicas by rendezvous (highest-random-weight) hashing.

Every replica knows the same member set (the liveliness tokens ``pide/_replica/<group>/<name>``)
and computes the same owner for every run, with no coordination: the member with the highest
hash of ``(member, run)``. When a member leaves, only its runs move (each to the member with the
next highest weight); when one joins, it takes about ``1/m`` of the runs.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Iterable


def weight(member: str, run: str) -> int:
    """The rendezvous weight of ``member`` for ``run``: the first 8 bytes of a BLAKE2b hash."""
    h = hashlib.blake2b(f"{member}\x00{run}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "big")


def owner(members: Iterable[str], run: str) -> str | None:
    """The member that serves ``run`` (ties broken by name), or None without members."""
    best = None
    for m in members:
        w = (weight(m, run), m)
        if best is None or w > best:
            best = w
    return None if best is None else best[1]


class Membership:
    """The live member set of a replica group, as seen by one replica (thread-safe).

    Parameters
    ----------
    me : str
        This replica's name (always a member while it runs).
    on_change : callable, optional
        ``on_change(old_members, new_members)`` after every change.
    """

    def __init__(self, me: str, on_change: Callable[[frozenset, frozenset], None] | None = None):
        self.me = me
        self._members: frozenset[str] = frozenset({me})
        self._lock = threading.Lock()
        self._on_change = on_change

    @property
    def members(self) -> frozenset[str]:
        """The current member set."""
        return self._members

    def update(self, name: str, alive: bool) -> None:
        """A member's token appeared (``alive``) or went."""
        with self._lock:
            old = self._members
            new = old | {name} if alive else (old - {name}) | {self.me}
            if new == old:
                return
            self._members = new
        if self._on_change is not None:
            self._on_change(old, new)

    def owns(self, run: str) -> bool:
        """Whether this replica serves ``run`` now."""
        return owner(self._members, run) == self.me
