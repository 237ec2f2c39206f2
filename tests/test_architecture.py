"""The import contracts of pyproject.toml hold (import-linter), and --json output is clean to pipe."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    r = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "3 kept, 0 broken" in r.stdout


@pytest.mark.parametrize("argv", [
    ["simulate", "--T", "0.5", "--json"],      # (bench latency --json: tests/test_services_bench.py)
])
def test_json_output_is_one_object_on_stdout_with_the_logs_on_stderr(argv):
    r = subprocess.run([sys.executable, "-m", "pide_cli", *argv], capture_output=True, text=True, timeout=180,
                       cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    json.loads(r.stdout)
