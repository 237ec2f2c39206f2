"""The codec of the pide service: every message, both directions, in one module (protobuf ``pide.v1``, version 3).

The messages are defined in ``services/pide.proto`` (generated code: ``pide_pb2.py``). Every node
builds and parses payloads only through the ``encode_*`` / ``decode_*`` functions here, and the
recorder stores the received bytes unchanged, so the wire and the log hold the same bytes.

Encoding is the generated (upb, C) serializer: the arrays of a State are ``bytes`` fields
holding float64 little-endian values, so encoding copies each array once and decoding gives
NumPy views of the parsed bytes, with no per-element Python work. Every timestamp is given by
the caller (the node's clock): no encoder reads a clock.

Decoding validates, vectorised, and raises :class:`SchemaError` (a ``ValueError``) whose
message says what was wrong and whose :attr:`SchemaError.reason` is the
:class:`~services.enums.Reason` set where the check failed: a payload that is not the expected
protobuf, another schema version, another run id, arrays of the wrong size, a delay state of
the wrong form, non-finite numbers, negative timestamps, invalid names. Consumers pass what
they know of the run (its :class:`MetaData`) and get exactly the checks the plant, the
controller and the recorder share, so they accept and refuse the same messages.

Versions: 3 is written. 2 is read too: its arrays were ``repeated double`` (packed), which is
the same bytes on the wire as version 3's ``bytes`` fields; it has no outlet history, no
``delay_state`` (read as ``grid``) and no ``instance`` fields. Version 3 added
``State.history``, ``history_dt``, ``history_t0``, ``RunMeta.delay_state``, ``history_len``,
``history_dt``, ``instance``, ``NodeSummary.instance`` and the status ``diverged``.
"""

from __future__ import annotations

import json
import math
import struct
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError

from pide import native
from pide.delay_state import DelayStateKind, OutletHistory
from pide.errors import PideError
from pide.jsonable import dumps as json_dumps
from pide.jsonable import loads_strict
from pide.scenario import MAX_HISTORY_LEN, MAX_N, Scenario
from pide.sums import weighted_sum
from services import keys
from services import pide_pb2 as pb
from services.enums import LogLevel, NodeStatus, Reason, RunMode

__all__ = [
    "SCHEMA_VERSION", "READABLE_VERSIONS", "READABLE_VERSION_BITS", "MAX_PAYLOAD", "state_head", "SchemaError",
    "StateData", "ControlData", "MetaData", "EventData", "SummaryData", "encode_state", "decode_state",
    "encode_control", "decode_control", "answer_state", "encode_meta", "decode_meta", "encode_event", "decode_event",
    "encode_summary", "decode_summary", "decode_any", "DECODERS", "file_descriptor_set",
]

SCHEMA_VERSION = 3
#: schema versions a reader accepts (live and recorded): 2's payloads parse with version 3's schema
READABLE_VERSIONS = frozenset({2, 3})
#: the readable versions as the compiled parsers take them (bit v set for version v)
READABLE_VERSION_BITS = sum(1 << v for v in READABLE_VERSIONS)
#: the compiled State and Control codec (pide.native), None where the Python reference runs
_native = native.load("services._wire_native")
if _native is not None:
    _parse_state, _pack_state = _native.parse_state, _native.pack_state
    _parse_control, _pack_control = _native.parse_control, _native.pack_control
    _answer_state = _native.answer_state
#: longest text fields accepted in events and summaries [characters]
MAX_TEXT = 4096
MAX_REASON = 200
#: largest payload of each message type a decoder parses [bytes]: a State of the largest scenario (the
#: (n+1)^2 grid at ``MAX_N``, or ``MAX_HISTORY_LEN`` history samples) with room for its header; the others far
#: above what a node sends (a RunMeta's four expressions are at most 2000 characters each)
MAX_PAYLOAD: dict[str, int] = {
    "State": 8 * ((MAX_N + 1) ** 2 + 2 * (MAX_N + 1) + MAX_HISTORY_LEN) + 64 * 1024,
    "Control": 4 * 1024,
    "RunMeta": 256 * 1024,
    "Event": 64 * 1024,
    "NodeSummary": 1024 * 1024,
}


class SchemaError(PideError, ValueError):
    """A payload that does not decode to a valid message of the expected type.

    Parameters
    ----------
    text : str
        What was wrong, in one line.
    reason : Reason
        The stable category of the failure (counted per reason), set where the check failed.
    """

    def __init__(self, text: str, reason: Reason = Reason.INVALID_FIELD):
        super().__init__(text)
        self.reason = Reason(reason)


def file_descriptor_set() -> bytes:
    """Serialized ``google.protobuf.FileDescriptorSet`` of ``pide.proto`` (the MCAP schema data)."""
    fds = descriptor_pb2.FileDescriptorSet()
    pb.DESCRIPTOR.CopyToProto(fds.file.add())
    return fds.SerializeToString()


# ----------------------------------------------------------------------------- shared checks

def _check_size(payload: bytes, type_name: str, what: str) -> None:
    """Refuse a payload larger than :data:`MAX_PAYLOAD` of its type before it is parsed."""
    limit = MAX_PAYLOAD[type_name]
    if len(payload) > limit:
        raise SchemaError(f"{what}: payload of {len(payload):,} bytes; the limit of a {type_name} is {limit:,} "
                          f"(MAX_PAYLOAD)", Reason.OUT_OF_RANGE)


def _parse(cls, payload: bytes, what: str):
    _check_size(payload, cls.DESCRIPTOR.name, what)
    msg = cls()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, TypeError) as exc:
        raise SchemaError(f"{what}: payload ({len(payload)} bytes) is not a {cls.DESCRIPTOR.full_name} protobuf: {exc}",
                          Reason.NOT_PROTOBUF) from None
    if msg.schema_version not in READABLE_VERSIONS:
        raise SchemaError(
            f"{what}: schema_version {msg.schema_version}, expected {SCHEMA_VERSION}"
            + (" (field missing or payload of another type?)" if msg.schema_version == 0 else ""),
            Reason.SCHEMA_VERSION)
    return msg


def _check_run(got: str, run_id: str | None, what: str) -> None:
    if run_id is not None and got != run_id:
        raise SchemaError(f"{what}: run_id {got[:80]!r}, expected {run_id!r}", Reason.OTHER_RUN)


def _check_name(value: str, kind: str, what: str) -> None:
    """Run ids, node names and instance ids must be what the key layout allows (they become key chunks)."""
    check = keys.check_run if kind == "run id" else keys.check_chunk
    try:
        check(value, kind)
    except ValueError as exc:
        raise SchemaError(f"{what}: {exc}", Reason.INVALID_NAME) from None


def _check_instance(value: str, what: str) -> None:
    if value:
        _check_name(value, "instance id", what)


def _check_times(what: str, **times: int) -> None:
    """Timestamps and durations [ns] must be >= 0 (a recording's publish_time is unsigned)."""
    for name, v in times.items():
        if v < 0:
            raise SchemaError(f"{what}: {name} = {v} is negative", Reason.OUT_OF_RANGE)


def _check_finite(what: str, **values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise SchemaError(f"{what}: {name} is not finite ({v})", Reason.NON_FINITE)


def _finite_array(name: str, arr: np.ndarray, what: str) -> None:
    bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
    if bad:
        raise SchemaError(f"{what}: {name} has {bad} non-finite value(s)", Reason.NON_FINITE)


_add_reduce = np.add.reduce


def _as_bytes(payload) -> bytes:
    return payload if isinstance(payload, bytes) else bytes(payload)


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
        Plant time t_k [time units].
    n : int
        Grid parameter; tau and x have n+1 points.
    tau : ndarray, shape (n+1,)
        Delay samples tau(s_i) [time units]. Read-only when decoded (a view of the payload).
    x : ndarray, shape (n+1,)
        State samples x(s_i, t_k). Read-only when decoded.
    u : ndarray, shape (n+1, n+1), or None
        Grid delay state u(s_i, r_j, t_k); None when the state carries an outlet history.
    history : OutletHistory or None
        Outlet history ``y(t_k - (H-1-j) dt)``, shape (H,), when the run's delay state is ``history``.
    send_mono_ns, send_wall_ns : int
        Plant monotonic / Unix clock at publication [ns], >= 0.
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
    schema_version : int
        The version the payload was written with (2 or 3).
    """

    run_id: str
    seq: int
    t: float
    n: int
    tau: np.ndarray
    x: np.ndarray
    u: np.ndarray | None
    send_mono_ns: int = 0
    send_wall_ns: int = 0
    u_applied: float = 0.0
    x_rms: float = 0.0
    last_rtt_ns: int = -1
    final: bool = False
    attempt: int = 0
    history: OutletHistory | None = None
    schema_version: int = SCHEMA_VERSION
    #: grid: ``[x, u.ravel()]`` as one read-only view (the exact law's weights meet it in one sum); None otherwise
    xu: np.ndarray | None = None

    def xu_values(self) -> tuple[np.ndarray | bytes, int]:
        """Where the grid state's ``[x, u.ravel()]`` is: a float64 vector (or raw float64 bytes) and the index of
        ``x[0]`` in it; the values run on to its end. A law reads them in place (one weighted sum)."""
        assert self.xu is not None, "xu_values is for grid states"
        return self.xu, 0

    def history_values(self) -> tuple[np.ndarray | bytes, int, np.ndarray | bytes, int]:
        """Where a history state's ``x`` and ``y`` are: ``(x values, index of x[0], y values, index of y[0])``, the
        values float64 vectors or raw float64 bytes (n+1 and H values from those indices on)."""
        assert self.history is not None, "history_values is for history states"
        return self.x, 0, self.history.y, 0

    def history_form(self) -> tuple[float, int, float | None] | None:
        """``(dt, H, t)`` of the outlet history (spacing, samples, time of the newest sample), None for a grid
        state."""
        h = self.history
        return None if h is None else (float(h.dt), h.length, cast(float | None, h.t))

    @property
    def tau_bytes(self) -> bytes:
        """``tau``'s float64 bytes (a backend's cache key of its gains per delay profile)."""
        return self.tau.tobytes()

    @property
    def delay(self) -> np.ndarray | OutletHistory:
        """The delay state a backend takes as its third argument: the grid ``u`` or the :class:`OutletHistory`."""
        if self.history is not None:
            return self.history
        assert self.u is not None, "a State carries a grid u or an outlet history"
        return self.u

    @property
    def delay_kind(self) -> DelayStateKind:
        """Which form the delay state has."""
        return DelayStateKind.HISTORY if self.history is not None else DelayStateKind.GRID


def encode_state(run_id: str, seq: int, t: float, tau: np.ndarray, x: np.ndarray,
                 u: np.ndarray | OutletHistory | None, *, send_mono_ns: int, send_wall_ns: int,
                 u_applied: float = 0.0, last_rtt_ns: int = -1, final: bool = False, attempt: int = 0) -> bytes:
    """Serialize a ``pide.v1.State``.

    Parameters
    ----------
    run_id : str
    seq : int
        Control step k >= 0.
    t : float
        Plant time [time units].
    tau, x : array_like, shape (n+1,)
    u : ndarray of shape (n+1, n+1), or OutletHistory
        The delay state: the grid ``u``, or the outlet history (then ``u`` and ``u_shape`` are empty).
    send_mono_ns, send_wall_ns : int
        The sender's monotonic and Unix clocks at publication [ns], >= 0.
    u_applied : float
        Boundary value held over the previous period.
    last_rtt_ns : int
        Previous step's round trip [ns] or -1.
    final : bool
        The last state of the run (t = T), which no controller answers.
    attempt : int
        Republication count of this seq (0 the first time).

    Returns
    -------
    bytes
        Standard protobuf encoding.

    Raises
    ------
    ValueError
        If the shapes are inconsistent or a time is negative.
    """
    if _native is not None:
        m = getattr(x, "size", 0)
        lay = _LAYOUTS.get((run_id, m))       # (_state_layout's cache, read here: a call less per state)
        head = (lay if lay is not None else _state_layout(run_id, m))[0] if m >= 2 else b""
        if isinstance(u, OutletHistory):
            packed = _pack_state(head, seq, t, tau, x, None, u.y, u.dt, send_mono_ns, send_wall_ns, u_applied,
                                 last_rtt_ns, final, attempt)
        else:
            packed = _pack_state(head, seq, t, tau, x, u, None, 0.0, send_mono_ns, send_wall_ns, u_applied,
                                 last_rtt_ns, final, attempt)
        if packed is not None:
            return packed
    return encode_state_reference(run_id, seq, t, tau, x, u, send_mono_ns=send_mono_ns, send_wall_ns=send_wall_ns,
                                  u_applied=u_applied, last_rtt_ns=last_rtt_ns, final=final, attempt=attempt)


def encode_state_reference(run_id: str, seq: int, t: float, tau: np.ndarray, x: np.ndarray,
                           u: np.ndarray | OutletHistory | None, *, send_mono_ns: int, send_wall_ns: int,
                           u_applied: float = 0.0, last_rtt_ns: int = -1, final: bool = False,
                           attempt: int = 0) -> bytes:
    """:func:`encode_state` in Python (what the compiled codec must equal byte for byte; it takes what that
    codec leaves: other dtypes, lists, and the arguments it refuses)."""
    tau = _ascontiguous(tau, _F8)
    x = _ascontiguous(x, _F8)
    if x.ndim != 1 or x.size < 2:
        raise ValueError(f"state x must have shape (n+1,) with n >= 1, got {x.shape}")
    m = x.size
    if tau.shape != (m,):
        raise ValueError(f"state tau must have shape ({m},) like x, got {tau.shape}")
    if seq < 0 or send_mono_ns < 0 or send_wall_ns < 0:
        raise ValueError(f"seq and send times must be >= 0, got seq {seq}, mono {send_mono_ns}, wall {send_wall_ns}")
    # the protobuf wire format written directly (fields in number order, proto3 defaults omitted: byte for byte
    # what the generated serializer writes, tested), with the parts that depend only on the run id and the grid
    # built once
    head, n_part, tau_tag, x_tag, u_tag, shape_part = _state_layout(run_id, m)
    t = float(t)
    # fields 10..16 (and 17..19, the history) by the generated serializer of a State holding only them: it writes
    # them in number order after the arrays, as it would in the whole message, in less time than Python's varints
    tail = _PB_STATE_NEW(send_mono_ns=send_mono_ns, send_wall_ns=send_wall_ns, u_applied=u_applied, x_rms=_rms(x),
                         last_rtt_ns=last_rtt_ns, final=final, attempt=attempt)
    front = head + (_F_SEQ + _varint(seq) if seq else b"") + _d(_F_T, t) + n_part
    if isinstance(u, OutletHistory):
        y = _ascontiguous(u.y, _F8)
        if y.ndim != 1 or y.size < 2:
            raise ValueError(f"state history must have shape (H,) with H >= 2, got {y.shape}")
        dt = float(u.dt)
        tail.history, tail.history_dt, tail.history_t0 = y.tobytes(), dt, t - (y.size - 1) * dt
        return b"".join((front, tau_tag, tau.tobytes(), x_tag, x.tobytes(), tail.SerializeToString()))
    u = _ascontiguous(u, _F8)
    if u.shape != (m, m):
        raise ValueError(f"state u must have shape ({m}, {m}), got {u.shape}")
    return b"".join((front, tau_tag, tau.tobytes(), x_tag, x.tobytes(), u_tag, u.tobytes(), shape_part,
                     tail.SerializeToString()))


_F8 = np.dtype("<f8")
_ascontiguous = np.ascontiguousarray
_PB_STATE_NEW = pb.State


# ----------------------------------------------------------------------------- the State's wire format
_U64 = (1 << 64) - 1
_SMALL_VARINTS = [bytes((i,)) for i in range(0x80)]
_pack_d = struct.Struct("<d").pack


def _varint(v: int) -> bytes:
    """Base-128 varint of ``v`` (a negative int64 as its 10-byte two's complement).

    Two 7-bit groups at a time from a table of the 16384 two-byte pairs, and the part above bit 28 (a clock's,
    which changes every 0.27 s) from a small cache: a 64-bit clock in a few operations on small integers
    instead of a loop over its bytes (:func:`_varint_reference` is that loop; tested equal).
    """
    if 0 <= v < 0x80:
        return _SMALL_VARINTS[v]
    v = int(v)
    if v < 0:
        v &= _U64
    if v < 0x4000:
        return bytes((v & 0x7F | 0x80, v >> 7))
    i = (v & 0x3FFF) << 1
    if v < 0x10000000:
        return _PAIRS[i:i + 2] + _varint(v >> 14)
    j = (v >> 13) & 0x7FFE
    hi = v >> 28
    rest = _HIGH.get(hi)
    if rest is None:
        if len(_HIGH) > 256:
            _HIGH.clear()
        rest = _HIGH[hi] = _varint_reference(hi)
    return _PAIRS[i:i + 2] + _PAIRS[j:j + 2] + rest


#: the two varint bytes (both with the continuation bit) of each 14-bit value c, at ``2c``
_PAIRS = b"".join(bytes((c & 0x7F | 0x80, c >> 7 | 0x80)) for c in range(1 << 14))
#: varints of ``v >> 28`` met so far (a clock has a handful over a run)
_HIGH: dict[int, bytes] = {}


def _varint_reference(v: int) -> bytes:
    """The byte-by-byte varint (what :func:`_varint` must equal; kept for the tests)."""
    if 0 <= v < 0x80:
        return _SMALL_VARINTS[v]
    v = int(v) & _U64
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def _tag(name: str, wire_type: int) -> bytes:
    """The tag of a State field, from the generated descriptor (number) and the wire type."""
    return _varint((pb.State.DESCRIPTOR.fields_by_name[name].number << 3) | wire_type)


_VARINT, _FIXED64, _LEN = 0, 1, 2
_F_SV, _F_RUN, _F_SEQ, _F_T, _F_N = (_tag("schema_version", _VARINT), _tag("run_id", _LEN), _tag("seq", _VARINT),
                                     _tag("t", _FIXED64), _tag("n", _VARINT))
_F_TAU, _F_X, _F_U, _F_U_SHAPE = _tag("tau", _LEN), _tag("x", _LEN), _tag("u", _LEN), _tag("u_shape", _LEN)
_F_MONO, _F_WALL, _F_U_APPLIED, _F_X_RMS = (_tag("send_mono_ns", _VARINT), _tag("send_wall_ns", _VARINT),
                                            _tag("u_applied", _FIXED64), _tag("x_rms", _FIXED64))
_F_RTT, _F_ATTEMPT = _tag("last_rtt_ns", _VARINT), _tag("attempt", _VARINT)
_F_FINAL_TRUE = _tag("final", _VARINT) + b"\x01"
_F_HISTORY, _F_HISTORY_DT, _F_HISTORY_T0 = (_tag("history", _LEN), _tag("history_dt", _FIXED64),
                                            _tag("history_t0", _FIXED64))


def _v(tag: bytes, value: int) -> bytes:
    """A varint field; proto3 omits 0."""
    return tag + _varint(value) if value else b""


def _d(tag: bytes, value: float) -> bytes:
    """A double field; proto3 omits +0.0 (-0.0 has another bit pattern and is written)."""
    return tag + _pack_d(value) if (value != 0.0 or math.copysign(1.0, value) < 0) else b""


_LAYOUTS: dict[tuple[str, int], tuple[bytes, ...]] = {}


def _state_layout(run_id: str, m: int) -> tuple[bytes, ...]:
    """The parts of a State's encoding that depend only on the run id and the grid (built once per pair)."""
    lay = _LAYOUTS.get((run_id, m))
    if lay is None:
        if len(_LAYOUTS) > 4096:        # a fleet has one per plant; bound it all the same
            _LAYOUTS.clear()
        run = run_id.encode()
        shape = _varint(m) * 2
        lay = _LAYOUTS[(run_id, m)] = (
            _F_SV + _varint(SCHEMA_VERSION) + (_F_RUN + _varint(len(run)) + run if run else b""),
            _v(_F_N, m - 1),
            _F_TAU + _varint(8 * m), _F_X + _varint(8 * m), _F_U + _varint(8 * m * m),
            _F_U_SHAPE + _varint(len(shape)) + shape,
        )
    return lay


def state_head(run_id: str, m: int) -> bytes:
    """The first bytes of every State of run ``run_id`` with ``m`` = n + 1 grid points: its schema version and run
    id, encoded (what a compiled writer of States puts first; :func:`encode_state` writes the same)."""
    return _state_layout(run_id, m)[0]


def _rms(x: np.ndarray) -> float:
    """``sqrt(mean(x^2))`` without overflow for |x| up to the float64 limit (a diverging plant's state).

    The squares are summed by NumPy's pairwise sum (``np.add.reduce``), which the compiled codec repeats
    operation for operation; BLAS's dot product sums in an order of its own.
    """
    ss = weighted_sum(x, x)
    if math.isfinite(ss):
        return math.sqrt(ss / x.size)
    scale = float(np.max(np.abs(x)))
    if not math.isfinite(scale):
        return math.inf
    y = x / scale
    return scale * math.sqrt(weighted_sum(y, y) / x.size)


def decode_state(payload: bytes, *, run_id: str | None = None, n: int | None = None,
                 meta: "MetaData | None" = None) -> StateData:
    """Parse and validate a ``pide.v1.State`` payload.

    Parameters
    ----------
    payload : bytes
    run_id : str, optional
        Required run id.
    n : int, optional
        Required grid parameter.
    meta : MetaData, optional
        The run's metadata: then ``n``, the form of the delay state and (history) the number and
        spacing of the samples must be the run's, exactly as the plant, the controller and the
        recorder require.

    Returns
    -------
    StateData
        Arrays are read-only views of the parsed payload.

    Raises
    ------
    SchemaError
        Not a State, wrong version / run / size / delay form, a negative time, or a non-finite value.
    """
    if type(payload) is not bytes:
        payload = bytes(payload)
    if len(payload) > _MAX_STATE:
        _check_size(payload, "State", "state")
    if meta is not None and n is None:
        n = meta.n
    if _native is not None:
        if meta is None:
            got = _parse_state(payload, run_id, -1 if n is None else n, 0, 0, 0.0, READABLE_VERSION_BITS)
        elif meta.delay_state is _HISTORY:
            got = _parse_state(payload, run_id, -1 if n is None else n, 2, meta.history_len, meta.history_dt,
                               READABLE_VERSION_BITS)
        else:
            got = _parse_state(payload, run_id, -1 if n is None else n, 1, 0, 0.0, READABLE_VERSION_BITS)
        if got is not None:
            return _state_from_native(got)
    return decode_state_reference(payload, run_id=run_id, n=n, meta=meta)


def decode_state_summed(payload: bytes, meta: "MetaData", run_id: str, tau: bytes, w1: np.ndarray, at1: int,
                        w2: np.ndarray | None = None, at2: int = 0) -> tuple[StateData, float | None, int]:
    """:func:`decode_state` with a law's weighted sum of the state's values done in the same compiled call.

    The values are the float64 numbers ``tau, x`` and the delay state (the grid ``u`` row by row, or the history
    ``y``) in wire order, indexed from 0; the sum is ``w1 . values[at1 : at1 + len(w1)]`` (plus the same of ``w2``
    at ``at2``), added as :func:`pide.sums.weighted_sum` adds, so it equals the law's own sum bit for bit.

    Parameters
    ----------
    payload : bytes
    meta : MetaData
        The run's metadata (as :func:`decode_state`'s ``meta``).
    run_id : str
        The run the state must be of.
    tau : bytes
        The delay samples the weights are for, float64 LE (8 (n+1) bytes): the sum is made only for a state whose
        ``tau`` is these bytes.
    w1, w2 : ndarray, shape (k,), float64
        The weights (``w2`` None: one sum).
    at1, at2 : int
        Index of the first value each weight meets.

    Returns
    -------
    (StateData, float or None, int)
        The state as :func:`decode_state` returns it; the sum, or None where it was not made (another ``tau``,
        weights that do not fit, a message the compiled parser leaves to the reference, no compiled codec); the
        monotonic time the sum took [ns] (0 when not made).

    Raises
    ------
    SchemaError
        As :func:`decode_state`.
    """
    if _native is not None and type(payload) is bytes and len(payload) <= _MAX_STATE:
        hist = meta.delay_state is _HISTORY
        got = _parse_state(payload, run_id, meta.n, 2 if hist else 1, meta.history_len if hist else 0,
                           meta.history_dt if hist else 0.0, READABLE_VERSION_BITS, tau, w1, at1, w2, at2)
        if got is not None:
            fields, dot, dot_ns = got
            st = _new_object(_WireState)
            st.__dict__ = fields       # (_state_from_native, inline: a call less per state)
            return st, dot, dot_ns
    return decode_state(payload, run_id=run_id, meta=meta), None, 0


def answer_state(payload: bytes, meta: "MetaData", run_id: str, tau: bytes, w1: np.ndarray, at1: int,
                 w2: np.ndarray | None, at2: int, backend: str, recv_mono_ns: int, clock: Callable[[], int],
                 wall_ns: Callable[[], int]) -> tuple[int, int, float, int, bool, float, int, bytes] | None:
    """A State summed as :func:`decode_state_summed` sums it, and the Control answering it with U = the sum, both in
    one compiled call; no decoded state is built.

    Parameters
    ----------
    payload, meta, run_id, tau, w1, at1, w2, at2 :
        As for :func:`decode_state_summed`.
    backend : str
        The Control's backend name.
    recv_mono_ns : int
        When the state arrived (monotonic, ns): the Control's ``state_recv_mono_ns``.
    clock, wall_ns : callable
        The sender's monotonic and Unix clocks [ns], read after the sum for the Control's send times.

    Returns
    -------
    (seq, attempt, t, send_mono_ns, final, U, sum_ns, control) or None
        The state's seq, attempt, time [time units], send time [ns] and ``final`` flag, the sum, the monotonic ns it
        took, and the Control as :func:`encode_control` writes it (``compute_ns`` = the sum's ns); None wherever
        :func:`decode_state_summed` would give no finite sum (the caller then takes that path, which reads the state
        again, or refuses it with its reason), and where the compiled codec is not built.
    """
    if _native is None or type(payload) is not bytes or len(payload) > _MAX_STATE:
        return None
    hist = meta.delay_state is _HISTORY
    return _answer_state(payload, run_id, meta.n, 2 if hist else 1, meta.history_len if hist else 0,
                         meta.history_dt if hist else 0.0, READABLE_VERSION_BITS, tau, w1, at1, w2, at2, SCHEMA_VERSION,
                         backend, recv_mono_ns, clock, wall_ns)


class _Lazy:
    """A StateData array made from the decoded buffer on first use, then kept in the instance (each NumPy view
    costs a few microseconds on a cold cache; a backend uses two or three of the five)."""

    def __init__(self, make: Callable[["_WireState"], Any]):
        self.make = make

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None) -> Any:
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.make(obj)
        return value


def _part(start: int, stop: int | None):
    """A lazy view of the buffer's values ``[start (n+1) : stop (n+1)]`` (to the end for None): one NumPy call."""
    def make(st: "_WireState") -> np.ndarray:
        m = st.n + 1
        count = -1 if stop is None else (stop - start) * m
        return _frombuffer(st.buffer, _F8, count, 8 * start * m)
    return make


def _tau_bytes(st: "_WireState") -> bytes:
    return _part(0, 1)(st).tobytes()


def _grid(st: "_WireState") -> np.ndarray:
    return _part(2, None)(st).reshape(st.n + 1, st.n + 1)


def _history(st: "_WireState") -> OutletHistory:
    return OutletHistory(_part(2, None)(st), st.history_dt, t=st.t)


class _WireState(StateData):
    """A :class:`StateData` read by the compiled parser: the same fields, its arrays read-only views of one buffer
    (``tau``, ``x``, then the grid or the history, float64) made when first read.

    The parser gives its instance dict (:func:`_state_from_native`): no dataclass ``__init__`` runs.
    """

    buffer: bytes   # tau, x and the delay state, float64 LE
    is_history: bool
    history_dt: float

    tau_bytes = _Lazy(_tau_bytes)   # (set by the parser: its copy of tau's bytes)
    tau = _Lazy(_part(0, 1))
    x = _Lazy(_part(1, 2))
    u = _Lazy(_grid)
    xu = _Lazy(_part(1, None))
    history = _Lazy(_history)

    @property
    def delay_kind(self) -> DelayStateKind:
        """Which form the delay state has."""
        return DelayStateKind.HISTORY if self.is_history else DelayStateKind.GRID

    def xu_values(self) -> tuple[bytes, int]:
        """The parser's buffer and the index of ``x[0]`` in its float64 values (grid states)."""
        return self.buffer, self.n + 1

    def history_values(self) -> tuple[bytes, int, bytes, int]:
        """The parser's buffer twice, with the indices of ``x[0]`` and of ``y[0]`` in its float64 values (history
        states)."""
        return self.buffer, self.n + 1, self.buffer, 2 * self.n + 2

    def history_form(self) -> tuple[float, int, float | None] | None:
        """``(dt, H, t)`` of the history (its newest sample at the state's time), None for a grid state."""
        if not self.is_history:
            return None
        return self.history_dt, len(self.buffer) // 8 - 2 * self.n - 2, self.t


def _state_from_native(fields: dict) -> StateData:
    st = _new_object(_WireState)
    st.__dict__ = fields
    return st


_new_object = object.__new__


def decode_state_reference(payload: bytes, *, run_id: str | None = None, n: int | None = None,
                           meta: "MetaData | None" = None) -> StateData:
    """:func:`decode_state` with the generated parser and the checks in Python: what the compiled parser must
    equal, and what reads (or refuses, naming why) every payload that parser leaves."""
    if type(payload) is not bytes:
        payload = bytes(payload)
    if len(payload) > _MAX_STATE:
        _check_size(payload, "State", "state")
    msg = _PB_STATE()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, TypeError) as exc:
        raise SchemaError(f"state: payload ({len(payload)} bytes) is not a pide.v1.State protobuf: {exc}",
                          Reason.NOT_PROTOBUF) from None
    # the checks in the order they are documented; the message of a failure is built only when one fails
    nn = msg.n
    if meta is not None and n is None:
        n = meta.n
    if (msg.schema_version not in READABLE_VERSIONS or (run_id is not None and msg.run_id != run_id) or nn < 1
            or (n is not None and nn != n)):
        _state_header_error(msg, run_id, n)
    m = nn + 1
    tau_b, x_b, hist_bytes = msg.tau, msg.x, msg.history
    if len(tau_b) != 8 * m or len(x_b) != 8 * m:
        raise SchemaError(f"state seq {msg.seq}: tau has {len(tau_b) / 8:g} and x has {len(x_b) / 8:g} values, "
                          f"expected n+1 = {m}", Reason.ARRAY_SIZE)
    t = msg.t
    if hist_bytes:
        if msg.u or len(msg.u_shape):
            raise SchemaError(f"state seq {msg.seq}: carries both a grid u and an outlet history", Reason.DELAY_STATE)
        dt = msg.history_dt
        if len(hist_bytes) & 7 or len(hist_bytes) < 16 or not (_isfinite(dt) and dt > 0):
            raise SchemaError(f"state seq {msg.seq}: outlet history of {len(hist_bytes)} bytes with spacing {dt}: "
                              f"needs >= 2 float64 samples and a positive spacing", Reason.ARRAY_SIZE)
        if meta is not None and (meta.delay_state is not _HISTORY or len(hist_bytes) != 8 * meta.history_len
                                 or dt != meta.history_dt):
            _check_state_form(meta, OutletHistory(_frombuffer(hist_bytes, _F8), dt, t=t), f"state seq {msg.seq}")
        every = _frombuffer(tau_b + x_b + hist_bytes, _F8)
        rest = every[2 * m:]
        history = OutletHistory(rest, dt, t=t)     # the newest sample is at the state's time
        u = xu = None
        finite = _isfinite(msg.history_t0)
    else:
        delay_b = msg.u
        if len(delay_b) != 8 * m * m or msg.u_shape != _square(m):
            _grid_error(msg, delay_b, m)
        if meta is not None and meta.delay_state is not _GRID:
            _check_state_form(meta, None, f"state seq {msg.seq}")
        # one buffer, one read-only float64 view: tau, x and the delay state are views into it
        every = _frombuffer(tau_b + x_b + delay_b, _F8)
        rest = every[2 * m:]
        u = rest.reshape(m, m)
        xu = every[m:]
        history = None
        finite = True
    tau, x = every[:m], every[m:2 * m]
    u_applied, x_rms, mono, wall, rtt = msg.u_applied, msg.x_rms, msg.send_mono_ns, msg.send_wall_ns, msg.last_rtt_ns
    # one dot product with ones: finite unless some value is NaN/inf (or the sum overflows near 1e308, which the
    # value-by-value check then clears)
    if (not (finite and _isfinite(every.dot(_ones(every.size)) + t + u_applied + x_rms)) or mono < 0 or wall < 0
            or rtt < -1):
        _state_value_error(msg, tau, x, rest, history is not None)
    return StateData(msg.run_id, msg.seq, t, nn, tau, x, u, mono, wall, u_applied, x_rms, rtt, msg.final, msg.attempt,
                     history, msg.schema_version, xu)


_MAX_STATE = MAX_PAYLOAD["State"]
_ONES: dict[int, np.ndarray] = {}


def _ones(size: int) -> np.ndarray:
    """A read-only vector of ``size`` ones (cached per size): the finiteness check's one dot product."""
    v = _ONES.get(size)
    if v is None:
        if len(_ONES) > 64:
            _ONES.clear()
        v = _ONES[size] = np.ones(size)
        v.flags.writeable = False
    return v


# the one-dot-product finiteness check of decode_state (and the value-by-value one) meets NaN, inf and values near
# 1e308 only in messages it then refuses or re-checks value by value: NumPy's "invalid value" / "overflow" warnings
# there are not news
warnings.filterwarnings("ignore", message=r"(invalid value|overflow) encountered in (reduce|dot|scalar add)",
                        category=RuntimeWarning, module=r"services\.schema")
_PB_STATE = pb.State
_GRID, _HISTORY = DelayStateKind.GRID, DelayStateKind.HISTORY
_frombuffer = np.frombuffer
_isfinite = math.isfinite
_SQUARES: dict[int, list[int]] = {}


def _square(m: int) -> list[int]:
    sq = _SQUARES.get(m)
    if sq is None:
        sq = _SQUARES[m] = [m, m]
    return sq


def _state_header_error(msg, run_id: str | None, n: int | None) -> None:
    """Raise the SchemaError of the first failed header check of :func:`decode_state`."""
    if msg.schema_version not in READABLE_VERSIONS:
        raise SchemaError(f"state: schema_version {msg.schema_version}, expected {SCHEMA_VERSION}"
                          + (" (field missing or payload of another type?)" if msg.schema_version == 0 else ""),
                          Reason.SCHEMA_VERSION)
    what = f"state seq {msg.seq}"
    _check_run(msg.run_id, run_id, what)
    if msg.n < 1:
        raise SchemaError(f"{what}: n = {msg.n}, must be >= 1", Reason.GRID_SIZE)
    raise SchemaError(f"{what}: n = {msg.n}, this node expects n = {n}", Reason.GRID_SIZE)


def _grid_error(msg, delay_b: bytes, m: int) -> None:
    what = f"state seq {msg.seq}"
    if len(delay_b) & 7:
        raise SchemaError(f"{what}: u has {len(delay_b)} bytes, not a whole number of float64 values",
                          Reason.ARRAY_SIZE)
    if len(delay_b) != 8 * m * m:
        raise SchemaError(f"{what}: u has {len(delay_b) // 8} values, expected (n+1)^2 = {m * m}", Reason.ARRAY_SIZE)
    raise SchemaError(f"{what}: u_shape {list(msg.u_shape)[:8]}, expected [{m}, {m}]", Reason.ARRAY_SIZE)


def _state_value_error(msg, tau, x, rest, is_history: bool) -> None:
    """Raise the SchemaError naming the non-finite value or the time out of range (the rare path); return when
    every value is finite after all (only the one-sum check overflowed)."""
    what = f"state seq {msg.seq}"
    _finite_array("tau", tau, what)
    _finite_array("x", x, what)
    _finite_array("history" if is_history else "u", rest, what)
    _check_finite(what, t=msg.t, u_applied=msg.u_applied, x_rms=msg.x_rms)
    if is_history:
        _check_finite(what, history_t0=msg.history_t0)
    _check_times(what, send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns)
    if msg.last_rtt_ns < -1:
        raise SchemaError(f"{what}: last_rtt_ns = {msg.last_rtt_ns}, must be -1 or >= 0", Reason.OUT_OF_RANGE)
    # every value finite, only their sum overflowed (values near the float64 limit): a valid state


def _check_state_form(meta: "MetaData", history: OutletHistory | None, what: str) -> None:
    """The delay state must have the form, the length and the spacing the run's metadata announced."""
    want = meta.delay_state
    if history is None:
        if want is not DelayStateKind.GRID:
            raise SchemaError(f"{what}: carries a grid u, but the run's delay state is {want.value}",
                              Reason.DELAY_STATE)
        return
    if want is not DelayStateKind.HISTORY:
        raise SchemaError(f"{what}: carries an outlet history, but the run's delay state is {want.value}",
                          Reason.DELAY_STATE)
    if history.length != meta.history_len or history.dt != meta.history_dt:
        raise SchemaError(f"{what}: outlet history of {history.length} samples every {history.dt:g}, the run "
                          f"announced {meta.history_len} every {meta.history_dt:g}", Reason.ARRAY_SIZE)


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


def encode_control(run_id: str, seq: int, u: float, backend: str, *, send_mono_ns: int, send_wall_ns: int,
                   compute_ns: int = 0, state_send_mono_ns: int = 0, state_recv_mono_ns: int = 0, t: float = 0.0,
                   shadow: bool = False, gain_solve_ns: int = 0) -> bytes:
    """Serialize a ``pide.v1.Control`` answering state ``seq`` with boundary value ``u``.

    ``send_mono_ns`` / ``send_wall_ns`` are the controller's clocks at publication [ns];
    ``state_send_mono_ns`` echoes the state's send time, ``state_recv_mono_ns`` is when it arrived.
    """
    latency = state_recv_mono_ns - state_send_mono_ns if state_recv_mono_ns and state_send_mono_ns else 0
    if _native is not None:
        packed = _pack_control(SCHEMA_VERSION, run_id, seq, u, backend, compute_ns, send_mono_ns, send_wall_ns,
                               state_send_mono_ns, t, shadow, gain_solve_ns, state_recv_mono_ns, latency)
        if packed is not None:
            return packed
    return _encode_control_pb(run_id, seq, u, backend, compute_ns, send_mono_ns, send_wall_ns, state_send_mono_ns,
                              t, shadow, gain_solve_ns, state_recv_mono_ns, latency)


def encode_control_reference(run_id: str, seq: int, u: float, backend: str, *, send_mono_ns: int,
                             send_wall_ns: int, compute_ns: int = 0, state_send_mono_ns: int = 0,
                             state_recv_mono_ns: int = 0, t: float = 0.0, shadow: bool = False,
                             gain_solve_ns: int = 0) -> bytes:
    """:func:`encode_control` by the generated serializer alone (what the compiled codec must equal)."""
    latency = state_recv_mono_ns - state_send_mono_ns if state_recv_mono_ns and state_send_mono_ns else 0
    return _encode_control_pb(run_id, seq, u, backend, compute_ns, send_mono_ns, send_wall_ns, state_send_mono_ns,
                              t, shadow, gain_solve_ns, state_recv_mono_ns, latency)


def _encode_control_pb(run_id, seq, u, backend, compute_ns, send_mono_ns, send_wall_ns, state_send_mono_ns, t,
                       shadow, gain_solve_ns, state_recv_mono_ns, latency) -> bytes:
    # the generated (upb) serializer: with its keyword constructor, faster than writing the fields in Python
    return _PB_CONTROL_NEW(
        schema_version=SCHEMA_VERSION, run_id=run_id, seq=int(seq), u=float(u), backend=backend,
        compute_ns=int(compute_ns), send_mono_ns=int(send_mono_ns), send_wall_ns=int(send_wall_ns),
        state_send_mono_ns=int(state_send_mono_ns), t=float(t), shadow=bool(shadow),
        gain_solve_ns=int(gain_solve_ns), state_recv_mono_ns=int(state_recv_mono_ns),
        state_latency_ns=int(latency),
    ).SerializeToString()


_PB_CONTROL_NEW = pb.Control


def decode_control(payload: bytes, *, run_id: str | None = None, require_finite: bool = True) -> ControlData:
    """Parse and validate a ``pide.v1.Control`` payload.

    Raises
    ------
    SchemaError
        Not a Control, wrong version or run, an invalid backend name, a negative time, a
        non-finite ``t`` or (``require_finite``, what the plant requires) a non-finite U.
    """
    if type(payload) is not bytes:
        payload = bytes(payload)
    if len(payload) > _MAX_CONTROL:
        _check_size(payload, "Control", "control")
    if _native is not None:
        got = _parse_control(payload, run_id, require_finite, READABLE_VERSION_BITS)
        if got is not None and got["backend"] in _GOOD_BACKENDS:
            ctrl = _new_object(ControlData)
            ctrl.__dict__ = got      # the fields, checked (no dataclass __init__ on the hot path)
            return ctrl
    return decode_control_reference(payload, run_id=run_id, require_finite=require_finite)


def decode_control_reference(payload: bytes, *, run_id: str | None = None,
                             require_finite: bool = True) -> ControlData:
    """:func:`decode_control` with the generated parser and the checks in Python (what the compiled parser must
    equal; it reads or refuses what that parser leaves, and it is the first to see a new backend's name)."""
    if type(payload) is not bytes:
        payload = bytes(payload)
    if len(payload) > _MAX_CONTROL:
        _check_size(payload, "Control", "control")
    msg = _PB_CONTROL()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, TypeError):
        _parse(pb.Control, payload, "control")    # raises the NOT_PROTOBUF error
    u, t, backend = msg.u, msg.t, msg.backend
    if (msg.schema_version not in READABLE_VERSIONS or (run_id is not None and msg.run_id != run_id)
            or (require_finite and not _isfinite(u)) or not _isfinite(t)
            or (backend not in _GOOD_BACKENDS and not _good_backend(backend)) or msg.send_mono_ns < 0
            or msg.send_wall_ns < 0 or msg.compute_ns < 0 or msg.state_send_mono_ns < 0
            or msg.state_recv_mono_ns < 0 or msg.gain_solve_ns < 0):
        _parse(pb.Control, payload, "control")        # the schema version's error, if that is what failed
        _control_error(msg, run_id, require_finite)   # names the first failed check (the rare path)
    return ControlData(msg.run_id, msg.seq, u, backend, msg.compute_ns, msg.send_mono_ns, msg.send_wall_ns,
                       msg.state_send_mono_ns, t, msg.shadow, msg.gain_solve_ns, msg.state_recv_mono_ns,
                       msg.state_latency_ns)


_PB_CONTROL = pb.Control
_MAX_CONTROL = MAX_PAYLOAD["Control"]
#: backend names already found valid key chunks (a controller has one or two)
_GOOD_BACKENDS: set[str] = set()


def _good_backend(name: str) -> bool:
    """Whether ``name`` is a valid backend name (a key chunk), remembered when it is."""
    if not _CHUNK_NAME.fullmatch(name):
        return False
    if len(_GOOD_BACKENDS) > 256:
        _GOOD_BACKENDS.clear()
    _GOOD_BACKENDS.add(name)
    return True


_CHUNK_NAME = keys.CHUNK


def _control_error(msg, run_id: str | None, require_finite: bool) -> None:
    what = f"control for seq {msg.seq} from backend {msg.backend[:40]!r}"
    _check_run(msg.run_id, run_id, what)
    if require_finite and not math.isfinite(msg.u):
        raise SchemaError(f"{what}: U is not finite ({msg.u})", Reason.NON_FINITE)
    _check_finite(what, t=msg.t)
    _check_name(msg.backend, "backend name", what)
    _check_times(what, send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns, compute_ns=msg.compute_ns,
                 state_send_mono_ns=msg.state_send_mono_ns, state_recv_mono_ns=msg.state_recv_mono_ns,
                 gain_solve_ns=msg.gain_solve_ns)


# ----------------------------------------------------------------------------- RunMeta

@dataclass
class MetaData:
    """A decoded and validated ``pide.v1.RunMeta``: the one description of a run every consumer uses.

    Attributes
    ----------
    run_id : str
    scenario : dict
        ``Scenario.to_dict()`` as sent.
    spec : Scenario
        The validated scenario built from ``scenario`` (consistent with every field below).
    n : int
        Published grid cells; ``s`` and ``r`` are the grids ``i/n``, shape (n+1,).
    control_period : float
        Sample-and-hold period [time units].
    steps : int
        Control periods in the run.
    mode : RunMode
    rate_hz : float
        Realtime rate [Hz] (0 in lockstep).
    versions : dict of str to str
    scheme, domain : str
    start_wall_ns : int
        The plant's Unix time at the start [ns].
    delay_state : DelayStateKind
        The form of every State's delay state.
    history_len : int
        History: H, the samples of each State's outlet history (0 with a grid).
    history_dt : float
        History: their spacing [time units] (0 with a grid).
    instance : str
        The plant's instance id ("" from a version-2 plant).
    schema_version : int
    """

    run_id: str
    scenario: dict
    spec: Scenario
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
    delay_state: DelayStateKind = DelayStateKind.GRID
    history_len: int = 0
    history_dt: float = 0.0
    instance: str = ""
    schema_version: int = SCHEMA_VERSION

    def differences(self, other: "MetaData") -> list[str]:
        """Names of the fields in which ``other`` describes another run than this one (empty if the same run)."""
        fields_ = ("scenario", "n", "control_period", "steps", "mode", "rate_hz", "scheme", "domain",
                   "delay_state", "history_len", "history_dt", "instance")
        return [f for f in fields_ if getattr(self, f) != getattr(other, f)]


def encode_meta(run_id: str, scenario: dict, *, n: int, control_period: float, steps: int, mode: RunMode | str,
                start_wall_ns: int, rate_hz: float = 0.0, versions: dict[str, str] | None = None, scheme: str = "",
                domain: str = "", delay_state: DelayStateKind | str = DelayStateKind.GRID, history_len: int = 0,
                history_dt: float = 0.0, instance: str = "") -> bytes:
    """Serialize a ``pide.v1.RunMeta``; ``s`` and ``r`` are the grids ``i/n``, i = 0..n; ``start_wall_ns`` [ns]."""
    grid = np.arange(n + 1, dtype=np.float64) / n
    return pb.RunMeta(
        schema_version=SCHEMA_VERSION, run_id=run_id, scenario_json=json.dumps(scenario, sort_keys=True),
        n=int(n), s=grid.tolist(), r=grid.tolist(), control_period=float(control_period),
        steps=int(steps), mode=RunMode(mode).value, rate_hz=float(rate_hz), versions=dict(versions or {}),
        scheme=scheme, domain=domain, start_wall_ns=int(start_wall_ns),
        delay_state=DelayStateKind(delay_state).value, history_len=int(history_len), history_dt=float(history_dt),
        instance=instance,
    ).SerializeToString()


def decode_meta(payload: bytes, *, run_id: str | None = None) -> MetaData:
    """Parse and validate a ``pide.v1.RunMeta`` payload: the one RunMeta decoder of every consumer.

    Checked: the run id (a valid key chunk sequence, and ``run_id`` if given); the scenario is a
    JSON object that is a valid scenario (:meth:`pide.scenario.Scenario.validate`) whose grid,
    control period, steps, scheme, domain and delay state are the ones the message states;
    ``n >= 1`` with ``n+1`` grid values; a known mode and a finite rate (> 0 in realtime); a
    non-negative start time; with a history, a length that covers the longest delay at the
    stated spacing; a valid instance id.

    Raises
    ------
    SchemaError
    """
    msg = _parse(pb.RunMeta, _as_bytes(payload), "run metadata")
    what = "run metadata"
    _check_run(msg.run_id, run_id, what)
    _check_name(msg.run_id, "run id", what)
    _check_instance(msg.instance, what)
    try:
        scenario = json.loads(msg.scenario_json)
    except (ValueError, RecursionError) as exc:   # JSONDecodeError, or an integer beyond int()'s digit limit
        raise SchemaError(f"{what}: scenario_json is not JSON: {exc}", Reason.INVALID_JSON) from None
    if not isinstance(scenario, dict):
        raise SchemaError(f"{what}: scenario_json is a JSON {type(scenario).__name__}, not an object",
                          Reason.INVALID_JSON)
    if msg.n < 1 or len(msg.s) != msg.n + 1 or len(msg.r) != msg.n + 1:
        raise SchemaError(f"{what}: n = {msg.n} with {len(msg.s)} s and {len(msg.r)} r samples", Reason.GRID_SIZE)
    if not (math.isfinite(msg.control_period) and msg.control_period > 0):
        raise SchemaError(f"{what}: control_period must be a positive number, got {msg.control_period}",
                          Reason.OUT_OF_RANGE)
    try:
        mode = RunMode(msg.mode)
    except ValueError:
        raise SchemaError(f"{what}: mode {msg.mode[:40]!r} is not one of {', '.join(m.value for m in RunMode)}",
                          Reason.INVALID_MODE) from None
    if not (math.isfinite(msg.rate_hz) and msg.rate_hz >= 0) or (mode is RunMode.REALTIME and msg.rate_hz <= 0):
        raise SchemaError(f"{what}: rate_hz must be a finite number >= 0 (> 0 in realtime), got {msg.rate_hz}",
                          Reason.OUT_OF_RANGE)
    _check_times(what, start_wall_ns=msg.start_wall_ns)
    try:
        delay_state = DelayStateKind(msg.delay_state or DelayStateKind.GRID.value)
    except ValueError:
        raise SchemaError(f"{what}: delay_state {msg.delay_state[:40]!r} is not one of "
                          f"{', '.join(k.value for k in DelayStateKind)}", Reason.DELAY_STATE) from None
    try:
        spec = Scenario.from_dict(scenario).validate()
    except (ValueError, TypeError) as exc:
        raise SchemaError(f"{what}: invalid scenario: {str(exc)[:300]}", Reason.INVALID_SCENARIO) from None
    stated = {"n": msg.n, "control_period": msg.control_period, "steps": msg.steps, "scheme": msg.scheme,
              "domain": msg.domain, "delay_state": delay_state}
    own = {"n": spec.n, "control_period": spec.control_period, "steps": spec.steps, "scheme": spec.scheme,
           "domain": spec.domain, "delay_state": _scenario_delay_state(spec)}
    wrong = [k for k in stated if stated[k] != own[k]]
    if wrong:
        k = wrong[0]
        raise SchemaError(f"{what}: {k} = {_shown(stated[k])} but its scenario has {_shown(own[k])}",
                          Reason.INVALID_SCENARIO)
    if delay_state is DelayStateKind.HISTORY:
        # exactly what its own scenario implies (H = ceil(tau_max M) + 1 every 1/M), which validate() caps at
        # MAX_HISTORY_LEN: a RunMeta never sets a consumer's memory beyond what its scenario needs
        want_len, want_dt = spec.history_length(), 1.0 / spec.plant_cells
        if msg.history_len > MAX_HISTORY_LEN:
            raise SchemaError(f"{what}: an outlet history of {msg.history_len} samples; the limit is "
                              f"{MAX_HISTORY_LEN:,} (MAX_HISTORY_LEN)", Reason.ARRAY_SIZE)
        if msg.history_len != want_len or not math.isclose(msg.history_dt, want_dt, rel_tol=1e-12, abs_tol=0.0):
            raise SchemaError(f"{what}: an outlet history of {msg.history_len} samples every {msg.history_dt:.6g}, "
                              f"but its scenario implies {want_len} every 1/plant.cells = {want_dt:.6g}",
                              Reason.ARRAY_SIZE)
    elif msg.history_len or msg.history_dt:
        raise SchemaError(f"{what}: history_len / history_dt set with a grid delay state", Reason.DELAY_STATE)
    return MetaData(
        run_id=msg.run_id, scenario=scenario, spec=spec, n=msg.n, s=np.asarray(msg.s), r=np.asarray(msg.r),
        control_period=msg.control_period, steps=msg.steps, mode=mode, rate_hz=msg.rate_hz,
        versions=dict(msg.versions), scheme=msg.scheme, domain=msg.domain, start_wall_ns=msg.start_wall_ns,
        delay_state=delay_state, history_len=msg.history_len, history_dt=msg.history_dt, instance=msg.instance,
        schema_version=msg.schema_version,
    )


def _scenario_delay_state(spec: Scenario) -> DelayStateKind:
    """The delay state a scenario's plant publishes (its setting, or the plant's default)."""
    return DelayStateKind(spec.delay_state_kind)


def _shown(v) -> str:
    return v.value if isinstance(v, DelayStateKind) else repr(v)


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


def encode_event(run_id: str, node: str, level: LogLevel | str, kind: str, text: str, *, send_mono_ns: int,
                 send_wall_ns: int, seq: int = 0, value: float = 0.0, reason: str = "") -> bytes:
    """Serialize a ``pide.v1.Event`` (``reason`` defaults to ``kind``; a non-finite ``value`` is sent as 0).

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
        schema_version=SCHEMA_VERSION, run_id=run_id, node=node, level=level.value, kind=kind,
        text=text[:MAX_TEXT], seq=int(seq), value=float(value) if math.isfinite(value) else 0.0,
        send_mono_ns=int(send_mono_ns), send_wall_ns=int(send_wall_ns), reason=(reason or kind)[:MAX_REASON],
    ).SerializeToString()


def decode_event(payload: bytes, *, run_id: str | None = None) -> EventData:
    """Parse and validate a ``pide.v1.Event`` payload (raises :class:`SchemaError`).

    Checked: run id and node name, a known level, a kind that is a key-chunk-like word, a
    non-empty reason and text of bounded length, a finite value and non-negative times.
    """
    msg = _parse(pb.Event, _as_bytes(payload), "event")
    what = "event"
    _check_run(msg.run_id, run_id, what)
    _check_name(msg.run_id, "run id", what)
    _check_name(msg.node, "node name", what)
    try:
        level = LogLevel(msg.level)
    except ValueError:
        raise SchemaError(f"{what}: level {msg.level[:40]!r} is not one of info, warning, error",
                          Reason.INVALID_LEVEL) from None
    try:
        keys.check_chunk(msg.kind, "event kind")
    except ValueError as exc:
        raise SchemaError(f"{what}: {exc}", Reason.INVALID_KIND) from None
    if not msg.reason or len(msg.reason) > MAX_REASON or not msg.reason.isprintable():
        raise SchemaError(f"{what}: reason must be 1..{MAX_REASON} printable characters, got {msg.reason[:40]!r}",
                          Reason.INVALID_FIELD)
    if len(msg.text) > MAX_TEXT:
        raise SchemaError(f"{what}: text of {len(msg.text)} characters, at most {MAX_TEXT}", Reason.INVALID_FIELD)
    _check_finite(what, value=msg.value)
    _check_times(what, send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns)
    return EventData(msg.run_id, msg.node, level, msg.kind, msg.text, msg.seq, msg.value, msg.send_mono_ns,
                     msg.send_wall_ns, msg.reason)


# ----------------------------------------------------------------------------- NodeSummary

@dataclass
class SummaryData:
    """A decoded ``pide.v1.NodeSummary``; ``stats`` is the parsed ``stats_json`` (a dict).

    ``published`` maps each full Zenoh key the node published on (e.g. ``pide/r1/state``) to the
    number of messages it put there, its own summary excluded. ``instance`` is the node's
    instance id ("" from a version-2 node).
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
    instance: str = ""

    @property
    def ok(self) -> bool:
        """True when the node finished its work normally."""
        return self.status is NodeStatus.OK


def encode_summary(run_id: str, node: str, status: NodeStatus | str, published: dict[str, int], *,
                   send_mono_ns: int, send_wall_ns: int, reason: str = "", steps: int = 0, deadline_misses: int = 0,
                   fallbacks: int = 0, final_x_norm: float = 0.0, stats: dict[str, Any] | None = None,
                   instance: str = "") -> bytes:
    """Serialize a ``pide.v1.NodeSummary`` (``published``: key -> count, the summary itself excluded).

    ``stats`` is written as strict JSON (non-finite numbers become ``null``, NumPy values plain numbers).

    Raises
    ------
    ValueError
        A non-finite ``final_x_norm`` (a node reports the last finite norm; ``status`` says it diverged).
    """
    if not math.isfinite(final_x_norm):
        raise ValueError(f"final_x_norm must be finite, got {final_x_norm}")
    return pb.NodeSummary(
        schema_version=SCHEMA_VERSION, run_id=run_id, node=node, status=NodeStatus(status).value,
        published={k: int(v) for k, v in published.items()}, steps=int(steps),
        deadline_misses=int(deadline_misses), fallbacks=int(fallbacks), final_x_norm=float(final_x_norm),
        send_mono_ns=int(send_mono_ns), send_wall_ns=int(send_wall_ns),
        stats_json=json_dumps(stats or {}, sort_keys=True), reason=reason[:MAX_TEXT], instance=instance,
    ).SerializeToString()


def decode_summary(payload: bytes, *, run_id: str | None = None) -> SummaryData:
    """Parse and validate a ``pide.v1.NodeSummary`` payload (raises :class:`SchemaError`).

    Checked: run id, node name and instance id, a known status, ``stats_json`` a strict JSON
    object (no NaN / Infinity), the keys of ``published`` concrete pide keys of this summary's
    run, a finite ``final_x_norm`` and non-negative times.
    """
    msg = _parse(pb.NodeSummary, _as_bytes(payload), "node summary")
    what = "node summary"
    _check_run(msg.run_id, run_id, what)
    _check_name(msg.run_id, "run id", what)
    _check_name(msg.node, "node name", what)
    _check_instance(msg.instance, what)
    try:
        status = NodeStatus(msg.status)
    except ValueError:
        raise SchemaError(f"{what}: status {msg.status[:40]!r} is not one of {', '.join(s.value for s in NodeStatus)}",
                          Reason.INVALID_STATUS) from None
    try:
        stats = loads_strict(msg.stats_json) if msg.stats_json else {}
    except (ValueError, RecursionError) as exc:   # JSONDecodeError, NaN, or an integer beyond int()'s digit limit
        raise SchemaError(f"{what}: stats_json is not JSON: {exc}", Reason.INVALID_JSON) from None
    if not isinstance(stats, dict):
        raise SchemaError(f"{what}: stats_json is a JSON {type(stats).__name__}, not an object", Reason.INVALID_JSON)
    for k in msg.published:
        try:
            run, _, _ = keys.parse(k)
        except ValueError:
            raise SchemaError(f"{what}: published key {k[:80]!r} is not a pide key",
                              Reason.INVALID_PUBLISHED_KEY) from None
        if run != msg.run_id:
            raise SchemaError(f"{what}: published key {k[:80]!r} belongs to another run", Reason.INVALID_PUBLISHED_KEY)
    _check_finite(what, final_x_norm=msg.final_x_norm)
    _check_times(what, send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns)
    return SummaryData(
        run_id=msg.run_id, node=msg.node, status=status, published=dict(msg.published), steps=msg.steps,
        deadline_misses=msg.deadline_misses, fallbacks=msg.fallbacks, final_x_norm=msg.final_x_norm, stats=stats,
        send_mono_ns=msg.send_mono_ns, send_wall_ns=msg.send_wall_ns, reason=msg.reason, instance=msg.instance,
    )


# ----------------------------------------------------------------------------- any message

#: message type -> decoder that fully validates a payload of that type, as its consumers do
DECODERS: dict[str, Callable[[bytes], Any]] = {
    "pide.v1.State": decode_state,
    "pide.v1.Control": decode_control,
    "pide.v1.RunMeta": decode_meta,
    "pide.v1.Event": decode_event,
    "pide.v1.NodeSummary": decode_summary,
}


def decode_any(type_name: str, payload: bytes, *, meta: MetaData | None = None):
    """Decode and validate a payload of the named type exactly as the consumers of that key do.

    ``meta``: the run's metadata, for the checks of a State against its run (grid, delay state).
    Raises :class:`SchemaError` for an unknown type or an invalid payload.
    """
    dec = DECODERS.get(type_name)
    if dec is None:
        raise SchemaError(f"unknown message type {type_name[:60]!r}", Reason.UNKNOWN_TYPE)
    if type_name == "pide.v1.State":
        return decode_state(payload, meta=meta)
    return dec(payload)


def send_times(msg) -> tuple[int, int]:
    """``(seq, send_wall_ns)`` of a decoded message (0 where it has none): MCAP sequence and publish_time."""
    seq = int(getattr(msg, "seq", 0))
    send = int(getattr(msg, "send_wall_ns", 0) or getattr(msg, "start_wall_ns", 0))
    return seq, send
