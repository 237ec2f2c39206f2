"""One damaged chunk costs that chunk only: real recordings (written by McapLog with small chunks), one byte
flipped in one chunk, read back through the summary's chunk indexes (and by streaming when there is no summary)."""

from __future__ import annotations

import io
import struct
import time
from pathlib import Path

import msg_util as msgs
import pytest
from mcap.reader import make_reader
from mcap.records import MessageIndex
from mcap.stream_reader import StreamReader

from pide_cli.main import main
from recorder.mcapfile import read_run

RUN = "dmg"
STEPS = 150


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[bytes, list]:
    """The bytes of a finished recording and, per chunk in file order, ``(chunk index, [(topic, sequence)])``.

    The oracle is the mcap library's own reader: every message of the intact file, assigned to the chunk whose
    message index lists its log time (each message of the recording has its own log time).
    """
    p = tmp_path_factory.mktemp("dmg") / f"{RUN}.mcap"
    msgs.record_run(p, RUN, steps=STEPS, chunk_size=16 * 1024)
    data = p.read_bytes()
    everything = [(ch.topic, m.sequence, m.log_time)
                  for _, ch, m in make_reader(io.BytesIO(data)).iter_messages(log_time_order=False)]
    assert len({lt for *_, lt in everything}) == len(everything)
    chunks = []
    for ci in sorted(make_reader(io.BytesIO(data)).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset):
        times = set()
        for off in ci.message_index_offsets.values():
            rec = next(StreamReader(io.BytesIO(data[off:]), skip_magic=True).records)
            assert isinstance(rec, MessageIndex)
            times |= {t for t, _ in rec.records}
        chunks.append((ci, [(topic, seq) for topic, seq, lt in everything if lt in times]))
    assert len(chunks) >= 5 and sum(len(g) for _, g in chunks) == len(everything)
    return data, chunks


def _flip(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0x5A
    return bytes(b)


def test_each_chunk_damaged_in_turn_loses_that_chunk_only_and_is_named(recording, tmp_path):
    data, chunks = recording
    all_msgs = [m for _, got in chunks for m in got]
    for i, (ci, got) in enumerate(chunks):
        p = tmp_path / f"flip{i}.mcap"
        p.write_bytes(_flip(data, ci.chunk_start_offset + ci.chunk_length // 2))   # inside the compressed data
        log = read_run(p)
        assert log.indexed and log.chunks == len(chunks)
        assert [(d.index, d.offset, d.messages) for d in log.damaged_chunks] == [(i, ci.chunk_start_offset, len(got))]
        expect = [m for j, (_, g) in enumerate(chunks) if j != i for m in g]
        assert [(r.topic, r.sequence) for r in log.records] == expect
        assert len(log.records) == len(all_msgs) - len(got)
        assert not log.complete and f"chunk {i + 1} of {len(chunks)} at byte {ci.chunk_start_offset}" in log.error
        assert log.messages_lost() == len(got)
        if i == len(chunks) - 1:   # the metadata records are outside the chunks: still read
            assert "pide.recorder" in log.metadata


def test_a_damaged_chunk_header_is_skipped_by_its_index(recording, tmp_path):
    data, chunks = recording
    ci, got = chunks[2]
    p = tmp_path / "len.mcap"
    p.write_bytes(_flip(data, ci.chunk_start_offset + 3))     # the record's length field
    log = read_run(p)
    assert [d.index for d in log.damaged_chunks] == [2] and log.damaged_chunks[0].messages == len(got)
    assert len(log.records) == sum(len(g) for _, g in chunks) - len(got)


def test_without_a_summary_the_stream_skips_a_damaged_chunk_and_reads_on_to_the_cut(recording, tmp_path):
    data, chunks = recording
    ci, got = chunks[1]
    last_ci, last_got = chunks[-1]
    p = tmp_path / "cut.mcap"
    cut = last_ci.chunk_start_offset + last_ci.chunk_length // 2   # the last chunk cut: as a killed writer leaves it
    p.write_bytes(_flip(data, ci.chunk_start_offset + ci.chunk_length // 2)[:cut])
    log = read_run(p)
    assert not log.indexed and not log.complete
    assert [(d.index, d.offset, d.messages) for d in log.damaged_chunks] == [(1, ci.chunk_start_offset, len(got))]
    expect = [m for j, (_, g) in enumerate(chunks[:-1]) if j != 1 for m in g]
    assert [(r.topic, r.sequence) for r in log.records] == expect
    assert "chunk 2" in log.error and "ends early" in log.error


def test_a_damaged_summary_falls_back_to_reading_every_chunk(recording, tmp_path):
    data, chunks = recording
    p = tmp_path / "summ.mcap"
    summary_start = int.from_bytes(data[-8 - 29 + 9:-8 - 29 + 17], "little")
    p.write_bytes(_flip(data, summary_start + 20))
    log = read_run(p)
    assert not log.indexed and log.damaged_chunks == []
    assert len(log.records) == sum(len(g) for _, g in chunks) and "summary section is damaged" in log.error


def test_pide_report_on_a_damaged_file_reports_the_rest_and_names_the_chunk(recording, tmp_path, capsys):
    data, chunks = recording
    ci, got = chunks[0]
    p = tmp_path / "r.mcap"
    p.write_bytes(_flip(data, ci.chunk_start_offset + ci.chunk_length // 2))
    assert main(["report", str(p), "--json"]) == 0
    import json

    rep = json.loads(capsys.readouterr().out)
    lost_states = sum(1 for t, _ in got if t.endswith("/state"))
    assert rep["states"] == STEPS + 1 - lost_states and not rep["file_complete"]
    assert rep["damaged_chunks"] == [{"index": 0, "offset": ci.chunk_start_offset, "messages": len(got),
                                      "error": rep["damaged_chunks"][0]["error"]}]
    assert main(["report", str(p)]) == 0
    assert f"chunk 1 of {len(chunks)}" in capsys.readouterr().out


def test_the_file_written_by_the_recorder_reads_whole_through_its_index(recording, tmp_path):
    data, chunks = recording
    p = Path(tmp_path / "ok.mcap")
    p.write_bytes(data)
    log = read_run(p)
    assert log.complete and log.indexed and log.error == "" and log.damaged_chunks == []
    assert [(r.topic, r.sequence) for r in log.records] == [m for _, g in chunks for m in g]


def _chunk_record(data: bytes, claimed: int, compression: str = "zstd") -> bytes:
    body = (struct.pack("<QQQI", 0, 0, claimed, 0) + struct.pack("<I", len(compression)) + compression.encode()
            + struct.pack("<Q", len(data)) + data)
    return bytes([0x06]) + struct.pack("<Q", len(body)) + body


@pytest.mark.parametrize("claim", ["true", "understated"])
def test_a_decompression_bomb_chunk_is_damage_and_is_never_inflated(recording, tmp_path, claim):
    """A chunk of 200 MB of zeros, zstd-compressed to a few kB, put in the place of the third chunk: refused by
    the size it claims (or, claiming 1 kB, by the size its zstd frame claims) before anything is allocated; the
    other chunks are read (the file's offsets moved, so it is streamed; the first chunk defines the channels)."""
    import zstandard

    data, chunks = recording
    ci0 = chunks[2][0]
    bomb = zstandard.ZstdCompressor(write_content_size=True).compress(bytes(200 << 20))
    rec = _chunk_record(bomb, 200 << 20 if claim == "true" else 1000)
    p = tmp_path / "bomb.mcap"
    p.write_bytes(data[:ci0.chunk_start_offset] + rec + data[ci0.chunk_start_offset + ci0.chunk_length:])
    t0 = time.perf_counter()
    log = read_run(p)
    assert time.perf_counter() - t0 < 3.0
    assert len(log.damaged_chunks) == 1 and log.damaged_chunks[0].index == 2
    why = log.damaged_chunks[0].error
    assert ("MAX_RECORD_BYTES" if claim == "true" else "zstd frame claims 209,715,200 bytes") in why, why
    want = {key for i, (_, group) in enumerate(chunks) if i != 2 for key in group}
    got = {(r.topic, r.sequence) for r in log.records}
    assert want <= got and not (got - want), (len(want), len(got))


def test_a_recording_over_the_size_limit_is_refused_in_one_line(tmp_path):
    """A (sparse) file of MAX_RECORDING_BYTES + 1 bytes that starts like an MCAP file: refused by its size."""
    from pide.errors import InputError
    from recorder.mcapfile import MAGIC, MAX_RECORDING_BYTES

    p = tmp_path / "huge.mcap"
    with open(p, "wb") as f:
        f.write(MAGIC)
        f.truncate(MAX_RECORDING_BYTES + 1)
    with pytest.raises(InputError) as exc:
        read_run(p)
    assert "MAX_RECORDING_BYTES" in str(exc.value) and "\n" not in str(exc.value)
