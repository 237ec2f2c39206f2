"""Keep idle connections to a node's listening ports out of Zenoh's accept loop.

A TCP connection that is opened and then sends nothing costs the accepting process one file descriptor for as
long as it is held. Zenoh 1.10 accepts every connection at once, holds it while its TLS handshake times out, and
drains failed handshakes at about ten a second; once the process runs out of descriptors its accept loop reports
the error before it looks at the pending handshakes again, so it never recovers and a node can be cut off by an
outsider with no certificate (issue 25; docs/SECURITY.md has the figures).

Both Zenoh's TCP and TLS links are opened by the connecting side speaking first (a Zenoh ``InitSyn`` or a TLS
``ClientHello``), so a connection that has sent nothing is not a Zenoh peer yet. Linux's ``TCP_DEFER_ACCEPT``
leaves such a connection in the kernel, costing the process nothing, until its first bytes arrive;
:func:`defer_idle_accepts` sets it on the listening sockets a session has just opened. The socket is Zenoh's:
it is wrapped by its descriptor number (no ``dup``, so it works at the descriptor limit too) and let go again
without being closed.

The kernel still hands an idle connection over when the deferral ends (:data:`DEFER_ACCEPT_S`), and a peer that
sends a few bytes and then stalls is accepted at once; both are Zenoh's to time out.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys

#: how long the kernel keeps a connection that has sent nothing away from ``accept()`` [s]
DEFER_ACCEPT_S = 3600


def _listening_tcp_sockets() -> dict[int, int]:
    """This process's listening TCP sockets: ``{descriptor: local port}`` (empty where /proc is missing)."""
    found: dict[int, int] = {}
    try:
        fds = [int(name) for name in os.listdir("/proc/self/fd")]
    except OSError:
        return found
    for fd in fds:
        try:
            sock = socket.socket(fileno=fd)
        except OSError:   # not a socket, or closed since the listing
            continue
        try:
            if (sock.family in (socket.AF_INET, socket.AF_INET6) and sock.type == socket.SOCK_STREAM
                    and sock.getsockopt(socket.SOL_SOCKET, socket.SO_ACCEPTCONN)):
                found[fd] = sock.getsockname()[1]
        except OSError:
            pass
        finally:
            sock.detach()   # the descriptor stays its owner's: never closed here
    return found


def listening_snapshot() -> dict[int, int]:
    """The listening TCP sockets of this process now, to pass to :func:`defer_idle_accepts` after a session opens."""
    if not sys.platform.startswith("linux"):
        return {}
    return _listening_tcp_sockets()


def defer_idle_accepts(before: dict[int, int], seconds: int = DEFER_ACCEPT_S) -> list[int]:
    """Set ``TCP_DEFER_ACCEPT`` on the listening TCP sockets opened since ``before``; return their ports.

    Parameters
    ----------
    before : dict of int to int
        :func:`listening_snapshot` taken just before the session was opened.
    seconds : int
        How long an idle connection is kept in the kernel [s].

    Returns
    -------
    list of int
        The local ports whose listening sockets now defer idle connections (empty off Linux).
    """
    if not sys.platform.startswith("linux") or not hasattr(socket, "TCP_DEFER_ACCEPT"):
        return []
    ports = []
    for fd, port in _listening_tcp_sockets().items():
        if before.get(fd) == port:
            continue
        try:
            sock = socket.socket(fileno=fd)
        except OSError:
            continue
        try:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_DEFER_ACCEPT, int(seconds))
                ports.append(port)
        finally:
            sock.detach()
    return sorted(ports)
