"""Protobuf wire format by hand, for the one message that is large: ``pide.v1.State``.

A State carries ``(n+1)^2 + 2(n+1)`` doubles as packed fields, i.e. the raw little-endian bytes
of the arrays. Writing those bytes directly and reading them back as NumPy views (no copy, no
per-element Python objects) is what keeps a 101 x 101 state in tens of microseconds, where the
generated message class needs milliseconds. Everything here is plain protobuf encoding: the bytes
parse with any protobuf library, and :func:`scan` gives up (returns ``None``) on anything it was
not written for, so the caller can fall back to the generic parser.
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


def scan(buf: bytes) -> dict[int, tuple[int, object]] | None:
    """Split a message into its fields: ``field number -> (wire type, value)``.

    Varint fields give the (unsigned, 64-bit) integer, fixed64 fields the 8 raw bytes as an
    unsigned integer, length-delimited fields a ``(offset, length)`` pair into ``buf``.

    Returns
    -------
    dict or None
        ``None`` when the message uses anything this fast path leaves to a full protobuf parser:
        a field that occurs twice (merge semantics), groups, fixed32, field number 0, or a
        truncated / overlong encoding.
    """
    out: dict[int, tuple[int, object]] = {}
    pos, end = 0, len(buf)
    while pos < end:
        r = _read_varint(buf, pos, end)
        if r is None:
            return None
        tag, pos = r
        field_no, wt = tag >> 3, tag & 7
        if field_no == 0 or field_no in out:
            return None
        if wt == WIRE_VARINT:
            r = _read_varint(buf, pos, end)
            if r is None:
                return None
            val, pos = r
            out[field_no] = (wt, val & _U64)
        elif wt == WIRE_FIXED64:
            if pos + 8 > end:
                return None
            out[field_no] = (wt, int.from_bytes(buf[pos:pos + 8], "little"))
            pos += 8
        elif wt == WIRE_LEN:
            r = _read_varint(buf, pos, end)
            if r is None:
                return None
            length, pos = r
            if pos + length > end:
                return None
            out[field_no] = (wt, (pos, length))
            pos += length
        else:
            return None
    return out


def as_int64(v: int) -> int:
    """Two's complement reading of a 64-bit varint (int64 fields)."""
    return v - (1 << 64) if v >= 1 << 63 else v


def as_double(bits: int) -> float:
    """The float64 whose IEEE bits are the unsigned integer ``bits``."""
    return _DBL.unpack(bits.to_bytes(8, "little"))[0]


def packed_doubles(buf: bytes, offset: int, length: int) -> np.ndarray | None:
    """A read-only float64 view of a packed field (no copy), or None if its length is not a multiple of 8."""
    if length % 8:
        return None
    return np.frombuffer(buf, dtype="<f8", count=length // 8, offset=offset)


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
