"""The guard from the command line: pide simulate and pide up report the share of steps on each law."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pide_cli.main import main


def test_simulate_with_a_guard_reports_every_step_on_some_law(capsys):
    assert main(["simulate", "--backend", "gain-operator", "--guard", "exact", "--T", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert sum(out["steps_by_law"].values()) == out["steps"] == 400
    assert set(out["steps_by_law"]) <= {"gain-operator", "exact"}


def test_a_guard_around_the_exact_law_is_refused_in_one_line(capsys):
    assert main(["simulate", "--backend", "exact", "--guard", "exact"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--guard applies to a learned backend" in err


@pytest.mark.slow
def test_up_with_a_guard_passes_it_to_the_controller_and_sums_the_laws(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pide_cli", "up", "--backend", "deeponet", "--guard", "exact",
                        "--T", "1", "--out", str(tmp_path), "--json"], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["backend"] == "deeponet" and sum(s["steps_by_law"].values()) == s["steps"] == 200
