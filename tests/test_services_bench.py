"""``pide bench latency`` on a short run: both measurements present, counted and compared."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest


@pytest.mark.slow
@pytest.mark.realtime
def test_bench_latency_reports_loop_raw_and_ratio():
    count = 150
    r = subprocess.run([sys.executable, "-m", "pide_cli", "bench", "latency", "--n", "8", "--count", str(count),
                        "--json", "--compare-shm"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    (row,) = out["results"]
    loop, raw = row["loop_us"], row["raw_us"]
    assert loop["status"] == "ok" and loop["steps"] == count
    assert loop["count"] + loop["gain_solve_steps"] == count and raw["count"] == count and raw["lost"] == 0
    for d in (loop, raw):
        assert 0 < d["p50"] <= d["p90"] <= d["p99"] <= d["p99.9"] <= d["max"]
    # the ping carries exactly the State's size: 99 packed doubles (tau, x, u at n = 8) plus a small header
    assert 8 * 99 < row["state_bytes"] < 8 * 99 + 150
    assert abs(row["ratio_p50"] - loop["p50"] / raw["p50"]) < 1e-12
    assert row["lockstep_steps_per_s"] > 0
    # the same two measurements with shared memory off, back to back
    off = row["no_shm"]
    assert off["loop_us"]["steps"] == count and off["raw_us"]["count"] == count and off["raw_us"]["lost"] == 0
    assert off["state_bytes"] == row["state_bytes"] and out["compare_shm"] is True


@pytest.mark.slow
def test_bench_rejects_bad_sizes():
    r = subprocess.run([sys.executable, "-m", "pide_cli", "bench", "latency", "--n", "2", "--count", "20"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "grid sizes must be >= 4" in r.stderr


def test_own_work_is_the_sum_of_both_nodes_own_parts_and_the_clock_read_is_reported():
    """pide's own work per round trip sums decode, step, law and encode of both nodes, never the puts or 'other';
    a budget with parts on measures what one reading of its clock costs."""
    from pide_cli.bench import _own_work_us
    from services.budget import CpuBudget

    parts = {"plant": {"parts_us_per_state": {"decode+validate": 1.5, "encode": 2.0, "put": 100.0,
                                              "step+observe": 4.0, "other": 500.0}},
             "controller": {"parts_us_per_state": {"decode+validate": 3.0, "encode": 1.0, "law/exact": 0.5,
                                                   "put": 50.0, "other": 70.0}}}
    assert _own_work_us(parts) == 12.0
    assert _own_work_us({"plant": {}}) is None
    b = CpuBudget(parts=True)
    b.lap("x", b.mark())
    b.count()
    rep = b.report()
    assert 0 < rep["clock_read_us"] < 1000 and set(rep["parts_us_per_state"]) == {"x", "other"}
    assert "clock_read_us" not in CpuBudget(parts=False).report()
