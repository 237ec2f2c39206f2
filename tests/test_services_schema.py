"""Wire schema, key expressions and session options (no middleware needed)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from pide.delay_state import DelayStateKind, OutletHistory
from pide.scenario import load_scenario
from pide_cli.session_args import add_session_args, options_from_args, session_argv
from services import keys, schema
from services import pide_pb2 as pb
from services.enums import Reason
from services.session import SessionOptions, make_config

import stamped  # noqa: E402  (tests/ is on sys.path)


def _arrays(n, rng):
    return rng.normal(size=n + 1), rng.normal(size=n + 1), rng.normal(size=(n + 1, n + 1))


def _f64(a) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _v2_state_class():
    """pide.v1.State as schema version 2 declared it (arrays as packed ``repeated double``), built like a
    third-party client would from that .proto: the bytes of both versions must be the same on the wire."""
    fdp = descriptor_pb2.FileDescriptorProto()
    pb.DESCRIPTOR.CopyToProto(fdp)
    fdp.name, fdp.package = "pide_v2_test.proto", "pide.v2test"
    del fdp.message_type[1:]
    state = fdp.message_type[0]
    for f in state.field:
        if f.name in ("tau", "x", "u"):
            field_proto = descriptor_pb2.FieldDescriptorProto
            f.type, f.label = field_proto.TYPE_DOUBLE, field_proto.LABEL_REPEATED
            f.options.packed = True
    keep = [f for f in state.field if f.number <= 16]
    del state.field[:]
    state.field.extend(keep)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("pide.v2test.State"))


@pytest.mark.parametrize("n", [4, 20, 100])
def test_state_round_trip_and_the_arrays_are_raw_little_endian_bytes(n, rng):
    tau, x, u = _arrays(n, rng)
    p = stamped.encode_state("run-1", 7, 0.035, tau, x, u, u_applied=-1.5, last_rtt_ns=-1,
                             send_mono_ns=123, send_wall_ns=456, final=True)
    msg = pb.State.FromString(p)
    assert msg.schema_version == schema.SCHEMA_VERSION == 3
    assert (msg.tau, msg.x, msg.u) == (_f64(tau), _f64(x), _f64(u)) and list(msg.u_shape) == [n + 1, n + 1]
    assert msg.x_rms == math.sqrt(float(np.dot(x, x)) / (n + 1)) and not msg.history
    st = schema.decode_state(p, run_id="run-1", n=n)
    assert (st.seq, st.t, st.n, st.last_rtt_ns, st.final, st.send_wall_ns) == (7, 0.035, n, -1, True, 456)
    np.testing.assert_array_equal(st.tau, tau)
    np.testing.assert_array_equal(st.x, x)
    np.testing.assert_array_equal(st.u, u)
    assert st.u.shape == (n + 1, n + 1) and st.history is None and st.delay is st.u


def test_a_version_2_state_payload_decodes_unchanged(rng):
    """Recordings of schema 2 (packed repeated doubles) are read by version 3: the same bytes on the wire."""
    tau, x, u = _arrays(20, rng)
    V2 = _v2_state_class()
    old = V2(schema_version=2, run_id="r", seq=3, t=0.015, n=20, tau=tau.tolist(), x=x.tolist(),
             u=u.ravel().tolist(), u_shape=[21, 21], send_mono_ns=5, send_wall_ns=6).SerializeToString()
    st = schema.decode_state(old, run_id="r", n=20)
    assert st.schema_version == 2 and st.seq == 3 and st.history is None
    np.testing.assert_array_equal(st.u, u)
    np.testing.assert_array_equal(st.tau, tau)
    # and the other way: a version-3 payload is a valid version-2 message for a client built from the old .proto
    back = V2.FromString(stamped.encode_state("r", 3, 0.015, tau, x, u))
    np.testing.assert_array_equal(np.array(back.u).reshape(21, 21), u)


def test_state_with_an_outlet_history_round_trips(rng):
    tau, x, _ = _arrays(20, rng)
    y = rng.normal(size=141)
    p = stamped.encode_state("r", 9, 0.7, tau, x, OutletHistory(y, 0.005))
    msg = pb.State.FromString(p)
    assert not msg.u and not msg.u_shape and msg.history == _f64(y) and msg.history_dt == 0.005
    assert msg.history_t0 == pytest.approx(0.7 - 140 * 0.005)
    st = schema.decode_state(p)
    assert st.u is None and st.delay_kind is DelayStateKind.HISTORY and st.delay is st.history
    np.testing.assert_array_equal(st.history.y, y)
    assert st.history.dt == 0.005 and len(p) < 8 * (2 * 21 + 141) + 120     # O(n + H) bytes, no (n+1)^2 grid


def test_state_defaults_and_negative_zero_survive(rng):
    tau, x, u = _arrays(4, rng)
    b = stamped.encode_state("r", 0, 0.0, tau, x, u, u_applied=-0.0, send_mono_ns=0, send_wall_ns=0)
    st = schema.decode_state(b)
    assert st.seq == 0 and st.t == 0.0 and math.copysign(1.0, st.u_applied) == -1.0 and not st.final


def test_state_encoder_rejects_inconsistent_shapes_and_negative_times(rng):
    tau, x, u = _arrays(4, rng)
    with pytest.raises(ValueError, match=r"u must have shape \(5, 5\)"):
        stamped.encode_state("r", 0, 0.0, tau, x, u[:, :4])
    with pytest.raises(ValueError, match="tau must have shape"):
        stamped.encode_state("r", 0, 0.0, tau[:3], x, u)
    with pytest.raises(ValueError, match="send times must be >= 0"):
        schema.encode_state("r", 0, 0.0, tau, x, u, send_mono_ns=-1, send_wall_ns=0)


def _state_pb(n=4, **over):
    m = n + 1
    d = dict(schema_version=3, run_id="r", seq=3, t=0.1, n=n, tau=_f64([0.5] * m), x=_f64([1.0] * m),
             u=_f64([0.0] * (m * m)), u_shape=[m, m], send_mono_ns=1, send_wall_ns=2)
    d.update(over)
    return pb.State(**d).SerializeToString()


@pytest.mark.parametrize("payload, kw, message, reason", [
    (b"\xff\xff\xff\xff garbage", {}, "is not a pide.v1.State protobuf", Reason.NOT_PROTOBUF),
    (_state_pb(schema_version=1), {}, "schema_version 1, expected 3", Reason.SCHEMA_VERSION),
    (_state_pb(schema_version=0), {}, "schema_version 0", Reason.SCHEMA_VERSION),
    (_state_pb(), {"run_id": "other"}, "run_id 'r', expected 'other'", Reason.OTHER_RUN),
    (_state_pb(), {"n": 20}, "n = 4, this node expects n = 20", Reason.GRID_SIZE),
    (_state_pb(u=_f64([0.0] * 24)), {}, "u has 24 values, expected", Reason.ARRAY_SIZE),
    (_state_pb(u=b"\x00" * 7), {}, "u has 7 bytes, not a whole number", Reason.ARRAY_SIZE),
    (_state_pb(x=_f64([1.0] * 4)), {}, "tau has 5 and x has 4 values", Reason.ARRAY_SIZE),
    (_state_pb(u_shape=[25, 1]), {}, r"u_shape \[25, 1\]", Reason.ARRAY_SIZE),
    (_state_pb(x=_f64([1.0, float("nan"), 1.0, 1.0, 1.0])), {}, "x has 1 non-finite", Reason.NON_FINITE),
    (_state_pb(tau=_f64([0.5, 0.5, float("inf"), 0.5, 0.5])), {}, "tau has 1 non-finite", Reason.NON_FINITE),
    (_state_pb(u_applied=float("nan")), {}, "u_applied is not finite", Reason.NON_FINITE),
    (_state_pb(n=0, tau=_f64([1.0]), x=_f64([1.0]), u=_f64([1.0]), u_shape=[1, 1]), {}, "n = 0, must be >= 1",
     Reason.GRID_SIZE),
    (_state_pb(send_wall_ns=-5), {}, "send_wall_ns = -5 is negative", Reason.OUT_OF_RANGE),
    (_state_pb(send_mono_ns=-1), {}, "send_mono_ns = -1 is negative", Reason.OUT_OF_RANGE),
    (_state_pb(last_rtt_ns=-7), {}, "last_rtt_ns = -7", Reason.OUT_OF_RANGE),
    (_state_pb(history=_f64([0.0] * 3), history_dt=0.01), {}, "both a grid u and an outlet history",
     Reason.DELAY_STATE),
    (_state_pb(u=b"", u_shape=[], history=_f64([0.0] * 3), history_dt=0.0), {},
     "needs >= 2 float64 samples and a positive", Reason.ARRAY_SIZE),
])
def test_decode_state_rejects_with_reason(payload, kw, message, reason):
    with pytest.raises(schema.SchemaError, match=message) as exc:
        schema.decode_state(payload, **kw)
    assert exc.value.reason is reason      # set where the check failed, never parsed from the text


def test_a_reason_is_never_guessed_from_text_the_sender_chose():
    """A non-finite U from a backend named like a reason word is counted as non-finite, not "not protobuf"."""
    p = stamped.encode_control("r", 1, float("nan"), "protobuf-schema_version-run_id")
    with pytest.raises(schema.SchemaError) as exc:
        schema.decode_control(p)
    assert exc.value.reason is Reason.NON_FINITE


def test_a_state_is_checked_against_the_run_metadata(rng):
    """What the plant announced in its RunMeta: grid size, form of the delay state, history length and spacing."""
    sc = load_scenario("paper-d2")
    grid_meta = schema.decode_meta(stamped.encode_meta("r", sc.to_dict(), n=20, control_period=sc.control_period,
                                                       steps=sc.steps, mode="lockstep", scheme="upwind",
                                                       domain="D2"))
    tau, x, u = _arrays(20, rng)
    assert schema.decode_state(stamped.encode_state("r", 1, 0.0, tau, x, u), meta=grid_meta).seq == 1
    with pytest.raises(schema.SchemaError, match="the run's delay state is grid") as exc:
        schema.decode_state(stamped.encode_state("r", 1, 0.0, tau, x, OutletHistory(np.zeros(101), 0.005)),
                            meta=grid_meta)
    assert exc.value.reason is Reason.DELAY_STATE
    tau4, x4, u4 = _arrays(4, rng)
    with pytest.raises(schema.SchemaError, match="this node expects n = 20"):
        schema.decode_state(stamped.encode_state("r", 1, 0.0, tau4, x4, u4), meta=grid_meta)


def test_a_control_payload_is_not_a_state():
    c = stamped.encode_control("r", 1, 0.5, "exact")
    with pytest.raises(schema.SchemaError):
        schema.decode_state(c)


def test_control_roundtrip_and_non_finite_rejected():
    b = stamped.encode_control("r", 41, -2.5, "exact", compute_ns=9, state_send_mono_ns=5, state_recv_mono_ns=6,
                              t=0.205, gain_solve_ns=0)
    c = schema.decode_control(b, run_id="r")
    assert (c.seq, c.u, c.backend, c.compute_ns, c.state_send_mono_ns, c.t) == (41, -2.5, "exact", 9, 5, 0.205)
    for bad in (float("nan"), float("inf")):
        p = stamped.encode_control("r", 1, bad, "exact")
        with pytest.raises(schema.SchemaError, match="U is not finite"):
            schema.decode_control(p)
        assert not math.isfinite(schema.decode_control(p, require_finite=False).u)
    with pytest.raises(schema.SchemaError, match="run_id 'r', expected 'q'"):
        schema.decode_control(b, run_id="q")


def _meta(**over):
    sc = load_scenario("paper-d2")
    kw = dict(n=20, control_period=sc.control_period, steps=sc.steps, mode="lockstep", versions={"pide": "0.1.0"},
              scheme="upwind", domain="D2")
    kw.update(over)
    return stamped.encode_meta("r", over.pop("scenario", sc.to_dict()), **{k: v for k, v in kw.items()
                                                                          if k != "scenario"})


def test_meta_event_summary_roundtrip():
    sc = load_scenario("paper-d2")
    m = schema.decode_meta(_meta())
    assert m.scenario == sc.to_dict() and m.n == 20 and m.steps == 3200 and m.versions == {"pide": "0.1.0"}
    assert m.spec.domain == "D2" and m.delay_state is DelayStateKind.GRID
    np.testing.assert_array_equal(m.s, np.arange(21) / 20)
    e = schema.decode_event(stamped.encode_event("r", "plant", "warning", "fallback_hold", "holding", seq=9, value=0.2))
    assert (e.node, e.level, e.kind, e.seq, e.value) == ("plant", "warning", "fallback_hold", 9, 0.2)
    with pytest.raises(ValueError, match="event level"):
        stamped.encode_event("r", "plant", "loud", "k", "t")
    s = schema.decode_summary(stamped.encode_summary("r", "plant", "ok", {"pide/r/state": 101}, steps=100,
                                                    stats={"rtt_us": {"p50": 1.0}}))
    assert s.published == {"pide/r/state": 101} and s.steps == 100 and s.stats["rtt_us"]["p50"] == 1.0


@pytest.mark.parametrize("over, message", [
    ({"n": 40}, "n = 40 but its scenario has 20"),
    ({"control_period": 0.01}, "control_period = 0.01 but its scenario has 0.005"),
    ({"steps": 10}, "steps = 10 but its scenario has 3200"),
    ({"scheme": "characteristics"}, "scheme = 'characteristics' but its scenario has 'upwind'"),
    ({"domain": "D1"}, "domain = 'D1' but its scenario has 'D2'"),
    ({"mode": "realtime", "rate_hz": 0.0}, "rate_hz must be"),
    ({"start_wall_ns": -1}, "start_wall_ns = -1 is negative"),
    ({"delay_state": "history", "history_len": 3, "history_dt": 0.005}, "delay_state"),
    ({"scenario": {"name": "x", "functions": {"c": "20*(1-s)"}}}, "invalid scenario"),
])
def test_one_run_metadata_decoder_checks_the_message_against_its_scenario(over, message):
    """Every consumer decodes RunMeta with this one function: what one refuses, all refuse."""
    with pytest.raises(schema.SchemaError, match=message):
        schema.decode_meta(_meta(**over))


def test_a_later_run_metadata_that_describes_another_run_is_told_apart():
    a = schema.decode_meta(_meta())
    b = schema.decode_meta(_meta(mode="realtime", rate_hz=100.0))
    assert a.differences(schema.decode_meta(_meta())) == [] and a.differences(b) == ["mode", "rate_hz"]


def test_summaries_and_events_are_strict():
    ok = stamped.encode_summary("r", "plant", "ok", {}, stats={"x": float("nan"), "y": np.float64(2.0)})
    assert schema.decode_summary(ok).stats == {"x": None, "y": 2.0}      # strict JSON: null, never NaN
    with pytest.raises(ValueError, match="final_x_norm must be finite"):
        stamped.encode_summary("r", "plant", "diverged", {}, final_x_norm=float("inf"))
    raw = pb.NodeSummary(schema_version=3, run_id="r", node="plant", status="ok", stats_json='{"a": NaN}')
    with pytest.raises(schema.SchemaError, match="not JSON") as exc:
        schema.decode_summary(raw.SerializeToString())
    assert exc.value.reason is Reason.INVALID_JSON
    for bad, why in ((dict(kind=""), Reason.INVALID_KIND), (dict(reason=""), Reason.INVALID_FIELD),
                     (dict(value=float("nan")), Reason.NON_FINITE), (dict(send_wall_ns=-3), Reason.OUT_OF_RANGE)):
        d = dict(schema_version=3, run_id="r", node="plant", level="info", kind="k", text="t", reason="why")
        d.update(bad)
        with pytest.raises(schema.SchemaError) as exc:
            schema.decode_event(pb.Event(**d).SerializeToString())
        assert exc.value.reason is why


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
    msg = State.FromString(stamped.encode_state("r", 5, 0.025, tau, x, u))
    assert msg.seq == 5 and list(msg.u_shape) == [21, 21]
    np.testing.assert_array_equal(np.frombuffer(msg.u, "<f8").reshape(21, 21), u)


def test_decoded_arrays_are_read_only_views_without_per_element_work(rng):
    tau, x, u = _arrays(100, rng)
    st = schema.decode_state(stamped.encode_state("r", 1, 0.0, tau, x, u))
    for arr in (st.tau, st.x, st.u):
        assert not arr.flags.owndata and not arr.flags.writeable and arr.dtype == np.dtype("<f8")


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
    with pytest.raises(ValueError, match="no such Zenoh config file"):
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
    assert options_from_args(p.parse_args(session_argv(o))) == o


def test_the_state_encoder_writes_exactly_what_the_generated_serializer_writes(rng):
    """The hand-written State encoder (tags from the descriptor) is byte for byte the generated protobuf
    encoding, for grids and histories, zero and negative-zero values, negative round trips, empty run ids."""
    for trial in range(400):
        n = int(rng.integers(1, 8))
        m = n + 1
        tau, x, u = rng.normal(size=m), rng.normal(size=m), rng.normal(size=(m, m))
        if trial % 5 == 0:
            x[:] = 0.0
        kw = dict(u_applied=float(rng.choice([0.0, -0.0, 1.5])), last_rtt_ns=int(rng.choice([-1, 0, 5, -(1 << 40)])),
                  final=bool(trial % 2), attempt=int(rng.choice([0, 1, 300])),
                  send_mono_ns=int(rng.choice([0, 1, 1 << 62])), send_wall_ns=int(rng.choice([0, 1 << 61])))
        seq, t = int(rng.choice([0, 1, 127, 128, 1 << 50])), float(rng.choice([0.0, -0.0, 0.35]))
        run = str(rng.choice(["r", "fleet/p001", ""]))
        delay = OutletHistory(rng.normal(size=int(rng.integers(2, 30))), 0.005) if trial % 3 == 0 else u
        ref = pb.State(schema_version=3, run_id=run, seq=seq, t=t, n=n, tau=_f64(tau), x=_f64(x),
                       send_mono_ns=kw["send_mono_ns"], send_wall_ns=kw["send_wall_ns"], u_applied=kw["u_applied"],
                       x_rms=math.sqrt(float(np.add.reduce(x * x)) / m), last_rtt_ns=kw["last_rtt_ns"],
                       final=kw["final"], attempt=kw["attempt"])
        if isinstance(delay, OutletHistory):
            ref.history, ref.history_dt = _f64(delay.y), delay.dt
            ref.history_t0 = t - (delay.y.size - 1) * delay.dt
        else:
            ref.u = _f64(u)
            ref.u_shape.extend((m, m))
        assert schema.encode_state(run, seq, t, tau, x, delay, **kw) == ref.SerializeToString(), trial


def test_the_table_varint_equals_the_byte_by_byte_varint(rng):
    """The varint of the hand-written encoders (14-bit pairs and a cache of the high part) is the reference
    loop's, at every length (1..10 bytes), for negative int64 values and for NumPy integers."""
    edges = [0, 1, 0x7F, 0x80, 0x3FFF, 0x4000, (1 << 28) - 1, 1 << 28, (1 << 63) - 1, (1 << 64) - 1, -1, -2, -(1 << 63)]
    edges += [(1 << k) + d for k in range(7, 64, 7) for d in (-1, 0, 1)]
    bits = rng.integers(1, 64, size=20000)
    vals = edges + [int(rng.integers(0, 1 << int(b))) * int(rng.choice([1, -1])) for b in bits]
    for v in vals:
        assert schema._varint(v) == schema._varint_reference(v), v
    assert schema._varint(np.int64(300)) == schema._varint_reference(300)
    assert schema._varint(np.uint64(1 << 40)) == schema._varint_reference(1 << 40)

