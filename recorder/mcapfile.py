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

:func:`read_run` reads such a file (also a truncated one) into a :class:`RunLog`.
"""

from __future__ import annotations

import io
import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.exceptions import McapError
from mcap.records import Channel, ChunkIndex, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pide.errors import InputError, no_such_file
from services import keys, schema


class PackedChunkIndexes:
    """The MCAP writer's chunk indexes, kept as their serialized records in one bytearray.

    The writer keeps one :class:`mcap.records.ChunkIndex` per closed chunk until it writes the
    summary section at the end: about 750 bytes of Python objects each, the only structure of the
    recorder that grows for the life of a run (measured: +4.5 MB of RSS over 10 minutes at 1 kHz,
    about 4700 chunks). Packed, a chunk costs the ~120 bytes of its record, and the summary written
    from them is byte for byte what the writer would write.
    """

    def __init__(self) -> None:
        self._records = bytearray()
        self._count = 0

    def append(self, index: ChunkIndex) -> None:
        """Serialize one chunk index (what the writer calls when it closes a chunk)."""
        rb = RecordBuilder()
        index.write(rb)
        self._records += rb.end()
        self._count += 1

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
        Output file (parent directories are created).
    chunk_size : int
        Uncompressed bytes after which a chunk is closed.
    """

    def __init__(self, path: str | Path, chunk_size: int = 512 * 1024):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # our own buffered stream, flushed after every chunk, so closed chunks reach the OS
        self._stream = io.BufferedWriter(io.FileIO(self.path, "w"))
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        if isinstance(getattr(self._writer, _WRITER_CHUNK_INDEXES, None), list):
            # bounded memory per chunk (see PackedChunkIndexes); another mcap version keeps its own list
            self.chunk_indexes = PackedChunkIndexes()
            setattr(self._writer, _WRITER_CHUNK_INDEXES, self.chunk_indexes)
        else:  # pragma: no cover - a future mcap without that attribute
            self.chunk_indexes = None
        self._writer.start(profile="", library="pide-recorder")
        self._fds = schema.file_descriptor_set()
        self._schema_ids: dict[str | tuple[str, str], int] = {}
        self._channel_ids: dict[str, int] = {}
        self.counts: dict[str, int] = defaultdict(int)
        self.extra_counts: dict[str, int] = defaultdict(int)   # channels that are not Zenoh keys
        self.finished = False

    def channel(self, topic: str, type_name: str) -> int:
        """Channel id of ``topic`` (registered on first use with the schema ``type_name``)."""
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = self._schema_ids.get(type_name)
            if sid is None:
                sid = self._writer.register_schema(name=type_name, encoding="protobuf", data=self._fds)
                self._schema_ids[type_name] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid,
                                                metadata={"zenoh_key": topic})
            self._channel_ids[topic] = cid
        return cid

    def write(self, topic: str, type_name: str, data: bytes, log_time: int, publish_time: int, sequence: int) -> None:
        """Append one message (times in ns)."""
        self._writer.add_message(self.channel(topic, type_name), log_time=int(log_time), data=data,
                                 publish_time=int(publish_time), sequence=int(sequence) & 0xFFFFFFFF)
        self.counts[topic] += 1

    def write_view(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str, data: bytes, log_time: int) -> None:
        """Append a message on a channel that is not a Zenoh key (derived ``/pide/view/*``, ``.../_rejected``).

        Counted in :attr:`extra_counts`, never in :attr:`counts` (which the published/recorded check reads).
        """
        cid = self._channel_ids.get(topic)
        if cid is None:
            sid = self._schema_ids.get((schema_name, schema_encoding))
            if sid is None:
                sid = self._writer.register_schema(name=schema_name, encoding=schema_encoding, data=schema_data)
                self._schema_ids[(schema_name, schema_encoding)] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=sid,
                                                metadata={"not_on_the_bus": "derived or rejected samples"})
            self._channel_ids[topic] = cid
        self._writer.add_message(cid, log_time=int(log_time), data=data, publish_time=int(log_time), sequence=0)
        self.extra_counts[topic] += 1

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record (values must be strings)."""
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._stream.flush()

    def flush(self) -> None:
        """Close the chunk in progress and push everything to the OS."""
        self._writer.flush()

    def sync_closed_chunks(self) -> None:
        """Push bytes of chunks already closed by the writer to the OS (cheap if none)."""
        self._stream.flush()

    def finish(self) -> None:
        """Write the summary section and close the file (idempotent)."""
        if not self.finished:
            self._writer.finish()
            self._stream.flush()
            self._stream.close()
            self.finished = True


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
        False when the file ended before its footer (recorder killed, file cut); the records
        are those of every complete chunk.
    error : str
        Why reading stopped early ("" if complete).
    bad : dict of str -> dict
        Samples that did not decode, skipped by the accessors below: topic ->
        ``{"count", "reasons": {reason: count}, "first": message}``.
    """

    path: str
    records: list[Record] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = True
    error: str = ""
    bad: dict[str, dict] = field(default_factory=dict)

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
        return sorted({keys.parse(r.topic)[2] for r in self.of_kind("shadow")})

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


def read_run(path: str | Path) -> RunLog:
    """Read a pide MCAP file, tolerating a damaged or missing end (reads every complete chunk).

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
        No such file, a directory, an empty file, or not an MCAP file at all.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not an MCAP file")
    if not path.is_file():
        raise no_such_file(path)
    log = RunLog(path=str(path))
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        head = f.read(8)
        if not head:
            raise InputError(f"{path}: the file is empty, not an MCAP file")
        if head != MAGIC:
            raise InputError(f"{path}: not an MCAP file (its first bytes are {head!r}, not the MCAP magic)")
        f.seek(0)
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels[rec.channel_id]
                    type_name = schemas[ch.schema_id].name if ch.schema_id in schemas else ""
                    log.records.append(Record(ch.topic, type_name, rec.log_time, rec.publish_time,
                                              rec.sequence, bytes(rec.data)))
                elif isinstance(rec, Metadata):
                    log.metadata[rec.name] = dict(rec.metadata)
        except Exception as exc:  # noqa: BLE001 - any damage after the magic: keep what was read, say why
            log.complete = False
            log.error = (f"the file ends early or is damaged after {len(log.records)} messages "
                         f"({type(exc).__name__}: {str(exc)[:160]})")
    if log.complete and "pide.recorder" not in log.metadata:
        # a file whose writer finished normally always has it; keep complete=True but say so
        log.error = "no pide.recorder metadata (not written by pide recorder?)"
    return log
def decode_metadata_json(log: RunLog, name: str, key: str):
    """``json.loads`` of one metadata value, or None if absent."""
    val = log.metadata.get(name, {}).get(key)
    return None if val is None else json.loads(val)
