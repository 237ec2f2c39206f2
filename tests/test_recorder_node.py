"""The MCAP recorder as a real process on real Zenoh sessions, its files read back with the mcap reader."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory
from svc_util import ep, finish, peer, ports, spawn, wait_until

from pide.scenario import load_scenario
from recorder.mcapfile import read_run
from services import keys, runtime
from services.enums import LogLevel, NodeStatus
from services.node import Node

import stamped  # noqa: E402  (tests/ is on sys.path)

SCENARIO = load_scenario("paper-d2", n=4, T=0.25).to_dict()


def _start_recorder(tmp_path, run, port, *extra):
    out = tmp_path / f"{run}.mcap"
    p = spawn(["recorder", "--run", run, "--out", str(out), "--listen", ep(port), *extra], tmp_path / "rec.log")
    return p, out


def _bus(run, port):
    """A bare node named "plant" connected to the recorder, once the recorder is alive."""
    bus = Node(peer(connect=[ep(port)]), "plant", log=runtime.setup_logging("test-plant"))
    bus.run = run
    assert not bus.wait_for(run, ["recorder"], 30), "the recorder's liveliness token"
    return bus


def _publish_states(bus, k0, k1, n=4):
    rng = np.random.default_rng(k0)
    for k in range(k0, k1):
        bus.put(keys.state(bus.run), stamped.encode_state(bus.run, k, k * 0.005, np.full(n + 1, 0.5),
                                                         rng.normal(size=n + 1), rng.normal(size=(n + 1, n + 1))))


@pytest.mark.slow
def test_recorder_counts_channels_times_and_metadata(tmp_path):
    run = "rec-a"
    (port,) = ports(1)
    proc, out = _start_recorder(tmp_path, run, port, "--exit-on-end")
    bus = _bus(run, port)
    try:
        bus.put(keys.meta(run), stamped.encode_meta(run, SCENARIO, n=4, control_period=0.005, steps=50,
                                                   mode="lockstep", versions=runtime.versions()))
        t_before = time.time_ns()
        _publish_states(bus, 0, 50)
        for i in range(3):
            bus.note(run, LogLevel.INFO, "test", f"event {i}", seq=i)
        bus.end(run, NodeStatus.OK, steps=50)
    finally:
        bus.close()
    assert finish(proc, 30) == 0, (tmp_path / "rec.log").read_text()
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {keys.meta(run), keys.state(run), keys.event(run, "plant"), keys.end(run, "plant")}
        assert all(c.message_encoding == "protobuf" for c in topics.values())
        names = {summary.schemas[c.schema_id].name for c in topics.values()}
        assert names == {"pide.v1.RunMeta", "pide.v1.State", "pide.v1.Event", "pide.v1.NodeSummary"}
        assert all(s.encoding == "protobuf" for s in summary.schemas.values())
        counts = {topics_c.topic: summary.statistics.channel_message_counts[cid]
                  for cid, topics_c in summary.channels.items()}
        assert counts == {keys.meta(run): 1, keys.state(run): 50, keys.event(run, "plant"): 3,
                          keys.end(run, "plant"): 1}
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        seqs, decoded = [], []
        for _sch, _ch, msg, dec in reader.iter_decoded_messages(topics=[keys.state(run)], log_time_order=False):
            seqs.append(msg.sequence)
            decoded.append(dec)
            assert msg.publish_time == dec.send_wall_ns >= t_before
            assert msg.log_time >= msg.publish_time  # receive time, after the send time (same host clock)
        assert seqs == list(range(50))  # no drop, no duplicate, no off-by-one
        assert [d.seq for d in decoded] == seqs and np.frombuffer(decoded[0].u, '<f8').size == 25
    log = read_run(out)
    assert log.complete and log.error == ""
    assert json.loads(log.metadata["pide.run"]["scenario"]) == SCENARIO
    rc = json.loads(log.metadata["pide.recorder"]["counts"])
    assert rc["lost_total"] == 0 and rc["published"][keys.state(run)] == 50 and rc["recorded"][keys.state(run)] == 50


@pytest.mark.slow
def test_recorder_reports_lost_messages(tmp_path):
    """A node that claims one more state than the recorder saw shows up as lost = 1."""
    run = "rec-b"
    (port,) = ports(1)
    proc, out = _start_recorder(tmp_path, run, port, "--exit-on-end")
    bus = _bus(run, port)
    try:
        _publish_states(bus, 0, 10)
        bus.published[keys.state(run)] += 1  # as if one state had been dropped on the way
        bus.end(run, NodeStatus.OK, steps=10)
    finally:
        bus.close()
    assert finish(proc, 30) == 1          # a recording that misses a message is not a success
    assert "1 message(s) lost" in (tmp_path / "rec.log").read_text()
    rc = json.loads(read_run(out).metadata["pide.recorder"]["counts"])
    assert rc["lost"][keys.state(run)] == 1 and rc["lost_total"] == 1 and rc["recorded"][keys.state(run)] == 10


@pytest.mark.slow
def test_recorder_finishes_the_file_on_sigterm(tmp_path):
    run = "rec-c"
    (port,) = ports(1)
    proc, out = _start_recorder(tmp_path, run, port, "--flush-interval", "0.05")
    bus = _bus(run, port)
    try:
        _publish_states(bus, 0, 20)
        # the recorder flushes a chunk every 50 ms: once all 20 are in the file they were received
        wait_until(lambda: len(read_run(out).states()) == 20, 20, "the 20 states in the file")
    finally:
        bus.close()
    proc.send_signal(signal.SIGTERM)
    assert finish(proc, 20) == 0
    log = read_run(out)
    assert log.complete and "signal" in log.metadata["pide.recorder"]["reason"]
    assert [s.seq for s in log.states()] == list(range(20))


@pytest.mark.slow
def test_sigkilled_recorder_leaves_a_file_readable_to_its_last_chunk(tmp_path):
    run = "rec-d"
    (port,) = ports(1)
    proc, out = _start_recorder(tmp_path, run, port, "--flush-interval", "0.2")
    bus = _bus(run, port)
    try:
        _publish_states(bus, 0, 30)
        wait_until(lambda: len(read_run(out).states()) == 30, 20, "the first 30 states in closed chunks")
        _publish_states(bus, 30, 35)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        bus.close()
    log = read_run(out)
    assert not log.complete  # no footer: the recorder never finished
    seqs = [s.seq for s in log.states()]
    assert 30 <= len(seqs) <= 35 and seqs == list(range(len(seqs)))
    # the plain mcap stream reader sees the same messages, then the truncated end
    got, err = 0, None
    with open(out, "rb") as f:
        try:
            for _sch, _ch, _msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                got += 1
        except Exception as exc:  # the truncated tail (no footer)
            err = exc
    assert err is not None, "a killed recorder's file has no footer; the stream reader must say so"
    assert got == len(log.records)


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_an_idle_recorder_runs_at_sched_idle_and_pide_up_asks_for_it_in_realtime_only(tmp_path):
    """`pide recorder --idle` puts the process (and the threads it starts after) at SCHED_IDLE, which any process may
    do; `pide up` asks for it in realtime mode, where the recorder must not take the CPU from the loop."""
    import argparse
    import subprocess
    import sys

    from pide_cli import up

    code = ("import os, threading; from recorder.node import _run_when_idle; _run_when_idle(); "
            "seen = []; t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0))); t.start(); "
            "t.join(); print(os.sched_getscheduler(0) == os.SCHED_IDLE, seen == [os.SCHED_IDLE])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["True", "True"]
    p = argparse.ArgumentParser()
    up.configure(p)
    for argv, idle in ((["--mode", "realtime"], True), (["--mode", "lockstep"], False),
                       (["--mode", "realtime", "--recorder-niced"], False)):
        cmds = up.node_commands(p.parse_args(argv), "r", [7001, 7002, 7003], tmp_path)
        assert ("--idle" in cmds["recorder"]) is idle, argv
        assert "--idle" not in cmds["plant"] and "--idle" not in cmds["controller"]
