"""Replay of a recorded run: onto the bus with a live controller, and offline through a backend."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from svc_util import ep, finish, ports, spawn


def _pide(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "pide_cli", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    r = _pide("up", "--T", "0.25", "--out", str(d), "--run", "orig", "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["mcap"]


@pytest.mark.slow
def test_replay_on_the_bus_is_answered_by_a_live_controller(recorded, tmp_path):
    (port,) = ports(1)
    ctl = spawn(["controller", "--run", "again", "--exit-on-end", "--listen", ep(port)], tmp_path / "ctl.log")
    try:
        r = _pide("replay", recorded, "--run", "again", "--rate", "100", "--connect", ep(port), "--json")
        assert r.returncode == 0, r.stderr + (tmp_path / "ctl.log").read_text()
        assert finish(ctl, 20) == 0
    finally:
        if ctl.poll() is None:
            ctl.kill()
    out = json.loads(r.stdout)
    ctl_summary = json.loads((tmp_path / "ctl.log").read_text().strip().splitlines()[-1])
    assert out["states_sent"] == 51 and out["answers_expected"] == 50 and out["bad_answers"] == 0
    # newest-state-only: a state overtaken by the next one while the controller was busy is skipped, not queued
    assert ctl_summary["received"] == 51 and ctl_summary["rejected"] == 0
    assert out["answered"] == ctl_summary["answered"] == 50 - ctl_summary["skipped"] >= 25
    assert out["vs_recorded"]["compared"] == out["answered"] and out["vs_recorded"]["max_abs_diff"] == 0.0


@pytest.mark.slow
def test_offline_replay_compares_a_backend_with_the_recorded_u(recorded):
    r = _pide("replay", recorded, "--offline", "--backend", "zero", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["evaluated"] == 50 and out["vs_recorded"]["compared"] == 50
    assert out["vs_recorded"]["max_abs_diff"] > 1.0  # the zero law is not the exact one
    assert out["recorded_backend"] == "exact"


@pytest.mark.slow
def test_replay_and_report_reject_missing_or_foreign_files(tmp_path):
    r = _pide("replay", str(tmp_path / "nope.mcap"), "--offline")
    assert r.returncode == 2 and "nope.mcap" in r.stderr
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = _pide("report", str(bad))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr
