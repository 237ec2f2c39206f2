"""The core runs without the heavy dependencies it does not need.

``pide simulate`` with every backend runs while zenoh, mcap and torch cannot be imported; the main job
(``pide up``: plant, controller and recorder processes) runs with learned backends while torch cannot be
imported in any of its processes (a ``sitecustomize`` on ``PYTHONPATH`` installs the blocker in each).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from controller.backends import available
from controller.learned import DEFAULT_CHECKPOINTS

ROOT = Path(__file__).resolve().parents[1]

BLOCKER = textwrap.dedent('''
    import importlib.abc, sys

    BLOCKED = {blocked!r}

    class _Blocked(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{{name}} is blocked in this process")
            return None

    sys.meta_path.insert(0, _Blocked())
''')

needs_checkpoints = pytest.mark.skipif(not all(p.is_file() for p in DEFAULT_CHECKPOINTS.values()),
                                       reason="shipped checkpoints missing")


@needs_checkpoints
def test_simulate_runs_every_backend_without_zenoh_mcap_or_torch():
    script = BLOCKER.format(blocked=("zenoh", "mcap", "mcap_protobuf", "torch")) + textwrap.dedent(f'''
        import contextlib, io, json
        from pide_cli.main import main
        for name in {available()!r}:
            out = io.StringIO()
            with contextlib.redirect_stdout(out):
                rc = main(["simulate", "--scenario", "paper-d2", "--T", "0.05", "--backend", name, "--json"])
            assert rc == 0, (name, rc)
            res = json.loads(out.getvalue())
            assert res["x_norm"] and all(v == v for v in res["x_norm"]), name
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("zenoh", "mcap", "mcap_protobuf", "torch"))
        assert not heavy, heavy
        print("ok")
    ''')
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-4000:]
    assert p.stdout.strip().endswith("ok")


@needs_checkpoints
@pytest.mark.slow
def test_the_main_job_runs_learned_backends_with_torch_blocked_in_every_process(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCKER.format(blocked=("torch",)))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    probe = subprocess.run([sys.executable, "-c", "import torch"], capture_output=True, text=True, env=env, timeout=60)
    assert probe.returncode != 0 and "blocked" in probe.stderr          # the blocker is active in a child process
    p = subprocess.run([sys.executable, "-m", "pide_cli.main", "up", "--scenario", "paper-d2", "--T", "0.2",
                        "--backend", "deeponet", "--shadow", "fno", "--out", str(tmp_path / "runs"), "--json"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=180)
    assert p.returncode == 0, p.stderr[-4000:]
    res = json.loads(p.stdout)
    steps = round(0.2 / 0.005)
    assert res["status"] == "ok" and res["steps"] == steps and res["lost"] == 0, res
    assert "torch" not in p.stderr
