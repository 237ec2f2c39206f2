"""The wire schema of the pide service (protobuf ``pide.v1``, schema version 1).

The messages are defined in ``services/pide.proto`` (generated code: ``pide_pb2.py``).
This module is the only one that builds or parses payloads: every node calls the
``encode_*`` / ``decode_*`` functions here, and the recorder stores the received bytes
unchanged, so the wire and the log hold the same bytes.

Decoding validates: a payload that is not the expected protobuf, has another schema version,
another run id, arrays of the wrong length or non-finite numbers raises :class:`SchemaError`
(a ``ValueError``) whose message says what was wrong.

``encode_state`` writes the protobuf wire format directly (packed doubles are the raw
little-endian bytes of the arrays), which is ~20x faster than filling the generated message at
101x101; the bytes parse with any protobuf library to the same ``pide.v1.State``.
"""

from __future__ import annotations

import json
import math
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError

from services import pide_pb2 as pb

SCHEMA_VERSION = 1

#: full type name -> generated message class
MESSAGE_CLASSES = {
    "pide.v1.State": pb.State,
    "pide.v1.Control": pb.Control,
    "pide.v1.RunMeta": pb.RunMeta,
    "pide.v1.Event": pb.Event,
    "pide.v1.NodeSummary": pb.NodeSummary,
}


class SchemaError(ValueError):
    """A payload that does not decode to a valid message of the expected type."""


def mono_ns() -> int:
    """Monotonic clock [ns] (CLOCK_MONOTONIC: comparable between processes on one host)."""
    return time.monotonic_ns()


def wall_ns() -> int:
    """Unix time [ns]."""
    return time.time_ns()


def file_descriptor_set() -> bytes:
    """Serialized ``google.protobuf.FileDescriptorSet`` of ``pide.proto`` (the MCAP schema data)."""
    fds = descriptor_pb2.FileDescriptorSet()
    pb.DESCRIPTOR.CopyToProto(fds.file.add())
    return fds.SerializeToString()


# ----------------------------------------------------------------------------- wire helpers

def _varint(v: int) -> bytes:
    if 0 <= v < 0x80:
        return _SMALL[v]
    v &= 0xFFFFFFFFFFFFFFFF  # int64 negatives: two's complement, 10 bytes
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


_SMALL = [bytes((i,)) for i in range(0x80)]
_KEYS: dict[tuple[int, int], bytes] = {}


def _key(field_no: int, wire_type: int) -> bytes:
    k = _KEYS.get((field_no, wire_type))
    if k is None:
        k = _KEYS[(field_no, wire_type)] = _varint((field_no << 3) | wire_type)
    return k


_DBL = struct.Struct("<d")


def _f_varint(field_no: int, v: int) -> bytes:
    return _key(field_no, 0) + _varint(v) if v else b""


def _f_double(field_no: int, v: float) -> bytes:
    # proto3 omits a default (+0.0) scalar; -0.0 has a different bit pattern and is kept
    return _key(field_no, 1) + _DBL.pack(v) if (v != 0.0 or math.copysign(1.0, v) < 0) else b""


def _f_bytes(field_no: int, data: bytes) -> bytes:
    return _key(field_no, 2) + _varint(len(data)) + data if data else b""


def _f_packed_doubles(field_no: int, arr: np.ndarray) -> bytes:
    data = np.ascontiguousarray(arr, dtype="<f8").tobytes()
    return _f_bytes(field_no, data)


def _f_packed_varints(field_no: int, values) -> bytes:
    return _f_bytes(field_no, b"".join(_varint(int(v)) for v in values))


def _finite(name: str, arr: np.ndarray, what: str) -> None:
    # a finite sum means no NaN or inf (fast path); otherwise look element by element
    if math.isfinite(float(arr.sum())) or np.isfinite(arr).all():
        return
    bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
    raise SchemaError(f"{what}: {name} has {bad} non-finite value(s)")


def _parse(cls, payload: bytes, what: str):
    msg = cls()
    try:
        msg.ParseFromString(bytes(payload))
    except DecodeError as exc:
        raise SchemaError(f"{what}: payload ({len(payload)} bytes) is not a {cls.DESCRIPTOR.full_name} protobuf: {exc}") from None
    if msg.schema_version != SCHEMA_VERSION:
        raise SchemaError(
            f"{what}: schema_version {msg.schema_version}, expected {SCHEMA_VERSION}"
            + (" (field missing or payload of another type?)" if msg.schema_version == 0 else "")
        )
    return msg


def _check_run(msg, run_id: str | None, what: str) -> None:
    if run_id is not None and msg.run_id != run_id:
        raise SchemaError(f"{what}: run_id {msg.run_id!r}, expected {run_id!r}")


# ----------------------------------------------------------------------------- State

@dataclass
class StateData:
    """A decoded ``pide.v1.State``.

    Attributes
    ----------
    run_id : str
    seq : int
        Control step k.
    t : float
        Plant time t_k [s].
    n : int
        Grid parameter; arrays have n+1 points.
    tau : ndarray, shape (n+1,)
        Delay samples tau(s_i) [s].
    x : ndarray, shape (n+1,)
        State samples x(s_i, t_k).
    u : ndarray, shape (n+1, n+1)
        Delay state u(s_i, r_j, t_k).
    send_mono_ns, send_wall_ns : int
        Plant monotonic / Unix clock at publication [ns].
    u_applied : float
        Boundary value held over the previous period.
    x_norm : float
        RMS of x on the grid.
    last_rtt_ns : int
        Round trip of the previous step [ns], -1 if none.
    """

    run_id: str
    seq: int
    t: float
    n: int
    tau: np.ndarray
    x: np.ndarray
    u: np.ndarray
    send_mono_ns: int = 0
    send_wall_ns: int = 0
    u_applied: float = 0.0
    x_norm: float = 0.0
    last_rtt_ns: int = -1
    final: bool = False


def encode_state(
    run_id: str,
    seq: int,
    t: float,
    tau: np.ndarray,
    x: np.ndarray,
    u: np.ndarray,
    *,
    u_applied: float = 0.0,
    last_rtt_ns: int = -1,
    send_mono_ns: int | None = None,
    send_wall_ns: int | None = None,
    final: bool = False,
) -> bytes:
    """Serialize a ``pide.v1.State``.

    Parameters
    ----------
    run_id : str
    seq : int
        Control step k >= 0.
    t : float
        Plant time [s].
    tau, x : array_like, shape (n+1,)
    u : array_like, shape (n+1, n+1)
    u_applied : float
        Boundary value held over the previous period.
    last_rtt_ns : int
        Previous step's round trip [ns] or -1.
    send_mono_ns, send_wall_ns : int, optional
        Send times [ns]; default: now.
    final : bool
        The last state of the run (t = T), which no controller answers.

    Returns
    -------
    bytes
        Standard protobuf encoding (fields in number order, proto3 defaults omitted).

    Raises
    ------
    ValueError
        If the shapes are inconsistent.
    """
    tau = np.asarray(tau, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if x.ndim != 1 or x.size < 2:
        raise ValueError(f"state x must have shape (n+1,) with n >= 1, got {x.shape}")
    m = x.size
    if tau.shape != (m,):
        raise ValueError(f"state tau must have shape ({m},) like x, got {tau.shape}")
    if u.shape != (m, m):
        raise ValueError(f"state u must have shape ({m}, {m}), got {u.shape}")
    if seq < 0:
        raise ValueError(f"seq must be >= 0, got {seq}")
    x_norm = math.sqrt(float(np.dot(x, x)) / m)
    parts = [
        _f_varint(1, SCHEMA_VERSION),
        _f_bytes(2, run_id.encode()),
        _f_varint(3, int(seq)),
        _f_double(4, float(t)),
        _f_varint(5, m - 1),
        _f_packed_doubles(6, tau),
        _f_packed_doubles(7, x),
        _f_packed_doubles(8, u),
        _f_packed_varints(9, (m, m)),
        _f_varint(10, mono_ns() if send_mono_ns is None else int(send_mono_ns)),
        _f_varint(11, wall_ns() if send_wall_ns is None else int(send_wall_ns)),
        _f_double(12, float(u_applied)),
        _f_double(13, x_norm),
        _f_varint(14, int(last_rtt_ns)),
        _f_varint(15, 1 if final else 0),
    ]
    return b"".join(parts)


def decode_state(payload: bytes, *, run_id: str | None = None, n: int | None = None) -> StateData:
    """Parse and validate a ``pide.v1.State`` payload.

    Parameters
    ----------
    payload : bytes
    run_id : str, optional
        Required run id.
    n : int, optional
        Required grid parameter.

    Returns
    -------
    StateData

    Raises
    ------
    SchemaError
        Not a State, wrong version / run / size, or a non-finite tau, x or u.
    """
    what = "state"
    msg = _parse(pb.State, payload, what)
    what = f"state seq {msg.seq}"
    _check_run(msg, run_id, what)
    m = msg.n + 1
    if msg.n < 1:
        raise SchemaError(f"{what}: n = {msg.n}, must be >= 1")
    if n is not None and msg.n != n:
        raise SchemaError(f"{what}: n = {msg.n}, this node expects n = {n}")
    if len(msg.tau) != m or len(msg.x) != m:
        raise SchemaError(f"{what}: tau has {len(msg.tau)} and x has {len(msg.x)} values, expected n+1 = {m}")
    if len(msg.u) != m * m:
        raise SchemaError(f"{what}: u has {len(msg.u)} values, expected (n+1)^2 = {m * m}")
    if list(msg.u_shape) != [m, m]:
        raise SchemaError(f"{what}: u_shape {list(msg.u_shape)}, expected [{m}, {m}]")
    tau = np.asarray(msg.tau, dtype=np.float64)
    x = np.asarray(msg.x, dtype=np.float64)
    u = np.asarray(msg.u, dtype=np.float64).reshape(m, m)
    _finite("tau", tau, what)
    _finite("x", x, what)
    _finite("u", u, what)
    if not math.isfinite(msg.t):
        raise SchemaError(f"{what}: t is not finite ({msg.t})")
    return StateData(
        run_id=msg.run_id, seq=msg.seq, t=msg.t, n=msg.n, tau=tau, x=x, u=u,
        send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns,
        u_applied=msg.u_applied, x_norm=msg.x_norm, last_rtt_ns=msg.last_rtt_ns, final=msg.final,
    )


# ----------------------------------------------------------------------------- Control

@dataclass
class ControlData:
    """A decoded ``pide.v1.Control`` (fields as in ``pide.proto``; ``u`` is U_k, times in ns)."""

    run_id: str
    seq: int
    u: float
    backend: str
    compute_ns: int = 0
    send_mono_ns: int = 0
    send_wall_ns: int = 0
    state_send_mono_ns: int = 0
    t: float = 0.0
    shadow: bool = False
    gain_solve_ns: int = 0
    state_recv_mono_ns: int = 0
    state_latency_ns: int = 0


def encode_control(
    run_id: str,
    seq: int,
    u: float,
    backend: str,
    *,
    compute_ns: int = 0,
    state_send_mono_ns: int = 0,
    state_recv_mono_ns: int = 0,
    t: float = 0.0,
    shadow: bool = False,
    gain_solve_ns: int = 0,
    send_mono_ns: int | None = None,
    send_wall_ns: int | None = None,
) -> bytes:
    """Serialize a ``pide.v1.Control`` answering state ``seq`` with boundary value ``u``."""
    msg = pb.Control(
        schema_version=SCHEMA_VERSION, run_id=run_id, seq=int(seq), u=float(u), backend=backend,
        compute_ns=int(compute_ns), send_mono_ns=mono_ns() if send_mono_ns is None else int(send_mono_ns),
        send_wall_ns=wall_ns() if send_wall_ns is None else int(send_wall_ns),
        state_send_mono_ns=int(state_send_mono_ns), t=float(t), shadow=bool(shadow),
        gain_solve_ns=int(gain_solve_ns), state_recv_mono_ns=int(state_recv_mono_ns),
        state_latency_ns=int(state_recv_mono_ns - state_send_mono_ns) if state_recv_mono_ns and state_send_mono_ns else 0,
    )
    return msg.SerializeToString()


def decode_control(payload: bytes, *, run_id: str | None = None, require_finite: bool = True) -> ControlData:
    """Parse and validate a ``pide.v1.Control`` payload.

    Raises
    ------
    SchemaError
        Not a Control, wrong version or run, or (``require_finite``) U is NaN or infinite.
    """
    msg = _parse(pb.Control, payload, "control")
    what = f"control for seq {msg.seq} from backend {msg.backend!r}"
    _check_run(msg, run_id, what)
    if require_finite and not math.isfinite(msg.u):
        raise SchemaError(f"{what}: U is not finite ({msg.u})")
    return ControlData(
        run_id=msg.run_id, seq=msg.seq, u=msg.u, backend=msg.backend, compute_ns=msg.compute_ns,
        send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns,
        state_send_mono_ns=msg.state_send_mono_ns, t=msg.t, shadow=msg.shadow,
        gain_solve_ns=msg.gain_solve_ns, state_recv_mono_ns=msg.state_recv_mono_ns,
        state_latency_ns=msg.state_latency_ns,
    )


# ----------------------------------------------------------------------------- RunMeta

@dataclass
class MetaData:
    """A decoded ``pide.v1.RunMeta``; ``scenario`` is ``Scenario.to_dict()``."""

    run_id: str
    scenario: dict
    n: int
    s: np.ndarray
    r: np.ndarray
    control_period: float
    steps: int
    mode: str
    rate_hz: float
    versions: dict[str, str]
    scheme: str
    domain: str
    start_wall_ns: int


def encode_meta(
    run_id: str,
    scenario: dict,
    *,
    n: int,
    control_period: float,
    steps: int,
    mode: str,
    rate_hz: float = 0.0,
    versions: dict[str, str] | None = None,
    scheme: str = "",
    domain: str = "",
    start_wall_ns: int | None = None,
) -> bytes:
    """Serialize a ``pide.v1.RunMeta``; ``s`` and ``r`` are the grids ``i/n``, i = 0..n."""
    grid = np.arange(n + 1, dtype=np.float64) / n
    msg = pb.RunMeta(
        schema_version=SCHEMA_VERSION, run_id=run_id, scenario_json=json.dumps(scenario, sort_keys=True),
        n=int(n), s=grid.tolist(), r=grid.tolist(), control_period=float(control_period),
        steps=int(steps), mode=mode, rate_hz=float(rate_hz), versions=dict(versions or {}),
        scheme=scheme, domain=domain, start_wall_ns=wall_ns() if start_wall_ns is None else int(start_wall_ns),
    )
    return msg.SerializeToString()


def decode_meta(payload: bytes, *, run_id: str | None = None) -> MetaData:
    """Parse and validate a ``pide.v1.RunMeta`` payload (raises :class:`SchemaError`)."""
    msg = _parse(pb.RunMeta, payload, "run metadata")
    _check_run(msg, run_id, "run metadata")
    try:
        scenario = json.loads(msg.scenario_json)
    except json.JSONDecodeError as exc:
        raise SchemaError(f"run metadata: scenario_json is not JSON: {exc}") from None
    if msg.n < 1 or len(msg.s) != msg.n + 1 or len(msg.r) != msg.n + 1:
        raise SchemaError(f"run metadata: n = {msg.n} with {len(msg.s)} s and {len(msg.r)} r samples")
    return MetaData(
        run_id=msg.run_id, scenario=scenario, n=msg.n, s=np.asarray(msg.s), r=np.asarray(msg.r),
        control_period=msg.control_period, steps=msg.steps, mode=msg.mode, rate_hz=msg.rate_hz,
        versions=dict(msg.versions), scheme=msg.scheme, domain=msg.domain, start_wall_ns=msg.start_wall_ns,
    )


# ----------------------------------------------------------------------------- Event

@dataclass
class EventData:
    """A decoded ``pide.v1.Event``."""

    run_id: str
    node: str
    level: str
    kind: str
    text: str
    seq: int = 0
    value: float = 0.0
    send_mono_ns: int = 0
    send_wall_ns: int = 0


def encode_event(run_id: str, node: str, level: str, kind: str, text: str, *, seq: int = 0, value: float = 0.0) -> bytes:
    """Serialize a ``pide.v1.Event`` (``level`` is ``info``, ``warning`` or ``error``)."""
    if level not in ("info", "warning", "error"):
        raise ValueError(f"event level must be info, warning or error, got {level!r}")
    return pb.Event(
        schema_version=SCHEMA_VERSION, run_id=run_id, node=node, level=level, kind=kind, text=text,
        seq=int(seq), value=float(value), send_mono_ns=mono_ns(), send_wall_ns=wall_ns(),
    ).SerializeToString()


def decode_event(payload: bytes, *, run_id: str | None = None) -> EventData:
    """Parse and validate a ``pide.v1.Event`` payload (raises :class:`SchemaError`)."""
    msg = _parse(pb.Event, payload, "event")
    _check_run(msg, run_id, "event")
    return EventData(msg.run_id, msg.node, msg.level, msg.kind, msg.text, msg.seq, msg.value,
                     msg.send_mono_ns, msg.send_wall_ns)


# ----------------------------------------------------------------------------- NodeSummary

@dataclass
class SummaryData:
    """A decoded ``pide.v1.NodeSummary``; ``stats`` is the parsed ``stats_json``."""

    run_id: str
    node: str
    status: str
    published: dict[str, int]
    steps: int = 0
    deadline_misses: int = 0
    fallbacks: int = 0
    final_x_norm: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    send_mono_ns: int = 0
    send_wall_ns: int = 0


def encode_summary(
    run_id: str,
    node: str,
    status: str,
    published: dict[str, int],
    *,
    steps: int = 0,
    deadline_misses: int = 0,
    fallbacks: int = 0,
    final_x_norm: float = 0.0,
    stats: dict[str, Any] | None = None,
) -> bytes:
    """Serialize a ``pide.v1.NodeSummary`` (``published``: key -> count, the summary itself excluded)."""
    return pb.NodeSummary(
        schema_version=SCHEMA_VERSION, run_id=run_id, node=node, status=status,
        published={k: int(v) for k, v in published.items()}, steps=int(steps),
        deadline_misses=int(deadline_misses), fallbacks=int(fallbacks), final_x_norm=float(final_x_norm),
        send_mono_ns=mono_ns(), send_wall_ns=wall_ns(), stats_json=json.dumps(stats or {}, sort_keys=True),
    ).SerializeToString()


def decode_summary(payload: bytes, *, run_id: str | None = None) -> SummaryData:
    """Parse and validate a ``pide.v1.NodeSummary`` payload (raises :class:`SchemaError`)."""
    msg = _parse(pb.NodeSummary, payload, "node summary")
    _check_run(msg, run_id, "node summary")
    try:
        stats = json.loads(msg.stats_json) if msg.stats_json else {}
    except json.JSONDecodeError as exc:
        raise SchemaError(f"node summary: stats_json is not JSON: {exc}") from None
    return SummaryData(
        run_id=msg.run_id, node=msg.node, status=msg.status, published=dict(msg.published),
        steps=msg.steps, deadline_misses=msg.deadline_misses, fallbacks=msg.fallbacks,
        final_x_norm=msg.final_x_norm, stats=stats, send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns,
    )


def header_fields(type_name: str, payload: bytes) -> tuple[int, int]:
    """``(seq, send_wall_ns)`` of any pide message, for MCAP sequence / publish_time.

    Messages without a ``seq`` field give 0. Raises :class:`SchemaError` if unparsable.
    """
    cls = MESSAGE_CLASSES.get(type_name)
    if cls is None:
        raise SchemaError(f"unknown message type {type_name!r}")
    msg = _parse(cls, payload, type_name)
    seq = getattr(msg, "seq", 0)
    send = getattr(msg, "send_wall_ns", 0) or getattr(msg, "start_wall_ns", 0)
    return int(seq), int(send)
