"""deploy/plants.yml and deploy/controllers.yml: validated with Debian's ``docker-compose config``, and every
service's command run as a local process on loopback (no Docker engine needed): the two hosts' ``pide router``
processes connected to each other, a fleet and a lockstep plant with its recorder on the first, two controller
replicas on the second; one replica is SIGKILLed halfway and the other takes its runs over."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import zenoh
from svc_util import compose_services, ep, finish, interpolate, ports, wait_until
from test_up_compose import COMPOSE, _healthy, config_blocks, router_command

from controller.backends import make_backend
from controller.options import backend_options
from pide.scenario import load_scenario
from pide_cli.local import single_threaded_env
from plant_sim.closed_loop import simulate
from recorder.mcapfile import read_run
from services import keys, schema
from services.session import SessionOptions, open_session

from conftest import documented_owner

ROOT = Path(__file__).resolve().parents[1]
PLANTS = ROOT / "deploy" / "plants.yml"
CONTROLLERS = ROOT / "deploy" / "controllers.yml"
#: the address variables each file requires, with a value for the checks
#: the routers' healthcheck line, the same in every compose file
HEALTH = re.search(r"^  test: \[.*\]$", COMPOSE.read_text(), re.M).group(0).strip()


def _listening(port: int) -> bool:
    """What the routers' compose healthcheck tests (the port in LISTEN state), or a connection where no /proc."""
    healthy = _healthy(port)
    if healthy is not None:
        return healthy
    try:
        socket.create_connection(("127.0.0.1", port), 1).close()
        return True
    except OSError:
        return False


def _compose(exe: str, path: Path, env: dict, *args: str) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k not in ("ROUTER_BIND", "PLANTS_HOST")}
    return subprocess.run([exe, "-f", str(path), *args], capture_output=True, text=True, cwd=ROOT, env={**e, **env})


def test_deploy_files_are_valid_compose_and_require_the_host_addresses():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian package) not installed; .ci/run installs it")
    missing = _compose(exe, CONTROLLERS, {}, "config", "-q")
    assert missing.returncode != 0 and "PLANTS_HOST" in missing.stderr, missing.stderr
    # the plants host needs no address for `down` (or any command): without one the router is published on
    # this host's loopback only, where no other host reaches it
    alone = _compose(exe, PLANTS, {}, "config")
    assert alone.returncode == 0, alone.stderr
    assert "- 127.0.0.1:7447:7447/tcp" in alone.stdout
    plants = _compose(exe, PLANTS, {"ROUTER_BIND": "192.0.2.5"}, "--profile", "single", "config")
    assert plants.returncode == 0, plants.stderr
    assert "- 192.0.2.5:7447:7447/tcp" in plants.stdout   # the router is published on the given address only
    ctl = _compose(exe, CONTROLLERS, {"PLANTS_HOST": "192.0.2.7", "BACKEND": "gain-operator"}, "config")
    assert ctl.returncode == 0, ctl.stderr
    # the controllers' router connects to the plants host; nothing of the controllers host is published
    assert "- tcp/192.0.2.7:7447" in ctl.stdout and "ports:" not in ctl.stdout
    assert ctl.stdout.count("- gain-operator") == 2
    for path, text in ((PLANTS, plants.stdout), (CONTROLLERS, ctl.stdout)):
        blocks = config_blocks(text)
        nodes = [s for s in compose_services(path) if s != "router"]
        assert set(blocks) == {"router", *nodes}, path.name
        # only the router builds the image; nothing is pulled; every process gets an init; a client node fails at
        # once without its router, so every node waits for its router's healthcheck
        assert "build:" in blocks["router"] and "pull_policy: build" in blocks["router"], path.name
        assert "healthcheck:" in blocks["router"] and "init: true" in blocks["router"], path.name
        for n in nodes:
            b = blocks[n]
            assert "build:" not in b and "pull_policy: never" in b and "init: true" in b, (path.name, n)
            assert re.search(r"      router:\n        condition: service_healthy", b), (path.name, n)
        # the same healthcheck as docker-compose.yml's routers (tests/test_up_compose.py runs it)
        assert HEALTH in path.read_text(), path.name


def _replica_tokens(session, group: str) -> set[str]:
    return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(keys.replica(group), timeout=2.0)
            if r.ok is not None}


@pytest.mark.slow
@pytest.mark.realtime
def test_deploy_commands_serve_runs_across_two_routers_and_a_replica_takes_over(tmp_path):
    plants, controllers = compose_services(PLANTS), compose_services(CONTROLLERS)
    assert set(plants) == {"router", "fleet", "recorder", "plant"}
    assert set(controllers) == {"router", "replica-a", "replica-b"}
    p_a, p_b = ports(2)
    # the values a user would set, small sizes; everything else keeps the files' defaults
    # (the kill below makes the moved runs miss deadlines until the other replica answers: a budget of 100 % keeps
    # that out of the fleet's status, which this test judges on the failover itself)
    # 50 Hz: a 20 ms deadline (one period, services/deadline.py) — through two routers on a loaded 2-vCPU machine
    # the round trip's p50 reached 11.5 ms, and a state past its deadline is dropped unanswered by the replicas
    values = {"ROUTER_BIND": "127.0.0.1", "PLANTS_HOST": "127.0.0.1", "PLANTS": "4", "RATE": "50", "T": "1",
              "FAMILY": "D2", "HOLD": "1.0", "MISS_BUDGET": "100"}
    # endpoints of the two hosts, as the containers see them -> loopback ports of this machine
    endpoints = {
        "plants": {"tcp/0.0.0.0:7447": ep(p_a), "tcp/router:7447": ep(p_a)},
        "controllers": {"tcp/0.0.0.0:7447": ep(p_b), "tcp/router:7447": ep(p_b), "tcp/127.0.0.1:7447": ep(p_a)},
    }

    def command(host: str, spec: dict) -> tuple[list[str], dict]:
        cmd = [interpolate(w, values) for w in spec["command"]]
        assert cmd[0] == "pide"
        cmd = [endpoints[host].get(w, w) for w in cmd]
        cmd = [str(tmp_path) + "/" if w == "/app/runs/" else w for w in cmd]
        env = {k: endpoints[host].get(interpolate(v, values), interpolate(v, values))
               for k, v in spec["environment"].items()}
        return [sys.executable, "-m", "pide_cli", *cmd[1:]], env

    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, host: str, spec: dict) -> None:
        cmd, env = command(host, spec)
        fh = open(tmp_path / f"{name}.log", "wb")
        procs[name] = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=single_threaded_env(
            dict(os.environ, **env)))
        fh.close()

    def log(name: str) -> str:
        return (tmp_path / f"{name}.log").read_text(errors="replace")

    prefix, group = "plants", "default"
    runs = [f"{prefix}/p{i:03d}" for i in range(4)]
    single = f"{prefix}/single"
    members = {"c1-a", "c1-b"}
    moved = [r for r in runs if documented_owner(members, r) == "c1-a"]
    assert 0 < len(moved) < len(runs)   # the default replica names split these runs between the two replicas
    controls: dict[str, list[float]] = defaultdict(list)
    lock = threading.Lock()
    watcher = None
    try:
        start("router-plants", "plants", {**plants["router"], "command": router_command(plants["router"])})
        start("router-controllers", "controllers", controllers["router"])
        # compose starts the nodes once the routers' healthchecks pass
        wait_until(lambda: _listening(p_a) and _listening(p_b), 60, "both routers listening")
        start("replica-a", "controllers", controllers["replica-a"])
        start("replica-b", "controllers", controllers["replica-b"])
        watcher = open_session(SessionOptions(mode="client", connect=[ep(p_a)]))   # on the plants host

        def on_control(smp):
            with lock:
                controls[keys.parse(str(smp.key_expr))[0]].append(time.monotonic())

        watcher.declare_subscriber(keys.control(f"{prefix}/*"), zenoh.handlers.Callback(on_control, indirect=False))
        # both replicas are members, seen from the plants host, before any plant starts
        wait_until(lambda: _replica_tokens(watcher, group) == members, 60, "both replicas across the routers")
        start("recorder", "plants", plants["recorder"])
        start("plant", "plants", plants["plant"])
        start("fleet", "plants", plants["fleet"])
        wait_until(lambda: all(len(controls[r]) > 20 for r in moved), 90, "replica c1-a answering its runs")
        procs["replica-a"].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        codes = {n: finish(procs[n], 90) for n in ("fleet", "plant", "recorder")}
        codes["replica-b"] = finish(procs["replica-b"], 0.5)   # servers without --exit-on-end: SIGTERM ends them
    finally:
        if watcher is not None:
            watcher.close()
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    assert codes == {"fleet": 0, "plant": 0, "recorder": 0, "replica-b": 0}, {n: log(n)[-2000:] for n in procs}
    # the fleet: every run to its end; c1-b answered c1-a's runs within a second of the kill
    fleet = json.loads(log("fleet").strip().splitlines()[-1])
    assert fleet["status"] == "ok" and fleet["runs_ok"] == 4 and fleet["plants"] == 4
    assert fleet["controls_received"] > 0.8 * fleet["steps"], fleet
    for run in moved:
        after = [t for t in controls[run] if t > t_kill]
        assert after and after[0] - t_kill < 1.0, (run, after[:1])
    assert sum(f"[replica_takeover] replica c1-b took over run {r} from c1-a" in log("replica-b") for r in moved) \
        == len(moved)
    # the lockstep plant through both routers: every state recorded, nothing lost, the trajectory of pide simulate
    rec = read_run(tmp_path / f"{single.replace('/', '.')}.mcap")
    K = 200  # T = 1 at control_period 0.005
    assert rec.complete and [s.seq for s in rec.states()] == list(range(K + 1))
    # one control per seq, except the state c1-b answered again when it took the run over (the plant applies the
    # first one only); every answer to a seq is the same U
    answers: dict[int, set[float]] = defaultdict(set)
    for c in rec.controls():
        answers[c.seq].add(c.u)
    assert sorted(answers) == list(range(K)) and all(len(v) == 1 for v in answers.values())
    assert K <= len(rec.controls()) <= K + 1
    counts = json.loads(rec.metadata["pide.recorder"]["counts"])
    # (the replicas send no end summary, so the recorder can count losses of the plant's keys only)
    assert counts["lost"][keys.state(single)] == 0 and counts["published"][keys.state(single)] == K + 1
    sc = load_scenario("paper-d2", T=1.0)
    ref = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    assert np.array_equal(np.array([answers[k].pop() for k in range(K)]), ref.U)
    assert np.array_equal(np.array([s.x for s in rec.states()]), ref.x)
    assert schema.decode_meta(rec.of_kind("meta")[0].data).run_id == single
