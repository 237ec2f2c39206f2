"""What a node keeps per step or per message is bounded: the plant's applied controls (a fixed ring), the
recorder's rejected channel and event counts under a flood (rate-limited, with an injected clock)."""

from __future__ import annotations

import numpy as np
from svc_util import ep, peer, ports

import plant_sim.node as plant_node
from pide.scenario import load_scenario
from recorder.intake import REJECTED_BURST, REJECTED_PER_S
from recorder.mcapfile import read_run
from recorder.node import Recorder
from services import keys
from services.events import MAX_REASONS_PER_KIND
from services.node import Node

import stamped  # noqa: E402  (tests/ is on sys.path)


def test_the_plant_keeps_its_applied_controls_in_a_fixed_ring(monkeypatch):
    monkeypatch.setattr(plant_node, "APPLIED_KEEP", 5)
    (port,) = ports(1)
    with Node(peer(listen=[ep(port)]), "plant") as node:
        run = plant_node.PlantRun(node, load_scenario("paper-d2", T=1.0), "ring")
        nbytes = run.applied.nbytes
        for k in range(3):
            run._apply(float(k))
        assert run.U_applied == [0.0, 1.0, 2.0]
        for k in range(3, 12):
            run._apply(float(k))
        # the newest 5 in order, the ring's memory unchanged, every step counted
        assert run.U_applied == [7.0, 8.0, 9.0, 10.0, 11.0] and run.applied.nbytes == nbytes == 5 * 8
        assert run.steps == 12


def test_a_flood_of_bad_samples_keeps_the_recorder_file_and_counts_bounded(tmp_path):
    """20 000 undecodable samples over 10 s of injected time: all counted, at most the burst plus the rate times
    the elapsed time kept on the rejected channel, and the file stays small."""
    now = [0]
    (port,) = ports(1)
    run = "bounded"
    rec = Recorder(peer(listen=[ep(port)]), run, tmp_path / "b.mcap", clock=lambda: now[0])
    rng = np.random.default_rng(1)
    junk = [rng.bytes(int(k)) for k in rng.integers(1, 200, size=50)]
    try:
        for i in range(20_000):
            now[0] = i * 500_000          # 0.5 ms apart: 10 s in all
            rec.handle((keys.state(run), junk[i % 50], 1_000 + i))
        good = stamped.encode_state(run, 0, 0.0, np.full(5, 0.3), np.zeros(5), np.zeros((5, 5)))
        rec.handle((keys.state(run), good, 30_000))
        kept = rec.refused.channel.count
        assert rec.refused.count == 20_000
        assert REJECTED_BURST <= kept <= REJECTED_BURST + REJECTED_PER_S * 10 + 1
        summary = rec.events.summary()["rejected_sample"]
        assert summary["count"] == 20_000 and len(summary["reasons"]) <= MAX_REASONS_PER_KIND
        assert summary["published"] < 200      # logged and published: rate-limited too
        rec.finish("test")
    finally:
        rec.close()
    assert (tmp_path / "b.mcap").stat().st_size < 200_000
    log = read_run(tmp_path / "b.mcap")
    assert [s.seq for s in log.states()] == [0]


def _write_many_chunks(path, chunks: int) -> float:
    """``chunks`` one-message chunks of states; returns the bytes allocated per chunk while writing."""
    import tracemalloc

    from recorder.mcapfile import McapLog

    st = stamped.encode_state("r", 1, 0.0, np.zeros(21), np.zeros(21), np.zeros((21, 21)), send_mono_ns=1,
                             send_wall_ns=1)
    log = McapLog(path, chunk_size=1024)      # a 4 kB state closes a chunk every message
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for i in range(chunks):
            log.write(keys.state("r"), "pide.v1.State", st, log_time=i, publish_time=i, sequence=i)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    log.finish()
    return grown / chunks


def test_the_recorder_keeps_about_a_hundred_bytes_per_chunk_and_writes_the_same_file(tmp_path, monkeypatch):
    """The MCAP writer's chunk indexes are kept packed: ~110 bytes per chunk instead of ~530 (tracemalloc), and
    the file is byte for byte the one the unpatched writer writes, its summary usable by the indexed reader."""
    from mcap.reader import make_reader

    import recorder.mcapfile as mf

    packed = _write_many_chunks(tmp_path / "packed.mcap", 2000)
    monkeypatch.setattr(mf, "_WRITER_CHUNK_INDEXES", "_no_such_attribute")
    plain = _write_many_chunks(tmp_path / "plain.mcap", 2000)
    assert packed < 200 < plain, (packed, plain)
    assert (tmp_path / "packed.mcap").read_bytes() == (tmp_path / "plain.mcap").read_bytes()
    with open(tmp_path / "packed.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count == 2000
        seqs = [m.sequence for _, _, m in reader.iter_messages()]   # seeks chunk by chunk through the index
    assert seqs == list(range(2000))


def test_the_recorder_queue_is_bounded_in_bytes(tmp_path, monkeypatch):
    """A backlog beyond QUEUE_LIMIT_BYTES is dropped and counted (memory bounded, loss visible); the bytes are
    released as samples are written, so recording goes on."""
    (port,) = ports(1)
    run = "qbytes"
    rec = Recorder(peer(listen=[ep(port)]), run, tmp_path / "q.mcap")
    try:
        payloads = [stamped.encode_state(run, k, 0.0, np.full(5, 0.3), np.zeros(5), np.zeros((5, 5)), send_mono_ns=1,
                                        send_wall_ns=1) for k in range(1, 61)]     # all of one size
        size = len(payloads[0])
        assert {len(p) for p in payloads} == {size}
        rec.queue.limit_bytes = 10 * size + size // 2   # room for 10
        for k in range(30):
            rec.queue.offer((keys.state(run), payloads[k], k))
        assert rec.queue.qsize() == 10 and rec.queue.dropped == 20 and rec.queue.queued_bytes == 10 * size
        assert rec.drain() == 10 and rec.queue.queued_bytes == 0
        for k in range(30, 40):
            rec.queue.offer((keys.state(run), payloads[k], k))
        assert rec.queue.dropped == 20 and rec.drain() == 10
        assert rec.counts()["dropped_queue_full"] == 20 and rec.mcap.counts[keys.state(run)] == 20
    finally:
        rec.close()
