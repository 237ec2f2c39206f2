"""The liveliness part of every node: tokens, watches, waits, and the queries behind the run rules.

:class:`Liveliness` is mixed into :class:`services.node.Node`, which gives it what it uses: ``session``,
``name``, ``instance``, ``log``, ``clock``, ``bus``, ``guarded``, ``_own`` and ``_closed``. Every key it
declares or asks is one of :mod:`services.keys`.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable

import zenoh

from services import keys
from services.session import SessionOptions

__all__ = ["NOBODY_HINT_S", "Liveliness", "undeclare"]

#: a node waiting for peers says so (once, one line) after this long [s]: within 5 s of its start, its own start-up
#: and the log line included
NOBODY_HINT_S = 4.0


def undeclare(entity) -> None:
    try:
        entity.undeclare()
    except Exception:  # noqa: BLE001 - already undeclared, or the session is closing
        pass


class Liveliness:
    """Liveliness tokens of a node and of its peers: declare, watch, wait for, ask (a mixin of ``Node``)."""

    session: zenoh.Session
    name: str
    instance: str
    log: logging.Logger
    clock: Callable[[], int]
    bus: SessionOptions | None
    _closed: bool
    guarded: Callable[[Callable, str], Callable]
    _own: Callable

    def _claims_elsewhere(self, run: str) -> list[str]:
        """Instance ids of the other claims of ``run`` (a liveliness query; a failed one finds nobody)."""
        found = []
        try:
            for reply in self.session.liveliness().get(keys.claim(run), timeout=1.0):
                if reply.ok is None:
                    continue
                try:
                    inst = keys.parse_claim(str(reply.ok.key_expr))[1]
                except ValueError:
                    continue
                if inst != self.instance:
                    found.append(inst)
        except Exception as exc:  # noqa: BLE001 - a failed query is "nobody found", said in the log
            self.log.debug(f"liveliness query on {keys.claim(run)} failed: {exc}")
        return found

    def declare_alive(self, run: str):
        """Declare this node's liveliness token ``pide/<run>/alive/<name>/<instance>``."""
        return self._own(self.session.liveliness().declare_token(keys.alive(run, self.name, self.instance)))

    def watch_alive(self, run: str, on_change: Callable[[str, bool, str], None], history: bool = True,
                    per_instance: bool = False):
        """Call ``on_change(node, alive, key)`` when a node of ``run`` (a run id or pattern) appears or goes.

        A node is alive while any of its instances' tokens is; ``on_change`` is called when the
        first instance of a node appears (``alive=True``) and when its last one goes
        (``alive=False``), per run: ``key`` is the token's key (``keys.parse_alive`` gives
        ``(run, node, instance)``). With ``per_instance`` it is called for every instance that appears or
        goes (replicas of a controller are instances of one node). With ``history`` the nodes already alive
        are reported first.
        """
        instances: dict[tuple[str, str], set[str]] = {}
        lock = threading.Lock()

        def on_sample(smp):
            key = str(smp.key_expr)
            try:
                r, node, inst = keys.parse_alive(key)
            except ValueError:
                return
            put = smp.kind == zenoh.SampleKind.PUT
            with lock:
                live = instances.setdefault((r, node), set())
                before = (inst in live) if per_instance else bool(live)
                (live.add if put else live.discard)(inst)
                after = (inst in live) if per_instance else bool(live)
            if before != after:
                on_change(node, after, key)

        cb = zenoh.handlers.Callback(self.guarded(on_sample, f"liveliness {run}"), indirect=False)
        return self._own(self.session.liveliness().declare_subscriber(keys.alive_all(run), cb, history=history))

    def alive_elsewhere(self, run: str, node: str, timeout: float = 1.0) -> list[str]:
        """Instance ids of ``node`` already alive on ``run`` other than this one (a liveliness query)."""
        found = []
        try:
            replies = self.session.liveliness().get(keys.alive(run, node), timeout=timeout)
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    _, _, inst = keys.parse_alive(str(reply.ok.key_expr))
                except ValueError:
                    continue
                if inst != self.instance:
                    found.append(inst)
        except Exception as exc:  # noqa: BLE001 - a failed query is "nobody found", said in the log
            self.log.debug(f"liveliness query on {keys.alive(run, node)} failed: {exc}")
        return found

    def wait_for(self, run: str, nodes: list[str], timeout: float, stop: threading.Event | None = None) -> set[str]:
        """Block until every node in ``nodes`` of ``run`` is alive; return the missing ones (empty on success).

        Wakes on arrival (a liveliness subscriber and a condition, no polling). After
        :data:`NOBODY_HINT_S` seconds without them it logs one line: who is missing, on which
        key, where this node is reachable, what to start, and how long it waits (``timeout``: ``math.inf`` waits
        until stopped).
        """
        until = "until stopped (--wait-timeout S gives up after S)" if math.isinf(timeout) else \
            f"at most {timeout:g} s (--wait-timeout)"
        missing = self.wait_alive(run, {(run, str(n)) for n in nodes}, timeout, stop,
                                  hint=lambda left: self.nobody_hint(run, sorted({n for _, n in left}))
                                  + f"; it waits {until}")
        return {n for _, n in missing}

    def wait_alive(self, pattern: str, want: set[tuple[str, str]], timeout: float,
                   stop: threading.Event | None = None,
                   hint: Callable[[set], str] | None = None) -> set[tuple[str, str]]:
        """Block until every ``(run, node)`` of ``want`` is alive (runs matching ``pattern``); return the missing.

        ``hint(missing)`` is logged once after :data:`NOBODY_HINT_S` seconds (or ``timeout`` if shorter).
        """
        alive: set[tuple[str, str]] = set()
        cond = threading.Condition()

        def on_change(node, is_alive, key):
            pair = (keys.parse_alive(key)[0], node)
            with cond:
                (alive.add if is_alive else alive.discard)(pair)
                cond.notify_all()

        sub = self.watch_alive(pattern, on_change)
        t0 = self.clock()
        hinted = False
        try:
            with cond:
                while not want <= alive:
                    waited = (self.clock() - t0) / 1e9
                    if waited >= timeout or (stop is not None and stop.is_set()):
                        break
                    if hint is not None and not hinted and waited >= min(NOBODY_HINT_S, timeout):
                        hinted = True
                        self.log.warning(hint(want - alive))
                    cond.wait(min(timeout - waited, 0.25))  # wakes early on arrival; the cap bounds the stop check
                return want - alive
        finally:
            undeclare(sub)

    def alive_nodes(self, run: str, timeout: float = 0.5) -> set[str]:
        """The node names with a live token on ``run`` other than this node's instance (a liveliness query)."""
        found = set()
        try:
            for reply in self.session.liveliness().get(keys.alive_all(run), timeout=timeout):
                if reply.ok is None:
                    continue
                try:
                    _, node, inst = keys.parse_alive(str(reply.ok.key_expr))
                except ValueError:
                    continue
                if inst != self.instance:
                    found.add(node)
        except Exception as exc:  # noqa: BLE001 - a failed query is "nobody found"
            self.log.debug(f"liveliness query on {keys.alive_all(run)} failed: {exc}")
        return found

    def announce_waiting(self, run: str, peers: tuple[str, ...], stop: threading.Event,
                         after_s: float = NOBODY_HINT_S, until: str = "until stopped") -> threading.Thread:
        """A thread that says once, after ``after_s`` seconds, which of ``peers`` of ``run`` are not alive (with
        :meth:`nobody_hint`, and how long it waits: ``until``), unless ``stop`` is set or the node closed first;
        nothing when they all are."""

        def watch():
            if stop.wait(after_s) or self._closed:
                return
            missing = [p for p in peers if p not in self.alive_nodes(run)]
            if missing and not stop.is_set() and not self._closed:
                self.log.warning(self.nobody_hint(run, missing) + f"; it waits {until}")

        th = threading.Thread(target=watch, name=f"{self.name}-waiting", daemon=True)
        th.start()
        return th

    def nobody_hint(self, run: str, missing: list[str]) -> str:
        """One line: which nodes of ``run`` are not there, where this node is, and what to start."""
        where = self.bus.describe() if self.bus is not None else "its Zenoh session"
        starts = " and ".join(f"pide {m} --run {run}" for m in missing)
        which = "it" if len(missing) == 1 else "them"
        return (f"waiting for {', '.join(missing)} of run {run} (no token of {which} on {keys.alive_all(run)}); "
                f"this node: {where}; start {starts}" + (self.bus.join_hint() if self.bus is not None else ""))
