"""A rogue peer sends crafted messages of every type while a run goes on: the run ends ok, equal to the in-process
loop, and its file is complete and holds nothing a consumer would refuse.

The crafted messages are the ones that used to get through or kill a node: negative and huge timestamps (the MCAP
publish time is unsigned), NaN and infinities, a State of another grid size or with the other delay state, a
second RunMeta of another run, events without a kind, summaries with NaN statistics or from another plant
instance, controls answering seqs that were never published.
"""

from __future__ import annotations

import json
import math
import threading
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from svc_util import ep, finish, peer, ports, spawn, wait_until

from controller.backends import make_backend
from controller.options import backend_options
from pide.scenario import load_scenario
from plant_sim.closed_loop import simulate
from recorder.mcapfile import read_run
from services import keys, schema
from services import pide_pb2 as pb
from services.enums import NodeName

import stamped  # noqa: E402  (tests/ is on sys.path)

U64 = (1 << 64) - 1


def _f64(a) -> bytes:
    return np.asarray(a, dtype="<f8").tobytes()


def crafted(run: str, n: int = 20) -> list[tuple[str, bytes]]:
    """One payload per crafted case: every message type, values no consumer accepts."""
    m = n + 1
    now = time.time_ns()
    good_state = dict(schema_version=3, run_id=run, seq=2, t=0.01, n=n, tau=_f64(np.full(m, 0.3)), x=_f64(np.zeros(m)),
                      u=_f64(np.zeros(m * m)), u_shape=[m, m], send_mono_ns=1, send_wall_ns=now)

    def state(**over):
        return pb.State(**{**good_state, **over}).SerializeToString()

    def control(**over):
        d = dict(schema_version=3, run_id=run, seq=1, u=0.5, backend="exact", send_mono_ns=1, send_wall_ns=now)
        return pb.Control(**{**d, **over}).SerializeToString()

    def event(**over):
        d = dict(schema_version=3, run_id=run, node="plant", level="info", kind="k", text="t", reason="r",
                 send_wall_ns=now)
        return pb.Event(**{**d, **over}).SerializeToString()

    def summary(**over):
        d = dict(schema_version=3, run_id=run, node="plant", status="ok", send_wall_ns=now)
        return pb.NodeSummary(**{**d, **over}).SerializeToString()

    sc = load_scenario("paper-d2", T=99.0)
    return [
        (keys.state(run), state(send_wall_ns=-5)),
        (keys.state(run), state(send_mono_ns=-1)),
        (keys.state(run), state(x=_f64([math.nan] * m))),
        (keys.state(run), state(t=math.inf)),
        (keys.state(run), state(n=4, tau=_f64([0.3] * 5), x=_f64([0.0] * 5), u=_f64([0.0] * 25), u_shape=[5, 5])),
        (keys.state(run), state(u=b"", u_shape=[], history=_f64([0.0] * 50), history_dt=0.01)),
        (keys.state(run), state(u_applied=math.nan)),
        (keys.state(run), b"\xff" * 64),
        (keys.control(run), control(u=math.nan)),
        (keys.control(run), control(send_wall_ns=-1)),
        (keys.control(run), control(seq=10**9)),                                          # past the run's end
        (keys.control(run), control(backend="bad name")),
        (keys.shadow(run, "zero"), control(u=math.inf, shadow=True)),
        (keys.meta(run), stamped.encode_meta(run, sc.to_dict(), n=20, control_period=sc.control_period,
                                             steps=sc.steps, mode="lockstep")),           # another run: T = 99
        (keys.meta(run), stamped.encode_meta(run, sc.to_dict(), n=20, control_period=sc.control_period,
                                             steps=sc.steps, mode="lockstep", start_wall_ns=0) + b"\x70\x01"),
        (keys.event(run, "plant"), event(kind="")),
        (keys.event(run, "plant"), event(value=math.nan)),
        (keys.event(run, "plant"), event(send_wall_ns=-7)),
        (keys.event(run, "controller"), event(node="plant")),                               # node not its key's
        (keys.end(run, "plant"), summary(stats_json='{"x": NaN}')),
        (keys.end(run, "plant"), summary(final_x_norm=math.inf)),
        (keys.end(run, "plant"), stamped.encode_summary(run, NodeName.PLANT, "ok", {}, instance="forged-0")),
        (keys.end(run, "recorder"), summary(node="recorder", send_wall_ns=U64 >> 1, status="exploded")),
    ]


def _consumer_accepts_everything_in(path, run: str) -> dict:
    """Re-validate every recorded message of the run as its consumer would; return counts per kind."""
    log = read_run(path)
    assert log.complete and not log.damaged_chunks, log.error
    meta_recs = log.of_kind("meta")
    assert meta_recs
    meta = schema.decode_meta(meta_recs[0].data, run_id=run)
    # a RunMeta may be recorded again (the same run), never one that describes another run
    assert all(meta.differences(schema.decode_meta(r.data)) == [] for r in meta_recs)
    counts: dict[str, int] = {}
    for rec in log.records:
        if rec.topic.endswith("/_rejected") or not rec.topic.startswith("pide/"):
            continue
        _, kind, detail = keys.parse(rec.topic)
        msg = schema.decode_any(keys.message_type(rec.topic), rec.data, meta=meta)
        assert msg.run_id == run and rec.publish_time >= 0 and rec.log_time >= 0
        if kind in ("event", "end"):
            assert msg.node == detail
        if kind == "end" and detail == "plant":
            assert msg.instance == meta.instance
        counts[kind] = counts.get(kind, 0) + 1
    return counts


@pytest.mark.slow
def test_a_run_under_a_rogue_peer_ends_ok_equal_to_the_in_process_loop(tmp_path):
    run = "rogue-a"
    p_rec, p_ctl, p_plant, p_rogue = ports(4)
    out = tmp_path / "r.mcap"
    T = "4.0"
    # the rogue listens first and every node connects to it as it opens: its links are up before the plant's first
    # step (a rogue that connected out would wait on its retry back-off, and a fast lockstep run can end before it)
    rogue = peer(listen=[ep(p_rogue)])
    rec = spawn(["recorder", "--run", run, "--out", str(out), "--exit-on-end", "--listen", ep(p_rec),
                 "--connect", ep(p_rogue)], tmp_path / "rec.log")
    ctl = spawn(["controller", "--run", run, "--exit-on-end", "--listen", ep(p_ctl), "--connect", ep(p_rec),
                 "--connect", ep(p_rogue)], tmp_path / "ctl.log")
    plant = spawn(["plant", "--run", run, "--T", T, "--json", "--wait-for", "controller,recorder",
                   "--listen", ep(p_plant), "--connect", ep(p_rec), "--connect", ep(p_ctl), "--connect", ep(p_rogue)],
                  tmp_path / "plant.log")
    cases = crafted(run)
    pubs = {key: rogue.declare_publisher(key) for key, _ in cases}
    stop = threading.Event()
    sent = [0]

    def attack():
        while not stop.is_set():
            for key, payload in cases:
                pubs[key].put(payload)
                sent[0] += 1
            time.sleep(0.02)     # ~1150 crafted messages/s: every case dozens of times over the run

    try:
        wait_until(lambda: "mode=lockstep" in (tmp_path / "plant.log").read_text(), 60, "the plant to start")
        wait_until(lambda: len(list(rogue.info.peers_zid())) >= 3, 30, "the rogue linked to the three nodes")
        th = threading.Thread(target=attack, daemon=True)
        th.start()
        assert finish(plant, 90) == 0, (tmp_path / "plant.log").read_text()[-2000:]
        stop.set()
        th.join(5)
        assert finish(ctl, 20) == 0, (tmp_path / "ctl.log").read_text()[-2000:]
        assert finish(rec, 30) == 0, (tmp_path / "rec.log").read_text()[-2000:]
    finally:
        stop.set()
        rogue.close()
        for p in (plant, ctl, rec):
            if p.poll() is None:
                p.kill()
    assert sent[0] >= len(cases)
    plant_out = json.loads((tmp_path / "plant.log").read_text().strip().splitlines()[-1])
    assert plant_out["status"] == "ok" and plant_out["steps"] == 800
    counts = _consumer_accepts_everything_in(out, run)
    assert counts["state"] == 801 and counts["control"] == 800
    rc = json.loads(read_run(out).metadata["pide.recorder"]["counts"])
    assert rc["rejected"] > 0 and rc["lost_total"] == 0, (rc, sent[0])
    # nothing the rogue sent was applied: the trajectory is the in-process loop's, bit for bit
    sc = load_scenario("paper-d2", T=float(T))
    sim = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    X = np.array([s.x for s in read_run(out).states()])
    assert np.array_equal(X, sim.x)


@pytest.fixture(scope="module")
def one_session():
    s = peer()
    yield s
    s.close()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(st.data())
@pytest.mark.slow
def test_any_message_through_the_recorder_reaches_the_file_only_if_a_consumer_accepts_it(tmp_path_factory,
                                                                                       one_session, data):
    """Property: generated protobuf messages of every type with extreme field values, pushed through the
    recorder's own handler into a real MCAP file: never an exception, and the file holds only accepted ones."""
    from recorder.node import Recorder

    run = "prop"
    d = tmp_path_factory.mktemp("rec")
    rec = Recorder(one_session, run, d / "p.mcap")     # its session is shared: the recorder is not closed here
    ints = st.one_of(st.integers(-(1 << 63), (1 << 63) - 1), st.sampled_from([0, -1, 1, (1 << 63) - 1]))
    floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
    try:
        sc = load_scenario("paper-d2", T=0.5)
        rec.handle((keys.meta(run), stamped.encode_meta(run, sc.to_dict(), n=20, control_period=sc.control_period,
                                                        steps=sc.steps, mode="lockstep", instance="plant-1"), 1))
        for _ in range(data.draw(st.integers(1, 6))):
            kind = data.draw(st.sampled_from(["state", "control", "event", "end", "meta"]))
            if kind == "state":
                m = data.draw(st.sampled_from([21, 5]))
                hist = data.draw(st.booleans())
                vals = data.draw(st.lists(floats, min_size=1, max_size=3))
                d_ = dict(schema_version=data.draw(st.sampled_from([3, 2, 0])), run_id=run, seq=data.draw(
                    st.integers(0, U64)), t=data.draw(floats), n=m - 1, tau=_f64(np.full(m, 0.3)),
                    x=_f64((vals * m)[:m]), send_mono_ns=data.draw(ints), send_wall_ns=data.draw(ints),
                    u_applied=data.draw(floats), last_rtt_ns=data.draw(ints))
                if hist:
                    d_.update(history=_f64(np.zeros(data.draw(st.integers(0, 120)))), history_dt=data.draw(floats))
                else:
                    d_.update(u=_f64(np.zeros(m * m)), u_shape=[m, m])
                payload, key = pb.State(**d_).SerializeToString(), keys.state(run)
            elif kind == "control":
                payload = pb.Control(schema_version=3, run_id=run, seq=data.draw(st.integers(0, U64)),
                                     u=data.draw(floats), backend=data.draw(st.sampled_from(["exact", "", "a b"])),
                                     send_wall_ns=data.draw(ints), compute_ns=data.draw(ints),
                                     t=data.draw(floats)).SerializeToString()
                key = keys.control(run)
            elif kind == "event":
                payload = pb.Event(schema_version=3, run_id=run, node=data.draw(st.sampled_from(["plant", "x y"])),
                                   level=data.draw(st.sampled_from(["info", "loud"])),
                                   kind=data.draw(st.sampled_from(["k", ""])), reason=data.draw(st.text(max_size=3)),
                                   value=data.draw(floats), send_wall_ns=data.draw(ints)).SerializeToString()
                key = keys.event(run, "plant")
            elif kind == "end":
                payload = pb.NodeSummary(schema_version=3, run_id=run, node="plant", status=data.draw(
                    st.sampled_from(["ok", "diverged", "bad"])), final_x_norm=data.draw(floats),
                    stats_json=data.draw(st.sampled_from(["{}", '{"a": NaN}', "[1]", '{"b": 1e999}'])),
                    instance=data.draw(st.sampled_from(["plant-1", "other", ""])),
                    send_wall_ns=data.draw(ints)).SerializeToString()
                key = keys.end(run, "plant")
            else:
                payload = stamped.encode_meta(run, sc.to_dict(), n=20, control_period=sc.control_period,
                                              steps=data.draw(st.sampled_from([sc.steps, 7])), mode="lockstep",
                                              instance="plant-1")
                key = keys.meta(run)
            rec.handle((key, payload, data.draw(st.integers(0, (1 << 63) - 1))))
        rec.finish("test")
    finally:
        rec.mcap.finish()
    _consumer_accepts_everything_in(d / "p.mcap", run)
