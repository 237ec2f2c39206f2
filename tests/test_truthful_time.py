"""A realtime run tells the truth about time: past its deadline budget (``--miss-budget``, 1 % by default) it
ends ``late``, not ``ok``, with exit status 1 and a line saying how many deadlines were missed and why: in
``pide plant``, ``pide up``, the fleet and their summaries (real Zenoh sessions on loopback)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import zenoh
from svc_util import ep, peer, ports, wait_until

from pide.scenario import load_scenario
from pide_cli.local import single_threaded_env
from plant_sim.fleet import FleetNode, fleet_scenarios
from plant_sim.node import PlantNode, PlantSettings, late_reason
from recorder.mcapfile import read_run
from services import keys, schema
from services.enums import NodeStatus, RunMode
from services.node import EXIT_FAILED, NodeResult

import stamped  # noqa: E402  (tests/ is on sys.path)

RT = PlantSettings(mode=RunMode.REALTIME, rate_hz=500.0)


def _pide(*argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pide_cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=single_threaded_env())


def test_the_budget_is_a_share_of_the_ticks_and_the_line_says_where_the_time_went():
    assert late_reason(32, 3200, RT) == ""                  # exactly 1 %: within the budget
    line = late_reason(672, 3200, RT, {"count": 2528, "p50": 2500.0, "p99": 9000.0}, overruns=12, load=(2.31, 2))
    assert line.startswith("672 of 3200 deadlines missed (21.0 %, budget 1 %, --miss-budget) at 500 Hz (period 2 ms)")
    assert "round trip p50 2.5 ms, p99 9 ms (longer than the period" in line
    assert "12 tick(s) of the plant" in line and "load average 2.31 on 2 CPU(s)" in line
    assert late_reason(1, 3200, PlantSettings(mode=RunMode.REALTIME, miss_budget_pct=0.0)).startswith("1 of 3200")
    assert late_reason(3200, 3200, PlantSettings(mode=RunMode.REALTIME, miss_budget_pct=100.0)) == ""
    assert late_reason(3200, 3200, PlantSettings()) == ""      # lockstep has no deadlines
    assert NodeResult(NodeStatus.LATE, "x").exit_code == EXIT_FAILED == 1


@pytest.mark.parametrize("bad", ["-1", "101", "nan"])
@pytest.mark.slow
def test_a_miss_budget_outside_0_to_100_is_refused_in_one_line(bad):
    for cmd in (["plant", "--mode", "realtime", "--wait-for", ""], ["fleet", "--plants", "1"]):
        p = _pide(*cmd, "--miss-budget", bad, timeout=60)
        assert p.returncode == 2 and "--miss-budget must be a share of the deadlines between 0 and 100 %" in p.stderr
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


@pytest.mark.slow
@pytest.mark.realtime
def test_a_realtime_plant_nobody_answers_ends_late_with_the_count_and_exit_1():
    (port,) = ports(1)
    base = ["plant", "--mode", "realtime", "--rate", "200", "--T", "0.5", "--wait-for", "", "--json",
            "--listen", ep(port), "--linger", "0"]
    p = _pide(*base)
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert p.returncode == 1 and s["status"] == "late" and s["deadline_misses"] == 100 and s["steps"] == 100
    assert s["miss_budget_pct"] == 1.0
    line = "pide plant: run late: 100 of 100 deadlines missed (100.0 %, budget 1 %, --miss-budget) at 200 Hz"
    assert line in p.stderr and "no control arrived in time" in p.stderr, p.stderr
    (port,) = ports(1)
    base[base.index("--listen") + 1] = ep(port)
    p = _pide(*base, "--miss-budget", "100")            # the same run with a budget of every deadline: ok
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert p.returncode == 0 and s["status"] == "ok" and s["deadline_misses"] == 100


@pytest.mark.slow
@pytest.mark.realtime
def test_a_slow_controller_that_answers_every_other_state_makes_the_run_late():
    run = "late-half"
    p_plant, = ports(1)
    sc = load_scenario("paper-d2", T=1.0)   # 200 ticks at 100 Hz: 2 s
    node = PlantNode(peer(listen=[ep(p_plant)]), sc, run, PlantSettings(mode=RunMode.REALTIME, rate_hz=100.0),
                     linger_s=0.0)
    ctl = peer(connect=[ep(p_plant)])
    try:
        node.start()
        pub = ctl.declare_publisher(keys.control(run), congestion_control=zenoh.CongestionControl.BLOCK)

        def answer(smp):
            st = schema.decode_state(smp.payload.to_bytes())
            if not st.final and st.seq % 2 == 0:    # odd states are never answered: half the deadlines missed
                pub.put(stamped.encode_control(run, st.seq, 0.0, "slow"))

        sub = ctl.declare_subscriber(keys.state(run), zenoh.handlers.Callback(answer, indirect=False))
        wait_until(lambda: pub.matching_status.matching, 10, "the plant's control subscriber")
        state_pub = node.publisher(keys.state(run))
        wait_until(lambda: state_pub.matching_status.matching, 10, "the controller's state subscriber")
        res = node.run_loop()
        sub.undeclare()
    finally:
        ctl.close()
        node.close()
    K = sc.steps
    misses = res.summary["deadline_misses"]
    assert res.status is NodeStatus.LATE and res.exit_code == 1 and K == 200
    assert K // 2 <= misses <= K, misses
    assert res.reason.startswith(f"{misses} of {K} deadlines missed ({100 * misses / K:.1f} %, budget 1 %"), res.reason
    assert "round trip p50" in res.reason           # the even states were answered: their round trip is known


def test_a_lockstep_run_is_never_late():
    run = "late-lock"
    p_plant, = ports(1)
    sc = load_scenario("paper-d2", T=0.05)
    node = PlantNode(peer(listen=[ep(p_plant)]), sc, run, PlantSettings(miss_budget_pct=0.0), linger_s=0.0)
    ctl = peer(connect=[ep(p_plant)])
    try:
        node.start()
        pub = ctl.declare_publisher(keys.control(run), congestion_control=zenoh.CongestionControl.BLOCK)

        def answer(smp):
            st = schema.decode_state(smp.payload.to_bytes())
            if not st.final:
                pub.put(stamped.encode_control(run, st.seq, 0.0, "zero"))

        sub = ctl.declare_subscriber(keys.state(run), zenoh.handlers.Callback(answer, indirect=False))
        wait_until(lambda: pub.matching_status.matching, 10, "the plant's control subscriber")
        wait_until(lambda: node.publisher(keys.state(run)).matching_status.matching, 10, "the state subscriber")
        res = node.run_loop()
        sub.undeclare()
    finally:
        ctl.close()
        node.close()
    assert res.status is NodeStatus.OK and res.summary["deadline_misses"] == 0


@pytest.mark.slow
def test_a_fleet_nobody_serves_ends_late_and_counts_its_late_runs():
    p_fleet, = ports(1)
    fleet = FleetNode(peer(listen=[ep(p_fleet)]), fleet_scenarios(2, 0, T=0.25), "lf", rate_hz=200.0)
    try:
        fleet.start()
        res = fleet.tick_all()
    finally:
        fleet.close()
    s = res.summary
    assert res.status is NodeStatus.LATE and res.exit_code == 1
    assert s["runs_late"] == 2 and s["runs_ok"] == 0 and s["deadline_misses"] == s["steps"] > 0
    assert res.reason.startswith("2 of 2 runs late (e.g. lf/p000: ") and "deadlines missed" in res.reason
    # nothing ever arrived: the U = 0 line says so (not "no valid control for 0.25 s" at the first tick)
    first = {r.book.summary()["fallback_zero"]["reasons"]["fallback_zero"]["first"] for r in fleet.runs}
    assert first == {"no control received yet (seq 0): applying U = 0"}, first


@pytest.mark.slow
@pytest.mark.realtime
def test_pide_up_past_its_rate_ends_late_with_exit_1_and_the_count(tmp_path):
    """100 kHz (a 10 us period) is faster than any round trip between processes: every deadline is missed."""
    p = _pide("up", "--mode", "realtime", "--rate", "100000", "--T", "0.5", "--out", str(tmp_path), "--run", "lt",
              timeout=180)
    assert p.returncode == 1, p.stdout + p.stderr
    first = p.stdout.splitlines()[0]
    # late, or overloaded: every control that came arrived past its 10 us deadline and was shed (issue 24)
    assert first.endswith(("status=late", "status=overloaded")), p.stdout
    misses = next(ln for ln in p.stdout.splitlines() if "deadline misses" in ln)
    n = int(misses.split()[2])
    assert n >= 90 and f"{n} of 100 (" in misses and "budget 1 %)" in misses, misses
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"pide up: run late ({n} of 100 deadlines missed") and "run failed" not in p.stderr, last
    assert "; of the round trip, the controller's compute took p50 " in last, last
    # the recording says it too: the plant's summary has the status and the reason
    log = read_run(tmp_path / "lt.mcap")
    (plant,) = [schema.decode_summary(r.data) for r in log.of_kind("end")
                if schema.decode_summary(r.data).node == "plant"]
    assert plant.status in (NodeStatus.LATE, NodeStatus.OVERLOADED)
    assert plant.deadline_misses == n and plant.reason.startswith(f"{n} of 100")
    rep = _pide("report", str(tmp_path / "lt.mcap"), "--json", timeout=60)
    assert json.loads(rep.stdout)["status"] == plant.status.value
