"""services.latest.LatestSubscriber on real Zenoh sessions (loopback): a busy consumer gets the newest sample of
each key, never a backlog, and its undeclare ends the drain thread."""

from __future__ import annotations

import threading

from svc_util import ep, peer, ports, wait_until

from services.latest import LatestSubscriber


def test_a_busy_consumer_gets_the_newest_per_key_and_no_backlog():
    (p,) = ports(1)
    pub, sub = peer(listen=[ep(p)]), peer(connect=[ep(p)])
    got: list[tuple[str, int, int]] = []
    gate = threading.Event()

    def fn(smp, replaced):
        gate.wait(10)            # busy: everything published meanwhile waits in the ring, bounded
        got.append((str(smp.key_expr), int(smp.payload.to_bytes()), replaced))

    ls = LatestSubscriber(sub, "lt/*", fn, capacity=8, name="test-latest")
    # a plain subscriber of the same session sees each sample when it reaches the session, as the ring does
    arrived = []
    tap = sub.declare_subscriber("lt/*", lambda smp: arrived.append(1) if smp.payload.to_bytes() != b"-1" else None)
    try:
        # (repeated until the subscriber's declaration has reached the publisher's session)
        wait_until(lambda: pub.put("lt/a", b"-1") or ls.drained >= 1, 10, "the first sample to reach the drain")
        for i in range(300):
            pub.put(f"lt/{'abc'[i % 3]}", str(i).encode())
        wait_until(lambda: len(arrived) == 300, 10, "every sample to reach the subscriber's session")
        gate.set()
        wait_until(lambda: {(k, v) for k, v, _ in got} >= {("lt/a", 297), ("lt/b", 298), ("lt/c", 299)}, 10,
                   "the newest sample of every key")
        assert len(got) < 40                     # not 301 calls: the ring (8) and newest-per-key shed the rest
        for key in ("lt/a", "lt/b", "lt/c"):
            vals = [v for k, v, _ in got if k == key]
            assert vals == sorted(vals)          # in order, newest last
        assert ls.drained <= 8 * len(got)       # never more than a ring's worth per round
        assert sum(r for *_, r in got) == ls.replaced
    finally:
        gate.set()
        tap.undeclare()
        ls.undeclare()
        assert not ls._thread.is_alive()
        pub.close()
        sub.close()


def test_batch_mode_hands_one_list_per_round():
    (p,) = ports(1)
    pub, sub = peer(listen=[ep(p)]), peer(connect=[ep(p)])
    rounds: list[list[tuple[str, int]]] = []
    ls = LatestSubscriber(sub, "lb/*", lambda pairs: rounds.append([(str(s.key_expr), r) for s, r in pairs]),
                          capacity=64, batch=True)
    try:
        wait_until(lambda: pub.put("lb/x", b"1") or rounds, 10, "a round")
        assert rounds[0] == [("lb/x", 0)]
    finally:
        ls.undeclare()
        pub.close()
        sub.close()
