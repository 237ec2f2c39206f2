"""Cap the TLS handshakes that peers without a certificate can keep pending on a node's listening ports.

Zenoh 1.10 accepts a TLS connection, runs its handshake concurrently with the others, and closes it when the
handshake fails or times out (``tls_handshake_timeout_ms`` in the endpoint's config; pide sets
:data:`TLS_HANDSHAKE_TIMEOUT_MS`). But its accept loop sleeps 100 ms after every failed handshake, so failures
are cleared at about ten a second, and a peer that opens connections, sends a few bytes and stalls holds one
descriptor each until then. Faster than ten a second they pile up; at the open-file limit the accept loop
meets the limit's error before it looks at the pending handshakes again, and the node is cut off for good
(issue 25; docs/SECURITY.md has the figures). :mod:`services.listen_guard` keeps connections that send nothing
out of the accept loop; this module bounds the ones that send something.

:class:`HandshakeValve` counts, on each new connection (an epoll wake), the connections accepted on a
session's listening ports that are not (yet) a Zenoh link plus those queued on them for Zenoh to accept. When
:data:`PENDING_HIGH` are pending it closes the listening sockets to new connections with a one-instruction
socket filter (``SO_ATTACH_FILTER``, "drop every packet": the kernel then drops SYNs and handshake ACKs for
that port, and connecting peers retry) and resets what is already queued (the kernel completes a burst faster
than Zenoh accepts it); when the pending count is back to :data:`PENDING_LOW` it removes the filter. Links
already up are separate sockets and never see the filter. So the descriptors an outsider can hold are bounded
by about ``PENDING_HIGH`` (measured: 1100 stallers a port, peaks of 61 to 119 descriptors a node), the node
never reaches its limit through its listeners, and a peer with a certificate gets in once the pending ones
have timed out (at most ``PENDING_HIGH`` × 0.1 s behind them, plus its own connection retries).
"""

from __future__ import annotations

import ctypes
import os
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from services.listen_guard import accepted_sockets, borrowed

#: Zenoh's TLS handshake timeout that pide writes into its TLS listening endpoints [ms] (Zenoh's default: 10 000)
TLS_HANDSHAKE_TIMEOUT_MS = 2000
#: pending handshakes at which new connections are paused
PENDING_HIGH = 64
#: pending handshakes at which they are let in again
PENDING_LOW = 16
#: how often the pending connections are counted while the listeners are paused [s]
POLL_S = 0.1
#: longest wait for a new connection while they are open [s] (a new connection wakes the watch at once)
IDLE_WAIT_S = 1.0
#: at most one line per this many seconds about a paused listener [s]
SAY_EVERY_S = 10.0

_SO_ATTACH_FILTER = 26
_SO_DETACH_FILTER = 27


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_uint16), ("jt", ctypes.c_uint8), ("jf", ctypes.c_uint8), ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_uint16), ("filter", ctypes.POINTER(_SockFilter))]


_TCP_INFO_BYTES = 104
_TCPI_UNACKED = 24   # offset of tcpi_unacked in struct tcp_info: after 8 one-byte fields, rto, ato, snd_mss, rcv_mss
_TCP_LISTEN = 10
_LINGER_RESET = struct.pack("ii", 1, 0)   # close with a RST: no FIN handshake, no TIME_WAIT
_DROP_ALL = (_SockFilter * 1)(_SockFilter(0x06, 0, 0, 0))   # BPF_RET | BPF_K, 0: keep 0 bytes of the packet
_DROP_ALL_PROG = _SockFprog(1, ctypes.cast(_DROP_ALL, ctypes.POINTER(_SockFilter)))


@contextmanager
def _listener(fd: int, port: int) -> Iterator[socket.socket | None]:
    """``fd`` borrowed (:func:`services.listen_guard.borrowed`) if it is still a listening TCP socket on ``port``
    (a descriptor closed with its session may have been reused), else None."""
    with borrowed(fd) as sock:
        try:
            ok = (sock is not None and sock.type == socket.SOCK_STREAM
                  and sock.getsockopt(socket.SOL_SOCKET, socket.SO_ACCEPTCONN) and sock.getsockname()[1] == port)
        except OSError:
            ok = False
        yield sock if ok else None


def _set_filter(fd: int, port: int, attach: bool) -> bool:
    """Attach the drop-all filter to, or detach any filter from, the listener ``fd`` on ``port``; whether it took."""
    with _listener(fd, port) as sock:
        if sock is None:
            return False
        try:
            if attach:
                sock.setsockopt(socket.SOL_SOCKET, _SO_ATTACH_FILTER, bytes(_DROP_ALL_PROG))
            else:
                sock.setsockopt(socket.SOL_SOCKET, _SO_DETACH_FILTER, 0)
            return True
        except OSError:   # (detach: no filter attached)
            return False


def shed_queued(fd: int, port: int, most: int = 4096) -> int:
    """Accept and reset (``SO_LINGER`` 0) the connections already queued on the listening socket ``fd`` on
    ``port``, so that they reach neither Zenoh nor this process's descriptor table; how many.

    The socket filter stops new connections only: those the kernel completed before it (a burst is completed at
    the kernel's pace, faster than Zenoh accepts) would still be accepted one by one. A peer with a certificate
    whose connection is shed this way retries, as for a dropped SYN.
    """
    shed = 0
    with _listener(fd, port) as sock:
        if sock is None:
            return 0
        ready = select.poll()
        ready.register(fd, select.POLLIN)
        # (Zenoh's listeners are non-blocking, so an accept that loses the race to Zenoh returns at once; the
        # poll keeps a blocking socket from waiting here as well)
        while shed < most and ready.poll(0):
            try:
                conn, _ = sock.accept()
            except OSError:   # (BlockingIOError: the queue is empty; EMFILE: nothing more can be taken now)
                break
            with conn:
                try:
                    conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _LINGER_RESET)
                except OSError:
                    pass   # (reset by its peer already: closed all the same)
            shed += 1
    return shed


def queued(fd: int) -> int:
    """Connections the kernel has completed on the listening socket ``fd`` that nobody has accepted yet (its
    accept queue, ``tcpi_unacked`` of ``TCP_INFO`` on a listener); 0 if it cannot tell.

    Connections that have sent nothing are not among them (``TCP_DEFER_ACCEPT`` keeps them in the kernel's
    queue of half-open ones, see :mod:`services.listen_guard`).
    """
    with borrowed(fd) as sock:
        try:
            info = sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, _TCP_INFO_BYTES) if sock else b""
            return int(struct.unpack_from("I", info, _TCPI_UNACKED)[0]) if info[:1] == bytes([_TCP_LISTEN]) else 0
        except (OSError, struct.error):
            return 0


def close_listener(fd: int, port: int) -> bool:
    """Make the listening socket ``fd`` on ``port`` drop every incoming packet, so that no new connection
    completes (SYNs and handshake ACKs are dropped; connecting peers retry); whether it took."""
    return _set_filter(fd, port, attach=True)


def open_listener(fd: int, port: int) -> bool:
    """Let new connections reach the listening socket ``fd`` on ``port`` again; whether a filter was removed."""
    return _set_filter(fd, port, attach=False)


@dataclass
class ValveRule:
    """When to pause and resume a node's listeners, from the number of pending handshakes (hysteresis).

    Parameters
    ----------
    high : int
        Pending handshakes at which the listeners close (>= 1).
    low : int
        Pending handshakes at which they open again (0 <= low < high).
    """

    high: int = PENDING_HIGH
    low: int = PENDING_LOW
    closed: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.low < self.high:
            raise ValueError(f"handshake valve: need 0 <= low < high, got low {self.low}, high {self.high}")

    def step(self, pending: int) -> bool | None:
        """Record a count; True when the listeners must close now, False when they must open now, else None."""
        if not self.closed and pending >= self.high:
            self.closed = True
            return True
        if self.closed and pending <= self.low:
            self.closed = False
            return False
        return None


def _open_descriptors() -> int | None:
    """How many descriptors this process holds; None if it cannot tell (listing them needs a descriptor: at the
    limit there is none)."""
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return None


def _link_peers(links: Iterable) -> set[tuple[str, int]]:
    """``(host, port)`` of each link's remote end (``dst``, e.g. ``tls/127.0.0.1:47968`` or ``tls/[::1]:5``)."""
    peers = set()
    for link in links:
        locator = str(link.dst).split("/", 1)[-1].split("#", 1)[0].split("?", 1)[0]
        host, _, port = locator.rpartition(":")
        if port.isdigit():
            peers.add((host.strip("[]"), int(port)))
    return peers


class HandshakeValve:
    """Watches a session's listening ports and pauses them while too many handshakes are pending.

    Parameters
    ----------
    session : zenoh.Session
        The session whose listeners these are (its links say which connections are peers already).
    listeners : dict[int, int]
        The session's listening sockets, ``{descriptor: port}``.
    rule : ValveRule, optional
        The thresholds.
    poll_s : float
        How often to count [s].
    say : callable, optional
        Where the one-line notices go (stderr).
    clock : callable, optional
        Monotonic clock [s], for the notices' rate limit.
    """

    def __init__(self, session, listeners: dict[int, int], rule: ValveRule | None = None, poll_s: float = POLL_S,
                 say: Callable[[str], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.session, self.listeners = session, dict(listeners)
        self.rule = rule or ValveRule()
        self.poll_s, self.clock = poll_s, clock
        self.say = say or (lambda line: print(line, file=sys.stderr, flush=True))
        self.pauses = 0
        #: connections queued on a listener when it closed, reset by the valve before Zenoh took them
        self.shed = 0
        self.max_pending = 0
        self._said_at: float | None = None
        self._thread: threading.Thread | None = None
        self._base = (_open_descriptors() or 0) - len(list(session.info.links()))
        # made here, not in the thread: a thread that starts late in a burst may find no descriptor left
        self._watch = select.epoll()
        for fd in self.listeners:
            try:
                self._watch.register(fd, select.EPOLLIN | select.EPOLLET)
            except OSError:
                pass   # a listener already gone: the session is closing

    def start(self) -> HandshakeValve:
        """Start watching in a daemon thread (it ends when the session closes)."""
        self._thread = threading.Thread(target=self._run, name="handshake-valve", daemon=True)
        self._thread.start()
        return self

    def pending(self) -> int:
        """Connections accepted on the listeners that are not a Zenoh link of the session."""
        ports = set(self.listeners.values())
        peers = _link_peers(self.session.info.links())
        return sum(1 for port, peer in accepted_sockets(ports) if (peer[0], peer[1]) not in peers)

    def check(self) -> None:
        """Count once and close or open the listeners as the rule says.

        While open, the count is the descriptors this process holds beyond its links and its descriptors at the
        start (listing them takes a few µs; looking at each socket would let a burst in meanwhile), plus the
        connections queued on the listeners for Zenoh to accept (a burst is completed by the kernel faster than
        Zenoh accepts: counting only what it has accepted, the queue would follow unseen). When that reaches
        ``high``, or cannot be taken, the accepted sockets that are not links are counted exactly, with the
        queue: confirmed, the listeners close, what is queued is reset and the pause begins; a false alarm
        (other files, or connections of this process's own clients) changes nothing but the descriptors
        counted at the start, taken anew (closing while counting would drop the SYNs of peers that are
        connecting, a second's retry each). While closed, the exact count decides; one that cannot be taken
        keeps them closed.
        """
        if not self.rule.closed:
            fds = _open_descriptors()
            rough = self.rule.high if fds is None else \
                fds - len(list(self.session.info.links())) - self._base + self._queued()
            if rough < self.rule.high:
                return
            n = self._pending_or_none()
            if n is not None and n < self.rule.high:   # a false alarm: the extra descriptors are not connections
                if fds is not None:
                    self._base = fds - len(list(self.session.info.links())) - n
                return
            self.rule.closed = True
            self._close()
            self._shed()
            self.pauses += 1
            self.max_pending = max(self.max_pending, n or 0)
            self._say(n)
            return
        self._shed()
        n = self._pending_or_none()
        if n is None:
            return
        self.max_pending = max(self.max_pending, n)
        if self.rule.step(n) is False:
            self._open()

    def _queued(self) -> int:
        return sum(queued(fd) for fd in self.listeners)

    def _close(self) -> None:
        for fd, port in self.listeners.items():
            close_listener(fd, port)

    def _open(self) -> None:
        for fd, port in self.listeners.items():
            open_listener(fd, port)

    def _shed(self) -> None:
        for fd, port in self.listeners.items():
            self.shed += shed_queued(fd, port)

    def _pending_or_none(self) -> int | None:
        """Pending handshakes: accepted and not a link, or queued; None when there is no descriptor to look."""
        try:
            return self.pending() + self._queued()
        except OSError:
            return None

    def _say(self, n: int | None) -> None:
        now = self.clock()
        if self._said_at is None or now - self._said_at >= SAY_EVERY_S:
            self._said_at = now
            ports = ", ".join(str(p) for p in sorted(set(self.listeners.values())))
            count = "all its descriptors held by" if n is None else str(n)
            self.say(f"pide: warning: {count} connections without a finished handshake on port {ports}: new "
                     f"connections paused until {self.rule.low} are left (pause {self.pauses}; docs/SECURITY.md)")

    def _run(self) -> None:
        # woken by the kernel as soon as a listener has a connection to accept (edge-triggered: this thread only
        # looks, Zenoh's accept loop is woken as well and takes it), so a burst is seen within a few connections
        try:
            while not self.session.is_closed():
                try:
                    self._watch.poll(self.poll_s if self.rule.closed else IDLE_WAIT_S)
                except OSError:
                    time.sleep(self.poll_s)
                self._check_safely()
        finally:
            self._watch.close()

    def _check_safely(self) -> None:
        try:
            self.check()
        except Exception:  # noqa: BLE001 - the watch must never take its node down; the listeners open again
            self._open()
            self.rule.closed = False
