"""End to end: ``pide up`` (three processes, peer mode on loopback) against ``pide simulate``."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from recorder.mcapfile import read_run
from services import keys


def _pide(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "pide_cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_up_lockstep_equals_simulate_and_loses_nothing(tmp_path):
    T, K = "0.5", 100  # control_period 0.005
    r = _pide("up", "--scenario", "paper-d2", "--T", T, "--shadow", "zero", "--out", str(tmp_path), "--run", "e2e",
              "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(r.stdout)
    assert s["status"] == "ok" and s["exit_codes"] == {"plant": 0, "controller": 0, "recorder": 0}
    assert s["steps"] == K and s["states_recorded"] == K + 1 and s["controls_recorded"] == K
    assert s["lost"] == 0 and s["published"] == s["recorded"] > 3 * K
    assert s["deadline_misses"] == 0 and s["rtt_us"]["count"] + s["gain_solve_steps"] == K
    assert s["shadow"]["zero"]["compared"] == K
    log = read_run(s["mcap"])
    assert log.complete
    topics = log.topics()
    assert topics[keys.state("e2e")] == K + 1 and topics[keys.control("e2e")] == K
    assert topics[keys.shadow("e2e", "zero")] == K and topics[keys.meta("e2e")] == 1
    assert [st.seq for st in log.states()] == list(range(K + 1))
    assert [c.seq for c in log.controls()] == list(range(K))
    assert [c.seq for c in log.controls("zero")] == list(range(K))
    assert [st.final for st in log.states()] == [False] * K + [True]
    # the MCAP sequence field is the seq
    assert [rec.sequence for rec in log.of_kind("state")] == list(range(K + 1))
    # same trajectory as the in-process closed loop
    npz = tmp_path / "sim.npz"
    r2 = _pide("simulate", "--scenario", "paper-d2", "--T", T, "--out", str(npz))
    assert r2.returncode == 0, r2.stderr
    sim = np.load(npz)
    X = np.array([st.x for st in log.states()])
    U = np.array([c.u for c in log.controls()])
    assert X.shape == sim["x"].shape and U.shape == sim["U"].shape
    assert np.abs(X - sim["x"]).max() <= 1e-12
    assert np.abs(U - sim["U"]).max() <= 1e-12
    # the shadow (zero backend) differs from the applied law by |U| exactly
    assert abs(s["max_abs_U_minus_shadow"] - np.abs(U).max()) < 1e-12
    assert abs(s["final_x_norm"] - sim_norm(sim["x"][-1])) < 1e-12
    assert json.loads(log.metadata["pide.run"]["scenario"])["name"] == "paper-d2"
    # human-readable report and offline replay of the same file
    rep = _pide("report", s["mcap"], "--plot", str(tmp_path / "plots"))
    assert rep.returncode == 0, rep.stderr
    assert "round_trip" in rep.stdout and (tmp_path / "plots" / f"{s['run']}.latency.png").stat().st_size > 1000
    off = _pide("replay", s["mcap"], "--offline", "--backend", "exact", "--json")
    assert off.returncode == 0, off.stderr
    o = json.loads(off.stdout)
    assert o["evaluated"] == K and o["vs_recorded"]["compared"] == K and o["vs_recorded"]["max_abs_diff"] == 0.0
    assert o["vs_shadow"]["zero"]["max_abs_diff"] == np.abs(U).max()


def sim_norm(x):
    n = x.size - 1
    w = np.full(n + 1, 1.0 / n)
    w[[0, -1]] *= 0.5
    return float(np.sqrt((x**2) @ w))


@pytest.mark.slow
def test_up_rejects_bad_arguments_with_a_clear_error(tmp_path):
    r = _pide("up", "--backend", "nonesuch", "--out", str(tmp_path), timeout=60)
    assert r.returncode == 2 and "unknown backend 'nonesuch'" in r.stderr
    r = _pide("up", "--run", "a b", "--out", str(tmp_path), timeout=60)
    assert r.returncode == 2 and "invalid run id 'a b'" in r.stderr


@pytest.mark.slow
def test_up_shuts_everything_down_cleanly_on_sigterm(tmp_path):
    import signal
    import time

    p = subprocess.Popen([sys.executable, "-m", "pide_cli", "up", "--T", "400", "--out", str(tmp_path), "--run",
                          "term", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    plant_log = tmp_path / "term.plant.log"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (plant_log.exists() and "mode=lockstep" in plant_log.read_text()):
        time.sleep(0.05)
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 1, err  # a run stopped before T is not a clean run
    s = json.loads(out)
    assert s["status"] == "stopped" and s["reason"].startswith("stopped at seq")
    assert s["exit_codes"] == {"plant": 1, "controller": 0, "recorder": 0}
    assert 0 < s["steps"] < 80000 and s["lost"] == 0 and s["states_recorded"] == s["steps"] + 1
    assert read_run(s["mcap"]).complete


def test_lost_is_unknown_not_zero_when_a_producer_never_sent_its_summary(tmp_path):
    """A recording with the plant's summary but none of the controller: ``lost`` is None and named, not 0."""
    from msg_util import record_run, summary

    from pide_cli.up import format_summary, summarize

    p = tmp_path / "r.mcap"
    record_run(p, "r", steps=20)                       # plant summary only
    s = summarize(p)
    assert s["lost"] is None and s["lost_unknown_without"] == ["controller"]
    assert "lost unknown (no summary from the controller)" in format_summary(s)
    # with the controller's summary (it says 20 controls published, 20 are in the file) the loss is known: 0
    log = record_run(tmp_path / "r2.mcap", "r", steps=20, finish=False)
    log.write(keys.end("r", "controller"), "pide.v1.NodeSummary",
              summary("r", "controller", published={keys.control("r"): 20}), log_time=10**18 + 10**7,
              publish_time=10**18 + 10**7, sequence=0)
    log.finish()
    s2 = summarize(tmp_path / "r2.mcap")
    assert s2["lost"] == 0 and s2["lost_unknown_without"] == []


@pytest.mark.slow
def test_the_open_loop_ends_diverged_with_a_nonzero_exit_in_simulate_and_up(tmp_path):
    """U = 0 grows past the stated bound (1000 max(||x0||, 1)): status diverged, exit 1, said up front too."""
    r = _pide("simulate", "--backend", "zero", "--json")
    assert r.returncode == 1, r.stderr
    s = json.loads(r.stdout)
    assert s["status"] == "diverged" and 0 < s["diverged_at"] < 16.0
    assert "warning: backend zero applies U = 0" in r.stderr and "the loop diverged" in r.stderr
    # the last reported norm is past the bound, the one before it is not: it stopped where it left the bound
    assert s["x_norm"][-1] > s["divergence_bound"] >= s["x_norm"][-2]
    u = _pide("up", "--backend", "zero", "--out", str(tmp_path), "--run", "z", "--json")
    assert u.returncode == 1, u.stderr
    su = json.loads(u.stdout)
    assert su["status"] == "diverged" and su["exit_codes"]["plant"] == 1 and su["steps"] < 3200
    assert "run failed" in u.stderr


@pytest.mark.slow
def test_up_lockstep_with_the_outlet_history_equals_simulate_bit_for_bit(tmp_path):
    """The exact-transport plant publishes its outlet history; the controller applies the law on it over the bus:
    the recorded trajectory, the histories and U are the in-process loop's, bit for bit."""
    args = ["--scenario", "paper-d1", "--scheme", "characteristics", "--control-period", "0.005", "--T", "1.0"]
    r = _pide("up", *args, "--out", str(tmp_path), "--run", "hist", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(r.stdout)
    assert s["status"] == "ok" and s["lost"] == 0 and s["steps"] == 200
    log = read_run(s["mcap"])
    assert log.meta().delay_state.value == "history" and log.meta().history_len > 0
    states = log.states()
    assert all(st.history is not None and st.u is None for st in states)
    from controller.backends import make_backend
    from controller.options import backend_options
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate

    sc = load_scenario("paper-d1", scheme="characteristics", control_period=0.005, T=1.0)
    sim = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    X = np.array([st.x for st in states])
    U = np.array([c.u for c in log.controls()])
    assert np.array_equal(X, sim.x) and np.array_equal(U, sim.U)
