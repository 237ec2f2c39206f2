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

import stamped  # noqa: E402  (tests/ is on sys.path)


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
                                                             mode="realtime", rate_hz=200.0))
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
            assert ctx.answered + ctx.skipped == 6 and ctx.skipped >= 4   # ... as answered or skipped
            assert seqs == sorted(seqs) and len(seqs) == ctx.answered
    finally:
        node.close()
