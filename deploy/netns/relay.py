"""A TCP relay that delays every byte by a random time each way: a slow link between two routers.

    python deploy/netns/relay.py --listen 127.0.0.1:17000 --to 10.201.1.1:7447 --delay-ms 1 --jitter-ms 0.2

The kernel of the project's machines has no ``netem`` qdisc, so the delay of a link between two
hosts comes from this process, put in front of one router: each chunk read from one side is
written to the other ``delay`` later, with ``delay`` drawn from a normal distribution (mean
``--delay-ms``, standard deviation ``--jitter-ms``, clipped to [0, mean + 4 standard deviations])
and never before the chunk read before it (the byte order of TCP is kept). Both directions are
delayed, so the round trip over the relay grows by about twice the mean. Each accepted connection
gets its own upstream connection and two forwarding pairs of threads; ``time.sleep`` (a
nanosleep) times the writes, which keeps the delay's error at tens of microseconds, where an event
loop's millisecond timers would not.

A cut link shows here as an upstream socket that neither sends nor fails for a while: TCP
retransmits once the link is back. When either side closes, the relay closes the other.
"""

from __future__ import annotations

import argparse
import queue
import random
import signal
import socket
import sys
import threading
import time

CHUNK = 65536


def parse_addr(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); raises ``ValueError`` naming the text."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class Delay:
    """Draws the one-way delays [s]: normal(mean, sd) clipped to [0, mean + 4 sd]; ``seed`` for repeatability."""

    def __init__(self, mean_s: float, sd_s: float, seed: int | None = None):
        if not (mean_s >= 0 and sd_s >= 0):
            raise ValueError(f"delay and jitter must be >= 0 s, got {mean_s}, {sd_s}")
        self.mean_s, self.sd_s = mean_s, sd_s
        self._rng = random.Random(seed)
        self._lock = threading.Lock()

    def draw(self) -> float:
        """One delay [s]."""
        if self.sd_s == 0:
            return self.mean_s
        with self._lock:
            d = self._rng.gauss(self.mean_s, self.sd_s)
        return min(max(d, 0.0), self.mean_s + 4 * self.sd_s)


def _pump(src: socket.socket, dst: socket.socket, delay: Delay, closed: threading.Event) -> None:
    """Forward ``src`` -> ``dst``: a reader stamps each chunk with its due time, a writer sleeps until it."""
    chunks: queue.Queue = queue.Queue()

    def reader():
        last_due = 0.0
        try:
            while True:
                data = src.recv(CHUNK)
                if not data:
                    break
                due = max(time.monotonic() + delay.draw(), last_due)   # in order: never before the previous chunk
                last_due = due
                chunks.put((due, data))
        except OSError:
            pass
        chunks.put((0.0, b""))

    def writer():
        try:
            while True:
                due, data = chunks.get()
                if not data:
                    break
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                dst.sendall(data)
        except OSError:
            pass
        closed.set()
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    for fn in (reader, writer):
        threading.Thread(target=fn, daemon=True).start()


def _serve_one(conn: socket.socket, target: tuple[str, int], delay: Delay) -> None:
    try:
        up = socket.create_connection(target, timeout=10)
    except OSError as exc:
        print(f"relay: cannot connect to {target[0]}:{target[1]}: {exc}", file=sys.stderr, flush=True)
        conn.close()
        return
    up.settimeout(None)
    for s in (conn, up):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    closed = threading.Event()
    _pump(conn, up, delay, closed)
    _pump(up, conn, delay, closed)
    closed.wait()
    time.sleep(0.1)
    conn.close()
    up.close()


def serve(listen: tuple[str, int], target: tuple[str, int], delay: Delay, stop: threading.Event,
          ready: threading.Event | None = None) -> None:
    """Accept on ``listen`` and relay every connection to ``target`` until ``stop`` is set."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(listen)
    srv.listen(16)
    srv.settimeout(0.2)
    if ready is not None:
        ready.set()
    try:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except socket.timeout:
                continue
            threading.Thread(target=_serve_one, args=(conn, target, delay), daemon=True).start()
    finally:
        srv.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="TCP relay with a random delay each way (a slow link)")
    p.add_argument("--listen", required=True, metavar="HOST:PORT", help="where to accept connections")
    p.add_argument("--to", required=True, metavar="HOST:PORT", help="where to relay them")
    p.add_argument("--delay-ms", type=float, default=1.0, help="mean one-way delay [ms] (default: 1)")
    p.add_argument("--jitter-ms", type=float, default=0.2, help="standard deviation of the delay [ms] (default: 0.2)")
    p.add_argument("--seed", type=int, default=None, help="seed of the delays (default: random)")
    a = p.parse_args(argv)
    try:
        listen, target = parse_addr(a.listen), parse_addr(a.to)
        delay = Delay(a.delay_ms / 1e3, a.jitter_ms / 1e3, a.seed)
    except ValueError as exc:
        print(f"relay: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    ready = threading.Event()
    t = threading.Thread(target=serve, args=(listen, target, delay, stop, ready), daemon=True)
    t.start()
    if not ready.wait(5):
        print(f"relay: cannot listen on {a.listen}", file=sys.stderr)
        return 2
    print(f"relay: {a.listen} -> {a.to}, delay {a.delay_ms:g} ms +- {a.jitter_ms:g} ms each way", file=sys.stderr,
          flush=True)
    while t.is_alive() and not stop.wait(0.5):
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
