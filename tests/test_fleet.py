"""A fleet of plants served by one controller over a pattern, and by two replicas that share the runs:
real Zenoh sessions on loopback, every control checked against the exact law of its own plant."""

from __future__ import annotations

import signal
import threading
import time
from collections import defaultdict

import pytest
from svc_util import ep, finish, peer, ports, spawn, wait_until

from controller.backends import make_backend
from plant_sim.fleet import FleetNode, fleet_scenarios
from services import keys, schema
from services.enums import NodeStatus

from conftest import documented_owner


class _Watch:
    """States and controls of every fleet run, seen by a third session."""

    def __init__(self, session, prefix="fleet"):
        self.states, self.controls = {}, defaultdict(list)
        self.lock = threading.Lock()
        self.subs = [
            session.declare_subscriber(keys.state(f"{prefix}/*"), self._state),
            session.declare_subscriber(keys.control(f"{prefix}/*"), self._control),
        ]

    def _state(self, smp):
        st = schema.decode_state(smp.payload.to_bytes())
        with self.lock:
            self.states[(st.run_id, st.seq)] = st

    def _control(self, smp):
        c = schema.decode_control(smp.payload.to_bytes())
        with self.lock:
            self.controls[c.run_id].append((time.monotonic(), c))


def _check_every_control_is_its_own_plants_exact_law(watch, fleet):
    laws = {r.run: make_backend("exact", n=r.sc.n) for r in fleet.runs}
    checked = 0
    for run, cs in watch.controls.items():
        for _, c in cs:
            st = watch.states.get((run, c.seq))
            if st is not None:
                assert abs(c.u - laws[run].control(st.tau, st.x, st.u)) <= 1e-9 * (1 + abs(c.u)), (run, c.seq)
                checked += 1
    return checked


@pytest.mark.slow
@pytest.mark.realtime
def test_one_controller_serves_a_fleet_through_a_run_pattern(tmp_path):
    p_fleet, p_ctl = ports(2)
    ctl = spawn(["controller", "--runs", "fleet/*", "--exit-on-end", "--listen", ep(p_ctl)], tmp_path / "ctl.log")
    scenarios = fleet_scenarios(4, seed=7, family="both", T=0.5)   # D2: 100 steps, 2 s at 50 Hz
    fleet = FleetNode(peer(listen=[ep(p_fleet)], connect=[ep(p_ctl)]), scenarios, "fleet", rate_hz=50.0,
                      miss_budget_pct=100.0)
    watcher = peer(connect=[ep(p_fleet), ep(p_ctl)])
    try:
        watch = _Watch(watcher)
        fleet.start()
        assert not fleet.wait_for_controllers(60), (tmp_path / "ctl.log").read_text()
        res = fleet.serve()
        assert finish(ctl, 20) == 0, (tmp_path / "ctl.log").read_text()
    finally:
        watcher.close()
        fleet.close()
        if ctl.poll() is None:
            ctl.kill()
    s = res.summary
    assert res.status is NodeStatus.OK and s["runs_ok"] == 4 and s["lost"] == 0
    assert s["controls_published"] == s["controls_received"] > 0.5 * s["steps"]
    assert {r.run for r in fleet.runs} == set(watch.controls) == {f"fleet/p00{i}" for i in range(4)}
    # every control was computed with the gains of its own plant's tau (4 different delays, D1 and D2)
    assert _check_every_control_is_its_own_plants_exact_law(watch, fleet) >= 0.5 * s["steps"]


@pytest.mark.slow
@pytest.mark.realtime
def test_two_replicas_share_the_runs_and_one_takes_over_when_the_other_dies(tmp_path):
    p_fleet, p_a, p_b = ports(3)
    common = ["controller", "--runs", "fleet/*", "--exit-on-end"]
    a = spawn(common + ["--replica", "a", "--listen", ep(p_a)], tmp_path / "a.log")
    b = spawn(common + ["--replica", "b", "--listen", ep(p_b), "--connect", ep(p_a)], tmp_path / "b.log")
    scenarios = fleet_scenarios(6, seed=3, family="D2", T=1.2)     # 240 steps: 4.8 s at 50 Hz
    fleet = FleetNode(peer(listen=[ep(p_fleet)], connect=[ep(p_a), ep(p_b)]), scenarios, "fleet", rate_hz=50.0,
                      hold_s=2.0, miss_budget_pct=100.0)
    watcher = peer(connect=[ep(p_fleet)])
    moved = [r.run for r in fleet.runs if documented_owner({"a", "b"}, r.run) == "a"]
    assert 0 < len(moved) < 6   # the rendezvous hash splits these six runs between the two replicas
    t = {}
    try:
        watch = _Watch(watcher)
        fleet.start()
        assert not fleet.wait_for_controllers(60)

        def kill_a():
            wait_until(lambda: all(len(watch.controls[r]) > 20 for r in moved), 60, "replica a answering")
            a.send_signal(signal.SIGKILL)
            t["kill"] = time.monotonic()

        th = threading.Thread(target=kill_a)
        th.start()
        res = fleet.serve()
        th.join()
        finish(b, 20)
    finally:
        watcher.close()
        fleet.close()
        for p in (a, b):
            if p.poll() is None:
                p.kill()
    assert res.status is NodeStatus.OK and res.summary["runs_ok"] == 6
    # after the kill, replica b answers the runs that were a's, within a second
    for run in moved:
        after = [ts for ts, _ in watch.controls[run] if ts > t["kill"]]
        assert after and after[0] - t["kill"] < 1.0, run
    text = (tmp_path / "b.log").read_text()
    assert text.count("[replica_takeover] replica b took over run") == len(moved)
    assert _check_every_control_is_its_own_plants_exact_law(watch, fleet) > 0
