"""Waiting as documented: a node started by hand waits until it is stopped unless ``--wait-timeout`` is given, says
so within 5 s (where it is, what to start, how long it waits), and a second controller of a run is refused at
start, before any plant, in one line (real Zenoh sessions on loopback; the plant's long wait on an injected
clock)."""

from __future__ import annotations

import datetime as dt
import itertools
import json
import logging
import signal
import threading

import pytest
from svc_util import ep, finish, peer, ports, spawn, wait_until

from pide.scenario import load_scenario
from plant_sim.node import PlantNode
from recorder.mcapfile import read_run
from services.enums import NodeStatus
from services.node import NOBODY_HINT_S

HOUR_NS = 3600 * 10**9


def _fast_clock():
    """A monotonic clock that moves an hour at every reading: a wait of "hours" takes a fraction of a second."""
    ticks = itertools.count()
    return lambda: next(ticks) * HOUR_NS


def _plant(run, wait_timeout_s, caplog_name):
    (port,) = ports(1)
    return PlantNode(peer(listen=[ep(port)]), load_scenario("paper-d2", T=0.05), run, clock=_fast_clock(),
                     wait=["controller"], wait_timeout_s=wait_timeout_s, linger_s=0.0,
                     log=logging.getLogger(caplog_name))


@pytest.mark.slow
def test_a_plant_without_wait_timeout_waits_until_stopped_and_says_how(caplog):
    caplog.set_level(logging.INFO, logger="t-plant-wait")
    node = _plant("w-forever", None, "t-plant-wait")
    stop = threading.Event()
    out: dict = {}
    try:
        node.start()
        th = threading.Thread(target=lambda: out.setdefault("r", node.serve(stop)), daemon=True)
        th.start()
        # the clock says hours went by (one hour a reading); the plant still waits
        wait_until(lambda: node.clock() > 48 * HOUR_NS, 10, "two days on the plant's clock")
        th.join(timeout=1.0)
        assert th.is_alive(), out
        stop.set()
        th.join(timeout=10)
    finally:
        node.close()
    assert out["r"].status is NodeStatus.STOPPED and out["r"].reason == "stopped (signal) before the run started"
    (hint,) = [r.getMessage() for r in caplog.records if r.getMessage().startswith("waiting for controller")]
    assert "of run w-forever" in hint and "start pide controller --run w-forever" in hint
    assert hint.endswith("; it waits until stopped (--wait-timeout S gives up after S)"), hint


def test_a_plant_with_wait_timeout_gives_up_and_names_the_option(caplog):
    caplog.set_level(logging.INFO, logger="t-plant-timeout")
    node = _plant("w-30", 30.0, "t-plant-timeout")
    try:
        node.start()
        res = node.serve(threading.Event())
    finally:
        node.close()
    assert res.status is NodeStatus.TIMEOUT
    assert res.reason == ("node(s) ['controller'] not alive on pide/w-30/alive/*/* after 30.0 s (--wait-timeout; "
                          "without it the plant waits until stopped)")
    assert any("[timeout]" in r.getMessage() and "(--wait-timeout;" in r.getMessage() for r in caplog.records)


def _stamp(line: str) -> dt.datetime:
    return dt.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")


@pytest.mark.slow
def test_a_recorder_alone_says_within_5_s_what_it_waits_for(tmp_path):
    (port,) = ports(1)
    log = tmp_path / "rec.log"
    rec = spawn(["recorder", "--run", "alone", "--out", str(tmp_path), "--listen", ep(port)], log)
    try:
        wait_until(lambda: "waiting for plant" in log.read_text(), 15, "the recorder's waiting line")
        assert rec.poll() is None            # it keeps waiting
    finally:
        rec.send_signal(2)
        finish(rec, 20)
    lines = log.read_text().splitlines()
    first = next(ln for ln in lines if "Zenoh session" in ln)
    hint = next(ln for ln in lines if "waiting for plant" in ln)
    assert (_stamp(hint) - _stamp(first)).total_seconds() < 5.0 and NOBODY_HINT_S < 5.0
    assert "waiting for plant, controller of run alone" in hint and f"listening on {ep(port)}" in hint
    assert "start pide plant --run alone and pide controller --run alone" in hint and "waits until stopped" in hint


@pytest.mark.slow
def test_any_start_order_completes_and_a_second_controller_is_refused_before_and_during_the_run(tmp_path):
    """Controller first, then the plant, then (after the plant's waiting line) the recorder: the run goes, and
    every node ends cleanly when the plant is stopped.
    A second controller is refused in one line before any plant exists, and a third while the run goes, neither
    with a callback_error line."""
    p_plant, p_ctl = ports(2)
    run = "order"
    procs = []
    try:
        ctl = spawn(["controller", "--run", run, "--exit-on-end", "--listen", ep(p_ctl)], tmp_path / "ctl.log")
        procs.append(ctl)
        wait_until(lambda: "Zenoh session" in (tmp_path / "ctl.log").read_text(), 60, "the controller's session")
        second = spawn(["controller", "--run", run, "--connect", ep(p_ctl)], tmp_path / "second.log")
        assert finish(second, 60) == 2, (tmp_path / "second.log").read_text()
        plant = spawn(["plant", "--run", run, "--T", "40", "--wait-for", "controller,recorder", "--json",
                       "--listen", ep(p_plant), "--connect", ep(p_ctl)], tmp_path / "plant.log")
        procs.append(plant)
        wait_until(lambda: "waiting for recorder" in (tmp_path / "plant.log").read_text(), 30,
                   "the plant's waiting line")
        rec = spawn(["recorder", "--run", run, "--out", str(tmp_path), "--exit-on-end", "--connect", ep(p_plant)],
                    tmp_path / "rec.log")
        procs.append(rec)
        wait_until(lambda: "mode=lockstep" in (tmp_path / "plant.log").read_text(), 60, "the run to start")
        third = spawn(["controller", "--run", run, "--connect", ep(p_ctl)], tmp_path / "third.log")
        procs.append(third)
        assert finish(third, 60) == 2, (tmp_path / "third.log").read_text()
        assert plant.poll() is None, "the run ended before the third controller was refused"
        plant.send_signal(signal.SIGINT)       # the run has shown what it is for: stopped now, not after its T
        assert finish(plant, 60) == 1, (tmp_path / "plant.log").read_text()[-2000:]
        assert finish(ctl, 30) == 0 and finish(rec, 60) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for name in ("second", "third"):
        text = (tmp_path / f"{name}.log").read_text()
        refusal = [ln for ln in text.splitlines() if ln.startswith("pide controller: ")]
        assert len(refusal) == 1, text
        assert refusal[0].startswith(f"pide controller: run {run} is already served by controller instance ")
        assert "(two controllers would both answer every state)" in refusal[0]
        assert "callback_error" not in text and "Traceback" not in text and "ERROR" not in text, text
        assert json.loads(text.strip().splitlines()[-1])["status"] == "error"
    out = json.loads((tmp_path / "plant.log").read_text().strip().splitlines()[-1])
    assert out["status"] == "stopped" and 0 < out["steps"] < 8000
    log = read_run(tmp_path / f"{run}.mcap")
    assert log.complete and [s.seq for s in log.states()] == list(range(out["steps"] + 1))
    # every state answered once, in order (the answer to the last state may have come after the stop)
    controls = [c.seq for c in log.controls()]
    assert controls == list(range(len(controls))) and out["steps"] <= len(controls) <= out["steps"] + 1


def test_the_waiting_line_does_not_say_none_are_alive_when_only_some_are_missing():
    """A recorder that sees the plant but not the controller says the controller has no token, not that none is
    alive (measured: plant first, recorder 70 s later, controller 140 s later completed the run)."""
    from services.node import Node

    (port,) = ports(1)
    node = Node(peer(listen=[ep(port)]), "recorder")
    try:
        assert node.nobody_hint("r", ["controller"]) == ("waiting for controller of run r (no token of it on "
                                                         "pide/r/alive/*/*); this node: its Zenoh session; start "
                                                         "pide controller --run r")
        assert "(no token of them on" in node.nobody_hint("r", ["plant", "controller"])
    finally:
        node.close()
