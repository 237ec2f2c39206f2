"""deploy/netns/relay.py, the delaying TCP relay that stands in for a slow link between two routers (no netem on
this kernel): the delays it draws, and on loopback the round trip it adds, the bytes kept whole and in order."""

from __future__ import annotations

import os
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy" / "netns"))
import relay  # noqa: E402
from echo import percentile  # noqa: E402


def test_delays_are_normal_around_the_mean_clipped_and_repeatable():
    d = relay.Delay(1e-3, 0.2e-3, seed=3)
    xs = [d.draw() for _ in range(20000)]
    assert abs(statistics.fmean(xs) - 1e-3) < 0.01e-3
    assert abs(statistics.pstdev(xs) - 0.2e-3) < 0.01e-3
    assert min(xs) >= 0.0 and max(xs) <= 1e-3 + 4 * 0.2e-3
    again = relay.Delay(1e-3, 0.2e-3, seed=3)
    assert [again.draw() for _ in range(5)] == xs[:5]   # a seed repeats the delays
    assert relay.Delay(2e-3, 0.0).draw() == 2e-3
    wide = relay.Delay(1e-3, 1e-3, seed=1)
    assert min(wide.draw() for _ in range(5000)) == 0.0   # clipped at zero, never negative
    with pytest.raises(ValueError):
        relay.Delay(-1e-3, 0.0)
    assert relay.parse_addr("10.1.2.3:7447") == ("10.1.2.3", 7447)
    for bad in ("10.1.2.3", ":7447", "h:x", "h:70000"):
        with pytest.raises(ValueError):
            relay.parse_addr(bad)


def _echo_server():
    srv = socket.create_server(("127.0.0.1", 0))

    def serve():
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

            def one(c=conn):
                with c:
                    while data := c.recv(65536):
                        c.sendall(data)

            threading.Thread(target=one, daemon=True).start()

    threading.Thread(target=serve, daemon=True).start()
    return srv


def _round_trips(port: int, n: int) -> list[float]:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    out = []
    for i in range(n + 10):
        t0 = time.monotonic()
        s.sendall(b"x" * 64)
        got = 0
        while got < 64:
            got += len(s.recv(64 - got))
        if i >= 10:
            out.append(time.monotonic() - t0)
    s.close()
    return out


@pytest.mark.realtime
def test_relay_adds_the_delay_both_ways_and_keeps_the_bytes_whole_and_in_order():
    srv = _echo_server()
    stop, ready = threading.Event(), threading.Event()
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    t = threading.Thread(target=relay.serve, args=(("127.0.0.1", port), srv.getsockname(),
                                                   relay.Delay(1e-3, 0.2e-3, seed=0), stop, ready), daemon=True)
    t.start()
    try:
        assert ready.wait(5)
        direct = _round_trips(srv.getsockname()[1], 100)
        relayed = _round_trips(port, 100)
        added = percentile(relayed, 0.5) - percentile(direct, 0.5)
        # two one-way delays of 1 ms +- 0.2 ms: the median round trip grows by about 2 ms (sleeps never end early)
        assert 1.8e-3 <= added <= 4e-3, (added, percentile(direct, 0.5))
        assert min(relayed) >= 1.0e-3      # no round trip skips the delay
        # 4 MiB of random bytes out and back through the relay (both directions, many chunks): identical
        data = os.urandom(4 << 20)
        s = socket.create_connection(("127.0.0.1", port), timeout=20)
        back = bytearray()

        def read():
            while len(back) < len(data):
                chunk = s.recv(1 << 16)
                if not chunk:
                    break
                back.extend(chunk)

        r = threading.Thread(target=read)
        r.start()
        s.sendall(data)
        r.join(30)
        s.close()
        assert bytes(back) == data
    finally:
        stop.set()
        t.join(5)
        srv.close()
