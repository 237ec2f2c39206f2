"""A controller says it serves a run only once it can reach the nodes it was told to wait for (controller.serve_gate).

The mesh of `pide up`: the controller connects to the recorder, the plant to both. When the controller's connect
comes before the recorder listens, Zenoh retries it a second or more later; a plant that already sees both tokens
starts meanwhile, and the controls put before that link is up never reach the recorder (found by a suite run with
one core busy: `pide up` exited 1, "recorded 81 of the 82 messages the nodes published, lost 1").
"""

from __future__ import annotations

import pytest
from svc_util import ep, finish, ports, spawn, wait_until

from controller.config import ControllerConfig
from controller.serve_gate import ServeGate
from recorder.mcapfile import read_run


def test_the_token_waits_for_the_run_and_every_awaited_node_and_comes_once():
    said: list[str] = []
    lines: list[str] = []
    gate = ServeGate(["recorder"], said.append, say=lines.append)
    gate.peer("r1", "plant", True)             # not awaited: no effect
    assert gate.accepted("r1") == {"recorder"} and said == []
    assert gate.accepted("r1") == {"recorder"} and lines == ["run r1: serving it once the recorder of it can be "
                                                             "seen (--wait-for)"]   # said once
    gate.peer("r2", "recorder", True)          # another run's recorder
    assert said == []
    gate.peer("r1", "recorder", True)
    assert said == ["r1"] and gate.declared("r1")
    gate.peer("r1", "recorder", False)
    gate.peer("r1", "recorder", True)
    assert gate.accepted("r1") == set() and said == ["r1"]      # once per run
    gate.peer("r3", "recorder", True)
    gate.peer("r3", "recorder", False)          # went before the run was accepted
    assert gate.accepted("r3") == {"recorder"} and said == ["r1"]
    assert ServeGate([], said.append).accepted("r4") == set() and said == ["r1", "r4"]   # nothing awaited


def test_a_controller_refuses_to_wait_for_what_is_not_a_node_of_a_run():
    with pytest.raises(ValueError, match="--wait-for: 'controller'"):
        ControllerConfig(runs="r", wait_for=("controller",)).validate()


@pytest.mark.slow
def test_a_plant_waiting_only_for_the_controller_starts_when_the_controller_sees_the_recorder(tmp_path):
    """The recorder starts last. The plant waits for the controller alone; the controller, told ``--wait-for
    recorder``, takes the run's RunMeta, says in one line that it waits for the recorder, and declares its token
    only once the recorder is up, so the plant's run begins then and the recording holds every state and control
    from the first (without the gate the plant would run before the recorder existed)."""
    run = "gate1"
    p_rec, p_ctl, p_plant = ports(3)
    out = tmp_path / f"{run}.mcap"
    ctl = spawn(["controller", "--run", run, "--exit-on-end", "--wait-for", "recorder", "--listen", ep(p_ctl)],
                tmp_path / "ctl.log")
    plant = spawn(["plant", "--run", run, "--T", "1.0", "--wait-for", "controller", "--wait-timeout", "60",
                   "--listen", ep(p_plant), "--connect", ep(p_ctl), "--connect", ep(p_rec)], tmp_path / "plant.log")
    rec = None
    try:
        wait_until(lambda: "serving it once the recorder of it can be seen" in (tmp_path / "ctl.log").read_text(),
                   60, "the controller to take the run and wait for its recorder")
        assert plant.poll() is None and "mode=lockstep" not in (tmp_path / "plant.log").read_text()
        rec = spawn(["recorder", "--run", run, "--out", str(out), "--exit-on-end", "--listen", ep(p_rec)],
                    tmp_path / "rec.log")
        assert finish(plant, 90) == 0, (tmp_path / "plant.log").read_text()[-2000:]
        assert finish(rec, 60) == 0, (tmp_path / "rec.log").read_text()[-2000:]
        assert finish(ctl, 30) == 0, (tmp_path / "ctl.log").read_text()[-2000:]
    finally:
        for p in (plant, rec, ctl):
            if p is not None:
                finish(p, 5)
    log = read_run(out)
    assert [x.seq for x in log.states()] == list(range(201))
    assert [c.seq for c in log.controls()] == list(range(200))
