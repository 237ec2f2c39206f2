"""docker-compose.yml: validated with Debian's ``docker-compose config``; each service's command run as a
local process in client mode against a local Zenoh router (no Docker engine needed)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from svc_util import compose_services, ep, finish, interpolate, ports

from recorder.mcapfile import read_run
from services import keys

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"


def test_docker_compose_config_is_valid():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian package) not installed; .ci/run installs it")
    r = subprocess.run([exe, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([exe, "-f", str(COMPOSE), "config"], capture_output=True, text=True, cwd=ROOT,
                       env=dict(os.environ, BACKEND="deeponet", SHADOW="exact"))
    assert r.returncode == 0, r.stderr
    ctl = r.stdout[r.stdout.index("  controller:"):r.stdout.index("  plant:")]
    assert "- --backend\n    - deeponet" in ctl and "PIDE_SHADOW: exact" in ctl


def test_compose_file_pins_the_router_to_the_binding_version():
    from importlib.metadata import version

    assert f"image: eclipse/zenoh:{version('eclipse-zenoh')}" in COMPOSE.read_text()


def test_compose_commands_run_as_local_processes_against_a_local_router(tmp_path):
    svc = compose_services(COMPOSE)
    assert {"router", "plant", "controller", "recorder"} <= set(svc)
    (port,) = ports(1)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps([ep(port)]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(cfg)
    run = "compose-test"
    values = {"RUN": run, "T": "0.25", "BACKEND": "exact"}
    procs = {}
    try:
        for name in ("recorder", "controller", "plant"):
            spec = svc[name]
            env = {k: interpolate(v, values) for k, v in spec["environment"].items()}
            assert env["PIDE_ZENOH_MODE"] == "client" and env["PIDE_CONNECT"] == "tcp/router:7447"
            env["PIDE_CONNECT"] = ep(port)  # the local router instead of the compose service
            cmd = [interpolate(w, values) for w in spec["command"]]
            assert cmd[0] == "pide"
            cmd = [sys.executable, "-m", "pide_cli", *cmd[1:]]
            cmd = [str(tmp_path) + "/" if w == "/app/runs/" else w for w in cmd]
            fh = open(tmp_path / f"{name}.log", "wb")
            procs[name] = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                           env=dict(os.environ, PYTHONUNBUFFERED="1", **env))
            fh.close()
        codes = {n: finish(procs[n], 90 if n == "plant" else 30) for n in ("plant", "controller", "recorder")}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        router.close()
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in procs}
    assert codes == {"plant": 0, "controller": 0, "recorder": 0}, logs
    log = read_run(tmp_path / f"{run}.mcap")
    K = 50  # T = 0.25 at control_period 0.005
    assert log.complete
    assert [s.seq for s in log.states()] == list(range(K + 1))
    assert [c.seq for c in log.controls()] == list(range(K))
    counts = json.loads(log.metadata["pide.recorder"]["counts"])
    assert counts["lost_total"] == 0 and counts["published"][keys.state(run)] == K + 1
