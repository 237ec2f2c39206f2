"""``pide router``: a Zenoh router, for running the nodes in client mode or across hosts.

Routers connect to each other into a mesh (``--connect`` another router's endpoint); nodes in
client mode connect to their host's router. This is the Zenoh router of the Python package (the
same Zenoh version as the nodes), so no zenohd binary or image is needed; docker-compose.yml and
deploy/*.yml run it. It routes until SIGINT or SIGTERM, or, with ``--exit-after-run RUN``, until
that run is over: its plant has been seen alive and then every node of the run has gone (their
liveliness tokens ``pide/RUN/alive/<node>/<instance>``). That makes a compose project of one run return by itself.
The exit status then says how the run went: 0 when every node of the run that was seen alive
published an ``ok`` end summary, 1 otherwise (or when no plant appeared within ``--exit-wait``, or
nodes outlived the plant by more than that).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

from pide.errors import PideError
from pide_cli.session_args import add_session_args, options_from_args
from services.node import EXIT_FAILED, EXIT_OK, EXIT_USAGE, stop_on_signals
from services.peer_watch import PeerWatch
from services.session import open_node_session

#: seconds the router keeps routing after the run is over, for messages still in flight to other clients
DRAIN_S = 0.3


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the router's options (the session options; ``--zenoh-mode`` is ignored: always router)."""
    parser.add_argument("--exit-after-run", default=None, metavar="RUN",
                        help="exit once run RUN is over (its plant was seen alive, then every node of the run went); "
                             "exit status 0 only if every node of the run ended 'ok' (default: route until a signal)")
    parser.add_argument("--exit-wait", type=float, default=300.0, metavar="SECONDS",
                        help="with --exit-after-run: how long to wait for the plant to appear, and for the other nodes "
                             "to go after the plant went, before exiting with status 1 (default: %(default)s)")
    add_session_args(parser)


class RunWatch:
    """The life of one run as its router sees it: which of its nodes are alive and how each ended.

    Fed by the router session's liveliness subscriber (``on_alive``, one call per token: a node
    may hold one token per instance) and end-summary subscriber (``on_end``); ``now`` is injected
    (monotonic seconds).
    """

    def __init__(self, run: str, wait_s: float, now: float):
        self.run = run
        self.wait_s = wait_s
        self.started = now
        self.tokens: dict[str, str] = {}      # live token key -> node name
        self.seen: set[str] = set()
        self.ended: dict[str, str] = {}       # node -> status of its (latest) end summary
        # the plant: the other nodes of the run may outlive it by wait_s (the methods here are given the time)
        self.plant = PeerWatch(wait_s, clock=time.monotonic_ns)
        self.cond = threading.Condition()

    @property
    def plant_gone_at(self) -> float | None:
        """When the plant went [s] (None while it is alive or was never seen)."""
        return None if self.plant.gone_at is None else self.plant.gone_at / 1e9

    @property
    def alive(self) -> set[str]:
        """Names of the nodes of the run that hold a token now."""
        return set(self.tokens.values())

    def on_alive(self, node: str, is_alive: bool, now: float, token: str | None = None) -> None:
        """The token ``token`` (default: one per node) of ``node`` appeared (``is_alive``) or went."""
        token = token or node
        with self.cond:
            if is_alive:
                self.tokens[token] = node
                self.seen.add(node)
                if node == "plant":
                    self.plant.back()
            else:
                self.tokens.pop(token, None)
                if node == "plant" and "plant" not in self.alive:
                    self.plant.gone(_ns(now))
            self.cond.notify_all()

    def on_end(self, node: str, status: str) -> None:
        """A valid end summary of ``node`` with ``status`` (a :class:`~services.enums.NodeStatus` value)."""
        with self.cond:
            self.ended[node] = status
            self.cond.notify_all()

    def over(self) -> bool:
        """The plant was seen and no node of the run is alive any more."""
        return "plant" in self.seen and not self.alive

    def timed_out(self, now: float) -> str | None:
        """Why waiting longer makes no sense (a line), or None."""
        if "plant" not in self.seen and now - self.started > self.wait_s:
            return f"no plant of run {self.run} appeared in {self.wait_s:g} s"
        if self.alive and self.plant.lost(_ns(now)):
            return (f"run {self.run}: {', '.join(sorted(self.alive))} still alive {self.wait_s:g} s after the plant "
                    f"went")
        return None

    def verdict(self) -> tuple[int, str]:
        """Exit status and one line: each node seen alive with how it ended."""
        parts, ok = [], True
        for node in sorted(self.seen, key=lambda n: (n != "plant", n)):
            status = self.ended.get(node)
            parts.append(f"{node} {status or 'gone without an end summary'}")
            ok = ok and status == "ok"
        return (EXIT_OK if ok else EXIT_FAILED), f"run {self.run} is over: " + ", ".join(parts)


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


def _watch_run(session, run: str, wait_s: float):
    """Declare the subscribers that feed a :class:`RunWatch`; return it and the entities to undeclare."""
    import zenoh

    from services import keys, schema

    watch = RunWatch(run, wait_s, time.monotonic())

    def on_token(smp):
        key = str(smp.key_expr)
        try:
            node = keys.parse_alive(key)[1]
        except ValueError:
            return       # not a node's token
        watch.on_alive(node, smp.kind == zenoh.SampleKind.PUT, time.monotonic(), key)

    def on_end(smp):
        try:
            s = schema.decode_summary(smp.payload.to_bytes(), run_id=run)
        except schema.SchemaError:
            return       # a malformed summary tells nothing about how the run went
        watch.on_end(s.node, s.status.value)

    entities = [
        session.liveliness().declare_subscriber(keys.alive_all(run), zenoh.handlers.Callback(on_token, indirect=False),
                                                history=True),
        session.declare_subscriber(keys.end_all(run), zenoh.handlers.Callback(on_end, indirect=False)),
    ]
    return watch, entities


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide router``."""
    try:
        args.zenoh_mode = "peer"          # validated as a peer (listen and connect allowed), opened as a router
        opts = options_from_args(args)
        if not opts.listen:
            raise ValueError("a router needs --listen ENDPOINT (where the nodes and other routers connect)")
        if args.exit_after_run is not None:
            from services import keys

            keys.check_run(args.exit_after_run, "--exit-after-run run id")
        if not (math.isfinite(args.exit_wait) and args.exit_wait > 0):
            raise ValueError(f"--exit-wait must be a positive number of seconds, got {args.exit_wait}")
        opts.mode = "router"
    except ValueError as exc:
        print(f"pide router: {exc}", file=sys.stderr)
        return EXIT_USAGE
    stop = stop_on_signals()
    try:
        session, opts = open_node_session(opts)
    except PideError as exc:     # one line: e.g. the address is in use
        print(f"pide router: {exc}", file=sys.stderr)
        return EXIT_USAGE
    watch, entities = (_watch_run(session, args.exit_after_run, args.exit_wait) if args.exit_after_run
                       else (None, []))
    print(f"pide router: routing on {', '.join(opts.listen)}"
          + (f", connected to {', '.join(opts.connect)}" if opts.connect else "")
          + (f", until run {args.exit_after_run} is over" if watch else ""), file=sys.stderr, flush=True)
    code = EXIT_OK
    try:
        while not stop.is_set():
            if watch is None:
                stop.wait(0.5)
                continue
            with watch.cond:
                watch.cond.wait(0.25)   # wakes on every token change; the cap bounds the signal and timeout checks
                over, why = watch.over(), watch.timed_out(time.monotonic())
            if over:
                stop.wait(DRAIN_S)      # the last end summaries are still routed to other clients
                with watch.cond:
                    code, line = watch.verdict()
                print(f"pide router: {line}", file=sys.stderr, flush=True)
                break
            if why:
                print(f"pide router: {why}", file=sys.stderr, flush=True)
                code = EXIT_FAILED
                break
    finally:
        for e in entities:
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - the session is closing
                pass
        session.close()
    return code
