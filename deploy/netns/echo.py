"""TCP round trips: an echo server, and a probe that measures the round trip of small messages to it.

    python deploy/netns/echo.py serve HOST:PORT
    python deploy/netns/echo.py probe HOST:PORT [--count N] [--size BYTES]   # one JSON line on stdout

deploy/netns/multihost.py runs the server on the plants host and probes it from a controllers host,
once straight over the veth link and once through the delaying relay: the difference is the round
trip that the link adds. Round trips are timed with the monotonic clock after a warm-up of 20.
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import sys
import threading
import time

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from relay import parse_addr  # noqa: E402


def serve(addr: tuple[str, int]) -> None:
    """Echo every byte back on every connection until SIGTERM."""
    srv = socket.create_server(addr, reuse_port=False)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))

    def one(conn):
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    print(f"echo: serving {addr[0]}:{addr[1]}", file=sys.stderr, flush=True)
    while True:
        conn, _ = srv.accept()
        threading.Thread(target=one, args=(conn,), daemon=True).start()


def percentile(values: list[float], q: float) -> float:
    """The ``q`` quantile (0..1) of ``values``, nearest rank."""
    s = sorted(values)
    return s[min(len(s) - 1, max(0, int(round(q * (len(s) - 1)))))]


def probe(addr: tuple[str, int], count: int, size: int, timeout: float = 30.0) -> dict:
    """Round trips [ms] of ``count`` messages of ``size`` bytes: p50, p90, p99, max (after 20 for warm-up)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            s = socket.create_connection(addr, timeout=2)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    s.settimeout(timeout)
    msg = b"x" * size
    rtts = []
    for i in range(count + 20):
        t0 = time.monotonic()
        s.sendall(msg)
        got = 0
        while got < size:
            got += len(s.recv(size - got))
        if i >= 20:
            rtts.append((time.monotonic() - t0) * 1e3)
    s.close()
    return {"count": count, "size": size, "p50_ms": percentile(rtts, 0.5), "p90_ms": percentile(rtts, 0.9),
            "p99_ms": percentile(rtts, 0.99), "max_ms": max(rtts)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="TCP echo server and round-trip probe")
    p.add_argument("mode", choices=("serve", "probe"))
    p.add_argument("addr", metavar="HOST:PORT")
    p.add_argument("--count", type=int, default=500)
    p.add_argument("--size", type=int, default=64)
    a = p.parse_args(argv)
    addr = parse_addr(a.addr)
    if a.mode == "serve":
        serve(addr)
        return 0
    print(json.dumps(probe(addr, a.count, a.size)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
