"""Keep idle connections to a node's listening ports out of Zenoh's accept loop.

A TCP connection that is opened and then sends nothing costs the accepting process one file descriptor for as
long as it is held. Zenoh 1.10 accepts every connection at once, holds it while its TLS handshake times out, and
drains failed handshakes at about ten a second; once the process runs out of descriptors its accept loop reports
the error before it looks at the pending handshakes again, so it never recovers and a node can be cut off by an
outsider with no certificate (issue 25; docs/SECURITY.md has the figures).

Both Zenoh's TCP and TLS links are opened by the connecting side speaking first (a Zenoh ``InitSyn`` or a TLS
``ClientHello``), so a connection that has sent nothing is not a Zenoh peer yet. Linux's ``TCP_DEFER_ACCEPT``
leaves such a connection in the kernel, costing the process nothing, until its first bytes arrive;
:class:`ListenerGuard` sets it on the listening sockets a session opens. The socket is Zenoh's:
it is wrapped by its descriptor number (no ``dup``, so it works at the descriptor limit too) and let go again
without being closed.

Deferred connections wait in the listening socket's queue of half-open connections, whose length is the
socket's backlog; past it the kernel answers with SYN cookies and a connection completed that way is accepted
at once. So the backlog is raised to the system's cap (``net.core.somaxconn``, 4096 here) as well.

The kernel still hands an idle connection over when the deferral ends (:data:`DEFER_ACCEPT_S`), and a peer that
sends a few bytes and then stalls is accepted at once; both are Zenoh's to time out, and on TLS listeners
:mod:`services.handshake_valve` bounds how many such handshakes may be pending at once.
"""

from __future__ import annotations

import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

#: how long the kernel keeps a connection that has sent nothing away from ``accept()`` [s]
DEFER_ACCEPT_S = 3600
#: how long :class:`ListenerGuard` waits, after the open, for a session's listening sockets to appear [s]
LISTENERS_WAIT_S = 2.0
#: how often the descriptors are looked at while a session opens [s]
POLL_S = 0.001


def _backlog_cap() -> int:
    """The system's cap on a listening socket's backlog (``net.core.somaxconn``; 4096 if unreadable)."""
    try:
        with open("/proc/sys/net/core/somaxconn") as f:
            return max(128, min(int(f.read().strip()), 65535))
    except (OSError, ValueError):
        return 4096


@contextmanager
def borrowed(fd: int) -> Iterator[socket.socket | None]:
    """The socket of descriptor ``fd``, wrapped by its number (no ``dup``: it works at the descriptor limit too)
    and let go again without being closed, since it is its owner's (Zenoh's); None if ``fd`` is no socket."""
    try:
        sock = socket.socket(fileno=fd)
    except OSError:
        yield None
        return
    try:
        yield sock
    finally:
        sock.detach()


def _descriptors() -> list[int]:
    """This process's open descriptors; at the descriptor limit (``listdir`` needs one) every number up to it."""
    try:
        return [int(name) for name in os.listdir("/proc/self/fd")]
    except OSError:
        import resource

        return list(range(resource.getrlimit(resource.RLIMIT_NOFILE)[0]))


def _listening_tcp_sockets() -> dict[int, int]:
    """This process's listening TCP sockets: ``{descriptor: local port}``."""
    found: dict[int, int] = {}
    for fd in _descriptors():
        with borrowed(fd) as sock:   # (None: not a socket, or closed since the listing)
            try:
                if (sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6)
                        and sock.type == socket.SOCK_STREAM
                        and sock.getsockopt(socket.SOL_SOCKET, socket.SO_ACCEPTCONN)):
                    found[fd] = sock.getsockname()[1]
            except OSError:
                pass
    return found


def accepted_sockets(ports: set[int]) -> list[tuple[int, tuple[str, int]]]:
    """This process's connected TCP sockets whose local port is one of ``ports`` (those its listeners accepted):
    ``[(local port, (peer host, peer port)), ...]``."""
    found: list[tuple[int, tuple[str, int]]] = []
    for fd in _descriptors():
        with borrowed(fd) as sock:
            try:
                if (sock is not None and sock.family in (socket.AF_INET, socket.AF_INET6)
                        and sock.type == socket.SOCK_STREAM
                        and not sock.getsockopt(socket.SOL_SOCKET, socket.SO_ACCEPTCONN)):
                    local = sock.getsockname()[1]
                    if local in ports:
                        peer = sock.getpeername()
                        found.append((local, (str(peer[0]), int(peer[1]))))
            except OSError:   # not connected (any more)
                pass
    return found


def _defer(fd: int, seconds: int, backlog: int) -> bool:
    """``TCP_DEFER_ACCEPT`` and the largest backlog on the listening socket ``fd`` (not closed); whether it took."""
    with borrowed(fd) as sock:
        try:
            if sock is None:
                return False
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_DEFER_ACCEPT, int(seconds))
            sock.listen(backlog)   # (on a listening socket: only its backlog changes)
            return True
        except OSError:
            return False


class ListenerGuard:
    """Defers idle connections on the listening sockets a session opens, from the moment they exist.

    Zenoh binds a session's listeners inside ``zenoh.open``, which may then spend a while connecting out; a
    thread watches this process's descriptors meanwhile (every :data:`POLL_S`) and sets ``TCP_DEFER_ACCEPT``
    on each new listening TCP socket as soon as it appears, so the window in which an idle connection can still
    be accepted is about one poll. Use it around the open::

        with ListenerGuard(expect=1) as guard:
            session = zenoh.open(config)
        guard.ports       # the deferred listeners' ports
        guard.listeners   # and their descriptors: {descriptor: port}

    Parameters
    ----------
    expect : int
        TCP/TLS listeners the session opens: after the open the thread waits for them at most ``wait_s``.
    seconds : int
        How long an idle connection is kept in the kernel [s].
    wait_s : float
        Longest wait after the open for the ``expect`` listeners [s].
    """

    def __init__(self, expect: int = 0, seconds: int = DEFER_ACCEPT_S, wait_s: float = LISTENERS_WAIT_S):
        self.expect, self.seconds, self.wait_s = expect, seconds, wait_s
        self.ports: list[int] = []
        self.listeners: dict[int, int] = {}
        self._before: dict[int, int] = {}
        self._done: dict[int, int] = {}
        self._opened_at: float | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> ListenerGuard:
        if sys.platform.startswith("linux") and hasattr(socket, "TCP_DEFER_ACCEPT"):
            self._before = _listening_tcp_sockets()
            self._thread = threading.Thread(target=self._watch, name="listen-guard", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._opened_at = time.monotonic()
        if self._thread is not None:
            self._thread.join()
        self.ports = sorted(self._done.values())
        self.listeners = dict(self._done)

    def _watch(self) -> None:
        backlog = _backlog_cap()
        while True:
            for fd, port in _listening_tcp_sockets().items():
                if self._before.get(fd) != port and self._done.get(fd) != port and \
                        _defer(fd, self.seconds, backlog):
                    self._done[fd] = port
            opened = self._opened_at
            if opened is not None and (len(self._done) >= self.expect or time.monotonic() - opened > self.wait_s):
                return
            time.sleep(POLL_S)
