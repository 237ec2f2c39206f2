"""The docker-compose ``secure`` profile without Docker: the secure router's command (``pide router --tls`` with
the router's certificate and the shipped access-control policy) run as a local process, each secure service's
command run as a local process in client mode against it, with a ``viewer`` client spoofing controls through the
same router; and the router itself dropping what a role may not send, seen by a client that enforces nothing."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import threading
import time

import numpy as np
import pytest
import zenoh
from svc_util import compose_services, finish, interpolate, ports, spawn, wait_until
from test_up_compose import COMPOSE, NODES, local, router_command

from controller.backends import make_backend
from controller.options import backend_options
from pide.scenario import load_scenario
from pide_testkit.probes import SPOOF_U, Spoofer
from plant_sim.closed_loop import simulate
from recorder.mcapfile import read_run
from services import keys, schema, security
from services.session import SessionOptions, open_session

import stamped

SECURE = ("router-secure", "recorder-secure", "controller-secure", "plant-secure")


def secure_router(tmp_path, certs, port: int, run: str):
    """The compose file's secure router as a local ``pide router`` process on ``tls/127.0.0.1:<port>``."""
    cmd = local(router_command(compose_services(COMPOSE)["router-secure"]), {"RUN": run},
                {"tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}", "/certs": str(certs)}, tmp_path)
    assert cmd[:1] == ["router"] and cmd[cmd.index("--tls-role") + 1] == "router"
    assert "--tls-acl" not in cmd   # the shipped policy, the one every node loads
    p = spawn(cmd, tmp_path / "router-secure.log")
    wait_until(lambda: "routing on" in (tmp_path / "router-secure.log").read_text() or p.poll() is not None, 60,
               "the secure router")
    assert p.poll() is None, (tmp_path / "router-secure.log").read_text()
    return p


def test_secure_profile_is_valid_and_binds_to_loopback():
    text = COMPOSE.read_text()
    assert re.findall(r'^      - "([^"]*:7447)"$', text, re.M) == ["127.0.0.1:${PIDE_PORT:-7447}:7447",
                                                                    "127.0.0.1:${PIDE_SECURE_PORT:-7448}:7447"]
    svc = compose_services(COMPOSE)
    assert set(SECURE) <= set(svc)
    for name in SECURE[1:]:
        role = name.removesuffix("-secure")
        block = text[text.index(f"  {name}:\n"):]
        block = block[:block.index("\n\n")] if "\n\n" in block else block
        # only the CA and this role's own certificate and key are mounted into the container
        mounted = re.findall(r"/certs/([a-z]+\.(?:pem|key)):ro", block)
        assert sorted(mounted) == sorted(["ca.pem", f"{role}.pem", f"{role}.key"]), (name, mounted)
        assert svc[name]["environment"]["PIDE_TLS"] == "/certs"
        assert svc[name]["environment"]["PIDE_CONNECT"] == "tls/router:7447"
    # the router's container makes the certificate set (with the router's own role) when there is none
    assert svc["router-secure"]["command"][:5] == ["pide-compose-init", "--runs", "/app/runs", "--certs", "/certs"]
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian package) not installed")
    r = subprocess.run([exe, "-f", str(COMPOSE), "--profile", "secure", "config", "-q"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_secure_compose_commands_run_against_the_secure_router_and_no_spoof_gets_through(tmp_path):
    svc = compose_services(COMPOSE)
    certs = tmp_path / "certs"
    security.generate(certs, ["router", "viewer"])
    (port,) = ports(1)
    run = "compose-secure-test"
    values = {"RUN": run, "T": "0.25", "BACKEND": "exact"}
    procs = {"router-secure": secure_router(tmp_path, certs, port, run)}
    spoofer = None
    try:
        spoofer = Spoofer(SessionOptions(mode="client", connect=[f"tls/127.0.0.1:{port}"], tls_dir=str(certs),
                                         tls_role="viewer"), run)
        wait_until(lambda: list(spoofer.session.info.routers_zid()), 10, "the viewer's link to the router")
        for name in (f"{n}-secure" for n in NODES):
            spec = svc[name]
            env = {k: interpolate(v, values) for k, v in spec["environment"].items()}
            env["PIDE_CONNECT"] = f"tls/127.0.0.1:{port}"  # the local router instead of the compose service
            env["PIDE_TLS"] = str(certs)
            procs[name] = spawn(local(spec["command"], values, {}, tmp_path), tmp_path / f"{name}.log", env=env)
        codes = {n: finish(procs[n], 90 if n == "plant-secure" else 30)
                 for n in ("plant-secure", "controller-secure", "recorder-secure")}
        codes["router-secure"] = finish(procs["router-secure"], 10)   # it exits by itself with the run
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        if spoofer is not None:
            spoofer.close()
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in procs}
    assert codes == {"plant-secure": 0, "controller-secure": 0, "recorder-secure": 0, "router-secure": 0}, logs
    # the viewer's session was seen by nobody as a node of the run: the verdict names the three nodes only
    assert f"run {run} is over: plant ok, controller ok, recorder ok" in logs["router-secure"]
    log = read_run(tmp_path / f"{run}.mcap")
    K = 50  # T = 0.25 at control_period 0.005
    assert log.complete
    assert [s.seq for s in log.states()] == list(range(K + 1))
    sc = load_scenario("paper-d2", T=0.25)
    ref = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    U = np.array([c.u for c in log.controls()])
    # the viewer saw the run through the router and spoofed on every state; not one spoof got through
    assert spoofer.states_seen == K + 1 and spoofer.sent == 4 * (K + 1)
    np.testing.assert_array_equal(U, ref.U)
    assert not np.any(U == SPOOF_U)
    assert np.array_equal([s.x for s in log.states()][-1], ref.x[-1])
    counts = json.loads(log.metadata["pide.recorder"]["counts"])
    assert counts["lost_total"] == 0 and counts["published"][keys.state(run)] == K + 1


def _unguarded_client(certs, role: str, port: int):
    """A TLS client of the router holding ``role``'s certificate but enforcing no access control itself."""
    files = security.role_files(certs, role)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/link/protocols", '["tls"]')
    for k, v in security.tls_settings(files).items():
        cfg.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    return zenoh.open(cfg)


@pytest.mark.slow
def test_the_secure_router_itself_enforces_the_policy(tmp_path):
    """What a role may not send is dropped by ``pide router --tls`` (as the zenohd config did), not only by the
    nodes: a receiver whose own session enforces nothing gets the controller's controls and the plant's end,
    and none of the same messages sent by a viewer or a recorder."""
    certs = tmp_path / "certs"
    security.generate(certs, ["router", "viewer"])
    (port,) = ports(1)
    run = "acl-probe"
    router = secure_router(tmp_path, certs, port, run)
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    sessions = []
    offset = {"controller": 0.0, "plant": 100.0, "viewer": 1000.0, "recorder": 2000.0}   # who sent a control
    try:
        receiver = _unguarded_client(certs, "recorder", port)
        sessions.append(receiver)

        def on_sample(smp):
            with lock:
                got.append((str(smp.key_expr), bytes(smp.payload.to_bytes())))

        receiver.declare_subscriber(f"pide/{run}/**", zenoh.handlers.Callback(on_sample, indirect=False))
        senders = {}
        for role in ("controller", "plant", "viewer"):
            senders[role] = open_session(SessionOptions(mode="client", connect=[f"tls/127.0.0.1:{port}"],
                                                        tls_dir=str(certs), tls_role=role))
            sessions.append(senders[role])
        senders["recorder"] = _unguarded_client(certs, "recorder", port)   # a forger that skips its own checks
        sessions.append(senders["recorder"])
        for s in senders.values():
            wait_until(lambda s=s: list(s.info.routers_zid()), 10, "a link to the router")
        time.sleep(0.5)   # the receiver's subscription has reached the router
        for i in range(5):
            for role, s in senders.items():
                s.put(keys.control(run), stamped.encode_control(run, i, offset[role] + i, "exact"))
                s.put(keys.end(run, "plant"), stamped.encode_summary(run, "plant", "ok", {}, reason=role))
        wait_until(lambda: len(got) >= 10, 10, "the allowed messages")
        time.sleep(0.5)   # anything forged that were routed would have arrived by now
    finally:
        for s in sessions:
            s.close()
        router_code = finish(router, 0.1)
    controls = [schema.decode_control(b).u for k, b in got if k == keys.control(run)]
    ends = [schema.decode_summary(b).reason for k, b in got if k == keys.end(run, "plant")]
    assert len(got) == len(controls) + len(ends)
    # the controller's controls and the plant's ends, each once; nothing of the viewer's or the recorder's
    assert sorted(controls) == [0.0, 1.0, 2.0, 3.0, 4.0], controls
    assert ends == ["plant"] * 5, ends
    assert router_code == 0
