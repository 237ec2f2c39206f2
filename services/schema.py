"""The wire schema of the pide service (protobuf ``pide.v1``, schema version 2).

The messages are defined in ``services/pide.proto`` (generated code: ``pide_pb2.py``).
This module is the only one that builds or parses payloads: every node calls the
``encode_*`` / ``decode_*`` functions here, and the recorder stores the received bytes
unchanged, so the wire and the log hold the same bytes.

Decoding validates: a payload that is not the expected protobuf, has another schema version,
another run id, arrays of the wrong length or non-finite numbers raises :class:`SchemaError`
(a ``ValueError``) whose message says what was wrong.

``encode_state`` writes the protobuf wire format directly and ``decode_state`` reads it back
with the arrays as NumPy views of the payload (:mod:`services.wire`), falling back to the
generated parser for any encoding the fast path was not written for; the bytes parse with any
protobuf library to the same ``pide.v1.State``.

Schema version 2 (from 1): ``State.x_norm`` was renamed ``x_rms`` (it always was the RMS of the
grid samples, while ``NodeSummary.final_x_norm`` is the trapezoid L2 norm on [0, 1]);
``State.attempt``, ``Event.reason`` and ``NodeSummary.reason`` are new; ``NodeSummary.status``,
``Event.level`` and ``RunMeta.mode`` hold the values of :mod:`services.enums`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError

from pide.errors import PideError
from services import keys
from services import pide_pb2 as pb
from services import wire
from services.enums import LogLevel, NodeStatus, RunMode

SCHEMA_VERSION = 2
#: States of at least this many bytes are decoded by the one-pass reader into views (no per-value copy)
FAST_DECODE_BYTES = 64 * 1024

#: full type name -> generated message class
MESSAGE_CLASSES = {
    "pide.v1.State": pb.State,
    "pide.v1.Control": pb.Control,
    "pide.v1.RunMeta": pb.RunMeta,
    "pide.v1.Event": pb.Event,
    "pide.v1.NodeSummary": pb.NodeSummary,
}


class SchemaError(PideError, ValueError):
    """A payload that does not decode to a valid message of the expected type.

    :attr:`reason` is a short stable category of the failure (for counting rejections per reason).
    """

    @property
    def reason(self) -> str:
        """``"not protobuf"``, ``"schema version"``, ``"other run"``, ``"grid size"``, ``"non-finite"``, ...."""
        text = str(self)
        for fragment, reason in _REASONS:
            if fragment in text:
                return reason
        return "invalid field"


#: message fragment -> reason, first match wins
_REASONS = (("invalid scenario", "invalid scenario"), ("protobuf", "not protobuf"), ("schema_version", "schema version"), ("run_id", "other run"),
            ("non-finite", "non-finite"), ("not finite", "non-finite"), ("this node expects n", "grid size"),
            ("values, expected", "array size"), ("u_shape", "array size"), ("invalid run id", "invalid name"),
            ("invalid node name", "invalid name"), ("not JSON", "invalid json"), ("status", "invalid status"),
            ("level", "invalid level"), ("mode", "invalid mode"), ("published key", "invalid published key"),
            ("invalid scenario", "invalid scenario"))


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
        raise SchemaError(f"{what}: run_id {msg.run_id[:80]!r}, expected {run_id!r}")


def _check_name(value: str, kind: str, what: str) -> None:
    """Run ids and node names must be what the key layout allows (they become key chunks)."""
    check = keys.check_run if kind == "run id" else keys.check_chunk
    try:
        check(value, kind)
    except ValueError as exc:
        raise SchemaError(f"{what}: {exc}") from None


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
        Delay samples tau(s_i) [s]. Read-only when decoded (a view of the payload).
    x : ndarray, shape (n+1,)
        State samples x(s_i, t_k). Read-only when decoded.
    u : ndarray, shape (n+1, n+1)
        Delay state u(s_i, r_j, t_k). Read-only when decoded.
    send_mono_ns, send_wall_ns : int
        Plant monotonic / Unix clock at publication [ns].
    u_applied : float
        Boundary value held over the previous period.
    x_rms : float
        RMS of the n+1 samples of x (``sqrt(mean(x_i^2))``).
    last_rtt_ns : int
        Round trip of the previous step [ns], -1 if none.
    final : bool
        The last state of the run (t = T), not to be answered.
    attempt : int
        0 on the first publication of this seq; 1, 2, ... on lockstep republications.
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
    x_rms: float = 0.0
    last_rtt_ns: int = -1
    final: bool = False
    attempt: int = 0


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
    attempt: int = 0,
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
    attempt : int
        Republication count of this seq (0 the first time).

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
    x_rms = math.sqrt(float(np.dot(x, x)) / m)
    head, n_field, tag_tau, tag_x, tag_u, shape = _state_layout(run_id, m)
    return b"".join((
        head,
        wire.f_varint(3, int(seq)),
        wire.f_double(4, float(t)),
        n_field,
        tag_tau, tau.astype("<f8", copy=False).tobytes(),
        tag_x, x.astype("<f8", copy=False).tobytes(),
        tag_u, u.astype("<f8", copy=False).tobytes(),
        shape,
        wire.f_varint(10, mono_ns() if send_mono_ns is None else int(send_mono_ns)),
        wire.f_varint(11, wall_ns() if send_wall_ns is None else int(send_wall_ns)),
        wire.f_double(12, float(u_applied)),
        wire.f_double(13, x_rms),
        wire.f_varint(14, int(last_rtt_ns)),
        wire.f_varint(15, 1 if final else 0),
        wire.f_varint(16, int(attempt)),
    ))


_LAYOUTS: dict[tuple[str, int], tuple[bytes, ...]] = {}


def _state_layout(run_id: str, m: int) -> tuple[bytes, ...]:
    """The parts of a State's encoding that depend only on the run id and the grid (built once per pair)."""
    lay = _LAYOUTS.get((run_id, m))
    if lay is None:
        if len(_LAYOUTS) > 4096:        # a fleet has one per plant; bound it all the same
            _LAYOUTS.clear()
        lay = _LAYOUTS[(run_id, m)] = (
            wire.f_varint(1, SCHEMA_VERSION) + wire.f_bytes(2, run_id.encode()),
            wire.f_varint(5, m - 1),
            wire.key(6, wire.WIRE_LEN) + wire.varint(8 * m),
            wire.key(7, wire.WIRE_LEN) + wire.varint(8 * m),
            wire.key(8, wire.WIRE_LEN) + wire.varint(8 * m * m),
            wire.f_packed_varints(9, (m, m)),
        )
    return lay


_EMPTY = np.empty(0)


_PB_STATE = pb.State


def _fast_state_fields(payload: bytes) -> tuple | None:
    """The State's fields (order of :data:`services.wire.STATE_FIELDS`), arrays as views; None to use protobuf."""
    f = wire.read_state(payload)
    if f is None:
        return None
    (sv, run, seq, t, n, tau, x, u, shape, mono, wall, u_applied, x_rms, rtt, final, attempt) = f
    return (sv, run, seq, t, n, _EMPTY if tau is None else tau, _EMPTY if x is None else x,
            _EMPTY if u is None else u, [] if shape is None else [v & 0xFFFFFFFF for v in shape],
            wire.as_int64(mono), wire.as_int64(wall), u_applied, x_rms, wire.as_int64(rtt), final, attempt)


def _generic_state_fields(payload: bytes, what: str) -> tuple:
    """The same fields through the generated (C) protobuf parser, arrays copied into float64 arrays."""
    msg = _PB_STATE()
    try:
        msg.ParseFromString(payload)
    except DecodeError as exc:
        raise SchemaError(f"{what}: payload ({len(payload)} bytes) is not a pide.v1.State protobuf: {exc}") from None
    f64 = np.float64
    return (msg.schema_version, msg.run_id, msg.seq, msg.t, msg.n, np.asarray(msg.tau, f64), np.asarray(msg.x, f64),
            np.asarray(msg.u, f64), list(msg.u_shape), msg.send_mono_ns, msg.send_wall_ns, msg.u_applied,
            msg.x_rms, msg.last_rtt_ns, msg.final, msg.attempt)


def decode_state(payload: bytes, *, run_id: str | None = None, n: int | None = None) -> StateData:
    """Parse and validate a ``pide.v1.State`` payload.

    Large states (:data:`FAST_DECODE_BYTES`) in the standard packed encoding are read in one
    pass with the arrays as read-only views of ``payload`` (no copy); smaller ones, and any
    other encoding, go through the generated parser into fresh arrays.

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
        Not a State, wrong version / run / size, or a non-finite t, tau, x or u.
    """
    if not isinstance(payload, bytes):
        payload = bytes(payload)
    # the generated (C) parser is cheaper for small states; its per-element array conversion makes the
    # one-pass view reader cheaper from about n = 90 (measured in instructions: docs/SERVICE.md)
    f = _fast_state_fields(payload) if len(payload) >= FAST_DECODE_BYTES else None
    if f is None:
        f = _generic_state_fields(payload, "state")
    (sv, run, seq, t, nn, tau, x, u, shape, mono, wall, u_applied, x_rms, rtt, final, attempt) = f
    m = nn + 1
    if (sv != SCHEMA_VERSION or (run_id is not None and run != run_id) or nn < 1 or (n is not None and nn != n)
            or tau.size != m or x.size != m or u.size != m * m or shape != [m, m]):
        _state_error(f, run_id, n)                 # says which check failed (the rare path)
    u = u.reshape(m, m)
    # one sum of everything: finite unless some value is NaN/inf (or the sum overflows near 1e308)
    if not math.isfinite(float(tau.sum() + x.sum() + u.sum())):
        what = f"state seq {seq}"
        _finite("tau", tau, what)
        _finite("x", x, what)
        _finite("u", u, what)
    if not math.isfinite(t):
        raise SchemaError(f"state seq {seq}: t is not finite ({t})")
    return StateData(run, seq, t, nn, tau, x, u, mono, wall, u_applied, x_rms, rtt, final, attempt)


def _state_error(f: tuple, run_id: str | None, n: int | None) -> None:
    """Raise the SchemaError naming the first failed check of :func:`decode_state`."""
    (sv, run, seq, _t, nn, tau, x, u, shape, *_rest) = f
    m = nn + 1
    if sv != SCHEMA_VERSION:
        raise SchemaError(f"state: schema_version {sv}, expected {SCHEMA_VERSION}"
                          + (" (field missing or payload of another type?)" if sv == 0 else ""))
    what = f"state seq {seq}"
    if run_id is not None and run != run_id:
        raise SchemaError(f"{what}: run_id {run[:80]!r}, expected {run_id!r}")
    if nn < 1:
        raise SchemaError(f"{what}: n = {nn}, must be >= 1")
    if n is not None and nn != n:
        raise SchemaError(f"{what}: n = {nn}, this node expects n = {n}")
    if tau.size != m or x.size != m:
        raise SchemaError(f"{what}: tau has {tau.size} and x has {x.size} values, expected n+1 = {m}")
    if u.size != m * m:
        raise SchemaError(f"{what}: u has {u.size} values, expected (n+1)^2 = {m * m}")
    raise SchemaError(f"{what}: u_shape {shape[:8]}, expected [{m}, {m}]")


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
    """A decoded ``pide.v1.RunMeta``; ``scenario`` is ``Scenario.to_dict()``.

    ``s`` and ``r`` are the grids ``i/n`` (shape (n+1,)); ``control_period`` is in seconds of
    plant time; ``rate_hz`` is the realtime rate (0 in lockstep).
    """

    run_id: str
    scenario: dict
    n: int
    s: np.ndarray
    r: np.ndarray
    control_period: float
    steps: int
    mode: RunMode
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
    mode: RunMode | str,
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
        steps=int(steps), mode=RunMode(mode).value, rate_hz=float(rate_hz), versions=dict(versions or {}),
        scheme=scheme, domain=domain, start_wall_ns=wall_ns() if start_wall_ns is None else int(start_wall_ns),
    )
    return msg.SerializeToString()


def decode_meta(payload: bytes, *, run_id: str | None = None) -> MetaData:
    """Parse and validate a ``pide.v1.RunMeta`` payload (raises :class:`SchemaError`).

    Checked: the run id (a valid key chunk sequence, and ``run_id`` if given), the scenario is a
    JSON object, ``n >= 1`` with ``n+1`` grid values, a finite positive control period, a known
    mode and a finite non-negative rate.
    """
    msg = _parse(pb.RunMeta, payload, "run metadata")
    _check_run(msg, run_id, "run metadata")
    _check_name(msg.run_id, "run id", "run metadata")
    try:
        scenario = json.loads(msg.scenario_json)
    except (ValueError, RecursionError) as exc:   # JSONDecodeError, or an integer beyond int()'s digit limit
        raise SchemaError(f"run metadata: scenario_json is not JSON: {exc}") from None
    if not isinstance(scenario, dict):
        raise SchemaError(f"run metadata: scenario_json is a JSON {type(scenario).__name__}, not an object")
    if msg.n < 1 or len(msg.s) != msg.n + 1 or len(msg.r) != msg.n + 1:
        raise SchemaError(f"run metadata: n = {msg.n} with {len(msg.s)} s and {len(msg.r)} r samples")
    if not (math.isfinite(msg.control_period) and msg.control_period > 0):
        raise SchemaError(f"run metadata: control_period must be a positive number, got {msg.control_period}")
    if not (math.isfinite(msg.rate_hz) and msg.rate_hz >= 0):
        raise SchemaError(f"run metadata: rate_hz must be a finite number >= 0, got {msg.rate_hz}")
    try:
        mode = RunMode(msg.mode)
    except ValueError:
        raise SchemaError(f"run metadata: mode {msg.mode[:40]!r} is not one of "
                          f"{', '.join(m.value for m in RunMode)}") from None
    return MetaData(
        run_id=msg.run_id, scenario=scenario, n=msg.n, s=np.asarray(msg.s), r=np.asarray(msg.r),
        control_period=msg.control_period, steps=msg.steps, mode=mode, rate_hz=msg.rate_hz,
        versions=dict(msg.versions), scheme=msg.scheme, domain=msg.domain, start_wall_ns=msg.start_wall_ns,
    )


# ----------------------------------------------------------------------------- Event

@dataclass
class EventData:
    """A decoded ``pide.v1.Event``; ``reason`` is the event's stable category within its ``kind``."""

    run_id: str
    node: str
    level: LogLevel
    kind: str
    text: str
    seq: int = 0
    value: float = 0.0
    send_mono_ns: int = 0
    send_wall_ns: int = 0
    reason: str = ""


def encode_event(run_id: str, node: str, level: LogLevel | str, kind: str, text: str, *, seq: int = 0,
                 value: float = 0.0, reason: str = "") -> bytes:
    """Serialize a ``pide.v1.Event``.

    Raises
    ------
    ValueError
        ``level`` is not a :class:`~services.enums.LogLevel` value.
    """
    try:
        level = LogLevel(level)
    except ValueError:
        raise ValueError(f"event level must be info, warning or error, got {level!r}") from None
    return pb.Event(
        schema_version=SCHEMA_VERSION, run_id=run_id, node=node, level=level.value, kind=kind, text=text,
        seq=int(seq), value=float(value), send_mono_ns=mono_ns(), send_wall_ns=wall_ns(), reason=reason,
    ).SerializeToString()


def decode_event(payload: bytes, *, run_id: str | None = None) -> EventData:
    """Parse and validate a ``pide.v1.Event`` payload (raises :class:`SchemaError`)."""
    msg = _parse(pb.Event, payload, "event")
    _check_run(msg, run_id, "event")
    _check_name(msg.node, "node name", "event")
    try:
        level = LogLevel(msg.level)
    except ValueError:
        raise SchemaError(f"event: level {msg.level[:40]!r} is not one of info, warning, error") from None
    return EventData(msg.run_id, msg.node, level, msg.kind, msg.text, msg.seq, msg.value,
                     msg.send_mono_ns, msg.send_wall_ns, msg.reason)


# ----------------------------------------------------------------------------- NodeSummary

@dataclass
class SummaryData:
    """A decoded ``pide.v1.NodeSummary``; ``stats`` is the parsed ``stats_json`` (a dict).

    ``published`` maps each full Zenoh key the node published on (e.g. ``pide/r1/state``) to the
    number of messages it put there, its own summary excluded.
    """

    run_id: str
    node: str
    status: NodeStatus
    published: dict[str, int]
    steps: int = 0
    deadline_misses: int = 0
    fallbacks: int = 0
    final_x_norm: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    send_mono_ns: int = 0
    send_wall_ns: int = 0
    reason: str = ""

    @property
    def ok(self) -> bool:
        """True when the node finished its work normally."""
        return self.status is NodeStatus.OK


def encode_summary(
    run_id: str,
    node: str,
    status: NodeStatus | str,
    published: dict[str, int],
    *,
    reason: str = "",
    steps: int = 0,
    deadline_misses: int = 0,
    fallbacks: int = 0,
    final_x_norm: float = 0.0,
    stats: dict[str, Any] | None = None,
) -> bytes:
    """Serialize a ``pide.v1.NodeSummary`` (``published``: key -> count, the summary itself excluded)."""
    return pb.NodeSummary(
        schema_version=SCHEMA_VERSION, run_id=run_id, node=node, status=NodeStatus(status).value,
        published={k: int(v) for k, v in published.items()}, steps=int(steps),
        deadline_misses=int(deadline_misses), fallbacks=int(fallbacks), final_x_norm=float(final_x_norm),
        send_mono_ns=mono_ns(), send_wall_ns=wall_ns(), stats_json=json.dumps(stats or {}, sort_keys=True,
                                                                                default=_json_default),
        reason=reason,
    ).SerializeToString()


def decode_summary(payload: bytes, *, run_id: str | None = None) -> SummaryData:
    """Parse and validate a ``pide.v1.NodeSummary`` payload (raises :class:`SchemaError`).

    Checked: run id and node name, a known status, ``stats_json`` a JSON object, and the keys of
    ``published`` concrete pide keys of this summary's run.
    """
    msg = _parse(pb.NodeSummary, payload, "node summary")
    _check_run(msg, run_id, "node summary")
    _check_name(msg.run_id, "run id", "node summary")
    _check_name(msg.node, "node name", "node summary")
    try:
        status = NodeStatus(msg.status)
    except ValueError:
        raise SchemaError(f"node summary: status {msg.status[:40]!r} is not one of "
                          f"{', '.join(s.value for s in NodeStatus)}") from None
    try:
        stats = json.loads(msg.stats_json) if msg.stats_json else {}
    except (ValueError, RecursionError) as exc:   # JSONDecodeError, or an integer beyond int()'s digit limit
        raise SchemaError(f"node summary: stats_json is not JSON: {exc}") from None
    if not isinstance(stats, dict):
        raise SchemaError(f"node summary: stats_json is a JSON {type(stats).__name__}, not an object")
    for k in msg.published:
        try:
            run, _, _ = keys.parse(k)
        except ValueError:
            raise SchemaError(f"node summary: published key {k[:80]!r} is not a pide key") from None
        if run != msg.run_id:
            raise SchemaError(f"node summary: published key {k[:80]!r} belongs to another run")
    return SummaryData(
        run_id=msg.run_id, node=msg.node, status=status, published=dict(msg.published),
        steps=msg.steps, deadline_misses=msg.deadline_misses, fallbacks=msg.fallbacks,
        final_x_norm=msg.final_x_norm, stats=stats, send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns,
        reason=msg.reason,
    )


def _json_default(v):
    """numpy scalars and enums in ``stats`` as plain JSON values."""
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON serializable: {type(v).__name__}")


# ----------------------------------------------------------------------------- any message

#: message type -> decoder that fully validates a payload of that type
DECODERS = {
    "pide.v1.State": decode_state,
    "pide.v1.Control": lambda p: decode_control(p, require_finite=False),
    "pide.v1.RunMeta": decode_meta,
    "pide.v1.Event": decode_event,
    "pide.v1.NodeSummary": decode_summary,
}


def decode_any(type_name: str, payload: bytes):
    """Decode and validate a payload of the named type (as the consumers of that key do).

    Raises :class:`SchemaError` for an unknown type or an invalid payload.
    """
    dec = DECODERS.get(type_name)
    if dec is None:
        raise SchemaError(f"unknown message type {type_name!r}")
    return dec(payload)


def header_fields(type_name: str, payload: bytes) -> tuple[int, int]:
    """``(seq, send_wall_ns)`` of any pide message, for MCAP sequence / publish_time.

    Messages without a ``seq`` field give 0. Raises :class:`SchemaError` if unparsable.
    """
    msg = decode_any(type_name, payload)
    seq = getattr(msg, "seq", 0)
    send = getattr(msg, "send_wall_ns", 0) or getattr(msg, "start_wall_ns", 0)
    return int(seq), int(send)
