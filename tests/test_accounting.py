"""Loss accounting: the run's data against every producer instance's summary; events counted apart.

A recorder fed real messages through :meth:`recorder.node.Recorder.handle` (the path a Zenoh sample takes),
with liveliness changes as the node's watcher queues them: two controller replicas (instances of one node)
each send their own summary, and an event published before the recorder existed is not a lost recording.
"""

from __future__ import annotations

import time

import msg_util as mu
from svc_util import ep, peer, ports

from recorder.accounting import loss
from recorder.mcapfile import read_run
from recorder.node import Recorder
from services import keys, schema

RUN = "acc"
K = 20


def _summary(node: str, instance: str, published: dict) -> bytes:
    return schema.encode_summary(RUN, node, "ok", published, send_mono_ns=time.monotonic_ns(), send_wall_ns=mu.WALL0,
                                 instance=instance)


def test_loss_sums_every_summary_and_counts_events_apart():
    a = {keys.control(RUN): 12, keys.event(RUN, "controller"): 1}
    b = {keys.control(RUN): 8}
    acc = loss([a, b], {keys.control(RUN): 20})
    assert acc["published"][keys.control(RUN)] == 20 and acc["lost_total"] == 0 and acc["lost_events"] == 1
    acc = loss([a, b], {keys.control(RUN): 19, keys.event(RUN, "controller"): 1})
    assert acc["lost_total"] == 1 and acc["lost_events"] == 0
    assert loss([a], {keys.control(RUN): 20}, ["controller (instance b)"])["lost_total"] is None


def _recorder(tmp_path):
    (port,) = ports(1)
    return Recorder(peer(listen=[ep(port)]), RUN, tmp_path / "acc.mcap")


def _run_data(rec):
    """meta, K+1 states, K controls answered by the replica named for each seq."""
    t = mu.WALL0 + 1000
    rec.handle((keys.meta(RUN), mu.meta(RUN, T=K * 0.005, mode="lockstep"), t))
    for k in range(K + 1):
        rec.handle((keys.state(RUN), mu.state(RUN, k, [0.1] * 21), t + 10 * k))
        if k < K:
            rec.handle((keys.control(RUN), mu.control(RUN, k, 0.01 * k), t + 10 * k + 5))


def test_two_replicas_each_count_and_a_missing_replica_summary_makes_the_loss_unknown(tmp_path):
    rec = _recorder(tmp_path)
    try:
        for who in (("controller", "b3"), ("controller", "c3"), ("plant", "p1")):
            rec.handle(("@alive", who, True))
        _run_data(rec)
        rec.handle((keys.end(RUN, "plant"), _summary("plant", "p1", {keys.state(RUN): K + 1, keys.meta(RUN): 1}),
                    mu.WALL0 + 10**6))
        # replica b3 joined its group before the recorder existed: its hand-over event never reached the file
        rec.handle((keys.end(RUN, "controller"),
                    _summary("controller", "b3", {keys.control(RUN): 12, keys.event(RUN, "controller"): 1}),
                    mu.WALL0 + 10**6 + 1))
        partial = rec.counts()
        assert partial["lost_total"] is None and partial["summaries_missing"] == ["controller (instance c3)"]
        rec.handle((keys.end(RUN, "controller"), _summary("controller", "c3", {keys.control(RUN): 8}),
                    mu.WALL0 + 10**6 + 2))
        c = rec.counts()
        assert c["published"][keys.control(RUN)] == 20 and c["lost_total"] == 0 and c["lost_events"] == 1
        assert c["summaries_missing"] == []
        res = rec.finish("test")
    finally:
        rec.close()
    assert res["lost_total"] == 0
    assert read_run(tmp_path / "acc.mcap").topics()[keys.end(RUN, "controller")] == 2   # both replicas' summaries
