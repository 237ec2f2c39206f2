"""What every pide node does the same way: logging, versions, counted publishers, events,
liveliness, end-of-run summaries and stop signals.
"""

from __future__ import annotations

import logging
import platform
import signal
import sys
import threading
import time
from collections import defaultdict

from services import keys, schema


def setup_logging(node: str, level: str = "INFO") -> logging.Logger:
    """Logger ``pide.<node>`` writing ``time node level message`` lines to stderr."""
    log = logging.getLogger(f"pide.{node}")
    if not log.handlers:
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter(f"%(asctime)s {node} %(levelname)s %(message)s"))
        log.addHandler(h)
        log.propagate = False
    log.setLevel(level)
    return log


def versions() -> dict[str, str]:
    """Versions of the pieces that shape a run (for RunMeta and MCAP metadata)."""
    out = {"python": platform.python_version(), "schema": str(schema.SCHEMA_VERSION)}
    for mod in ("pide", "numpy", "scipy", "zenoh", "google.protobuf", "mcap", "torch"):
        m = sys.modules.get(mod)
        if m is None and mod in ("pide", "numpy", "zenoh", "google.protobuf"):
            try:
                m = __import__(mod, fromlist=["__version__"])
            except ImportError:
                m = None
        v = getattr(m, "__version__", None) if m is not None else None
        if v is None and mod == "zenoh":
            try:
                from importlib.metadata import version

                v = version("eclipse-zenoh")
            except Exception:
                v = None
        if v is not None:
            out[mod.replace("google.", "")] = str(v)
    return out


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM (installed in the main thread)."""
    ev = threading.Event()

    def _handler(signum, _frame):
        ev.set()

    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)
    return ev


class Bus:
    """A node's view of one run on a Zenoh session.

    Publishers are declared reliable, blocking, express (no batching: lowest latency, and
    every publication of the session keeps its order). Counts per key are kept for the
    end-of-run summary.

    Parameters
    ----------
    session : zenoh.Session
    run : str
        Run id.
    node : str
        Node name (``plant``, ``controller``, ``recorder``, ...).
    log : logging.Logger
    """

    def __init__(self, session, run: str, node: str, log: logging.Logger):
        import zenoh

        self._zenoh = zenoh
        self.session = session
        self.run = keys.check_chunk(run, "run id")
        self.node = keys.check_chunk(node, "node name")
        self.log = log
        self.published: dict[str, int] = defaultdict(int)
        self._pubs: dict[str, object] = {}
        self._token = None

    def publisher(self, key: str):
        """The (cached) publisher of ``key``."""
        pub = self._pubs.get(key)
        if pub is None:
            z = self._zenoh
            pub = self.session.declare_publisher(
                key, congestion_control=z.CongestionControl.BLOCK, express=True,
                reliability=z.Reliability.RELIABLE,
            )
            self._pubs[key] = pub
        return pub

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` and count it."""
        self.publisher(key).put(payload)
        self.published[key] += 1

    def event(self, level: str, kind: str, text: str, *, seq: int = 0, value: float = 0.0) -> None:
        """Log ``text`` locally and publish it as an Event on ``pide/<run>/event/<node>``."""
        getattr(self.log, level if level != "warning" else "warning")(f"[{kind}] {text}")
        self.put(keys.event(self.run, self.node),
                 schema.encode_event(self.run, self.node, level, kind, text, seq=seq, value=value))

    def declare_alive(self) -> None:
        """Declare this node's liveliness token ``pide/<run>/alive/<node>``."""
        self._token = self.session.liveliness().declare_token(keys.alive(self.run, self.node))

    def alive_nodes(self, timeout: float = 0.5) -> set[str]:
        """Names of the nodes of this run whose liveliness tokens are present now."""
        out = set()
        for reply in self.session.liveliness().get(f"{keys.run_prefix(self.run)}/alive/*", timeout=timeout):
            if reply.ok is not None:
                out.add(keys.parse(str(reply.ok.key_expr))[2])
        return out

    def wait_for(self, nodes: list[str], timeout: float, stop: threading.Event | None = None) -> set[str]:
        """Block until every node in ``nodes`` is alive; return the missing ones (empty on success)."""
        deadline = time.monotonic() + timeout
        missing = set(nodes)
        while missing and time.monotonic() < deadline and not (stop and stop.is_set()):
            missing = set(nodes) - self.alive_nodes(timeout=min(0.5, max(0.05, deadline - time.monotonic())))
            if missing:
                time.sleep(0.05)
        return missing

    def end(self, status: str, **fields) -> None:
        """Publish this node's NodeSummary on ``pide/<run>/end/<node>`` (not counted in itself)."""
        payload = schema.encode_summary(self.run, self.node, status, dict(self.published), **fields)
        self.publisher(keys.end(self.run, self.node)).put(payload)

    def close(self) -> None:
        """Undeclare the token and publishers and close the session."""
        try:
            if self._token is not None:
                self._token.undeclare()
            for p in self._pubs.values():
                p.undeclare()
        finally:
            self.session.close()
