"""When a controller says it serves a run: its liveliness token on the run, declared once the run is ready.

A plant starts its run when it sees the controller's token (``--wait-for controller``). The controller declares it
when it has accepted the run's RunMeta and, with ``--wait-for`` (``pide up`` passes ``recorder``), when the nodes
named there are alive on the run *as this controller's own session sees them*. The reason is the mesh of peers:
a plant linked to both the recorder and the controller may start while the controller's own link to the recorder
is still being retried (a ``--connect`` refused at start is retried after 1 s and more), and the controls put
meanwhile never reach the recorder. A node declares its subscriptions before its token, on the same links, so a
controller that sees the recorder's token has seen its subscription too.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable


class ServeGate:
    """Declares a run's token once the run is accepted and every awaited node of it is alive (each run once).

    Parameters
    ----------
    wait_for : iterable of str
        Node names (``recorder``, ``plant``) that must be alive on a run before its token.
    declare : callable
        ``declare(run)``: declare this controller's token on ``run`` (called at most once per run).
    say : callable, optional
        Where the one line goes when an accepted run waits for its nodes (``say(text)``).
    """

    def __init__(self, wait_for: Iterable[str], declare: Callable[[str], None],
                 say: Callable[[str], None] | None = None) -> None:
        self.wait_for = frozenset(str(n) for n in wait_for)
        self._declare = declare
        self._say = say
        self._lock = threading.Lock()
        self._alive: dict[str, set[str]] = {}
        self._accepted: set[str] = set()
        self._declared: set[str] = set()

    def accepted(self, run: str) -> set[str]:
        """The run's RunMeta was accepted; declare if nothing is awaited, else say once what it waits for.
        Returns the nodes still awaited."""
        with self._lock:
            first = run not in self._accepted
            self._accepted.add(run)
        missing = self._try(run)
        if missing and first and self._say is not None:
            self._say(f"run {run}: serving it once the {', '.join(sorted(missing))} of it can be seen (--wait-for)")
        return missing

    def peer(self, run: str, node: str, alive: bool) -> None:
        """A node of ``run`` appeared (``alive``) or went."""
        if node not in self.wait_for:
            return
        with self._lock:
            live = self._alive.setdefault(run, set())
            (live.add if alive else live.discard)(node)
        if alive:
            self._try(run)

    def declared(self, run: str) -> bool:
        """Whether the run's token was declared."""
        return run in self._declared

    def _try(self, run: str) -> set[str]:
        with self._lock:
            missing = set(self.wait_for - self._alive.get(run, set()))
            if run not in self._accepted or run in self._declared or missing:
                return missing
            self._declared.add(run)
        self._declare(run)
        return set()
