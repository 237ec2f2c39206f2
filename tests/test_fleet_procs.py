"""``pide fleet --procs 2``: the plants spread over two processes, each its own session and summary, all served by
one controller through its run pattern (real processes, loopback)."""

from __future__ import annotations

import json

import pytest
from svc_util import ep, finish, ports, spawn

from pide_cli.fleet import child_argv, share_bounds


def test_shares_cover_every_plant_once():
    for plants in (1, 2, 7, 100):
        for procs in range(1, min(plants, 8) + 1):
            bounds = [share_bounds(plants, procs, j) for j in range(procs)]
            assert bounds[0][0] == 0 and bounds[-1][1] == plants
            assert all(a[1] == b[0] for a, b in zip(bounds, bounds[1:], strict=False))
            assert max(b - a for a, b in bounds) - min(b - a for a, b in bounds) <= 1


def test_a_child_connects_to_what_its_parent_listens_on():
    argv = ["--plants", "4", "--listen", "tcp/127.0.0.1:7600", "--connect", "tcp/127.0.0.1:7601",
            "--listen=tcp/127.0.0.1:7602"]
    assert child_argv(argv, 1) == ["--plants", "4", "--connect", "tcp/127.0.0.1:7600", "--listen", "tcp/127.0.0.1:0",
                                   "--connect", "tcp/127.0.0.1:7601", "--connect", "tcp/127.0.0.1:7602",
                                   "--listen", "tcp/127.0.0.1:0", "--share", "1"]


@pytest.mark.slow
@pytest.mark.realtime
def test_a_fleet_over_two_processes_is_served_and_summed(tmp_path):
    p_fleet, p_ctl = ports(2)
    ctl = spawn(["controller", "--runs", "fp/*", "--exit-on-end", "--listen", ep(p_ctl)], tmp_path / "ctl.log")
    fleet = spawn(["fleet", "--plants", "4", "--procs", "2", "--rate", "50", "--T", "0.5", "--prefix", "fp",
                   "--miss-budget", "100", "--wait-timeout", "60", "--listen", ep(p_fleet), "--connect", ep(p_ctl)],
                  tmp_path / "fleet.log")
    try:
        assert finish(fleet, 120) == 0, (tmp_path / "fleet.log").read_text()[-3000:]
        assert finish(ctl, 30) == 0, (tmp_path / "ctl.log").read_text()[-2000:]
    finally:
        for p in (fleet, ctl):
            if p.poll() is None:
                p.kill()
    lines = [json.loads(x) for x in (tmp_path / "fleet.log").read_text().splitlines() if x.startswith("{")]
    assert len(lines) == 2, (tmp_path / "fleet.log").read_text()[-3000:]
    assert sorted(x["plants"] for x in lines) == [2, 2]
    assert all(x["status"] == "ok" and x["lost"] == 0 and x["runs_ok"] == 2 for x in lines)
    assert sum(x["controls_received"] for x in lines) > 0.5 * sum(x["steps"] for x in lines)
