"""Plant and controller nodes on real Zenoh sessions: rejection of bad input, timeouts, the realtime
fallback and recovery when the controller is killed and restarted."""

from __future__ import annotations

import json
import queue
import signal
import time

import numpy as np
import pytest
import zenoh
from svc_util import ep, finish, peer, ports, spawn, wait_until

from pide.scenario import load_scenario
from plant_sim.closed_loop import simulate
from plant_sim.node import PlantNode, PlantSettings
from services import keys, runtime, schema
from services import pide_pb2 as pb
from services.enums import NodeStatus
from services.node import Node

import stamped  # noqa: E402  (tests/ is on sys.path)


class _Law:
    """A fixed linear law U = 0.3 x(s_10) - 0.1 x(1): deterministic, easy to evaluate twice."""

    name = "law"
    n = 20

    def control(self, tau, x, u):
        return 0.3 * x[10] - 0.1 * x[-1]


def test_plant_applies_only_finite_controls_answering_its_seq():
    """For every state the responder first sends a NaN U, garbage, an answer to the next seq, a control of
    another run, then the right one: the trajectory must equal the in-process loop under the same law."""
    run = "pl-a"
    p_plant, = ports(1)
    sc = load_scenario("paper-d2", T=0.1)  # 20 steps
    K = sc.steps
    node = PlantNode(peer(listen=[ep(p_plant)]), sc, run, PlantSettings(timeout_s=5.0))
    resp = peer(connect=[ep(p_plant)])
    law = _Law()
    try:
        node.start()
        pub = resp.declare_publisher(keys.control(run), congestion_control=zenoh.CongestionControl.BLOCK)

        def answer(smp):
            st = schema.decode_state(smp.payload.to_bytes())
            if st.final:
                return
            pub.put(stamped.encode_control(run, st.seq, float("nan"), "law"))
            pub.put(b"\x08\x01\x12garbage")
            pub.put(stamped.encode_control(run, st.seq + 1, 123.0, "law"))
            pub.put(stamped.encode_control("other-run", st.seq, 77.0, "law"))
            pub.put(stamped.encode_control(run, st.seq, law.control(st.tau, st.x, st.u), "law"))

        sub = resp.declare_subscriber(keys.state(run), zenoh.handlers.Callback(answer, indirect=False))
        wait_until(lambda: pub.matching_status.matching, 10, "the plant's control subscriber")
        state_pub = node.publisher(keys.state(run))
        wait_until(lambda: state_pub.matching_status.matching, 10, "the responder's state subscriber")
        res = node.run_loop()
        out = res.summary
        sub.undeclare()
    finally:
        resp.close()
        node.close()
    assert res.status is NodeStatus.OK and out["steps"] == K
    assert out["rejected_controls"] == 4 * K  # NaN, garbage, other run, and the answer to the next seq
    reasons = {r: d["count"] for r, d in out["events"]["rejected_control"]["reasons"].items()}
    assert reasons == {"non-finite": K, "not protobuf": K, "other run": K, "future seq": K}, reasons
    ref = simulate(sc, law)
    np.testing.assert_array_equal(np.array(node.U_applied), ref.U)
    np.testing.assert_array_equal(node.plant.observe().x, ref.x[-1])


def test_plant_lockstep_times_out_with_an_error_status():
    run = "pl-b"
    (port,) = ports(1)
    sc = load_scenario("paper-d2", T=0.05)
    node = PlantNode(peer(listen=[ep(port)]), sc, run, PlantSettings(timeout_s=0.3))
    try:
        node.start()
        t0 = time.monotonic()
        res = node.run_loop()
        assert 0.25 < time.monotonic() - t0 < 3.0
    finally:
        node.close()
    assert res.status is NodeStatus.TIMEOUT and res.reason.startswith("no valid control for seq 0 within 0.3 s")
    assert res.summary["steps"] == 0


def test_plant_rejects_bad_options():
    with pytest.raises(ValueError, match="plant mode must be"):
        PlantSettings(mode="fast").validate()
    with pytest.raises(ValueError, match="--rate must be a positive"):
        PlantSettings(mode="realtime", rate_hz=0.0).validate()


def _f64(values) -> bytes:
    return np.asarray(values, dtype="<f8").tobytes()


def _state_pb(run, seq, n, **over):
    m = n + 1
    d = dict(schema_version=3, run_id=run, seq=seq, t=seq * 0.005, n=n, tau=[0.5] * m, x=[1.0] * m,
             u=[0.0] * (m * m), u_shape=[m, m])
    d.update(over)
    for k in ("tau", "x", "u"):
        d[k] = _f64(d[k])
    return pb.State(**d).SerializeToString()


@pytest.mark.slow
def test_controller_rejects_malformed_and_out_of_domain_states_and_keeps_serving(tmp_path):
    run = "ctl-a"
    p_ctl, p_me = ports(2)
    sc = load_scenario("paper-d2", T=1.0)
    n = sc.n
    ctl = spawn(["controller", "--run", run, "--backend", "exact", "--exit-on-end", "--listen", ep(p_ctl)],
                tmp_path / "ctl.log")
    bus = Node(peer(listen=[ep(p_me)], connect=[ep(p_ctl)]), "plant", log=runtime.setup_logging("plant"))
    controls, events = queue.SimpleQueue(), queue.SimpleQueue()
    meta = stamped.encode_meta(run, sc.to_dict(), n=n, control_period=sc.control_period, steps=sc.steps,
                               mode="lockstep", scheme=sc.scheme, domain=sc.domain, instance=bus.instance)
    try:
        bus.queryable(keys.meta(run), lambda q: q.reply(keys.meta(run), meta))
        bus.subscribe(keys.control(run), lambda smp: controls.put(schema.decode_control(smp.payload.to_bytes())))
        bus.subscribe(keys.event(run, "controller"),
                      lambda smp: events.put(schema.decode_event(smp.payload.to_bytes())))
        bus.declare_alive(run)
        assert not bus.wait_for(run, ["controller"], 60), (tmp_path / "ctl.log").read_text()
        tau = sc.tau_samples()
        m = n + 1
        bad = [
            (b"\x00\x01garbage", "not a pide.v1.State protobuf"),
            (_state_pb(run, 1, n, schema_version=1), "schema_version 1, expected 3"),
            (_state_pb(run, 2, 10), "n = 10, this node expects n = 20"),
            (_state_pb(run, 3, n, x=[1.0] * 20 + [float("nan")]), "x has 1 non-finite"),
            (_state_pb(run, 4, n, u=[0.0] * (m * m - 1)), "u has 440 values"),
            (_state_pb(run, 5, n, tau=(-tau).tolist()), "rejected by backend exact"),
            (_state_pb("other", 6, n), "run_id 'other', expected 'ctl-a'"),
        ]
        for payload, reason in bad:
            bus.put(keys.state(run), payload)
            e = events.get(timeout=10)
            while e.kind == "gains":
                e = events.get(timeout=10)
            assert e.kind == "rejected_state" and reason in e.text, (reason, e.text)
        assert controls.empty()
        rng = np.random.default_rng(3)
        x, u = rng.normal(size=m), rng.normal(size=(m, m))
        bus.put(keys.state(run), stamped.encode_state(run, 7, 0.035, tau, x, u))
        c = controls.get(timeout=10)
        from controller.backends import make_backend
        from controller.options import backend_options

        assert c.seq == 7 and c.backend == "exact"
        assert c.u == make_backend("exact", **backend_options("exact", sc)).control(tau, x, u)
        bus.end(run, NodeStatus.OK)
        assert finish(ctl, 20) == 0
    finally:
        bus.close()
        if ctl.poll() is None:
            ctl.kill()
    summary = json.loads((tmp_path / "ctl.log").read_text().strip().splitlines()[-1])
    assert summary["rejected"] == len(bad) and summary["answered"] == 1
    assert "rejected by backend exact" in (tmp_path / "ctl.log").read_text()


@pytest.mark.parametrize("args, message", [
    (["plant", "--scenario", "nonesuch"], "neither a preset"),
    (["plant", "--run", "a b"], "invalid run id 'a b'"),
    (["plant", "--run", "a/state"], "'state' is a key kind"),
    (["plant", "--connect", "localhost:7447"], "invalid Zenoh endpoint 'localhost:7447'"),
    (["controller", "--backend", "nonesuch"], "unknown backend"),
    (["controller", "--backend", "exact", "--shadow", "exact"], "same backend"),
    (["recorder", "--run", "x y"], "invalid run id 'x y'"),
    (["recorder", "--out", "/proc/no/such/dir/x.mcap"],
     "cannot create the directory of the recording /proc/no/such/dir/x.mcap"),
    (["plant", "--mode", "realtime", "--rate", "-5", "--wait-for", ""], "--rate must be a positive"),
])
@pytest.mark.slow
def test_nodes_refuse_bad_options_with_a_clear_message(args, message):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "pide_cli", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and message in r.stderr, (r.returncode, r.stderr)


@pytest.mark.slow
def test_lockstep_survives_a_controller_restart_and_still_equals_simulate(tmp_path):
    run = "ls-restart"
    p_c1, p_c2, p_plant = ports(3)
    T = 16.0  # 3200 steps: most of a second or more of run to kill the controller in (lockstep: 3700-4400 steps/s)
    ctl_args = ["controller", "--run", run, "--backend", "exact", "--exit-on-end"]
    c1 = spawn(ctl_args + ["--listen", ep(p_c1)], tmp_path / "c1.log")
    plant = spawn(["plant", "--run", run, "--scenario", "paper-d2", "--T", str(T), "--timeout", "30",
                   "--republish", "0.5", "--json", "--listen", ep(p_plant), "--connect", ep(p_c1),
                   "--connect", ep(p_c2)], tmp_path / "plant.log")
    c2 = None
    try:
        wait_until(lambda: "mode=lockstep" in (tmp_path / "plant.log").read_text(), 60, "the plant to start")
        c1.send_signal(signal.SIGKILL)  # mid-run (the run takes well over the time to get here)
        c1.wait(timeout=10)
        c2 = spawn(ctl_args + ["--listen", ep(p_c2)], tmp_path / "c2.log")
        rc = finish(plant, 90)
        assert finish(c2, 20) == 0
    finally:
        for p in (c1, c2, plant):
            if p is not None and p.poll() is None:
                p.kill()
    text = (tmp_path / "plant.log").read_text()
    assert rc == 0, text
    out = json.loads(text.strip().splitlines()[-1])
    K = int(round(T / 0.005))
    assert out["status"] == "ok" and out["steps"] == K
    if out["republished"] == 0:
        pytest.skip("the run finished before the controller was killed (machine too fast for this test)")
    assert "[republish]" in text
    assert out["published"][keys.state(run)] == K + 1 + out["republished"]
    from controller.backends import make_backend
    from controller.options import backend_options

    sc = load_scenario("paper-d2", T=T)
    ref = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    assert abs(out["final_x_norm"] - float(ref.x_norm()[-1])) < 1e-12
