"""docker-compose.yml without a Docker engine: validated with Debian's ``docker-compose config`` (a run that
returns by itself: no restart policy, init, nothing pulled, nodes waiting for a healthy router), and each
service's command, the router's included, run as a local process in client mode; the router's end-of-run exit,
its healthcheck and the router container's first step (deploy/compose-init.sh) checked for real.
``.ci/compose_stack.sh`` runs the same file under a real engine."""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from svc_util import compose_services, ep, finish, interpolate, ports, spawn, wait_until

from pide_cli import router
from pide_cli.router import RunWatch
from recorder.mcapfile import read_run
from services import keys, security
from services.session import SessionOptions, open_session

import stamped

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
INIT = ROOT / "deploy" / "compose-init.sh"
NODES = ("recorder", "controller", "plant")


def config_blocks(text: str) -> dict[str, str]:
    """service -> its block of ``docker-compose config`` output (canonical YAML, services at two spaces)."""
    text = "\n" + text
    body = text[text.index("\nservices:\n") + len("\nservices:\n"):]
    body = re.split(r"\n[a-z]", body, maxsplit=1)[0]
    parts = re.split(r"^  ([a-z][a-z0-9_-]*):\n", body, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def router_command(spec: dict) -> list[str]:
    """The router service's ``pide router ...`` command, after the container's first step ``pide-compose-init``."""
    cmd = spec["command"]
    assert cmd[0] == "pide-compose-init" and "--" in cmd
    return cmd[cmd.index("--") + 1:]


def local(cmd: list[str], values: dict, endpoints: dict, out_dir: Path) -> list[str]:
    """A compose command ``pide VERB ...`` as the arguments of a local ``python -m pide_cli`` (``VERB ...``)."""
    cmd = [interpolate(w, values) for w in cmd]
    assert cmd[0] == "pide"
    cmd = [endpoints.get(w, w) for w in cmd]
    return [str(out_dir) + "/" if w == "/app/runs/" else w for w in cmd[1:]]


def test_docker_compose_config_is_valid_and_each_up_is_one_run_that_returns():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian package) not installed; .ci/run installs it")
    r = subprocess.run([exe, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([exe, "-f", str(COMPOSE), "config"], capture_output=True, text=True, cwd=ROOT,
                       env=dict(os.environ, BACKEND="deeponet", SHADOW="exact", PIDE_UID="4242", PIDE_GID="4343"))
    assert r.returncode == 0, r.stderr
    blocks = config_blocks(r.stdout)
    assert "- --backend\n    - deeponet" in blocks["controller"] and "PIDE_SHADOW: exact" in blocks["controller"]
    for rsvc, nodes in (("router", NODES), ("router-secure", tuple(f"{n}-secure" for n in NODES))):
        rb = blocks[rsvc]
        # the router's life is the run's: no restart policy, and it is the one service that builds the image
        assert "restart:" not in rb and "build:" in rb and "pull_policy: build" in rb and "init: true" in rb
        assert "healthcheck:" in rb and "PIDE_UID: '4242'" in rb and "PIDE_GID: '4343'" in rb
        for n in nodes:
            b = blocks[n]
            assert "restart:" not in b and "build:" not in b, n
            assert "pull_policy: never" in b and "init: true" in b and "user: 4242:4343" in b, n
            assert re.search(rf"      {rsvc}:\n        condition: service_healthy", b), n


def test_compose_router_is_the_project_image_running_pide_router_until_the_run_is_over():
    svc = compose_services(COMPOSE)
    text = COMPOSE.read_text()
    assert "eclipse/zenoh" not in text   # one image: pide router is the Zenoh of the Python binding
    for rsvc, suffix in (("router", ""), ("router-secure", "-secure")):
        cmd = router_command(svc[rsvc])
        assert cmd[:2] == ["pide", "router"]
        run = cmd[cmd.index("--exit-after-run") + 1]
        for n in NODES:   # the router waits for the very run its nodes serve (same RUN and default)
            node_cmd = svc[n + suffix]["command"]
            assert node_cmd[node_cmd.index("--run") + 1] == run, (rsvc, n)
    from importlib.metadata import requires, version

    assert f"eclipse-zenoh=={version('eclipse-zenoh')}" in requires("pide")


def _health_grep(port: int) -> list[str]:
    """The routers' healthcheck command of docker-compose.yml, for ``port`` instead of 7447."""
    text = COMPOSE.read_text()
    test = json.loads(re.search(r"^  test: (\[.*\])$", text, re.M).group(1))
    assert test[:3] == ["CMD", "grep", "-qsE"] and test[4:] == ["/proc/net/tcp", "/proc/net/tcp6"]
    assert ":1D17 " in test[3] and 0x1D17 == 7447
    return [test[1], test[2], test[3].replace(":1D17 ", f":{port:04X} "), *test[4:]]


def _healthy(port: int) -> bool | None:
    """The healthcheck's verdict on this machine (None without /proc/net/tcp)."""
    if not Path("/proc/net/tcp").exists():
        return None
    return subprocess.run(_health_grep(port), timeout=10).returncode == 0


@pytest.mark.slow
def test_compose_commands_run_as_local_processes_and_the_router_exits_with_the_run(tmp_path):
    svc = compose_services(COMPOSE)
    assert {"router", "plant", "controller", "recorder"} <= set(svc)
    (port,) = ports(1)
    run = "compose-test"
    values = {"RUN": run, "T": "0.25", "BACKEND": "exact"}
    endpoints = {"tcp/0.0.0.0:7447": ep(port)}
    health = [_healthy(port)]   # the routers' healthcheck before, while and after the router listens
    procs = {"router": spawn(local(router_command(svc["router"]), values, endpoints, tmp_path),
                             tmp_path / "router.log")}
    try:
        wait_until(lambda: "routing on" in (tmp_path / "router.log").read_text(), 60, "the router")
        health.append(_healthy(port))
        for name in NODES:
            spec = svc[name]
            env = {k: interpolate(v, values) for k, v in spec["environment"].items()}
            assert env["PIDE_ZENOH_MODE"] == "client" and env["PIDE_CONNECT"] == "tcp/router:7447"
            env["PIDE_CONNECT"] = ep(port)  # the local router instead of the compose service
            procs[name] = spawn(local(spec["command"], values, endpoints, tmp_path), tmp_path / f"{name}.log",
                                env=env)
        codes = {n: finish(procs[n], 90 if n == "plant" else 30) for n in ("plant", "controller", "recorder")}
        t_nodes = time.monotonic()
        codes["router"] = finish(procs["router"], 10)   # by itself: finish() would SIGTERM it after 10 s
        router_s = time.monotonic() - t_nodes
        health.append(_healthy(port))
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in procs}
    assert codes == {"plant": 0, "controller": 0, "recorder": 0, "router": 0}, logs
    assert router_s < 5.0, router_s
    assert f"pide router: run {run} is over: plant ok, controller ok, recorder ok" in logs["router"]
    assert health in ([False, True, False], [None, None, None]), health
    log = read_run(tmp_path / f"{run}.mcap")
    K = 50  # T = 0.25 at control_period 0.005
    assert log.complete
    assert [s.seq for s in log.states()] == list(range(K + 1))
    assert [c.seq for c in log.controls()] == list(range(K))
    counts = json.loads(log.metadata["pide.recorder"]["counts"])
    assert counts["lost_total"] == 0 and counts["published"][keys.state(run)] == K + 1


@pytest.mark.slow
def test_router_exits_1_when_a_node_of_the_run_goes_without_its_end_summary(tmp_path):
    """Tokens and summaries from a client session (the per-instance token layout alive/<node>/<instance>)."""
    (port,) = ports(1)
    run = "router-verdict"
    router = spawn(["router", "--listen", ep(port), "--exit-after-run", run], tmp_path / "router.log")
    client = None
    try:
        wait_until(lambda: "routing on" in (tmp_path / "router.log").read_text(), 60, "the router")
        client = open_session(SessionOptions(mode="client", connect=[ep(port)]))
        plant = client.liveliness().declare_token(f"pide/{run}/alive/plant/i1")
        ctl = client.liveliness().declare_token(f"pide/{run}/alive/controller/i2")
        other = client.liveliness().declare_token("pide/another-run/alive/plant/i3")   # not this run
        time.sleep(0.5)
        client.put(keys.end(run, "plant"), stamped.encode_summary(run, "plant", "ok", {}))
        plant.undeclare()
        time.sleep(0.5)
        assert router.poll() is None   # the controller is still alive
        ctl.undeclare()                # gone without a summary
        code = finish(router, 10)
        other.undeclare()
    finally:
        if client is not None:
            client.close()
        if router.poll() is None:
            router.kill()
    text = (tmp_path / "router.log").read_text()
    assert code == 1, text
    assert f"run {run} is over: plant ok, controller gone without an end summary" in text


def _router_in_process(argv: list[str]) -> int:
    """``pide router ARGV`` in this process (its signal handlers are put back afterwards)."""
    parser = argparse.ArgumentParser()
    router.configure(parser)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return router.run(parser.parse_args(argv))
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)


@pytest.mark.slow
def test_router_gives_up_when_no_plant_appears_and_refuses_bad_options(capsys):
    (port,) = ports(1)
    t = time.monotonic()
    assert _router_in_process(["--listen", ep(port), "--exit-after-run", "nobody", "--exit-wait", "1"]) == 1
    assert 1.0 <= time.monotonic() - t < 30
    assert "no plant of run nobody appeared in 1 s" in capsys.readouterr().err
    for bad, what in ((["--exit-after-run", "a b"], "--exit-after-run run id"), (["--exit-wait", "0"], "--exit-wait")):
        assert _router_in_process(["--listen", ep(port), *bad]) == 2   # before any session opens
        err = capsys.readouterr().err
        assert what in err and len(err.strip().splitlines()) == 1, err


def test_run_watch_over_timeouts_and_verdict_with_an_injected_clock():
    w = RunWatch("r", wait_s=10.0, now=100.0)
    w.on_alive("recorder", True, 100.5)
    w.on_alive("controller", True, 101.0)
    assert not w.over() and w.timed_out(110.0) is None   # 10 s after the start: not yet
    assert w.timed_out(110.1) == "no plant of run r appeared in 10 s"
    w.on_alive("plant", True, 111.0, "pide/r/alive/plant/a")
    w.on_alive("plant", True, 111.0, "pide/r/alive/plant/b")   # two instances: alive while either is
    w.on_end("plant", "ok")
    w.on_alive("plant", False, 111.5, "pide/r/alive/plant/a")
    assert w.plant_gone_at is None and w.alive == {"plant", "recorder", "controller"}
    w.on_alive("plant", False, 112.0, "pide/r/alive/plant/b")
    assert not w.over()                                  # the others are still alive
    assert w.timed_out(122.0) is None
    assert w.timed_out(122.1) == "run r: controller, recorder still alive 10 s after the plant went"
    w.on_end("controller", "ok")
    w.on_alive("controller", False, 113.0)
    w.on_end("recorder", "timeout")
    w.on_alive("recorder", False, 113.5)
    assert w.over() and w.timed_out(1e6) is None
    assert w.verdict() == (1, "run r is over: plant ok, controller ok, recorder timeout")
    w.on_end("recorder", "ok")
    assert w.verdict() == (0, "run r is over: plant ok, controller ok, recorder ok")


# ------------------------------------------ deploy/compose-init.sh (the router container's first step)
def _can_switch_users() -> bool:
    return os.geteuid() == 0 and shutil.which("setpriv") is not None


@pytest.fixture
def shared_dir():
    """A directory every user can traverse (pytest's tmp_path is private to root)."""
    d = Path(tempfile.mkdtemp(prefix="pide-init-"))
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def _init(args: list[str], uid: int = 4242) -> subprocess.CompletedProcess:
    env = dict(os.environ, PIDE_UID=str(uid), PIDE_GID=str(uid + 1),
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    return subprocess.run(["sh", str(INIT), *args], capture_output=True, text=True, env=env, timeout=60)


@pytest.mark.skipif(not _can_switch_users(), reason="needs root and setpriv (the router container's first step)")
def test_compose_init_gives_a_new_runs_dir_to_the_user_and_runs_the_command_as_that_user(shared_dir):
    runs = shared_dir / "runs"
    runs.mkdir()   # as Docker makes a missing bind source: empty, owned by root
    r = _init(["--runs", str(runs), "--", "sh", "-c", f"id -u; id -g; touch {runs}/x.mcap"])
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["4242", "4243"]
    assert (runs.stat().st_uid, runs.stat().st_gid) == (4242, 4243)
    assert (runs / "x.mcap").stat().st_uid == 4242
    # a root-owned directory that already holds files is not taken over: one line, exit 2, nothing run
    old = shared_dir / "old"
    old.mkdir()
    (old / "a.mcap").write_bytes(b"")
    r = _init(["--runs", str(old), "--", "touch", str(shared_dir / "ran")])
    assert r.returncode == 2 and "not writable by uid 4242 gid 4243" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert old.stat().st_uid == 0 and not (shared_dir / "ran").exists()


@pytest.mark.skipif(not _can_switch_users(), reason="needs root and setpriv (the router container's first step)")
def test_compose_init_makes_the_certificates_once_for_the_user_and_refuses_a_set_without_the_router(shared_dir):
    certs = shared_dir / "certs"
    certs.mkdir()
    r = _init(["--certs", str(certs), "--", "true"])
    assert r.returncode == 0, r.stderr
    for role in ("plant", "controller", "recorder", "router"):
        # a valid set, signed by one CA (owned by the compose user 4242, not by this test: hence the override)
        files = security.role_files(certs, role, allow_other_owner=True, warn=lambda _m: None)
        assert files.key.stat().st_uid == 4242 and stat.S_IMODE(files.key.stat().st_mode) == 0o600
    ca = (certs / "ca.pem").read_bytes()
    assert _init(["--certs", str(certs), "--", "true"]).returncode == 0
    assert (certs / "ca.pem").read_bytes() == ca   # an existing set is kept, not made again
    (certs / "router.pem").unlink()
    r = _init(["--certs", str(certs), "--", "touch", str(shared_dir / "ran")])
    assert r.returncode == 2 and "has a CA but no router certificate" in r.stderr, r.stderr
    assert not (shared_dir / "ran").exists()
