"""Wire schema, key expressions and session options (no middleware needed)."""

from __future__ import annotations

import argparse
import json
import math
import struct

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from services import keys, schema, wire
from services import pide_pb2 as pb
from services.session import SessionOptions, add_session_args, make_config, options_from_args


def _arrays(n, rng):
    return rng.normal(size=n + 1), rng.normal(size=n + 1), rng.normal(size=(n + 1, n + 1))


@pytest.mark.parametrize("n", [4, 20, 100])
def test_fast_state_encoder_is_byte_identical_to_protobuf(n, rng):
    tau, x, u = _arrays(n, rng)
    fast = schema.encode_state("run-1", 7, 0.035, tau, x, u, u_applied=-1.5, last_rtt_ns=-1,
                               send_mono_ns=123, send_wall_ns=456, final=True)
    ref = pb.State(schema_version=2, run_id="run-1", seq=7, t=0.035, n=n, tau=tau.tolist(), x=x.tolist(),
                   u=u.ravel().tolist(), u_shape=[n + 1, n + 1], send_mono_ns=123, send_wall_ns=456,
                   u_applied=-1.5, x_rms=math.sqrt(float(np.dot(x, x)) / (n + 1)), last_rtt_ns=-1, final=True)
    assert fast == ref.SerializeToString()
    st = schema.decode_state(fast, run_id="run-1", n=n)
    assert (st.seq, st.t, st.n, st.last_rtt_ns, st.final, st.send_wall_ns) == (7, 0.035, n, -1, True, 456)
    np.testing.assert_array_equal(st.tau, tau)
    np.testing.assert_array_equal(st.x, x)
    np.testing.assert_array_equal(st.u, u)
    assert st.u.shape == (n + 1, n + 1)


def test_state_defaults_and_negative_zero_survive(rng):
    tau, x, u = _arrays(4, rng)
    b = schema.encode_state("r", 0, 0.0, tau, x, u, u_applied=-0.0, send_mono_ns=0, send_wall_ns=0)
    st = schema.decode_state(b)
    assert st.seq == 0 and st.t == 0.0 and math.copysign(1.0, st.u_applied) == -1.0 and not st.final


def test_state_encoder_rejects_inconsistent_shapes(rng):
    tau, x, u = _arrays(4, rng)
    with pytest.raises(ValueError, match=r"u must have shape \(5, 5\)"):
        schema.encode_state("r", 0, 0.0, tau, x, u[:, :4])
    with pytest.raises(ValueError, match="tau must have shape"):
        schema.encode_state("r", 0, 0.0, tau[:3], x, u)


def _state_pb(n=4, **over):
    m = n + 1
    d = dict(schema_version=2, run_id="r", seq=3, t=0.1, n=n, tau=[0.5] * m, x=[1.0] * m, u=[0.0] * (m * m),
             u_shape=[m, m])
    d.update(over)
    return pb.State(**d).SerializeToString()


@pytest.mark.parametrize("payload, kw, message", [
    (b"\xff\xff\xff\xff garbage", {}, "is not a pide.v1.State protobuf"),
    (_state_pb(schema_version=1), {}, "schema_version 1, expected 2"),
    (_state_pb(schema_version=0), {}, "schema_version 0"),
    (_state_pb(), {"run_id": "other"}, "run_id 'r', expected 'other'"),
    (_state_pb(), {"n": 20}, "n = 4, this node expects n = 20"),
    (_state_pb(u=[0.0] * 24), {}, "u has 24 values, expected"),
    (_state_pb(x=[1.0] * 4), {}, "tau has 5 and x has 4 values"),
    (_state_pb(u_shape=[25, 1]), {}, r"u_shape \[25, 1\]"),
    (_state_pb(x=[1.0, float("nan"), 1.0, 1.0, 1.0]), {}, "x has 1 non-finite"),
    (_state_pb(tau=[0.5, 0.5, float("inf"), 0.5, 0.5]), {}, "tau has 1 non-finite"),
    (_state_pb(n=0, tau=[1.0], x=[1.0], u=[1.0], u_shape=[1, 1]), {}, "n = 0, must be >= 1"),
])
def test_decode_state_rejects_with_reason(payload, kw, message):
    with pytest.raises(schema.SchemaError, match=message):
        schema.decode_state(payload, **kw)


def test_a_control_payload_is_not_a_state():
    c = schema.encode_control("r", 1, 0.5, "exact")
    with pytest.raises(schema.SchemaError):
        schema.decode_state(c)


def test_control_roundtrip_and_non_finite_rejected():
    b = schema.encode_control("r", 41, -2.5, "exact", compute_ns=9, state_send_mono_ns=5, state_recv_mono_ns=6,
                              t=0.205, gain_solve_ns=0)
    c = schema.decode_control(b, run_id="r")
    assert (c.seq, c.u, c.backend, c.compute_ns, c.state_send_mono_ns, c.t) == (41, -2.5, "exact", 9, 5, 0.205)
    for bad in (float("nan"), float("inf")):
        p = schema.encode_control("r", 1, bad, "exact")
        with pytest.raises(schema.SchemaError, match="U is not finite"):
            schema.decode_control(p)
        assert not math.isfinite(schema.decode_control(p, require_finite=False).u)
    with pytest.raises(schema.SchemaError, match="run_id 'r', expected 'q'"):
        schema.decode_control(b, run_id="q")


def test_meta_event_summary_roundtrip():
    sc = {"name": "x", "functions": {"c": "20*(1-s)"}}
    m = schema.decode_meta(schema.encode_meta("r", sc, n=20, control_period=0.005, steps=3200, mode="lockstep",
                                              versions={"pide": "0.1.0"}, scheme="upwind", domain="D2"))
    assert m.scenario == sc and m.n == 20 and m.steps == 3200 and m.versions == {"pide": "0.1.0"}
    np.testing.assert_array_equal(m.s, np.arange(21) / 20)
    e = schema.decode_event(schema.encode_event("r", "plant", "warning", "fallback_hold", "holding", seq=9, value=0.2))
    assert (e.node, e.level, e.kind, e.seq, e.value) == ("plant", "warning", "fallback_hold", 9, 0.2)
    with pytest.raises(ValueError, match="event level"):
        schema.encode_event("r", "plant", "loud", "k", "t")
    s = schema.decode_summary(schema.encode_summary("r", "plant", "ok", {"pide/r/state": 101}, steps=100,
                                                    stats={"rtt_us": {"p50": 1.0}}))
    assert s.published == {"pide/r/state": 101} and s.steps == 100 and s.stats["rtt_us"]["p50"] == 1.0


def test_file_descriptor_set_decodes_like_a_third_party_client(rng):
    """What Foxglove does: build the message class from the MCAP schema data alone."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.file_descriptor_set())
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    names = {m.name for f in fds.file for m in f.message_type}
    assert {"State", "Control", "RunMeta", "Event", "NodeSummary"} <= names
    State = message_factory.GetMessageClass(pool.FindMessageTypeByName("pide.v1.State"))
    tau, x, u = _arrays(20, rng)
    msg = State.FromString(schema.encode_state("r", 5, 0.025, tau, x, u))
    assert msg.seq == 5 and list(msg.u_shape) == [21, 21]
    np.testing.assert_array_equal(np.array(msg.u).reshape(21, 21), u)


def test_large_state_arrays_are_views_of_the_payload_not_copies(rng):
    tau, x, u = _arrays(100, rng)
    payload = schema.encode_state("r", 1, 0.0, tau, x, u)
    st = schema.decode_state(payload)
    assert len(payload) > 8 * 101 * 103 and len(payload) < 8 * 101 * 103 + 200   # packed doubles
    for arr in (st.tau, st.x, st.u):
        assert not arr.flags.owndata and not arr.flags.writeable and np.shares_memory(arr, np.frombuffer(payload, "u1"))


@pytest.mark.parametrize("n", [4, 100])
def test_both_readers_agree_and_unusual_but_valid_encodings_fall_back(rng, n):
    """Both readers give the same fields; unknown fields and unpacked repeated doubles are valid protobuf."""
    tau, x, u = _arrays(n, rng)
    p = schema.encode_state("r", 3, 0.1, tau, x, u, send_mono_ns=-5, send_wall_ns=2, attempt=3, final=True,
                            last_rtt_ns=-1)
    fast, generic = schema._fast_state_fields(p), schema._generic_state_fields(p, "state")
    assert fast is not None and len(fast) == len(generic)
    for name, a, b in zip(wire.STATE_FIELDS, fast, generic):
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        else:
            assert a == b, name
    fast = schema.decode_state(schema.encode_state("r", 3, 0.1, tau, x, u, send_mono_ns=1, send_wall_ns=2))
    msg = pb.State.FromString(schema.encode_state("r", 3, 0.1, tau, x, u, send_mono_ns=1, send_wall_ns=2))
    # unpacked encoding of "repeated double x = 7" (tag 7, wire type 1, one element at a time) + unknown field 99
    head = msg.SerializeToString()
    msg.ClearField("x")
    unpacked = msg.SerializeToString() + b"".join(b"\x39" + struct.pack("<d", v) for v in x) + b"\x98\x06\x01"
    slow = schema.decode_state(unpacked)
    for name in ("seq", "t", "n", "send_mono_ns", "send_wall_ns", "final"):
        assert getattr(slow, name) == getattr(fast, name)
    np.testing.assert_array_equal(slow.x, x)
    np.testing.assert_array_equal(slow.u, fast.u)
    assert schema.decode_state(head).seq == 3


def test_keys_layout_and_parse():
    assert keys.state("r1") == "pide/r1/state"
    assert keys.shadow("r1", "deeponet") == "pide/r1/shadow/deeponet"
    assert keys.parse("pide/r1/shadow/deeponet") == ("r1", "shadow", "deeponet")
    assert keys.parse("pide/r1/meta") == ("r1", "meta", None)
    assert keys.message_type("pide/r1/end/plant") == "pide.v1.NodeSummary"
    assert keys.message_type("pide/r1/control") == "pide.v1.Control"
    for bad in ("a/b", "x/r1/state", "pide/r1/state/extra", "pide/r1/unknown"):
        with pytest.raises(ValueError, match="not a pide key"):
            keys.parse(bad)
    for bad in ("a//b", "", "has space", "r/state", "_x", "/".join("abcdefghi")):
        with pytest.raises(ValueError, match="invalid run"):
            keys.state(bad)
    with pytest.raises(ValueError, match="invalid run id"):
        keys.check_run("fleet/*")            # a pattern is not a run id
    # run ids of several parts (a fleet) split at the first kind word
    assert keys.state("fleet/p003") == "pide/fleet/p003/state"
    assert keys.parse("pide/fleet/p003/end/plant") == ("fleet/p003", "end", "plant")
    assert keys.parse("pide/fleet/p003/state") == ("fleet/p003", "state", None)
    assert keys.state("fleet/*") == "pide/fleet/*/state"
    with pytest.raises(ValueError, match="no '\\*'"):
        keys.state("fleet/p*")             # Zenoh's '*' stands for a whole part only
    with pytest.raises(ValueError, match="carries no message"):
        keys.message_type("pide/r1/alive/plant")


def test_session_options_validation_and_config(tmp_path):
    with pytest.raises(ValueError, match="invalid Zenoh endpoint 'localhost:7447'"):
        SessionOptions(connect=["localhost:7447"]).validate()
    with pytest.raises(ValueError, match="--listen is not allowed in client mode"):
        SessionOptions(mode="client", listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"]).validate()
    with pytest.raises(ValueError, match="client mode needs --connect"):
        SessionOptions(mode="client").validate()
    with pytest.raises(ValueError, match="no such file"):
        SessionOptions(config_file=str(tmp_path / "missing.json5")).validate()
    cfg = make_config(SessionOptions(listen=["tcp/127.0.0.1:17000"], connect=["tcp/127.0.0.1:17001"]))
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17001"]
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17999"] } }')
    cfg = make_config(SessionOptions(mode="client", config_file=str(f)))
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17999"]
    assert json.loads(make_config(SessionOptions(multicast_scouting=True)).get_json("scouting/multicast/enabled"))
    p = argparse.ArgumentParser()
    add_session_args(p)
    o = SessionOptions(listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"])
    assert options_from_args(p.parse_args(o.to_args())) == o
