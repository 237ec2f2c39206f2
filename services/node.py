"""One lifecycle for every pide node: the contract, the session, declarations, counters, events, summary.

The contract (:class:`Node`), as in a managed node of other robotics stacks: a node is built
with everything it needs (its session, its clock, its settings), then

1. :meth:`Node.start` declares what it listens to and announces itself (liveliness);
2. :meth:`Node.serve` runs it until its work is done or ``stop`` is set, and returns a
   :class:`NodeResult` (status, one-line reason, what it prints);
3. :meth:`Node.summary` is its node-specific statistics (also in its end-of-run summary);
4. :meth:`Node.close` undeclares everything in reverse order and closes the session.

:func:`run_node` drives these steps for every node command (plant, fleet, controller, recorder,
replay), given its checked options as typed values (:func:`pide_cli.node_command.run_node_command`
checks the command line first, before any session is opened): logging, signal handling, the
realtime knobs, one-line errors with exit status 2, and the exit status from the node's status.

What the base class owns, so that no node repeats it:

- the Zenoh session and every declaration made through it (publishers, subscribers,
  queryables, liveliness tokens and subscribers), undeclared by :meth:`close`;
- one :class:`~services.clock.Clock` for every timestamp, deadline and wait;
- its instance id (:func:`services.keys.new_instance`), in its liveliness tokens and summaries;
- counted publication (``published``: key -> messages put, reported in the summary, so the
  recorder can say exactly how many were lost);
- callbacks that never let an exception escape into Zenoh (counted as a ``callback_error`` event);
- events through an :class:`~services.events.EventBook` (rate limit per kind, every reason
  counted with its first and latest text), logged locally when published;
- named latency histograms (:func:`services.metrics.new_histogram`);
- liveliness (its part :class:`~services.liveliness.Liveliness`): :meth:`declare_alive`,
  :meth:`watch_alive` (per node, over all its instances), :meth:`wait_for` (wakes on arrival; says
  once, after :data:`NOBODY_HINT_S`, who it waits for and what to start) and :meth:`alive_elsewhere`;
- the run rules: :meth:`refuse_if_taken` (one node of a kind per run, asked once through
  :meth:`check_taken`); when a peer is lost is :class:`services.peer_watch.PeerWatch`, the
  summaries a node collects a :class:`services.summary_book.SummaryBook`;
- secure mode's certificate lifetimes (its part :class:`~services.cert_watch.CertificateWatch`);
- the end-of-run ``NodeSummary`` (:meth:`end`) with status, reason, statistics and instance.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from collections import Counter
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field

import zenoh

from pide.errors import PideError
from pide.jsonable import dumps as json_dumps
from services import keys, metrics, rt_knobs, runtime, schema
from services.cert_watch import CertificateWatch
from services.clock import Clock, as_clock
from services.enums import LogLevel, NodeStatus
from services.events import EventBook, LineBudget
from services.liveliness import NOBODY_HINT_S, Liveliness, undeclare
from services.session import SessionOptions, open_node_session

__all__ = ["EXIT_OK", "EXIT_FAILED", "EXIT_USAGE", "NOBODY_HINT_S", "Node", "NodeResult", "run_node",
           "stop_on_signals"]

#: exit status of a node command: finished normally / the run failed / bad input before the run
EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: nodes whose waiting :func:`run_node` announces for them (they wait inside their serve loop without a hint of
#: their own): node name -> the peers of its run it waits for
ANNOUNCED_WAITS = {"recorder": ("plant", "controller")}


@dataclass
class NodeResult:
    """How a node's run ended: status, one-line reason, and what it prints as JSON."""

    status: NodeStatus
    reason: str = ""
    summary: dict = field(default_factory=dict)
    #: servers (controller, recorder) stopped by a signal ended normally; a plant stopped before T did not
    stopped_is_ok: bool = False
    #: what went wrong although the node ended normally (e.g. messages lost): each makes the exit status 1
    problems: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """0 for ``ok`` (and ``stopped`` when that is normal) without problems; 2 for ``error`` (the node could
        not serve what it was given); 1 otherwise (the run failed: timeout, lost peer, diverged, stopped before
        its end, late past its deadline budget, or a problem such as lost messages)."""
        if self.status is NodeStatus.OK or (self.status is NodeStatus.STOPPED and self.stopped_is_ok):
            return EXIT_FAILED if self.problems else EXIT_OK
        return EXIT_USAGE if self.status is NodeStatus.ERROR else EXIT_FAILED


class Node(Liveliness, CertificateWatch):
    """Base class of every node: the lifecycle contract and what all nodes share.

    Its liveliness (:class:`services.liveliness.Liveliness`) and its certificates' lifetimes
    (:class:`services.cert_watch.CertificateWatch`) are parts of their own, mixed in.

    Parameters
    ----------
    session : zenoh.Session
        An open session; the node owns it from now on (closed by :meth:`close`).
    name : str
        Node name, a single key chunk (a :class:`~services.enums.NodeName` value).
    log : logging.Logger, optional
        Default: :func:`services.runtime.setup_logging` of ``name``.
    clock : Clock or callable
        The node's clocks (a bare callable is the monotonic clock in ns; injected in tests).
    bus : SessionOptions, optional
        How the session was opened (for the hints of :meth:`wait_for`).
    """

    def __init__(self, session, name: str, *, log: logging.Logger | None = None,
                 clock: Clock | Callable[[], int] | None = None, bus: SessionOptions | None = None):
        self.session = session
        self.name = keys.check_chunk(str(name), "node name")
        self.log = log or runtime.setup_logging(self.name)
        self.clocks = as_clock(clock)
        self.clock = self.clocks.mono_ns          # the monotonic clock [ns], the one most code reads
        self.wall_ns: Callable[[], int] = self.clocks.wall_ns   # the node's Unix time [ns]
        self.bus = bus
        self.instance = keys.new_instance()
        self.events = EventBook(clock=self.clock)
        self.lines = LineBudget(clock=self.clock)   # the log lines of all its events, over every run
        self.published: Counter[str] = Counter()
        #: event kinds counted and published but not logged line by line (a fleet's per-run fallbacks: its
        #: summary gives their counts); see :meth:`note`
        self.quiet_kinds: frozenset[str] = frozenset()
        self.histograms: dict[str, object] = {}
        self._recorders: dict[str, metrics.BatchRecorder] = {}
        self._hist_lock = threading.Lock()   # HdrHistogram is not safe to read while another thread records
        self._pubs: dict[str, object] = {}
        self._pub_lock = threading.Lock()
        self._stack = ExitStack()
        self._closed = False
        self._taken_checked = False
        self._taken_result: NodeResult | None = None

    # ------------------------------------------------------------------ the lifecycle contract
    def start(self) -> None:
        """Declare subscriptions, queryables and liveliness tokens (nothing by default)."""

    def serve(self, stop: threading.Event) -> NodeResult:  # pragma: no cover - every node implements it
        """Run until the work is done or ``stop`` is set; publish the end-of-run summaries; return the result."""
        raise NotImplementedError

    def summary(self) -> dict:
        """Node-specific statistics (JSON values); the base: events and histograms."""
        return self.base_stats()

    #: whether :func:`run_node` asks :meth:`check_taken` before :meth:`start` (a node whose ``serve`` cleans up
    #: after its own refusal, as the recorder does with its empty file, keeps asking there)
    refuse_before_start: bool = False

    def refuse_taken_run(self) -> NodeResult | None:
        """The refusal of a run another node of this kind has (None: not taken); with :meth:`refuse_if_taken`."""
        return None

    def check_taken(self) -> NodeResult | None:
        """:meth:`refuse_taken_run`, asked once (before :meth:`start`, so a refused node declares nothing)."""
        if not self._taken_checked:
            self._taken_checked = True
            self._taken_result = self.refuse_taken_run()
        return self._taken_result

    def refuse_if_taken(self, run: str, kind: str, refusal: Callable[[str], str], *,
                        claim: bool = False) -> NodeResult | None:
        """The rule "one node of a kind per run": refuse ``run`` when another ``kind`` node is alive on it.

        Parameters
        ----------
        run : str
            The run id this node would serve.
        kind : str
            The node name that may be there only once (usually this node's own).
        refusal : callable
            ``refusal(instance)``: the one-line reason, given the instance id of the node already there.
        claim : bool
            First declare a claim token (:func:`services.keys.claim`, kept until :meth:`close`) and count the other
            instances' claims too: for a node whose liveliness token comes only once it is ready (the controller),
            so that two started before any peer still see each other.

        Returns
        -------
        NodeResult or None
            An ``error`` result with ``refusal(...)`` as its reason, or None when the run is free.
        """
        if claim:
            self._own(self.session.liveliness().declare_token(keys.claim(run, self.instance)))
        others = self.alive_elsewhere(run, kind)
        if not others and claim:
            others = self._claims_elsewhere(run)
        return NodeResult(NodeStatus.ERROR, refusal(others[0])) if others else None

    # ------------------------------------------------------------------ declarations
    def _own(self, entity):
        """Register a declared entity so that :meth:`close` undeclares it."""
        self._stack.callback(undeclare, entity)
        return entity

    def guarded(self, fn: Callable, what: str) -> Callable:
        """``fn`` wrapped so that an exception is counted and logged instead of reaching Zenoh."""

        def call(arg):
            try:
                fn(arg)
            except Exception as exc:  # noqa: BLE001 - a callback must never raise into the Zenoh runtime
                if self._closed:   # e.g. a reply arriving while the session closes: nothing to serve any more
                    self.log.debug(f"{what} after close: {type(exc).__name__}: {exc}")
                    return
                self.note(None, LogLevel.ERROR, "callback_error", f"{what} failed: {type(exc).__name__}: {exc}",
                          reason=f"{what}: {type(exc).__name__}")

        return call

    def subscribe(self, key_expr: str, fn: Callable[[zenoh.Sample], None], what: str | None = None):
        """Declare a subscriber calling ``fn(sample)`` on Zenoh's thread (guarded)."""
        cb = zenoh.handlers.Callback(self.guarded(fn, what or f"subscriber {key_expr}"), indirect=False)
        return self._own(self.session.declare_subscriber(key_expr, cb))

    def queryable(self, key_expr: str, fn: Callable[[zenoh.Query], None], what: str | None = None):
        """Declare a queryable calling ``fn(query)`` (guarded)."""
        cb = zenoh.handlers.Callback(self.guarded(fn, what or f"queryable {key_expr}"), indirect=False)
        return self._own(self.session.declare_queryable(key_expr, cb))

    #: publishers send each message at once (no batching). Measured on the project's 2-vCPU VM: batching
    #: (express off) costs ~5x less CPU per put in a tight loop, but a fleet of 100 plants at 100 Hz then missed
    #: 99.98 % of its deadlines (round trip p50 0.41 s) against 23 % express (7.4 ms): the batches wait
    express: bool = True

    def publisher(self, key: str, drop: bool = False):
        """The (cached) publisher of ``key``: reliable, blocking, express unless :attr:`express` is off; with ``drop``
        (a realtime state, worthless late) congestion control DROP at priority REAL_TIME instead of blocking."""
        pub = self._pubs.get(key)
        if pub is None:
            with self._pub_lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._own(self.session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.REAL_TIME if drop else zenoh.Priority.DEFAULT, express=self.express,
                        reliability=zenoh.Reliability.RELIABLE))
                    self._pubs[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` and count it."""
        self.publisher(key).put(payload)
        self.published[key] += 1

    # ------------------------------------------------------------------ events, histograms, summary
    def note(self, run: str | None, level: LogLevel, kind: str, text: str, *, reason: str = "", seq: int = 0,
             value: float = 0.0, always: bool = False, book: EventBook | None = None) -> bool:
        """Count an event; log and publish it on ``pide/<run>/event/<name>`` if the rate limit allows.

        ``reason`` is the event's stable category within ``kind`` (default: ``kind``); the summary
        reports each reason's count with its first and latest text. ``book``: count it there instead
        of in the node's own :attr:`events` (a node hosting several runs keeps a book per run).
        Returns whether it was published. Kinds in :attr:`quiet_kinds` are published and counted, never logged.
        """
        reason = str(reason or kind)
        if not (book or self.events).admit(kind, reason, text, always=always):
            return False
        logged, left_out = self.lines.admit() if kind not in self.quiet_kinds else (False, 0)
        if logged:
            more = f" ({left_out} event line(s) before this one not logged: rate limit)" if left_out else ""
            getattr(self.log, LogLevel(level).value)(f"[{kind}] {text}{more}")
        if run is not None and not self._closed:
            try:
                self.put(keys.event(run, self.name),
                         schema.encode_event(run, self.name, level, kind, text, seq=seq, value=value, reason=reason,
                                             send_mono_ns=self.clock(), send_wall_ns=self.wall_ns()))
            except Exception as exc:  # noqa: BLE001 - e.g. the session is closing; the event is still counted
                self.log.debug(f"event not published: {exc}")
        return True

    def record(self, name: str, value: int) -> None:
        """Record ``value`` (ns, >= 1) in the named histogram, created on first use (thread-safe, buffered)."""
        with self._hist_lock:
            r = self._recorders.get(name)
            if r is None:
                h = self.histograms[name] = metrics.new_histogram()
                r = self._recorders[name] = metrics.BatchRecorder(h)
            r.record(max(1, int(value)))

    def _flush_histograms(self) -> None:
        for r in self._recorders.values():
            r.flush()

    def histogram_stats(self, name: str, scale: float = 1e-3) -> dict:
        """:func:`services.metrics.hist_stats` of one histogram (``{"count": 0}`` if none), thread-safe."""
        with self._hist_lock:
            self._flush_histograms()
            h = self.histograms.get(name)
            return metrics.hist_stats(h, scale) if h is not None else {"count": 0}

    def base_stats(self) -> dict:
        """Statistics every node reports: events by kind and reason, histograms (us), its instance id."""
        with self._hist_lock:
            self._flush_histograms()
            # durations in us; histograms of sizes (names ending in "_size") are reported by their node
            hists = {k: metrics.hist_stats(h) for k, h in sorted(self.histograms.items()) if not k.endswith("_size")}
        return {"events": self.events.summary(), "histograms_us": hists, "instance": self.instance}

    def published_in(self, run: str) -> dict[str, int]:
        """Messages this node put per key of ``run``."""
        prefix = keys.run_prefix(run) + "/"
        return {k: v for k, v in self.published.items() if k.startswith(prefix) and keys.parse(k)[0] == run}

    def end(self, run: str, status: NodeStatus, reason: str = "", *, stats: dict | None = None, **fields) -> None:
        """Publish this node's NodeSummary on ``pide/<run>/end/<name>`` (not counted in itself)."""
        try:
            payload = schema.encode_summary(run, self.name, status, self.published_in(run), reason=reason,
                                            stats={**self.base_stats(), **(stats or {})}, instance=self.instance,
                                            send_mono_ns=self.clock(), send_wall_ns=self.wall_ns(), **fields)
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


#: signals that end a node the way Ctrl-C does (SIGHUP: the terminal went; the node still finishes its files)
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT, SIGTERM or SIGHUP (installed in the main thread)."""
    ev = threading.Event()

    def _handler(signum, _frame):
        ev.set()

    for sig in STOP_SIGNALS:
        signal.signal(sig, _handler)
    return ev


def run_node(command: str, bus: SessionOptions, make_node: Callable[[zenoh.Session, SessionOptions], Node | NodeResult],
             *, knobs: rt_knobs.RtKnobs | None = None, print_json: bool = True) -> int:
    """The lifecycle of a node command once its options are checked: open the session, then the node's steps.

    Parameters
    ----------
    command : str
        The verb (``plant``, ``controller``, ``recorder``, ...): logger name and message prefix.
    bus : SessionOptions
        The validated session options (:func:`services.session.open_node_session` opens the session).
    make_node : callable
        ``make_node(session, options in effect) -> Node``: the node, which owns the session from
        then on; :func:`run_node` then calls ``start()``, ``serve(stop)`` and ``close()``. It may
        return a :class:`NodeResult` instead when it refuses to serve (its status gives the exit code).
        A :class:`~pide.errors.PideError`, ``ValueError`` or ``OSError`` it raises is bad input: one
        line on stderr and exit status 2.
    knobs : RtKnobs, optional
        The realtime knobs, applied before the session opens (None: the command has none).
    print_json : bool
        Print the result's summary as one JSON line on stdout.

    Returns
    -------
    int
        0 when the node's status is ``ok``, 1 when the run failed, 2 for bad input.
    """
    log = runtime.setup_logging(command)
    stop = stop_on_signals()
    # before the session opens: on Linux affinity and scheduling policy are per thread, and Zenoh's runtime
    # threads (where the callbacks, the hot path, run) inherit them only from the thread that creates them
    applied = rt_knobs.apply(knobs, log) if knobs is not None and knobs.any() else {}
    try:
        session, opts = open_node_session(bus)
    except PideError as exc:
        print(f"pide {command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    log.info(f"Zenoh session {opts.describe()}")
    try:
        node = make_node(session, opts)
    except (PideError, ValueError, OSError) as exc:
        session.close()
        print(f"pide {command}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if isinstance(node, NodeResult):
        result = node
        session.close()
    else:
        result = _lifecycle(node, stop)
    if applied:
        result.summary["rt_knobs"] = applied
    return _report(command, result, log, print_json)


def _lifecycle(node: Node, stop: threading.Event) -> NodeResult:
    """The node's ``start``, ``serve`` and ``close`` (a run another node already has: refused before anything is
    declared); :data:`ANNOUNCED_WAITS` said for the nodes that wait inside ``serve``."""
    with node:
        taken = node.check_taken() if node.refuse_before_start else None
        if taken is not None:
            return taken
        node.start()
        peers = ANNOUNCED_WAITS.get(node.name)
        run_id = getattr(node, "run", None)
        done = threading.Event()
        if peers and isinstance(run_id, str):
            limit = getattr(getattr(node, "settings", None), "max_duration_s", None)
            node.announce_waiting(run_id, peers, done, until=f"at most {limit:g} s (--max-duration)"
                                  if limit else "until stopped")
        try:
            return node.serve(stop)
        finally:
            done.set()


def _report(command: str, result: NodeResult, log: logging.Logger, print_json: bool) -> int:
    """Say how the node ended (log, stderr lines, the JSON summary on stdout); return its exit status."""
    log.info(f"{command} {result.status.value}" + (f": {result.reason}" if result.reason else ""))
    if result.status is NodeStatus.ERROR and result.reason:
        print(f"pide {command}: {result.reason}", file=sys.stderr)
    elif result.status in (NodeStatus.LATE, NodeStatus.OVERLOADED):   # not ok (exit 1): how many deadlines and why
        print(f"pide {command}: run {result.status.value}: {result.reason}", file=sys.stderr)
    for problem in result.problems:
        print(f"pide {command}: {problem}", file=sys.stderr)
    if print_json:
        print(json_dumps({"status": result.status.value, "reason": result.reason, **result.summary},
                         sort_keys=True), flush=True)
    return result.exit_code
