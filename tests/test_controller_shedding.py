"""A controller serving a run pattern sheds a backlog: while its worker is busy, the Zenoh callback keeps only
the newest raw state of each run; the older ones are counted as skipped, and the newest is the one answered."""

from __future__ import annotations

import time
from types import SimpleNamespace

from svc_util import peer

from controller.config import ControllerConfig
from controller.node import ControllerNode
from pide.scenario import load_scenario
from plant_sim import make_plant
from services import keys, schema
from services.clock import Clock

import stamped  # noqa: E402  (tests/ is on sys.path)

#: slow enough that the newest state (10 ms in the mailbox) is within its deadline (services.deadline)
RATE_SLOW = 20.0


def _sample(key: str, payload: bytes):
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))


def test_a_busy_worker_keeps_only_the_newest_state_of_each_run():
    sc = load_scenario("paper-d2", T=0.2)
    runs = ["fleet/p000", "fleet/p001"]
    plant = make_plant(sc)
    obs = plant.observe()
    node = ControllerNode(peer(), ControllerConfig(runs="fleet/*", backend="exact"))
    answered: list[tuple[str, int]] = []
    node.responder.publish = lambda key, payload: answered.append(  # no bus needed
        (key, schema.decode_control(payload).seq))
    try:
        for run in runs:
            node.intake.accept_meta(run, stamped.encode_meta(run, sc.to_dict(), n=sc.n,
                                                             control_period=sc.control_period, steps=sc.steps,
                                                             mode="realtime", rate_hz=RATE_SLOW))
        node.start()
        with node.responder.compute_lock:                # the worker is busy computing: states pile up behind it
            for seq in range(6):
                for run in runs:
                    node._on_state(_sample(keys.state(run), stamped.encode_state(
                        run, seq, seq * sc.control_period, obs.tau, obs.x, obs.u, u_applied=0.0, last_rtt_ns=-1,
                        send_mono_ns=time.monotonic_ns())))
                time.sleep(0.01)
            # the first state of each run may have reached the worker before it blocked; the rest wait as one
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and len(node.mailbox._raw) < len(runs):
                time.sleep(0.01)
            assert set(node.mailbox._raw) == {keys.state(r) for r in runs}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len([a for a in answered if a[1] == 5]) < len(runs):
            time.sleep(0.01)
        for run in runs:
            ctx = node.runs[run]
            seqs = [s for k, s in answered if k == keys.control(run)]
            assert seqs[-1] == 5                                   # the newest state is answered
            assert ctx.received == 6                               # every state is accounted for ...
            # ... as answered, skipped or expired (the first may have waited past its deadline for the lock)
            assert ctx.answered + ctx.skipped + ctx.expired == 6 and ctx.skipped >= 4
            assert seqs == sorted(seqs) and len(seqs) == ctx.answered
    finally:
        node.close()


def _serving(runs, sc, rate_hz, clock=None):
    node = ControllerNode(peer(), ControllerConfig(runs="fleet/*", backend="exact"), clock=clock)
    answered: list[tuple[str, int]] = []
    node.responder.publish = lambda key, payload: answered.append(  # no bus needed
        (key, schema.decode_control(payload).seq))
    for run in runs:
        node.intake.accept_meta(run, stamped.encode_meta(run, sc.to_dict(), n=sc.n,
                                                         control_period=sc.control_period, steps=sc.steps,
                                                         mode="realtime", rate_hz=rate_hz))
    node.start()
    return node, answered


def _wait(cond, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not cond():
        time.sleep(0.005)
    return cond()


def test_a_state_past_its_deadline_is_not_answered_and_is_counted():
    """200 Hz: a state older than 5 ms when the controller would answer it is dropped (its answer would be shed at
    the plant) and counted ``expired``; a fresh one of the same run is answered. The node's clocks are injected and
    move only when the test moves them, so a state's age is the test's, not the scheduler's."""
    sc = load_scenario("paper-d2", T=0.2)
    obs = make_plant(sc).observe()
    run = "fleet/p000"
    now = [10**12]
    clocks = Clock(mono_ns=lambda: now[0], wall_ns=lambda: 17 * 10**17 + now[0])
    node, answered = _serving([run], sc, 200.0, clock=clocks)
    try:
        def state(seq, age_ns):   # stamped on this host's clocks (the controller can tell its age), age_ns old
            return _sample(keys.state(run), stamped.encode_state(
                run, seq, seq * sc.control_period, obs.tau, obs.x, obs.u, u_applied=0.0, last_rtt_ns=-1,
                send_mono_ns=clocks.mono_ns() - age_ns, send_wall_ns=clocks.wall_ns() - age_ns))

        node._on_state(state(1, 30_000_000))          # published 30 ms ago: expired on arrival
        assert _wait(lambda: node.runs[run].expired == 1)
        node._on_state(state(2, 0))                   # fresh: answered
        assert _wait(lambda: answered == [(keys.control(run), 2)])
        with node.responder.compute_lock:             # fresh on arrival, but it waits 20 ms for the worker
            node._on_state(state(3, 0))
            now[0] += 20_000_000
        assert _wait(lambda: node.runs[run].expired == 2)
        assert answered == [(keys.control(run), 2)]
        assert node.runs[run].counts()["expired"] == 2 and node.runs[run].answered == 1
    finally:
        node.close()
