"""No message stops a node, a dead plant is noticed, a lost controller ends a lockstep run: real processes
on loopback, forged messages from a third session."""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest
from svc_util import ep, peer, ports, spawn, wait_until

from pide.scenario import load_scenario
from pide_testkit.probes import forgeries
from plant_sim.node import PlantNode, PlantSettings
from recorder.mcapfile import read_run
from services import keys, schema
from services.enums import NodeStatus
from services.node import Node


@pytest.mark.slow
@pytest.mark.realtime
def test_forged_messages_stop_nothing_and_a_killed_plant_is_noticed_within_2_s(tmp_path):
    run = "rob-a"
    p_rec, p_ctl, p_plant = ports(3)
    rec = spawn(["recorder", "--run", run, "--out", str(tmp_path / "r.mcap"), "--exit-on-end", "--listen", ep(p_rec)],
                tmp_path / "rec.log")
    ctl = spawn(["controller", "--run", run, "--exit-on-end", "--listen", ep(p_ctl), "--connect", ep(p_rec)],
                tmp_path / "ctl.log")
    plant = spawn(["plant", "--run", run, "--T", "200", "--mode", "realtime", "--rate", "200",
                   "--wait-for", "controller,recorder", "--listen", ep(p_plant), "--connect", ep(p_rec),
                   "--connect", ep(p_ctl)], tmp_path / "plant.log")
    attacker = Node(peer(connect=[ep(p_rec), ep(p_ctl), ep(p_plant)]), "viewer")
    controls: list[int] = []
    try:
        attacker.subscribe(keys.control(run), lambda smp: controls.append(schema.decode_control(
            smp.payload.to_bytes()).seq))
        wait_until(lambda: len(controls) > 50, 60, "the controller answering the plant")
        for key, payload in forgeries(run) * 3:
            attacker.put(key, payload)
        n_before = len(controls)
        time.sleep(0.5)
        assert len(controls) > n_before + 40, "the controller stopped answering after the forged messages"
        assert ctl.poll() is None and rec.poll() is None
        plant.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        plant.wait(timeout=10)
        wait_until(lambda: ctl.poll() is not None and rec.poll() is not None, 10, "controller and recorder to exit")
        took = time.monotonic() - t_kill
    finally:
        attacker.close()
        for p in (plant, ctl, rec):
            if p.poll() is None:
                p.kill()
    assert took < 2.0, f"controller and recorder took {took:.2f} s to notice the dead plant"
    ctl_out = json.loads((tmp_path / "ctl.log").read_text().strip().splitlines()[-1])
    assert ctl.returncode == 1 and ctl_out["status"] == "peer_lost", ctl_out["reason"]
    ev = ctl_out["events"]
    # (the controller listens to end/plant only: 4 forged kinds x 3)
    assert ev["rejected_end"]["count"] == 12 and ev["rejected_meta"]["count"] == 6
    assert ev["rejected_state"]["count"] == 3
    assert rec.returncode == 0
    log = read_run(tmp_path / "r.mcap")
    assert log.complete and "plant lost" in log.metadata["pide.recorder"]["reason"]
    counts = json.loads(log.metadata["pide.recorder"]["counts"])
    # the 24 forged samples were validated like their consumers do: none is on the run's channels
    assert counts["rejected"] == 24 and counts["rejected_kept"] == 24
    assert log.topics().get(keys.end(run, "plant"), 0) == 0 and len(log.summaries()) <= 1
    assert all(s.run_id == run for s in log.states()) and log.bad_total() == 0
    seqs = [s.seq for s in log.states()]
    assert seqs == list(range(len(seqs)))


@pytest.mark.slow
def test_lockstep_plant_ends_peer_lost_when_its_controller_dies_and_stays_away(tmp_path):
    run = "rob-b"
    p_ctl, p_plant = ports(2)
    ctl = spawn(["controller", "--run", run, "--listen", ep(p_ctl)], tmp_path / "ctl.log")
    sc = load_scenario("paper-d2", T=100.0)
    node = PlantNode(peer(listen=[ep(p_plant)], connect=[ep(p_ctl)]), sc, run,
                     PlantSettings(timeout_s=1.0, republish_s=0.0))
    try:
        node.start()
        assert not node.wait_for(run, ["controller"], 60)
        t = {}

        def kill_after_some_steps():
            wait_until(lambda: node.steps > 200, 60, "steps")
            ctl.send_signal(signal.SIGKILL)
            t["kill"] = time.monotonic()

        import threading

        th = threading.Thread(target=kill_after_some_steps)
        th.start()
        res = node.run_loop()
        t_end = time.monotonic()
        th.join()
    finally:
        node.close()
        if ctl.poll() is None:
            ctl.kill()
    assert res.status is NodeStatus.PEER_LOST, (res.status, res.reason)
    assert "liveliness token went" in res.reason and 0.5 < t_end - t["kill"] < 3.0
    assert 200 < res.summary["steps"] < sc.steps
    assert np.isfinite(node.plant.observe().x).all()
