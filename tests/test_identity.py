"""A run owns its identity: no second plant, controller, recorder or replay takes over a live run id, and no
recording is replaced. Real node processes on loopback."""

from __future__ import annotations

import hashlib
import json
import signal
import time

import numpy as np
import pytest
import zenoh
from svc_util import ep, finish, peer, ports, spawn, wait_until

from recorder.mcapfile import read_run
from services import keys, schema
from services.enums import NodeName, NodeStatus
from services.node import Node

import stamped  # noqa: E402  (tests/ is on sys.path)


def _live_run(tmp_path, run: str, T: str = "30"):
    """A realtime run (plant, controller, recorder) that lasts long enough for the tests to poke at it."""
    p_rec, p_ctl, p_plant = ports(3)
    out = tmp_path / f"{run}.mcap"
    rec = spawn(["recorder", "--run", run, "--out", str(out), "--exit-on-end", "--listen", ep(p_rec)],
                tmp_path / "rec.log")
    ctl = spawn(["controller", "--run", run, "--exit-on-end", "--listen", ep(p_ctl), "--connect", ep(p_rec)],
                tmp_path / "ctl.log")
    plant = spawn(["plant", "--run", run, "--T", T, "--mode", "realtime", "--rate", "200", "--json",
                   "--miss-budget", "100",
                   "--wait-for", "controller,recorder", "--listen", ep(p_plant), "--connect", ep(p_rec),
                   "--connect", ep(p_ctl)], tmp_path / "plant.log")
    wait_until(lambda: "mode=realtime" in (tmp_path / "plant.log").read_text(), 60, "the plant to start")
    return {"rec": rec, "ctl": ctl, "plant": plant}, [ep(p_rec), ep(p_ctl), ep(p_plant)], out


def _stop_all(procs):
    for p in procs.values():
        if p.poll() is None:
            p.terminate()
    for p in procs.values():
        finish(p, 20)


@pytest.mark.slow
def test_a_replay_or_a_second_plant_on_a_live_run_id_is_refused_and_changes_nothing(tmp_path):
    run = "live-a"
    # a recording to replay: any valid file of another run will do
    r = spawn(["up", "--run", "base-a", "--T", "0.2", "--out", str(tmp_path / "up")], tmp_path / "up.log")
    assert finish(r, 120) == 0, (tmp_path / "up.log").read_text()[-1500:]
    base = next((tmp_path / "up").glob("base-a*.mcap"))
    procs, eps, out = _live_run(tmp_path, run, T="60")    # stopped below by a signal, once both were refused
    try:
        connect = [a for e in eps for a in ("--connect", e)]
        rep = spawn(["replay", str(base), "--run", run, "--rate", "max", *connect], tmp_path / "replay.log")
        plant2 = spawn(["plant", "--run", run, "--T", "1", "--wait-for", "", *connect], tmp_path / "plant2.log")
        assert finish(rep, 60) == 2 and finish(plant2, 60) == 2
        for name in ("replay", "plant2"):
            text = (tmp_path / f"{name}.log").read_text()
            refusal = [ln for ln in text.splitlines() if ln.startswith("pide ")]
            assert len(refusal) == 1 and "live plant" in refusal[0] and "Traceback" not in text, text
        assert procs["plant"].poll() is None, "the live run ended before the second plant and the replay were refused"
        procs["plant"].send_signal(signal.SIGINT)
        assert finish(procs["plant"], 60) == 1 and finish(procs["ctl"], 20) == 0 and finish(procs["rec"], 30) == 0
    finally:
        _stop_all(procs)
    plant = json.loads((tmp_path / "plant.log").read_text().strip().splitlines()[-1])
    assert plant["status"] == "stopped" and 0 < plant["steps"] < 12000
    log = read_run(out)             # nothing of the replay or of the second plant entered the run's file
    assert [s.seq for s in log.states()] == list(range(plant["steps"] + 1))
    assert log.summaries()["plant"].status is NodeStatus.STOPPED


@pytest.mark.slow
def test_a_second_recorder_refuses_a_live_run_and_an_existing_file_stays_byte_for_byte(tmp_path):
    run = "live-b"
    procs, eps, out = _live_run(tmp_path, run, T="60")    # ended below by a signal, once the joined copy has states
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 40)      # someone's file, not ours to replace
    digest = hashlib.sha256(existing.read_bytes()).hexdigest()
    (p_watch,) = ports(1)
    watcher = peer(listen=[ep(p_watch)], connect=eps)        # the joined recorder connects to it: it sees its token
    seqs: list[int] = []
    recorders: set[str] = set()                               # the live recorder tokens
    try:
        watcher.declare_subscriber(keys.state(run), lambda smp: seqs.append(
            schema.decode_state(smp.payload.to_bytes()).seq))
        watcher.liveliness().declare_subscriber(keys.alive(run, NodeName.RECORDER), lambda smp: (
            recorders.add if smp.kind == zenoh.SampleKind.PUT else recorders.discard)(str(smp.key_expr)), history=True)
        wait_until(lambda: seqs and len(recorders) == 1, 30, "the run's first states and its recorder")
        connect = [a for e in eps for a in ("--connect", e)]
        second = spawn(["recorder", "--run", run, "--out", str(tmp_path / "second.mcap"), "--exit-on-end",
                        *connect], tmp_path / "rec2.log")
        onto = spawn(["recorder", "--run", "other", "--out", str(existing)], tmp_path / "rec3.log")
        joined = spawn(["recorder", "--run", run, "--join", "--out", str(tmp_path / "joined"), "--exit-on-end",
                        *connect, "--connect", ep(p_watch)], tmp_path / "rec4.log")
        assert finish(second, 30) == 2 and finish(onto, 30) == 2
        assert "already recorded by recorder instance" in (tmp_path / "rec2.log").read_text()
        assert "exists; not replaced" in (tmp_path / "rec3.log").read_text()
        assert not (tmp_path / "second.mcap").exists()                    # a refused recorder leaves no file
        # the joined recorder subscribes before it declares its token: 200 states after the token, it has them
        # (the refused one's token came and went: live now are the first recorder's and the joined one's)
        wait_until(lambda: len(recorders) == 2, 60, "the joined recorder's token")
        joined_at = seqs[-1]
        wait_until(lambda: seqs[-1] >= joined_at + 200, 60, "200 more states")
        procs["plant"].send_signal(signal.SIGINT)                         # the run ends (stopped) for everyone
        assert finish(procs["plant"], 60) == 1 and finish(procs["rec"], 30) == 0
        assert finish(joined, 30) == 0, (tmp_path / "rec4.log").read_text()[-1500:]
    finally:
        watcher.close()
        _stop_all(procs)
    assert hashlib.sha256(existing.read_bytes()).hexdigest() == digest
    plant = json.loads((tmp_path / "plant.log").read_text().strip().splitlines()[-1])
    assert plant["status"] == "stopped"
    last = plant["steps"]
    a, b = read_run(out), read_run(next((tmp_path / "joined").glob("*.mcap")))
    assert [s.seq for s in a.states()] == list(range(last + 1))
    joined_seqs = [s.seq for s in b.states()]                          # joined late, recorded its own copy
    # Its subscription is declared before its token, but the two travel on different links (to the plant, to the
    # watcher), and while the subscription propagates a state may reach it through another peer or not at all: a
    # window of a few states at 200 Hz (seen: the first at the token + 1, a gap right after the first). Past that
    # window it has every state, each once, and it says where it joined.
    settled = joined_at + 10
    assert 0 < joined_seqs[0] <= settled, (joined_seqs[0], joined_at)
    assert [q for q in joined_seqs if q >= settled] == list(range(settled, last + 1))
    assert joined_seqs == sorted(set(joined_seqs))
    counts = json.loads(b.metadata["pide.recorder"]["counts"])
    assert counts["joined_at_seq"] == joined_seqs[0] and counts["lost_total"] is None


@pytest.mark.slow
def test_an_end_of_run_from_another_plant_instance_ends_nothing(tmp_path):
    """A forged end/plant (valid, from another instance id) neither stops the controller nor enters the file."""
    run = "live-c"
    procs, eps, out = _live_run(tmp_path, run, T="4")
    rogue = Node(peer(connect=eps), NodeName.PLANT)
    try:
        time.sleep(0.5)
        for _ in range(3):
            rogue.put(keys.end(run, NodeName.PLANT), stamped.encode_summary(run, NodeName.PLANT, NodeStatus.OK, {},
                                                                           instance="forged-1"))
            time.sleep(0.2)
        assert procs["ctl"].poll() is None and procs["rec"].poll() is None   # still serving the real run
        assert finish(procs["plant"], 60) == 0 and finish(procs["ctl"], 20) == 0 and finish(procs["rec"], 30) == 0
    finally:
        rogue.close()
        _stop_all(procs)
    ctl = json.loads((tmp_path / "ctl.log").read_text().strip().splitlines()[-1])
    assert ctl["events"]["rejected_end"]["reasons"]["other instance"]["count"] == 3
    ends = [schema.decode_summary(r.data) for r in read_run(out).of_kind("end", "plant")]
    assert len(ends) == 1 and ends[0].instance != "forged-1"
    assert np.isfinite([s.x_rms for s in read_run(out).states()]).all()
