"""One lifecycle for every pide node: session, declarations, counters, events, histograms, summary.

A node subclasses :class:`Node` and keeps only its own logic. The base class owns what every
node repeats:

- the Zenoh session and every declaration made through it (publishers, subscribers,
  queryables, liveliness tokens and subscribers), undeclared in reverse order by
  :meth:`Node.close` (or on leaving a ``with`` block), then the session closed;
- counted publication (``published``: key -> messages put, reported in the summary, so the
  recorder can say exactly how many were lost);
- callbacks that never let an exception escape into Zenoh (it is counted as a
  ``callback_error`` event with its type as the reason);
- events through an :class:`~services.events.EventBook` (rate limit per kind, every reason
  counted with its first and latest text), logged locally when published;
- named latency histograms (:func:`services.metrics.new_histogram`);
- liveliness: :meth:`Node.declare_alive`, :meth:`Node.wait_for` (a liveliness subscriber and a
  condition, no polling) and :meth:`Node.watch_alive` (called on arrival and departure);
- the end-of-run :class:`NodeSummary` (:meth:`Node.end`) with status, reason and statistics.

:func:`run_node` is the common entry point of the node commands: logging, signal handling,
session options, one-line errors with exit status 2, and the exit status from the node's status.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field

import zenoh

from pide.errors import PideError
from services import keys, metrics, rt_knobs, runtime, schema
from services.enums import LogLevel, NodeStatus
from services.events import EventBook
from services.session import open_session, options_from_args

#: exit status of a node command: finished normally / the run failed / bad input before the run
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


@dataclass
class NodeResult:
    """How a node's run ended: status, one-line reason, and what it prints as JSON."""

    status: NodeStatus
    reason: str = ""
    summary: dict = field(default_factory=dict)
    #: servers (controller, recorder) stopped by a signal ended normally; a plant stopped before T did not
    stopped_is_ok: bool = False

    @property
    def exit_code(self) -> int:
        """0 for ``ok`` (and ``stopped`` when that is normal); 2 for ``error`` (the node could not serve what
        it was given); 1 otherwise (the run failed: timeout, lost peer, stopped before its end)."""
        if self.status is NodeStatus.OK or (self.status is NodeStatus.STOPPED and self.stopped_is_ok):
            return EXIT_OK
        return EXIT_USAGE if self.status is NodeStatus.ERROR else EXIT_FAILED


class Node:
    """Base class of the plant, controller and recorder nodes.

    Parameters
    ----------
    session : zenoh.Session
        An open session; the node owns it from now on (closed by :meth:`close`).
    name : str
        Node name, a single key chunk (``plant``, ``controller``, ``recorder``, ...).
    log : logging.Logger, optional
        Default: :func:`services.runtime.setup_logging` of ``name``.
    clock : callable
        Monotonic clock in ns (injected in tests).
    """

    def __init__(self, session, name: str, *, log: logging.Logger | None = None,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.session = session
        self.name = keys.check_chunk(name, "node name")
        self.log = log or runtime.setup_logging(name)
        self.clock = clock
        self.events = EventBook(clock=clock)
        self.published: Counter[str] = Counter()
        self.histograms: dict[str, object] = {}
        self._hist_lock = threading.Lock()   # HdrHistogram is not safe to read while another thread records
        self._pubs: dict[str, object] = {}
        self._pub_lock = threading.Lock()
        self._stack = ExitStack()
        self._closed = False

    # ------------------------------------------------------------------ declarations
    def _own(self, entity):
        """Register a declared entity so that :meth:`close` undeclares it."""
        self._stack.callback(_undeclare, entity)
        return entity

    def guarded(self, fn: Callable, what: str) -> Callable:
        """``fn`` wrapped so that an exception is counted and logged instead of reaching Zenoh."""

        def call(arg):
            try:
                fn(arg)
            except Exception as exc:  # noqa: BLE001 - a callback must never raise into the Zenoh runtime
                self.note(None, LogLevel.ERROR, "callback_error", f"{what} failed: {type(exc).__name__}: {exc}",
                          reason=f"{what}: {type(exc).__name__}")

        return call

    def subscribe(self, key_expr: str, fn: Callable, what: str | None = None):
        """Declare a subscriber calling ``fn(sample)`` on Zenoh's thread (guarded)."""
        cb = zenoh.handlers.Callback(self.guarded(fn, what or f"subscriber {key_expr}"), indirect=False)
        return self._own(self.session.declare_subscriber(key_expr, cb))

    def queryable(self, key_expr: str, fn: Callable, what: str | None = None):
        """Declare a queryable calling ``fn(query)`` (guarded)."""
        cb = zenoh.handlers.Callback(self.guarded(fn, what or f"queryable {key_expr}"), indirect=False)
        return self._own(self.session.declare_queryable(key_expr, cb))

    def publisher(self, key: str):
        """The (cached) publisher of ``key``: reliable, blocking, express (no batching: lowest latency)."""
        pub = self._pubs.get(key)
        if pub is None:
            with self._pub_lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._own(self.session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK, express=True,
                        reliability=zenoh.Reliability.RELIABLE))
                    self._pubs[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` and count it."""
        self.publisher(key).put(payload)
        self.published[key] += 1

    # ------------------------------------------------------------------ liveliness
    def declare_alive(self, run: str):
        """Declare this node's liveliness token ``pide/<run>/alive/<name>``."""
        return self._own(self.session.liveliness().declare_token(keys.alive(run, self.name)))

    def watch_alive(self, run: str, on_change: Callable[[str, bool], None], history: bool = True):
        """Call ``on_change(node, alive)`` whenever a node of ``run`` (a run id or pattern) appears or goes.

        With ``history`` the nodes already alive are reported first.
        """

        def on_sample(smp):
            try:
                _, _, node = keys.parse(str(smp.key_expr))
            except ValueError:
                return
            on_change(node, smp.kind == zenoh.SampleKind.PUT, str(smp.key_expr))

        cb = zenoh.handlers.Callback(self.guarded(on_sample, f"liveliness {run}"), indirect=False)
        return self._own(self.session.liveliness().declare_subscriber(
            f"{keys.run_prefix(run)}/alive/*", cb, history=history))

    def wait_for(self, run: str, nodes: list[str], timeout: float, stop: threading.Event | None = None) -> set[str]:
        """Block until every node in ``nodes`` of ``run`` is alive; return the missing ones (empty on success).

        Uses a liveliness subscriber and a condition variable: it wakes on arrival, not on a poll.
        """
        want = set(nodes)
        alive: set[str] = set()
        cond = threading.Condition()

        def on_change(node, is_alive, _key):
            with cond:
                (alive.add if is_alive else alive.discard)(node)
                cond.notify_all()

        sub = self.watch_alive(run, on_change)
        deadline = time.monotonic() + timeout
        try:
            with cond:
                while not want <= alive:
                    left = deadline - time.monotonic()
                    if left <= 0 or (stop is not None and stop.is_set()):
                        break
                    cond.wait(min(left, 0.25))  # wakes early on arrival; the cap only bounds the stop check
                return want - alive
        finally:
            _undeclare(sub)

    # ------------------------------------------------------------------ events, histograms, summary
    def note(self, run: str | None, level: LogLevel, kind: str, text: str, *, reason: str = "", seq: int = 0,
             value: float = 0.0, always: bool = False, book: EventBook | None = None) -> bool:
        """Count an event; log and publish it on ``pide/<run>/event/<name>`` if the rate limit allows.

        ``reason`` is the event's stable category within ``kind`` (default: ``kind``); the summary
        reports each reason's count with its first and latest text. ``book``: count it there instead
        of in the node's own :attr:`events` (a node hosting several runs keeps a book per run).
        Returns whether it was published.
        """
        if not (book or self.events).admit(kind, reason or kind, text, always=always):
            return False
        getattr(self.log, LogLevel(level).value)(f"[{kind}] {text}")
        if run is not None and not self._closed:
            try:
                self.put(keys.event(run, self.name),
                         schema.encode_event(run, self.name, level, kind, text, seq=seq, value=value,
                                             reason=reason or kind))
            except Exception as exc:  # noqa: BLE001 - e.g. the session is closing; the event is still counted
                self.log.debug(f"event not published: {exc}")
        return True

    def record(self, name: str, value: int) -> None:
        """Record ``value`` (ns, >= 1) in the named histogram, created on first use (thread-safe)."""
        with self._hist_lock:
            h = self.histograms.get(name)
            if h is None:
                h = self.histograms[name] = metrics.new_histogram()
            h.record_value(max(1, int(value)))

    def histogram_stats(self, name: str, scale: float = 1e-3) -> dict:
        """:func:`services.metrics.hist_stats` of one histogram (``{"count": 0}`` if none), thread-safe."""
        with self._hist_lock:
            h = self.histograms.get(name)
            return metrics.hist_stats(h, scale) if h is not None else {"count": 0}

    def base_stats(self) -> dict:
        """Statistics every node reports: events by kind and reason, histograms (us)."""
        with self._hist_lock:
            # durations in us; histograms of sizes (names ending in "_size") are reported by their node
            hists = {k: metrics.hist_stats(h) for k, h in sorted(self.histograms.items()) if not k.endswith("_size")}
        return {"events": self.events.summary(), "histograms_us": hists}

    def published_in(self, run: str) -> dict[str, int]:
        """Messages this node put per key of ``run``."""
        prefix = keys.run_prefix(run) + "/"
        return {k: v for k, v in self.published.items() if k.startswith(prefix) and keys.parse(k)[0] == run}

    def end(self, run: str, status: NodeStatus, reason: str = "", *, stats: dict | None = None, **fields) -> None:
        """Publish this node's NodeSummary on ``pide/<run>/end/<name>`` (not counted in itself)."""
        payload = schema.encode_summary(run, self.name, status, self.published_in(run), reason=reason,
                                        stats={**self.base_stats(), **(stats or {})}, **fields)
        try:
            self.publisher(keys.end(run, self.name)).put(payload)
        except Exception as exc:  # noqa: BLE001 - the session may be gone on shutdown
            self.log.warning(f"could not publish the summary of run {run}: {exc}")

    # ------------------------------------------------------------------ close
    def close(self) -> None:
        """Undeclare everything declared through this node (reverse order), then close the session."""
        if self._closed:
            return
        self._closed = True
        try:
            self._stack.close()
        finally:
            try:
                self.session.close()
            except Exception as exc:  # noqa: BLE001
                self.log.debug(f"session close: {exc}")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except Exception:  # noqa: BLE001 - already undeclared, or the session is closing
        pass


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (installed in the main thread)."""
    ev = threading.Event()

    def _handler(signum, _frame):
        ev.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return ev


def run_node(command: str, args: argparse.Namespace, prepare: Callable, serve: Callable, *,
             print_json: bool = True) -> int:
    """The entry point of a node command.

    Parameters
    ----------
    command : str
        The verb (``plant``, ``controller``, ``recorder``): logger name and message prefix.
    args : argparse.Namespace
        Parsed options, including the session options of :func:`services.session.add_session_args`.
    prepare : callable
        ``prepare(args) -> object``: validates the options and builds what does not need the bus
        (scenario, backends). A :class:`~pide.errors.PideError` or ``ValueError`` here is bad input:
        one line on stderr and exit status 2, before any session is opened.
    serve : callable
        ``serve(session, args, prepared, stop) -> NodeResult``: runs the node; it owns the session.
    print_json : bool
        Print the result's summary as one JSON line on stdout.

    Returns
    -------
    int
        0 when the node's status is ``ok``, 1 when the run failed, 2 for bad input.
    """
    import json

    log = runtime.setup_logging(command)
    try:
        prepared = prepare(args)
        opts = options_from_args(args)
        knobs = rt_knobs.knobs_from_args(args) if hasattr(args, "fifo") else None
    except (PideError, ValueError, OSError) as exc:
        print(f"pide {command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    stop = stop_on_signals()
    # before the session opens: on Linux affinity and scheduling policy are per thread, and Zenoh's runtime
    # threads (where the callbacks, the hot path, run) inherit them only from the thread that creates them
    applied = rt_knobs.apply(knobs, log) if knobs is not None and knobs.any() else {}
    try:
        session = open_session(opts)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError: e.g. the listen address is in use
        print(f"pide {command}: cannot open the Zenoh session ({', '.join(opts.listen + opts.connect)}): {exc}",
              file=sys.stderr)
        return EXIT_USAGE
    result: NodeResult = serve(session, args, prepared, stop)
    if applied:
        result.summary["rt_knobs"] = applied
    log.info(f"{command} {result.status.value}" + (f": {result.reason}" if result.reason else ""))
    if print_json:
        print(json.dumps({"status": result.status.value, "reason": result.reason, **result.summary},
                         sort_keys=True, default=_json_default), flush=True)
    return result.exit_code


def _json_default(v):
    try:
        import numpy as np

        if isinstance(v, np.generic):
            return v.item()
    except ImportError:  # pragma: no cover
        pass
    return str(v)
