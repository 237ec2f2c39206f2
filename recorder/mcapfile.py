"""Reading and writing pide MCAP files.

Layout written by the recorder:

- one channel per Zenoh key (topic = the key, e.g. ``pide/r1/state``), ``message_encoding`` =
  ``"protobuf"``, schema = the ``pide.v1.*`` type with encoding ``"protobuf"`` and the
  FileDescriptorSet of ``pide.proto`` as data (Foxglove decodes these natively);
- message data = the Zenoh payload bytes unchanged; ``log_time`` = recorder's Unix time when
  the sample arrived [ns]; ``publish_time`` = sender's ``send_wall_ns``; ``sequence`` = the
  message's ``seq`` (mod 2^32);
- zstd-compressed chunks, flushed at least every ``flush_interval`` seconds, so a recorder
  killed with SIGKILL leaves a file readable up to its last complete chunk;
- metadata records ``pide.run`` (scenario, grids, versions) and ``pide.recorder`` (counts);
- with ``--foxglove`` also the derived channels ``/pide/view/*`` (:mod:`recorder.foxglove.views`)
  and a ``pide.view`` metadata record; the channels above are unchanged.

What the writer guarantees (:class:`McapLog`):

- the file is created, never truncated (:func:`pide.paths.create_exclusive`): an existing file is
  refused in one line unless ``overwrite`` (and never while another writer holds it);
- a time or sequence that an MCAP record cannot hold is refused with :class:`FieldRangeError`
  (a ``ValueError`` naming the field) before anything is written, so the caller can count and go on;
- a failed write (disk full, I/O error) raises :class:`pide.errors.RecordingError` with the path,
  the system's reason and what the file keeps (its complete chunks, readable by :func:`read_run`).

:func:`read_run` reads such a file into a :class:`RunLog`: through the summary's chunk indexes
when the file has an intact summary, so that a damaged chunk costs that chunk only (named in
:attr:`RunLog.damaged_chunks`); by streaming up to the end when it has none (a recorder killed,
a file cut), skipping damaged chunks whose framing is intact.
"""

from __future__ import annotations

import bisect
import io
import json
import operator
import os
import struct
import zlib
from array import array
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Footer, Message, MessageIndex, Metadata, MetadataIndex, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

from pide.errors import InputError, PideError, RecordingError, no_such_file
from pide.paths import create_exclusive
from services import keys, schema
from services.enums import Reason

#: the largest value of an MCAP ``log_time`` / ``publish_time`` (u64, ns) and of a ``sequence`` (u32)
U64_MAX = (1 << 64) - 1
U32_MASK = 0xFFFFFFFF


class FieldRangeError(PideError, ValueError):
    """A value an MCAP record cannot hold (a negative or too large time, a time that is not an integer).

    Raised by :meth:`McapLog.write` before anything is written. :attr:`field` names the field
    (``log_time``, ``publish_time``, ``sequence``); :attr:`reason` is the category a rejection is
    counted under, :attr:`services.enums.Reason.OUT_OF_RANGE`, as for a :class:`services.schema.SchemaError`.
    """

    def __init__(self, field_name: str, message: str):
        super().__init__(message)
        self.field = field_name
        self.reason = Reason.OUT_OF_RANGE


def _u64(name: str, value) -> int:
    """``value`` as an int in [0, 2^64 - 1], else :class:`FieldRangeError` naming ``name``."""
    try:
        v = operator.index(value)
    except TypeError:
        raise FieldRangeError(name, f"MCAP {name} must be an integer number of ns, got "
                                    f"{type(value).__name__} {str(value)[:40]}") from None
    if not 0 <= v <= U64_MAX:
        raise FieldRangeError(name, f"MCAP {name} {str(v)[:40]} ns is outside 0 .. 2^64-1 (unsigned 64-bit)")
    return v


def _u32(name: str, value) -> int:
    """``value`` mod 2^32 (a seq beyond 32 bits wraps, as MCAP's ``sequence`` is u32)."""
    try:
        return operator.index(value) & U32_MASK
    except TypeError:
        raise FieldRangeError(name, f"MCAP {name} must be an integer, got {type(value).__name__} "
                                    f"{str(value)[:40]}") from None


class PackedChunkIndexes:
    """The MCAP writer's chunk indexes, kept as their serialized records in one bytearray.

    The writer keeps one :class:`mcap.records.ChunkIndex` per closed chunk until it writes the
    summary section at the end: about 750 bytes of Python objects each, the only structure of the
    recorder that grows for the life of a run (measured: +4.5 MB of RSS over 10 minutes at 1 kHz,
    about 4700 chunks). Packed, a chunk costs the ~120 bytes of its record, and the summary written
    from them is byte for byte what the writer would write.

    Parameters
    ----------
    on_append : callable, optional
        Called with each :class:`ChunkIndex` as the writer closes its chunk (the chunk and its
        message indexes are then in the writer's stream).
    """

    def __init__(self, on_append=None) -> None:
        self._records = bytearray()
        self._count = 0
        self._on_append = on_append

    def append(self, index: ChunkIndex) -> None:
        """Serialize one chunk index (what the writer calls when it closes a chunk)."""
        rb = RecordBuilder()
        index.write(rb)
        self._records += rb.end()
        self._count += 1
        if self._on_append is not None:
            self._on_append(index)

    def __len__(self) -> int:
        return self._count

    def __iter__(self):
        """One object whose ``write(stream)`` writes every record (the writer's summary loop calls it once)."""
        if self._count:
            yield self

    def write(self, stream: RecordBuilder) -> None:
        """Append all chunk index records to the summary being built."""
        stream.write(bytes(self._records))

    @property
    def nbytes(self) -> int:
        """Bytes held."""
        return len(self._records)


#: where mcap 1.x's Writer keeps its chunk indexes (a private, name-mangled attribute; mcap is pinned < 2)
_WRITER_CHUNK_INDEXES = "_Writer__chunk_indices"


class McapLog:
    """An MCAP file being written with pide channels.

    Parameters
    ----------
    path : str or Path
        Output file (parent directories are created). Created exclusively: an existing file is
        refused (:class:`pide.errors.InputError`, one line naming it) unless ``overwrite``; an
        existing empty one that no other writer holds is taken over (it holds nothing).
    chunk_size : int
        Uncompressed bytes after which a chunk is closed.
    overwrite : bool
        Replace an existing regular file (never one another process is writing).
    file : binary file object, optional
        The file already created for ``path`` by :func:`pide.paths.create_exclusive` (a node that
        checks its output before it opens a session hands it over here); ``overwrite`` is then unused.

    Raises
    ------
    pide.errors.InputError
        The file exists, is not a regular file, or cannot be created.

    Notes
    -----
    After a failed write (:class:`pide.errors.RecordingError`) every later write raises the same
    error and :meth:`finish` only closes the file: what reached the disk stays as it is.
    """

    def __init__(self, path: str | Path, chunk_size: int = 512 * 1024, *, overwrite: bool = False, file=None):
        self.path = Path(path)
        # our own buffered stream, flushed after every chunk, so closed chunks reach the OS
        # an empty file is taken over: it holds nothing (pide recorder checks its --out path by creating it)
        self._stream = file if file is not None else create_exclusive(self.path, overwrite=overwrite,
                                                                      what="recording", take_empty=True)
        self.failed: RecordingError | None = None
        self.messages_written = 0
        self.counts: dict[str, int] = defaultdict(int)
        self.extra_counts: dict[str, int] = defaultdict(int)   # channels that are not Zenoh keys
        self.finished = False
        # per closed chunk: its end offset in the file and the messages written up to it (for what a failure kept)
        self._chunk_ends = array("q")
        self._chunk_messages = array("q")
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.chunk_indexes: PackedChunkIndexes | None
        if isinstance(getattr(self._writer, _WRITER_CHUNK_INDEXES, None), list):
            # bounded memory per chunk (see PackedChunkIndexes); another mcap version keeps its own list
            self.chunk_indexes = PackedChunkIndexes(self._chunk_closed)
            setattr(self._writer, _WRITER_CHUNK_INDEXES, self.chunk_indexes)
        else:  # pragma: no cover - a future mcap without that attribute
            self.chunk_indexes = None
        self._fds = schema.file_descriptor_set()
        self._schema_ids: dict[str | tuple[str, str], int] = {}
        self._channel_ids: dict[str, int] = {}
        self._io("start the recording", self._writer.start, profile="", library="pide-recorder")

    # ------------------------------------------------------------------ failures
    def _chunk_closed(self, index: ChunkIndex) -> None:
        self._chunk_ends.append(index.chunk_start_offset + index.chunk_length)
        self._chunk_messages.append(self.messages_written)

    def _on_disk(self) -> tuple[int, int, int] | None:
        """``(bytes in the file, complete chunks in them, messages in those chunks)``; None if the file is gone."""
        try:
            size = os.stat(self.path).st_size
        except OSError:
            return None
        k = bisect.bisect_right(self._chunk_ends, size)
        return size, k, (self._chunk_messages[k - 1] if k else 0)

    def kept_messages(self) -> int:
        """Messages in the complete chunks the file holds now (what :func:`read_run` reads of it, cut here)."""
        on_disk = self._on_disk()
        return on_disk[2] if on_disk else 0

    def kept(self) -> str:
        """What the file holds now, in words: bytes on disk, complete chunks and the messages in them."""
        on_disk = self._on_disk()
        if on_disk is None:
            return "the file is gone"
        size, k, msgs = on_disk
        return (f"the file keeps {size} bytes: {k} complete chunk(s) with {msgs} of the {self.messages_written} "
                f"messages written (readable with pide report; the rest is lost)")

    def _io(self, doing: str, fn, *args, **kwargs):
        """``fn(*args, **kwargs)``; an OSError becomes the recording's :class:`RecordingError` (in :attr:`failed`)."""
        if self.failed is not None:
            raise self.failed
        try:
            return fn(*args, **kwargs)
        except OSError as exc:
            self._fail(doing, exc)

    def _fail(self, doing: str, exc: OSError):
        reason = exc.strerror or str(exc) or type(exc).__name__
        code = f" ({os.strerror(exc.errno)}, errno {exc.errno})" if exc.errno and exc.strerror is None else ""
        self.failed = RecordingError(f"{self.path}: could not {doing}: {reason}{code}; the recording stopped "
                                     f"there, {self.kept()}", errno=exc.errno, path=self.path)
        raise self.failed from None

    # ------------------------------------------------------------------ writing
    def channel(self, topic: str, type_name: str) -> int:
        """Channel id of ``topic`` (registered on first use with the schema ``type_name``)."""
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = self._schema_ids.get(type_name)
            if sid is None:
                sid = self._io("write a schema", self._writer.register_schema, name=type_name, encoding="protobuf",
                               data=self._fds)
                self._schema_ids[type_name] = sid
            cid = self._io("write a channel", self._writer.register_channel, topic=topic,
                           message_encoding="protobuf", schema_id=sid, metadata={"zenoh_key": topic})
            self._channel_ids[topic] = cid
        return cid

    def write(self, topic: str, type_name: str, data: bytes, log_time: int, publish_time: int, sequence: int) -> None:
        """Append one message (times in ns since the Unix epoch; ``sequence`` is stored mod 2^32).

        Raises
        ------
        FieldRangeError
            ``log_time`` or ``publish_time`` is not an integer in [0, 2^64 - 1], or ``sequence`` is not
            an integer; nothing is written.
        pide.errors.RecordingError
            The write failed (disk full, I/O error); the message says what the file keeps.
        """
        log_time = _u64("log_time", log_time)
        publish_time = _u64("publish_time", publish_time)
        sequence = _u32("sequence", sequence)
        if self.failed is not None:
            raise self.failed
        try:
            cid = self.channel(topic, type_name)
            self.messages_written += 1    # before: a chunk closed by this message holds it (_chunk_closed)
            self._writer.add_message(cid, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence)
        except OSError as exc:
            self._fail("write a message", exc)
        self.counts[topic] += 1

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time: int) -> None:
        """Append a message on a channel that is not a Zenoh key (derived ``/pide/view/*``, ``.../_rejected``).

        Counted in :attr:`extra_counts`, never in :attr:`counts` (which the published/recorded check reads).
        Raises as :meth:`write`.
        """
        log_time = _u64("log_time", log_time)
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = self._schema_ids.get((schema_name, schema_encoding))
            if sid is None:
                sid = self._io("write a schema", self._writer.register_schema, name=schema_name,
                               encoding=schema_encoding, data=schema_data)
                self._schema_ids[(schema_name, schema_encoding)] = sid
            cid = self._io("write a channel", self._writer.register_channel, topic=topic,
                           message_encoding=message_encoding, schema_id=sid,
                           metadata={"not_on_the_bus": "derived or rejected samples"})
            self._channel_ids[topic] = cid
        if self.failed is not None:
            raise self.failed
        self.messages_written += 1
        self._io("write a message", self._writer.add_message, cid, log_time=log_time, data=data,
                 publish_time=log_time, sequence=0)
        self.extra_counts[topic] += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record (keys and values are written as strings)."""
        self._io(f"write the {name} metadata", self._writer.add_metadata, str(name),
                 {str(k): str(v) for k, v in data.items()})
        self._io(f"write the {name} metadata", self._stream.flush)

    def flush(self) -> None:
        """Close the chunk in progress and push everything to the OS."""
        self._io("write a chunk", self._writer.flush)

    def sync_closed_chunks(self) -> None:
        """Push bytes of chunks already closed by the writer to the OS (cheap if none)."""
        self._io("write a chunk", self._stream.flush)

    def finish(self) -> None:
        """Write the summary section and close the file (idempotent).

        After a failed write only the file is closed (the error was raised then). Raises
        :class:`pide.errors.RecordingError` if writing the summary fails (the file is closed then too).
        """
        if self.finished:
            return
        self.finished = True
        try:
            if self.failed is None:
                self._io("write the summary section", self._writer.finish)
                self._io("write the summary section", self._stream.flush)
        finally:
            try:
                self._stream.close()
            except OSError:   # the buffered rest of a failed write: what is on disk stays
                pass

    def discard_if_empty(self) -> bool:
        """Close and delete the file if no message was written to it (a run that never started); True if deleted."""
        if self.messages_written:
            return False
        self.failed = self.failed or RecordingError(f"{self.path}: discarded (no message was written)", path=self.path)
        self.finished = True
        try:
            self._stream.close()
        except OSError:
            pass
        try:
            self.path.unlink()
        except OSError:
            return False
        return True


REJECTED_SCHEMA = {
    "title": "pide.Rejected",
    "description": "A sample that failed validation; it is not part of the run's data",
    "type": "object",
    "properties": {"key": {"type": "string"}, "reason": {"type": "string"}, "error": {"type": "string"},
                   "bytes": {"type": "integer"}, "head_b64": {"type": "string"}},
}


class RejectedChannel:
    """The ``.../_rejected`` channel of a recording: samples that failed validation, as JSON."""

    def __init__(self, log: McapLog, topic: str):
        self.log, self.topic = log, topic

    @property
    def count(self) -> int:
        """Rejected samples written."""
        return self.log.extra_counts.get(self.topic, 0)

    def write(self, log_time: int, obj: dict) -> None:
        """Append one rejected sample's description."""
        self.log.write_view(self.topic, "pide.Rejected", "jsonschema", json.dumps(REJECTED_SCHEMA).encode(), "json",
                            json.dumps(obj).encode(), log_time)


@dataclass
class Record:
    """One message read back: ``topic``, ``log_time``/``publish_time`` [ns], ``sequence``, raw ``data``."""

    topic: str
    type_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass(frozen=True)
class DamagedChunk:
    """A chunk of a file that could not be read (its messages are not in the :class:`RunLog`).

    Attributes
    ----------
    index : int
        Position of the chunk in the file, 0-based.
    offset : int
        Byte offset of the chunk record.
    length : int
        Bytes of the chunk record.
    messages : int or None
        Messages it held, from its message index records (None when those are unreadable too).
    start_ns, end_ns : int or None
        Log times of its first and last message [ns] (from its chunk index; None when streaming).
    error : str
        Why it could not be read (CRC mismatch, decompression error, ...).
    """

    index: int
    offset: int
    length: int
    messages: int | None
    start_ns: int | None
    end_ns: int | None
    error: str

    def describe(self, chunks: int | None = None) -> str:
        """``"chunk 3 of 11 at byte 123456 (120 messages): <error>"`` (1-based, as a person counts)."""
        of = f" of {chunks}" if chunks else ""
        held = ("messages unknown" if self.messages is None
                else f"{self.messages} message{'' if self.messages == 1 else 's'}")
        return f"chunk {self.index + 1}{of} at byte {self.offset} ({held}): {self.error}"


@dataclass
class RunLog:
    """Everything in a pide MCAP file.

    Attributes
    ----------
    records : list of Record
        In file order.
    metadata : dict of str -> dict
        Metadata records by name.
    complete : bool
        False when the file ended before its footer (recorder killed, file cut) or a chunk was
        damaged; the records are those of every chunk that could be read.
    error : str
        Why something is missing ("" if complete).
    bad : dict of str -> dict
        Samples that did not decode, skipped by the accessors below: topic ->
        ``{"count", "reasons": {reason: count}, "first": message}``.
    chunks : int or None
        Chunks in the file (from the summary; when streaming, those seen).
    damaged_chunks : list of DamagedChunk
        Chunks skipped because they could not be read.
    indexed : bool
        True when the file was read through its summary's chunk indexes.
    """

    path: str
    records: list[Record] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = True
    error: str = ""
    bad: dict[str, dict] = field(default_factory=dict)
    chunks: int | None = None
    damaged_chunks: list[DamagedChunk] = field(default_factory=list)
    indexed: bool = False

    def messages_lost(self) -> int | None:
        """Messages of the damaged chunks (None if a damaged chunk's count is unknown)."""
        total = 0
        for c in self.damaged_chunks:
            if c.messages is None:
                return None
            total += c.messages
        return total

    def damage_summary(self) -> str:
        """One line naming the damaged chunks ("" if none)."""
        if not self.damaged_chunks:
            return ""
        lost = self.messages_lost()
        total = len(self.records) + (lost or 0)
        share = f", {100.0 * lost / total:.1f} % of the messages" if lost is not None and total else ""
        names = "; ".join(c.describe(self.chunks) for c in self.damaged_chunks[:5])
        more = f"; and {len(self.damaged_chunks) - 5} more" if len(self.damaged_chunks) > 5 else ""
        held = "an unknown number of" if lost is None else str(lost)
        return (f"{len(self.damaged_chunks)} damaged chunk(s) skipped, {held} messages lost{share}: "
                f"{names}{more}")

    def topics(self) -> dict[str, int]:
        """topic -> message count."""
        out: dict[str, int] = defaultdict(int)
        for r in self.records:
            out[r.topic] += 1
        return dict(out)

    def of_kind(self, kind: str, detail: str | None = None) -> list[Record]:
        """Records on keys of one kind (``state``, ``control``, ``shadow``, ...), optionally one name."""
        out = []
        for r in self.records:
            try:
                _, k, d = keys.parse(r.topic)
            except ValueError:
                continue
            if k == kind and (detail is None or d == detail):
                out.append(r)
        return out

    def _decoded(self, records: list[Record], decode) -> list:
        """Decode each record, skipping (and counting in :attr:`bad`) the ones that do not decode."""
        out = []
        for r in records:
            try:
                out.append(decode(r.data))
            except schema.SchemaError as exc:
                b = self.bad.setdefault(r.topic, {"count": 0, "reasons": {}, "first": str(exc)[:200]})
                b["count"] += 1
                b["reasons"][exc.reason] = b["reasons"].get(exc.reason, 0) + 1
        return out

    def bad_total(self) -> int:
        """Samples skipped so far because they did not decode."""
        return sum(b["count"] for b in self.bad.values())

    def states(self) -> list[schema.StateData]:
        """Decoded states in seq order (bad samples skipped and counted)."""
        return sorted(self._decoded(self.of_kind("state"), schema.decode_state), key=lambda s: s.seq)

    def controls(self, shadow_backend: str | None = None) -> list[schema.ControlData]:
        """Decoded applied controls (or those of one shadow backend) in seq order."""
        recs = self.of_kind("control") if shadow_backend is None else self.of_kind("shadow", shadow_backend)
        return sorted(self._decoded(recs, lambda d: schema.decode_control(d, require_finite=False)),
                      key=lambda c: c.seq)

    def shadow_backends(self) -> list[str]:
        """Names of the shadow backends present."""
        # (a shadow key always names its backend)
        return sorted({name for r in self.of_kind("shadow") if (name := keys.parse(r.topic)[2]) is not None})

    def summaries(self) -> dict[str, schema.SummaryData]:
        """node -> its end-of-run summary."""
        return {s.node: s for s in self._decoded(self.of_kind("end"), schema.decode_summary)}

    def events(self) -> list[schema.EventData]:
        """All events in file order."""
        return self._decoded(self.of_kind("event"), schema.decode_event)

    def meta(self) -> schema.MetaData | None:
        """The run metadata message, if recorded (the first one that decodes)."""
        recs = self._decoded(self.of_kind("meta"), schema.decode_meta)
        return recs[0] if recs else None


MAGIC = b"\x89MCAP0\r\n"
#: a footer record: opcode, length, summary_start, summary_offset_start, summary_crc
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4
#: largest recording :func:`read_run` reads [bytes] (it holds every message in memory; a 16-time-unit run at
#: n = 200 is about 1 GB)
MAX_RECORDING_BYTES = 4 << 30
#: largest record, and largest chunk once decompressed, that is read [bytes]: the writer's chunks are 512 KiB and
#: the largest valid message (a State at the largest grid) 8.9 MB, so a bigger claim is damage, never allocated
MAX_RECORD_BYTES = 64 << 20


def _short(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {' '.join(str(exc).split())[:160]}"


class _Reading:
    """State of one :func:`read_run`: schemas and channels seen, records appended to ``log``."""

    def __init__(self, log: RunLog):
        self.log = log
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.unknown_channel = 0   # messages on a channel whose definition was in a lost chunk

    def take(self, rec) -> None:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = self.channels.get(rec.channel_id)
            if ch is None:
                self.unknown_channel += 1
                return
            type_name = self.schemas[ch.schema_id].name if ch.schema_id in self.schemas else ""
            self.log.records.append(Record(ch.topic, type_name, rec.log_time, rec.publish_time, rec.sequence,
                                           bytes(rec.data)))
        elif isinstance(rec, Metadata):
            self.log.metadata[rec.name] = dict(rec.metadata)


def _summary(f, size: int) -> tuple[Summary | None, str]:
    """The file's summary section when its footer and CRC are intact: ``(summary, "")``, else ``(None, why)``."""
    if size < 2 * len(MAGIC) + _FOOTER_BYTES:
        return None, "too short for a footer"
    f.seek(size - len(MAGIC))
    if f.read(len(MAGIC)) != MAGIC:
        return None, "no footer (the file ends early)"
    f.seek(size - len(MAGIC) - _FOOTER_BYTES)
    head = f.read(_FOOTER_BYTES)
    if head[0] != Opcode.FOOTER or struct.unpack_from("<Q", head, 1)[0] != _FOOTER_BYTES - 9:
        return None, "the footer is damaged"
    footer = Footer.read(ReadDataStream(io.BytesIO(head[9:])))
    start = footer.summary_start
    if start == 0:
        return None, "no summary section"
    if not len(MAGIC) <= start < size - len(MAGIC) - _FOOTER_BYTES:
        return None, "the footer is damaged (summary offset outside the file)"
    if footer.summary_crc:
        f.seek(start)
        body = f.read(size - 12 - start)   # the CRC covers the summary and the footer up to the CRC itself
        if zlib.crc32(body) != footer.summary_crc:
            return None, "the summary section is damaged (CRC mismatch)"
    f.seek(start)
    summary = Summary()
    for rec in StreamReader(f, skip_magic=True, record_size_limit=MAX_RECORD_BYTES).records:
        if isinstance(rec, Schema):
            summary.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            summary.channels[rec.id] = rec
        elif isinstance(rec, ChunkIndex):
            summary.chunk_indexes.append(rec)
        elif isinstance(rec, MetadataIndex):
            summary.metadata_indexes.append(rec)
        elif isinstance(rec, Footer):
            break
    return summary, ""


def _chunk_records(chunk: Chunk) -> list:
    """The records of one chunk, decompressed within :data:`MAX_RECORD_BYTES` and CRC-checked (raises on damage).

    The size a chunk claims, and the content size its zstd frame claims, are checked before anything is
    allocated, so a small file cannot make the reader reserve gigabytes.
    """
    if chunk.uncompressed_size > MAX_RECORD_BYTES:
        raise ValueError(f"the chunk claims {chunk.uncompressed_size:,} bytes uncompressed, over "
                         f"MAX_RECORD_BYTES = {MAX_RECORD_BYTES:,}")
    if chunk.compression == "zstd":
        import zstandard

        framed = zstandard.frame_content_size(chunk.data)
        if framed > chunk.uncompressed_size:   # (-1: the frame does not say)
            raise ValueError(f"the chunk's zstd frame claims {framed:,} bytes, its record "
                             f"{chunk.uncompressed_size:,}")
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=chunk.uncompressed_size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unknown chunk compression {chunk.compression!r}")
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"the chunk holds {len(data):,} bytes uncompressed, its record says "
                         f"{chunk.uncompressed_size:,}")
    plain = Chunk(compression="", data=data, message_start_time=chunk.message_start_time,
                  message_end_time=chunk.message_end_time, uncompressed_crc=chunk.uncompressed_crc,
                  uncompressed_size=chunk.uncompressed_size)
    return breakup_chunk(plain, validate_crc=True)


def _one_record(f, offset: int):
    """The record at ``offset`` (read with the stream reader)."""
    f.seek(offset)
    return next(StreamReader(f, skip_magic=True, record_size_limit=MAX_RECORD_BYTES).records)


def _index_message_count(f, ci: ChunkIndex) -> int | None:
    """Messages of a chunk from its message index records (None if one cannot be read)."""
    total = 0
    try:
        for off in ci.message_index_offsets.values():
            rec = _one_record(f, off)
            if not isinstance(rec, MessageIndex):
                return None
            total += len(rec.records)
    except Exception:  # noqa: BLE001 - damaged too: unknown
        return None
    return total


def _read_chunk_at(f, ci: ChunkIndex) -> list:
    """The records of the chunk a chunk index points to (raises on any damage)."""
    f.seek(ci.chunk_start_offset)
    head = f.read(9)
    if len(head) < 9 or head[0] != Opcode.CHUNK or struct.unpack_from("<Q", head, 1)[0] + 9 != ci.chunk_length:
        raise ValueError("the chunk record's header does not match its chunk index")
    chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(ci.chunk_length - 9))))
    if chunk.compression != ci.compression or len(chunk.data) != ci.compressed_size:
        raise ValueError("the chunk's compression or size does not match its chunk index")
    return _chunk_records(chunk)


def _read_indexed(f, summary: Summary, log: RunLog) -> None:
    """Every chunk through the summary's chunk indexes, a damaged one skipped and named; the metadata records."""
    rd = _Reading(log)
    rd.schemas.update(summary.schemas)
    rd.channels.update(summary.channels)   # also those defined in a chunk that is lost
    cis = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    log.chunks = len(cis)
    log.indexed = True
    for i, ci in enumerate(cis):
        try:
            records = _read_chunk_at(f, ci)
        except Exception as exc:  # noqa: BLE001 - CRC, zstd, framing: this chunk is lost, the others are not
            log.damaged_chunks.append(DamagedChunk(i, ci.chunk_start_offset, ci.chunk_length,
                                                   _index_message_count(f, ci), ci.message_start_time,
                                                   ci.message_end_time, _short(exc)))
            continue
        for rec in records:
            rd.take(rec)
    lost_meta = []
    for mi in summary.metadata_indexes:
        try:
            rec = _one_record(f, mi.offset)
            if not isinstance(rec, Metadata):
                raise ValueError(f"a {type(rec).__name__} record where its index says Metadata")
            rd.take(rec)
        except Exception as exc:  # noqa: BLE001
            lost_meta.append(f"metadata {mi.name!r} at byte {mi.offset}: {_short(exc)}")
    problems = ([log.damage_summary()] if log.damaged_chunks else []) + lost_meta
    if problems:
        log.complete = False
        log.error = "; ".join(problems)


def _read_streaming(f, log: RunLog, why: str) -> None:
    """The file record by record from the start; a chunk that does not decompress or fails its CRC is skipped.

    Reading stops where the framing of the records is lost (a cut or a damaged record header).
    """
    rd = _Reading(log)
    f.seek(0)
    n_chunks = 0
    last_damaged: list | None = None   # [DamagedChunk fields] of the chunk just skipped, counting its indexes
    damaged: list[list] = []
    offset = len(MAGIC)
    try:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=False, record_size_limit=MAX_RECORD_BYTES)
        for rec in reader.records:
            if isinstance(rec, Chunk):
                n_chunks += 1
                last_damaged = None
                try:
                    records = _chunk_records(rec)
                except Exception as exc:  # noqa: BLE001
                    last_damaged = [n_chunks - 1, offset, None, 0, None, None, _short(exc)]
                    damaged.append(last_damaged)
                    continue
                for r in records:
                    rd.take(r)
            elif isinstance(rec, MessageIndex):
                if last_damaged is not None:
                    last_damaged[3] += len(rec.records)
            else:
                last_damaged = None
                if isinstance(rec, Footer):
                    break
                rd.take(rec)
            offset = f.tell()
        else:
            raise ValueError("no footer")   # pragma: no cover - the stream reader raises at the end of the data
        closing = f.read(len(MAGIC))
        ended = "" if closing == MAGIC else (f"the file ends early: after its footer {len(closing)} of the "
                                            f"{len(MAGIC)} bytes of the closing magic")
    except Exception as exc:  # noqa: BLE001 - any damage after the magic: keep what was read, say why
        ended = (f"the file ends early or is damaged after {len(log.records)} messages ({_short(exc)})")
    log.chunks = n_chunks
    log.damaged_chunks = [DamagedChunk(*d) for d in damaged]
    problems = [p for p in (ended, log.damage_summary()) if p]
    if problems and "damaged" in why:
        problems.insert(0, why)
    if rd.unknown_channel:
        problems.append(f"{rd.unknown_channel} messages on channels defined in a damaged chunk")
    if problems:
        log.complete = False
        log.error = "; ".join(problems)
    elif "damaged" in why:   # every record read by streaming; only the index was lost
        log.error = f"{why}; every chunk was read without it"


def read_run(path: str | Path) -> RunLog:
    """Read a pide MCAP file, tolerating a damaged chunk and a damaged or missing end.

    A file with an intact summary is read chunk by chunk through its chunk indexes: a chunk that
    fails its CRC or does not decompress is skipped and named (:attr:`RunLog.damaged_chunks`,
    with the messages it held from its message index), every other chunk is read. A file
    without one (the writer killed, the file cut, the summary damaged) is streamed from the
    start up to where its records end, skipping damaged chunks whose framing is intact.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    RunLog
        ``complete`` is False and ``error`` says what is missing when the file is cut short
        (also when only its last byte is missing) or damaged after the start.

    Raises
    ------
    pide.errors.InputError
        No such file, a directory, a FIFO or device, an empty file, or not an MCAP file at all.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not an MCAP file")
    if not path.is_file():
        raise no_such_file(path)
    log = RunLog(path=str(path))
    with open(path, "rb") as f:
        head = f.read(8)
        if not head:
            raise InputError(f"{path}: the file is empty, not an MCAP file")
        if head != MAGIC:
            raise InputError(f"{path}: not an MCAP file (its first bytes are {head!r}, not the MCAP magic)")
        size = os.fstat(f.fileno()).st_size
        if size > MAX_RECORDING_BYTES:
            raise InputError(f"{path}: {size:,} bytes; the limit is {MAX_RECORDING_BYTES:,} "
                             f"(MAX_RECORDING_BYTES): not read")
        try:
            summary, why = _summary(f, size)
        except Exception as exc:  # noqa: BLE001 - a summary that does not parse: stream instead
            summary, why = None, f"the summary section is damaged ({_short(exc)})"
        if summary is not None and summary.chunk_indexes:
            _read_indexed(f, summary, log)
        else:
            _read_streaming(f, log, why)
    if log.complete and not log.error and "pide.recorder" not in log.metadata:
        # a file whose writer finished normally always has it; keep complete=True but say so
        log.error = "no pide.recorder metadata (not written by pide recorder?)"
    return log


def decode_metadata_json(log: RunLog, name: str, key: str):
    """``json.loads`` of one metadata value, or None if absent."""
    val = log.metadata.get(name, {}).get(key)
    return None if val is None else json.loads(val)
