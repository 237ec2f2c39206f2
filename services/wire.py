"""Protobuf wire format by hand, for the one message that is large: ``pide.v1.State``.

A State carries ``(n+1)^2 + 2(n+1)`` doubles as packed fields, i.e. the raw little-endian bytes
of the arrays. Writing those bytes directly and reading them back as NumPy views (no copy, no
per-element Python objects) is what keeps a 101 x 101 state in tens of microseconds, where the
generated message class needs milliseconds. Everything here is plain protobuf encoding: the bytes
parse with any protobuf library, and :func:`read_state` gives up (returns ``None``) on anything it
was not written for, so the caller can fall back to the generic parser.
"""

from __future__ import annotations

import math
import struct

import numpy as np

WIRE_VARINT, WIRE_FIXED64, WIRE_LEN, WIRE_FIXED32 = 0, 1, 2, 5
_U64 = (1 << 64) - 1
_DBL = struct.Struct("<d")
_SMALL = [bytes((i,)) for i in range(0x80)]
_KEYS: dict[tuple[int, int], bytes] = {}


def varint(v: int) -> bytes:
    """Base-128 varint of ``v`` (negative int64 values as 10-byte two's complement)."""
    if 0 <= v < 0x80:
        return _SMALL[v]
    v &= _U64
    out = bytearray()
    while v >= 0x80:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def key(field_no: int, wire_type: int) -> bytes:
    """The tag of a field (cached)."""
    k = _KEYS.get((field_no, wire_type))
    if k is None:
        k = _KEYS[(field_no, wire_type)] = varint((field_no << 3) | wire_type)
    return k


def f_varint(field_no: int, v: int) -> bytes:
    """A varint field; proto3 omits the default 0."""
    return key(field_no, WIRE_VARINT) + varint(v) if v else b""


def f_double(field_no: int, v: float) -> bytes:
    """A double field; proto3 omits +0.0 (-0.0 has another bit pattern and is kept)."""
    return key(field_no, WIRE_FIXED64) + _DBL.pack(v) if (v != 0.0 or math.copysign(1.0, v) < 0) else b""


def f_bytes(field_no: int, data: bytes) -> bytes:
    """A length-delimited field (string, bytes, packed repeated); omitted when empty."""
    return key(field_no, WIRE_LEN) + varint(len(data)) + data if data else b""


def f_packed_doubles(field_no: int, arr: np.ndarray) -> bytes:
    """A packed ``repeated double``: the array's little-endian float64 bytes."""
    return f_bytes(field_no, np.ascontiguousarray(arr, dtype="<f8").tobytes())


def f_packed_varints(field_no: int, values) -> bytes:
    """A packed ``repeated`` varint field."""
    return f_bytes(field_no, b"".join(varint(int(v)) for v in values))


def _read_varint(buf: bytes, pos: int, end: int) -> tuple[int, int] | None:
    """``(value, next position)`` of the varint at ``pos``, or None if truncated or longer than 10 bytes."""
    result = shift = 0
    while pos < end:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return (result, pos) if shift < 64 else None
        shift += 7
        if shift >= 70:
            return None
    return None


#: the fields of ``pide.v1.State`` that :func:`read_state` returns, in this order
STATE_FIELDS = ("schema_version", "run_id", "seq", "t", "n", "tau", "x", "u", "u_shape", "send_mono_ns",
                "send_wall_ns", "u_applied", "x_rms", "last_rtt_ns", "final", "attempt")
_UNPACK_D = _DBL.unpack_from


def read_state(buf: bytes) -> tuple | None:
    """The fields of a ``pide.v1.State`` (order of :data:`STATE_FIELDS`), arrays as views of ``buf``.

    One pass over the canonical encoding (every tag one of the State's; packed doubles); the
    int64 fields are returned as unsigned 64-bit values (see :func:`as_int64`). Returns ``None``
    for anything else (an unknown or repeated field, unpacked arrays, a truncated or overlong
    varint, invalid UTF-8), so that the caller can hand the payload to a full protobuf parser.
    """
    end = len(buf)
    pos = 0
    sv = seq = n = mono = wall = rtt = attempt = 0
    final = False
    t = u_applied = x_rms = 0.0
    run = ""
    tau = x = u = shape = None
    seen = 0
    while pos < end:
        tag = buf[pos]
        pos += 1
        if tag == 0x80:                          # field 16 (attempt) has a two-byte tag: 0x80 0x01
            if pos >= end or buf[pos] != 0x01:
                return None
            pos += 1
            tag = 0x100
        wt = tag & 7
        bit = 1 << (tag >> 3)
        if seen & bit:
            return None                          # a repeated field: protobuf merge semantics, not ours
        seen |= bit
        if wt == 0:
            if pos >= end:
                return None
            b = buf[pos]
            pos += 1
            v = b
            if b >= 0x80:
                v, shift = b & 0x7F, 7
                while True:
                    if pos >= end or shift >= 70:
                        return None
                    b = buf[pos]
                    pos += 1
                    v |= (b & 0x7F) << shift
                    if b < 0x80:
                        break
                    shift += 7
                v &= _U64
            if tag == 0x08:
                sv = v
            elif tag == 0x18:
                seq = v
            elif tag == 0x28:
                n = v
            elif tag == 0x50:
                mono = v
            elif tag == 0x58:
                wall = v
            elif tag == 0x70:
                rtt = v
            elif tag == 0x78:
                final = v != 0
            elif tag == 0x100:
                attempt = v
            else:
                return None
        elif wt == 1:
            if pos + 8 > end:
                return None
            d = _UNPACK_D(buf, pos)[0]
            pos += 8
            if tag == 0x21:
                t = d
            elif tag == 0x61:
                u_applied = d
            elif tag == 0x69:
                x_rms = d
            else:
                return None
        elif wt == 2:
            r = _read_varint(buf, pos, end)
            if r is None:
                return None
            ln, pos = r
            if pos + ln > end:
                return None
            if tag == 0x12:
                try:
                    run = buf[pos:pos + ln].decode("utf-8")
                except UnicodeDecodeError:
                    return None
            elif tag == 0x32 or tag == 0x3A or tag == 0x42:
                if ln & 7:
                    return None
                a = np.frombuffer(buf, dtype="<f8", count=ln >> 3, offset=pos)
                if tag == 0x32:
                    tau = a
                elif tag == 0x3A:
                    x = a
                else:
                    u = a
            elif tag == 0x4A:
                shape = packed_varints(buf, pos, ln)
                if shape is None:
                    return None
            else:
                return None
            pos += ln
        else:
            return None
    return (sv & 0xFFFFFFFF, run, seq, t, n & 0xFFFFFFFF, tau, x, u, shape, mono, wall, u_applied, x_rms, rtt,
            final, attempt & 0xFFFFFFFF)


def as_int64(v: int) -> int:
    """Two's complement reading of a 64-bit varint (int64 fields)."""
    return v - (1 << 64) if v >= 1 << 63 else v


def packed_varints(buf: bytes, offset: int, length: int) -> list[int] | None:
    """The integers of a packed varint field, or None if it is malformed."""
    out, pos, end = [], offset, offset + length
    while pos < end:
        r = _read_varint(buf, pos, end)
        if r is None:
            return None
        v, pos = r
        out.append(v)
    return out
