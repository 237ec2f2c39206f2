"""Issue 25 item 7: on a plain bus, the recorder and the controller take a RunMeta as the run's only when its plant
instance holds a live liveliness token, and the recording says which instance it followed.

Real node processes on loopback: a forger (no token) publishes a valid RunMeta for the run naming a plant instance
that does not exist, before and while the real plant runs; the run is the real plant's: the controller serves it to
its end (status ok), and the recording's ``pide.run`` names the real plant's instance.
"""

from __future__ import annotations

import json
import threading
import time

import pytest
from svc_util import ep, finish, peer, ports, spawn, wait_until

from pide.scenario import load_scenario
from recorder.mcapfile import read_run
from services import keys
from services.node import Node
from tests import stamped

FORGED = "f0rged0instance"


@pytest.mark.slow
def test_a_runmeta_whose_plant_holds_no_token_is_not_the_runs(tmp_path):
    run = "ident7"
    p_rec, p_ctl, p_plant, p_forger = ports(4)
    out = tmp_path / "ident7.mcap"
    rec = spawn(["recorder", "--run", run, "--out", str(out), "--exit-on-end", "--listen", ep(p_rec)],
                tmp_path / "rec.log")
    ctl = spawn(["controller", "--run", run, "--exit-on-end", "--listen", ep(p_ctl), "--connect", ep(p_rec)],
                tmp_path / "ctl.log")
    sc = load_scenario("paper-d2", T=0.5)
    forged = stamped.encode_meta(run, sc.to_dict(), n=sc.n, control_period=sc.control_period, steps=sc.steps,
                                 mode="lockstep", instance=FORGED)
    forger = Node(peer(listen=[ep(p_forger)], connect=[ep(p_rec), ep(p_ctl)]), "viewer")
    stop = threading.Event()

    def forge():
        while not stop.is_set():
            forger.put(keys.meta(run), forged)
            stop.wait(0.05)

    t = threading.Thread(target=forge, daemon=True)
    plant = None
    forger.run = run
    try:
        assert not forger.wait_for(run, ["recorder"], 60), "the recorder"
        # (the controller declares its token only once it serves a run: wait for its session instead)
        wait_until(lambda: "Zenoh session" in (tmp_path / "ctl.log").read_text(), 60, "the controller's session")
        t.start()
        time.sleep(1.0)   # the forged RunMeta reaches both before any plant exists
        plant = spawn(["plant", "--run", run, "--T", "0.5", "--listen", ep(p_plant), "--connect", ep(p_rec),
                       "--connect", ep(p_ctl)], tmp_path / "plant.log")
        assert finish(plant, 90) == 0, (tmp_path / "plant.log").read_text()[-3000:]
        assert finish(ctl, 30) == 0, (tmp_path / "ctl.log").read_text()[-3000:]
        assert finish(rec, 30) == 0, (tmp_path / "rec.log").read_text()[-3000:]
    finally:
        stop.set()
        if t.is_alive():
            t.join(timeout=5)
        forger.close()
        for p in (plant, ctl, rec):
            if p is not None and p.poll() is None:
                finish(p, 5)
    log = read_run(out)
    followed = log.metadata["pide.run"]["plant_instance"]
    plant_summary = log.summaries()["plant"]
    assert followed == plant_summary.instance != FORGED, (followed, plant_summary.instance)
    assert len(log.states()) == sc.steps + 1
    assert json.loads(log.metadata["pide.recorder"]["counts"])["rejected"] >= 1   # the forged ones, counted
    assert log.meta().instance == followed
