"""Fault injection, short cases (the long ones, with figures, are benchmarks/faults.py): a stopped controller,
a flood onto the run's keys, a router restart with every node in client mode, one-message stops in secure mode,
and the recorder's handling of the forgeries the fuzzing found. Real processes and sessions on loopback."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from svc_util import ep, finish, peer, ports, spawn, wait_until

from pide_testkit.probes import forgeries, fuzzed_forgeries
from recorder.mcapfile import decode_metadata_json, read_run
from services import keys, security
from services.node import Node
from services.session import SessionOptions, open_session

import stamped  # noqa: E402  (tests/ is on sys.path)

RATE = 200.0


def _events(log) -> list[tuple[str, int]]:
    """``(kind, seq)`` of the plant's fallback events, in order."""
    return [(e.kind, e.seq) for e in log.events() if e.node == "plant"
            and e.kind in ("fallback_hold", "fallback_zero", "recovered")]


def _last_json(path: Path) -> dict:
    return json.loads(path.read_text().strip().splitlines()[-1])


@pytest.mark.slow
def test_stopped_controller_then_a_flood_change_nothing_applied(tmp_path):
    """Realtime at 200 Hz: SIGSTOP the controller for 0.6 s (hold 0.25 s): hold -> zero -> recovered after
    SIGCONT, then 1 s of random bytes on every key of the run and of valid states of another run on the state
    key: every U the plant applied is a real answer of the controller or 0, and the run's channels hold only
    the run's own states, seq 0..K."""
    run = "fault-a"
    p_rec, p_ctl, p_plant = ports(3)
    T = 4.0
    K = int(round(T / 0.005))   # 800 steps, 4 s of wall time: the flood ends well before the run
    rec = spawn(["recorder", "--run", run, "--out", str(tmp_path / "a.mcap"), "--exit-on-end", "--listen", ep(p_rec)],
                tmp_path / "rec.log")
    ctl = spawn(["controller", "--run", run, "--exit-on-end", "--listen", ep(p_ctl), "--connect", ep(p_rec)],
                tmp_path / "ctl.log")
    plant = spawn(["plant", "--run", run, "--T", str(T), "--mode", "realtime", "--rate", str(RATE), "--hold", "0.25",
                   "--miss-budget", "100",
                   "--json", "--wait-for", "controller,recorder", "--listen", ep(p_plant), "--connect", ep(p_rec),
                   "--connect", ep(p_ctl)], tmp_path / "plant.log")
    flooder = None
    rng = np.random.default_rng(3)
    try:
        wait_until(lambda: "mode=realtime" in (tmp_path / "plant.log").read_text(), 60, "the plant to start")
        # the flooder connects once the three nodes listen: a connect refused earlier is retried on Zenoh's back-off,
        # which can come after this 4 s run (then no flood message reaches that node)
        flooder = peer(connect=[ep(p_rec), ep(p_ctl), ep(p_plant)])
        time.sleep(0.5)
        ctl.send_signal(signal.SIGSTOP)
        time.sleep(0.6)
        ctl.send_signal(signal.SIGCONT)
        time.sleep(0.4)
        wait_until(lambda: len(list(flooder.info.peers_zid())) >= 3, 10, "the flooder linked to the three nodes")
        targets = [keys.state(run), keys.control(run), keys.meta(run), keys.end(run, "plant"),
                   keys.end(run, "controller"), keys.event(run, "plant")]
        junk = [rng.bytes(int(k)) for k in rng.integers(1, 400, size=64)]
        foreign = [stamped.encode_state("other", k, 0.005 * k, np.full(21, 0.3), rng.normal(size=21),
                                       rng.normal(size=(21, 21))) for k in range(64)]
        # reliable, blocking publishers: every flood message is delivered (a DROP publisher loses some under load,
        # and then the counts below would not be exact)
        pubs = {k: flooder.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE) for k in targets}
        t0 = time.monotonic()
        for i in range(2000):          # 1 s at 2000 messages/s, in 10 ms batches of 20
            if i % 2:
                pubs[targets[i % len(targets)]].put(junk[i % 64])
            else:
                pubs[keys.state(run)].put(foreign[i % 64])
            if i % 20 == 19:
                time.sleep(max(0.0, t0 + (i + 1) / 2000 - time.monotonic()))
        assert finish(plant, 60) == 0, (tmp_path / "plant.log").read_text()[-2000:]
        assert finish(ctl, 20) == 0, (tmp_path / "ctl.log").read_text()[-2000:]
        assert finish(rec, 30) == 0, (tmp_path / "rec.log").read_text()[-2000:]
    finally:
        if flooder is not None:
            flooder.close()
        for p in (plant, ctl, rec):
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
    log = read_run(tmp_path / "a.mcap")
    states, controls = log.states(), log.controls()
    assert [s.seq for s in states] == list(range(K + 1)) and all(s.run_id == run for s in states)
    # the stop: one episode that reached U = 0 and recovered after SIGCONT, with 0 applied while in it
    ev = _events(log)
    zero = [i for i in range(1, len(ev) - 1) if [k for k, _ in ev[i - 1:i + 2]] ==
            ["fallback_hold", "fallback_zero", "recovered"]]
    assert zero, ev
    z_seq = ev[zero[0]][1]
    assert states[z_seq + 1].u_applied == 0.0
    # nothing forged was applied: each U is a real answer (the controller's recorded controls) or 0
    real = {c.u for c in controls}
    assert all(s.u_applied == 0.0 or s.u_applied in real for s in states[1:])
    assert len({c.seq for c in controls}) == len(controls) and max(c.seq for c in controls) < K
    ctl_out = _last_json(tmp_path / "ctl.log")
    # each of the 1000 foreign states was decoded and refused as another run's, or, when the controller was behind,
    # replaced in its newest-state mailbox by a later state before it was decoded (counted as skipped): on a quiet
    # machine all 1000 are refused; under load some are shed, never answered
    other = ctl_out["events"]["rejected_state"]["reasons"]["other run"]["count"]
    assert 0 < other <= 1000 and other + ctl_out["skipped"] >= 1000, (other, ctl_out["skipped"])
    assert ctl_out["answered"] <= K and ctl_out["status"] == "ok"
    counts = decode_metadata_json(log, "pide.recorder", "counts")
    # every flood message reached the recorder (reliable, blocking publishers) and was refused, none recorded
    assert counts["lost_total"] == 0 and counts["rejected"] == 2000
    assert counts["rejected_kept"] <= 200 + 20 * 10   # the rejected channel is rate-limited, the rest counted


@pytest.mark.slow
@pytest.mark.realtime
def test_router_restart_with_every_node_a_client_recovers(tmp_path):
    """Nodes in client mode through ``pide router``, served without --exit-on-end; the router is killed and
    restarted on the same port: the clients reconnect, the plant recovers from U = 0 and the recorder records
    the states published after the restart."""
    run = "fault-r"
    (port,) = ports(1)
    router_args = ["router", "--listen", ep(port)]
    r1 = spawn(router_args, tmp_path / "router1.log")
    client = ["--zenoh-mode", "client", "--connect", ep(port)]
    T = 6.0    # the clients reconnect about 2 s after the restart (Zenoh's connect retry); then 2.5 s of answers
    procs = []
    r2 = None
    try:
        wait_until(lambda: "routing on" in (tmp_path / "router1.log").read_text(), 60, "the router")
        rec = spawn(["recorder", "--run", run, "--out", str(tmp_path / "r.mcap"), *client], tmp_path / "rec.log")
        ctl = spawn(["controller", "--run", run, *client], tmp_path / "ctl.log")
        plant = spawn(["plant", "--run", run, "--T", str(T), "--mode", "realtime", "--rate", str(RATE), "--json",
                       "--miss-budget", "100",
                       "--wait-for", "controller,recorder", *client], tmp_path / "plant.log")
        procs = [plant, ctl, rec]
        wait_until(lambda: "mode=realtime" in (tmp_path / "plant.log").read_text(), 60, "the plant to start")
        time.sleep(1.0)
        r1.kill()
        r1.wait()
        time.sleep(0.5)
        t_restart = time.time()
        r2 = spawn(router_args, tmp_path / "router2.log")
        assert finish(plant, 60) == 0, (tmp_path / "plant.log").read_text()[-2000:]
        time.sleep(0.5)
        # the controller first, so that its summary (what it published) reaches the recorder before it stops: a
        # client of the same router sees the summary when the router forwards it to the recorder too
        seen = []
        watcher = open_session(SessionOptions(mode="client", connect=[ep(port)]))
        try:
            sub = watcher.declare_subscriber(keys.end(run, "controller"), lambda smp: seen.append(1))
            time.sleep(0.3)      # the subscription reaches the router before the summary is sent
            ctl.send_signal(signal.SIGINT)
            assert finish(ctl, 20) == 0
            wait_until(lambda: seen, 10, "the controller's summary on the router")
            time.sleep(0.2)
            sub.undeclare()
        finally:
            watcher.close()
        rec.send_signal(signal.SIGINT)
        # the states published while the router was down never reached the recorder: it says so (exit 1)
        assert finish(rec, 30) == 1
        assert "message(s) lost" in (tmp_path / "rec.log").read_text()
    finally:
        for p in (*procs, r1, r2):
            if p is not None and p.poll() is None:
                p.kill()
    log = read_run(tmp_path / "r.mcap")
    K = int(round(T / 0.005))
    states = log.states()
    after = [s.seq for s in states if s.send_wall_ns / 1e9 > t_restart + 1.0]
    assert after and after[-1] == K, "the recorder got nothing from the plant after the router came back"
    plant_out = _last_json(tmp_path / "plant.log")
    assert plant_out["status"] == "ok" and plant_out["fallbacks"] >= 1
    text = (tmp_path / "plant.log").read_text()
    assert "[fallback_zero]" in text and "[recovered]" in text
    # answers came back: the controls of the last second were applied
    controls = {c.seq for c in log.controls()}
    assert sum(1 for k in range(K - int(RATE), K) if k in controls) > 0.5 * RATE


@pytest.mark.slow
def test_no_message_from_another_role_stops_a_secure_run(tmp_path):
    """Secure mode: sessions holding the viewer and the recorder certificates put every forgery of the plain-bus
    test (and the ones the fuzzing found) on the run's keys; the access-control policy drops them, so the
    controller and the recorder serve to the end and exit 0 on the plant's real end, which the recorder records
    alone."""
    certs = tmp_path / "pki"
    security.generate(certs, ["viewer"])
    run = "fault-s"
    p_rec, p_ctl, p_plant = ports(3)
    tep = {n: f"tls/127.0.0.1:{p}" for n, p in (("rec", p_rec), ("ctl", p_ctl), ("plant", p_plant))}
    tls = ["--tls", str(certs)]
    rec = spawn(["recorder", "--run", run, "--out", str(tmp_path / "s.mcap"), "--exit-on-end", "--listen", tep["rec"],
                 *tls], tmp_path / "rec.log")
    ctl = spawn(["controller", "--run", run, "--exit-on-end", "--listen", tep["ctl"], "--connect", tep["rec"], *tls],
                tmp_path / "ctl.log")
    plant = spawn(["plant", "--run", run, "--T", "3", "--mode", "realtime", "--rate", str(RATE), "--json",
                   "--miss-budget", "100",
                   "--wait-for", "controller,recorder", "--listen", tep["plant"], "--connect", tep["rec"],
                   "--connect", tep["ctl"], *tls], tmp_path / "plant.log")
    # the attackers connect once all three listen: a connect refused earlier waits on Zenoh's retry back-off
    # (1, 2, 4 s), and on a loaded machine the 3 s run could end before the viewer is linked
    for name in ("rec", "ctl", "plant"):
        wait_until(lambda name=name: "listening on" in (tmp_path / f"{name}.log").read_text(), 60,
                   f"the {name} node to listen")
    attackers = []
    seen: list[float] = []
    try:
        for role in ("viewer", "recorder"):
            attackers.append(Node(open_session(SessionOptions(connect=list(tep.values()), tls_dir=str(certs),
                                                              tls_role=role)), "viewer"))
        attackers[0].subscribe(keys.control(run), lambda smp: seen.append(time.monotonic()))
        wait_until(lambda: len(seen) > 20, 60, "the viewer to see the controls")
        forged = forgeries(run) + fuzzed_forgeries(run)
        t_forge = time.monotonic()
        for a in attackers:
            for key, payload in forged * 3:
                a.put(key, payload)
        wait_until(lambda: sum(1 for t in seen if t > t_forge + 0.3) > 40, 10, "controls after the forgeries")
        assert ctl.poll() is None and rec.poll() is None
        assert finish(plant, 60) == 0
        assert finish(ctl, 20) == 0, (tmp_path / "ctl.log").read_text()[-2000:]
        assert finish(rec, 30) == 0
    finally:
        for a in attackers:
            a.close()
        for p in (plant, ctl, rec):
            if p.poll() is None:
                p.kill()
    ctl_out = _last_json(tmp_path / "ctl.log")
    # nothing forged reached the controller at all (a plain bus counts them as rejected instead)
    assert not any(k.startswith("rejected") for k in ctl_out["events"]), ctl_out["events"]
    log = read_run(tmp_path / "s.mcap")
    counts = decode_metadata_json(log, "pide.recorder", "counts")
    assert counts["rejected"] == 0 and counts["lost_total"] == 0
    assert log.topics()[keys.end(run, "plant")] == 1 and log.summaries()["plant"].status == "ok"


def test_the_recorder_rejects_the_forgeries_the_fuzzing_found_and_keeps_recording(tmp_path):
    """In process, with a real session: Recorder.handle on each forgery counts it on the rejected channel
    (before the fix the scenario section raised TypeError out of the recorder's loop)."""
    from recorder.node import Recorder

    (port,) = ports(1)
    run = "fault-f"
    rec = Recorder(peer(listen=[ep(port)]), run, tmp_path / "f.mcap")
    try:
        for i, (key, payload) in enumerate(fuzzed_forgeries(run)):
            rec.handle((key, payload, 1_000 + i))
        good = stamped.encode_state(run, 0, 0.0, np.full(5, 0.3), np.zeros(5), np.zeros((5, 5)))
        rec.handle((keys.state(run), good, 2_000))
        assert rec.refused.count == 3 and rec.refused.channel.count == 3 and rec.mcap.counts[keys.state(run)] == 1
        reasons = rec.events.summary()["rejected_sample"]["reasons"]
        assert set(reasons) == {"invalid scenario", "invalid json"}
        rec.finish("test")
    finally:
        rec.close()
    log = read_run(tmp_path / "f.mcap")
    assert [s.seq for s in log.states()] == [0] and log.bad_total() == 0
