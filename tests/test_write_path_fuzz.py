"""Property tests of the path from a message to the file and to the live view (hypothesis, fixed seed, real files).

Every message type of ``pide.v1`` is generated as a valid message of a run whose fields are then overwritten with
extreme values (negative, huge, NaN, +-inf, 1e308, arrays of the wrong size, any bytes), driven by the protobuf
descriptor, so every field of every type is reached. Each one goes

- through the MCAP write path as the recorder writes it (:meth:`recorder.mcapfile.McapLog.write` with the
  recorder's receive time and the message's own send time and seq): only :class:`FieldRangeError`, a
  ``ValueError``, may come out, and the file reads back with exactly the messages written, bit for bit;
- through the live view's validation and display (:meth:`recorder.foxglove.views.RunView.feed` with the run's
  RunMeta): it never raises, takes only what the consumers' decoders accept, and what it shows is strict JSON
  (nothing non-finite); and all of them through a real :class:`recorder.foxglove.live.LiveView` bridge thread.
"""

from __future__ import annotations

import json
import math
import time

import msg_util as msgs
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from recorder.mcapfile import FieldRangeError, McapLog, read_run
from services import keys, schema
from services import pide_pb2 as pb

pytestmark = [pytest.mark.filterwarnings("ignore::RuntimeWarning")]

RUN = "wp"
N = 20
M = N + 1
EXAMPLES = 120   # per message type
I64_MIN, I64_MAX, U64_MAX, U32_MAX = -(1 << 63), (1 << 63) - 1, (1 << 64) - 1, (1 << 32) - 1

_EXTREME_FLOATS = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1.7976931348623157e308, 5e-324, -0.0, 0.0, 1e-300,
                     1e154, -1e200]),
    st.floats(allow_nan=True, allow_infinity=True, width=64))
_INTS = {
    "i64": st.one_of(st.sampled_from([I64_MIN, -1, 0, 1, I64_MAX, -(10**18), 10**18]), st.integers(I64_MIN, I64_MAX)),
    "u64": st.one_of(st.sampled_from([0, 1, U32_MAX, U32_MAX + 1, 1 << 63, U64_MAX]), st.integers(0, U64_MAX)),
    "i32": st.integers(-(1 << 31), (1 << 31) - 1),
    "u32": st.one_of(st.sampled_from([0, 1, N, M, M * M, U32_MAX]), st.integers(0, U32_MAX)),
}
_SIZES = st.sampled_from([0, 1, 2, N, M, M + 1, M * M, M * M - 1, 3])
_TEXT = st.one_of(st.sampled_from(["", RUN, "plant", "controller", "exact", "ok", "warning", "realtime", "x" * 5000,
                                   "a/b", "\n", "\x00", "é"]), st.text(max_size=30))


def _doubles(k: int) -> st.SearchStrategy[list[float]]:
    return st.one_of(st.lists(_EXTREME_FLOATS, min_size=k, max_size=k), _EXTREME_FLOATS.map(lambda v: [v] * k))


def _value(field) -> st.SearchStrategy:
    """Extreme values for one protobuf field (by its type and whether it repeats)."""
    T = field
    if field.message_type is not None:   # map<string, string> / map<string, uint64>
        value = field.message_type.fields_by_name["value"]
        vals = _INTS["u64"] if value.type == T.TYPE_UINT64 else _TEXT
        return st.dictionaries(st.one_of(_TEXT, st.just(keys.state(RUN))), vals, max_size=3)
    if field.type == T.TYPE_BYTES:      # the packed float64 arrays (tau, x, u, history) or any bytes
        return st.one_of(_SIZES.flatmap(_doubles).map(lambda v: np.asarray(v, "<f8").tobytes()),
                         st.binary(max_size=64))
    if field.type == T.TYPE_DOUBLE:
        scalar = _EXTREME_FLOATS
        return _SIZES.flatmap(_doubles) if field.is_repeated else scalar
    if field.type == T.TYPE_BOOL:
        return st.booleans()
    if field.type == T.TYPE_STRING:
        return _TEXT
    kind = {T.TYPE_INT64: "i64", T.TYPE_SINT64: "i64", T.TYPE_SFIXED64: "i64", T.TYPE_UINT64: "u64",
            T.TYPE_FIXED64: "u64", T.TYPE_UINT32: "u32", T.TYPE_FIXED32: "u32"}.get(field.type, "i32")
    return st.lists(_INTS[kind], max_size=4) if field.is_repeated else _INTS[kind]


def _set(msg, field, value) -> None:
    if field.message_type is not None:
        getattr(msg, field.name).clear()
        getattr(msg, field.name).update(value)
    elif field.is_repeated:
        del getattr(msg, field.name)[:]
        getattr(msg, field.name).extend(value)
    else:
        setattr(msg, field.name, value)


#: type -> (message class, the keys it is published on, a valid payload of the run)
def _bases():
    x = np.cos(np.linspace(0, 3, M))
    return {
        "pide.v1.State": (pb.State, [keys.state(RUN)], lambda: msgs.state(RUN, 7, x, rtt=1000)),
        "pide.v1.Control": (pb.Control, [keys.control(RUN), keys.shadow(RUN, "exact")],
                            lambda: msgs.control(RUN, 7, 0.25)),
        "pide.v1.RunMeta": (pb.RunMeta, [keys.meta(RUN)], lambda: msgs.meta(RUN, T=0.5, n=N)),
        "pide.v1.Event": (pb.Event, [keys.event(RUN, "plant")], lambda: msgs.event(RUN)),
        "pide.v1.NodeSummary": (pb.NodeSummary, [keys.end(RUN, "plant")],
                                lambda: msgs.summary(RUN, published={keys.state(RUN): 3}, deadline_misses=2)),
    }


BASES = _bases()


@st.composite
def messages(draw, type_name: str):
    """``(key, payload, pb message)``: a valid message of the run with 0..4 fields replaced by extreme values."""
    cls, key_choices, base = BASES[type_name]
    msg = cls.FromString(base())
    fields = list(cls.DESCRIPTOR.fields)
    for field in draw(st.lists(st.sampled_from(fields), max_size=4, unique_by=lambda f: f.name)):
        _set(msg, field, draw(_value(field)))
    return draw(st.sampled_from(key_choices)), msg.SerializeToString(), msg


def _recorder_times(msg) -> tuple[int, int]:
    """(publish_time, sequence) as the recorder takes them from a message: its send time (the RunMeta's start
    time) and its seq, 0 when the type has none."""
    send = getattr(msg, "send_wall_ns", 0) or getattr(msg, "start_wall_ns", 0)
    return send, getattr(msg, "seq", 0)


def _json_strict(data: bytes):
    def refuse(name):
        raise AssertionError(f"non-finite {name} shown")

    return json.loads(data, parse_constant=refuse)


def _check_shown(view_messages) -> int:
    for m in view_messages:
        if m.message_encoding == "json":
            obj = _json_strict(m.data)
            for v in (obj.get("x") or []) + [obj.get(k) for k in ("t", "U", "x_norm", "rtt_us", "U_minus_shadow")]:
                assert v is None or (isinstance(v, (int, float)) and math.isfinite(v))
        else:
            assert m.topic == "/pide/view/waterfall" and len(m.data) > 0
    return len(view_messages)


@pytest.mark.parametrize("type_name", list(BASES))
@pytest.mark.slow
def test_any_message_reaches_the_file_or_a_value_error_and_the_view_survives_it(tmp_path, type_name):
    pytest.importorskip("foxglove")
    from recorder.foxglove.views import RunView

    path = tmp_path / f"{type_name}.mcap"
    log = McapLog(path, chunk_size=4096)
    written: list[tuple] = []
    outcomes = {"written": 0, "refused: field range": 0, "view took": 0, "view refused": 0}
    view = RunView(clock=lambda: time.monotonic() * 1e6, run=RUN)   # every due() call is past the display period
    meta_payload = msgs.meta(RUN, T=0.5, n=N)
    assert view.feed(keys.meta(RUN), meta_payload, 1)
    meta = schema.decode_meta(meta_payload)
    shown = 0
    offered = []

    @settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
    @given(item=messages(type_name), log_time=st.one_of(st.just(None), _INTS["i64"], _INTS["u64"]))
    def one(item, log_time):
        nonlocal shown
        key, data, msg = item
        rx = time.time_ns() if log_time is None else log_time
        send, seq = _recorder_times(msg)
        try:
            log.write(key, type_name, data, log_time=rx, publish_time=send or rx, sequence=seq)
        except FieldRangeError as exc:   # the only exception the write path may raise, and only for a real reason
            assert not (0 <= rx <= U64_MAX and 0 <= (send or rx) <= U64_MAX), exc
            outcomes["refused: field range"] += 1
        else:
            assert 0 <= rx <= U64_MAX and 0 <= (send or rx) <= U64_MAX
            written.append((key, data, rx, send or rx, seq & U32_MAX))
            outcomes["written"] += 1
        took = view.feed(key, data, rx)
        assert view.errors == {}, view.first_error
        if took:   # what the view takes, the consumers' decoders take (with the run's metadata)
            outcomes["view took"] += 1
            kind = keys.parse(key)[1]
            if kind == "state":
                schema.decode_state(data, run_id=RUN, meta=meta)
            elif kind in ("control", "shadow"):
                schema.decode_control(data, run_id=RUN, require_finite=True)
            else:
                schema.decode_any(type_name, data)
        else:
            outcomes["view refused"] += 1
        shown += _check_shown(view.due())
        offered.append((key, data, rx))

    one()
    shown += _check_shown(view.flush())
    log.finish()
    back = read_run(path)
    assert back.complete and back.damaged_chunks == []
    assert [(r.topic, r.data, r.log_time, r.publish_time, r.sequence) for r in back.records] == written
    assert outcomes["written"] > 0 and outcomes["view refused"] > 0
    if type_name != "pide.v1.RunMeta":   # a second RunMeta, even a valid one, is refused: the first one holds
        assert outcomes["view took"] > 0, outcomes
    if type_name == "pide.v1.State":
        assert shown > 0
    _through_the_bridge(offered)


def _through_the_bridge(offered) -> None:
    """Every generated sample offered to a real LiveView: its bridge thread takes them all and raises nothing."""
    from recorder.foxglove.live import LiveView

    live = LiveView(0, run=RUN)
    try:
        live.offer(keys.meta(RUN), msgs.meta(RUN, T=0.5, n=N), 1)
        for key, data, t in offered:
            live.offer(key, data, t)
        deadline = time.monotonic() + 60
        while True:
            st_ = live.stats()
            if st_["forwarded"] + sum(st_["skipped"].values()) + sum(st_["errors"].values()) >= live.offered:
                break
            assert time.monotonic() < deadline, st_
            time.sleep(0.01)
        assert live._thread.is_alive()
    finally:
        summary = live.close()
    assert summary["errors"] == {} and summary["dropped"] == 0, str(summary)


def test_view_and_metadata_writes_refuse_times_out_of_range_and_keep_the_file_readable(tmp_path):
    log = McapLog(tmp_path / "v.mcap")
    for bad in (-1, 1 << 64, math.nan, 1.0):
        with pytest.raises(FieldRangeError, match="log_time"):
            log.write_view("/pide/view/norm", "pide.view.Norm", "jsonschema", b"{}", "json", b"{}", bad)
    log.write_view("/pide/view/norm", "pide.view.Norm", "jsonschema", b"{}", "json", b"{}", U64_MAX)
    log.metadata("pide.test", {"nan": math.nan, 7: 1e308, "inf": math.inf})
    log.finish()
    back = read_run(tmp_path / "v.mcap")
    assert [r.log_time for r in back.records] == [U64_MAX]
    assert back.metadata["pide.test"] == {"nan": "nan", "7": "1e+308", "inf": "inf"}
