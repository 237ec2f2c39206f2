"""A fleet past its capacity degrades instead of drowning: states and controls older than their deadline are shed
and counted, no control arrives seconds late, none is lost, and the fleet's status says ``overloaded``.

10 plants at 2000 Hz (20 000 states/s, a 0.5 ms deadline) against one controller process on loopback: more than
two Python processes can answer on any machine this runs on."""

from __future__ import annotations

import pytest
from svc_util import ep, finish, peer, ports, spawn

from plant_sim.fleet import FleetNode, fleet_scenarios
from services.deadline import deadline_ns
from services.enums import NodeStatus

RATE_HZ = 2000.0
STEPS = 1000


@pytest.mark.slow
@pytest.mark.realtime
def test_an_overloaded_fleet_sheds_counts_and_says_overloaded(tmp_path):
    p_fleet, p_ctl = ports(2)
    ctl = spawn(["controller", "--runs", "ovl/*", "--exit-on-end", "--listen", ep(p_ctl)], tmp_path / "ctl.log")
    scenarios = [sc.with_overrides(T=round(STEPS * sc.control_period, 12))
                 for sc in fleet_scenarios(10, seed=3, family="both")]
    fleet = FleetNode(peer(listen=[ep(p_fleet)], connect=[ep(p_ctl)]), scenarios, "ovl", rate_hz=RATE_HZ)
    try:
        fleet.start()
        assert not fleet.wait_for_controllers(60), (tmp_path / "ctl.log").read_text()
        res = fleet.serve()
        assert finish(ctl, 30) == 0, (tmp_path / "ctl.log").read_text()
    finally:
        fleet.close()
        if ctl.poll() is None:
            ctl.kill()
    s = res.summary
    limit_us = deadline_ns(RATE_HZ) / 1e3
    assert res.status is NodeStatus.OVERLOADED, (res.status, res.reason)
    assert "shed past their deadline" in res.reason and "--miss-budget" in res.reason
    assert s["deadline_misses"] > 0.01 * s["steps"]
    # every miss is accounted for: shed (and counted by where), or a state that never got an answer in time
    assert s["shed"]["total"] > 0.01 * s["steps"]
    assert s["shed"]["total"] == sum(s["shed"][k] for k in ("states_expired", "states_replaced", "controls_expired"))
    assert s["lost"] == 0 and s["runs_with_controller_summary"] == 10
    # no control applied later than its deadline; the shed ones were late by milliseconds, never seconds
    if s["rtt_us"]["count"]:
        assert s["rtt_us"]["max"] <= limit_us * 1.01
    assert s["rtt_shed_us"]["count"] > 0 and s["rtt_shed_us"]["max"] < 1e6
