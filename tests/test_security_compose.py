"""The docker-compose ``secure`` profile without Docker: the secure router's command (its ``--config`` policy file
and ``--cfg`` TLS values) applied to an in-process Zenoh router, and each secure service's command run as a local
process in client mode against it, with a ``viewer`` client spoofing controls through the same router."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import zenoh
from svc_util import compose_services, finish, interpolate, ports, wait_until
from test_security_spoof import SPOOF_U, Spoofer
from test_up_compose import COMPOSE

from controller.backends import make_backend
from controller.options import backend_options
from pide.scenario import load_scenario
from plant_sim.closed_loop import simulate
from recorder.mcapfile import read_run
from services import keys, security
from services.session import SessionOptions

SECURE = ("router-secure", "recorder-secure", "controller-secure", "plant-secure")


def router_config(command: list[str], port: int, certs) -> zenoh.Config:
    """The ``zenohd`` command line of the compose file as a ``zenoh.Config`` (container paths mapped here)."""
    def local(v: str) -> str:
        return v.replace("/certs/", f"{certs}/").replace("/etc/pide/acl.json5", str(security.POLICY_FILE))

    args = list(command)
    cfg = zenoh.Config.from_file(local(args[args.index("--config") + 1]))
    cfg.insert_json5("mode", '"router"')
    listen = args[args.index("--listen") + 1]
    assert listen == "tls/0.0.0.0:7447"
    cfg.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    assert "--no-multicast-scouting" in args
    cfg.insert_json5("scouting/multicast/enabled", "false")
    for i, a in enumerate(args):
        if a == "--cfg":
            key, value = args[i + 1].split(":", 1)  # zenohd splits KEY:VALUE at the first ':'
            cfg.insert_json5(key, local(value))
    return cfg


def test_secure_profile_is_valid_and_binds_to_loopback():
    text = COMPOSE.read_text()
    assert re.findall(r'^      - "([^"]*:7447)"$', text, re.M) == ["127.0.0.1:7447:7447", "127.0.0.1:7448:7447"]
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
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian package) not installed")
    r = subprocess.run([exe, "-f", str(COMPOSE), "--profile", "secure", "config", "-q"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_secure_compose_commands_run_against_a_router_with_the_same_policy(tmp_path):
    svc = compose_services(COMPOSE)
    certs = tmp_path / "certs"
    security.generate(certs, ["router", "viewer"])
    (port,) = ports(1)
    router = zenoh.open(router_config(svc["router-secure"]["command"], port, certs))
    run = "compose-secure-test"
    values = {"RUN": run, "T": "0.25", "BACKEND": "exact"}
    procs = {}
    spoofer = None
    try:
        spoofer = Spoofer(SessionOptions(mode="client", connect=[f"tls/127.0.0.1:{port}"], tls_dir=str(certs),
                                         tls_role="viewer"), run)
        wait_until(lambda: list(spoofer.session.info.routers_zid()), 10, "the viewer's link to the router")
        for name in ("recorder-secure", "controller-secure", "plant-secure"):
            spec = svc[name]
            env = {k: interpolate(v, values) for k, v in spec["environment"].items()}
            env["PIDE_CONNECT"] = f"tls/127.0.0.1:{port}"  # the local router instead of the compose service
            env["PIDE_TLS"] = str(certs)
            cmd = [interpolate(w, values) for w in spec["command"]]
            assert cmd[0] == "pide"
            cmd = [sys.executable, "-m", "pide_cli", *cmd[1:]]
            cmd = [str(tmp_path) + "/" if w == "/app/runs/" else w for w in cmd]
            fh = open(tmp_path / f"{name}.log", "wb")
            procs[name] = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                           env=dict(os.environ, PYTHONUNBUFFERED="1", **env))
            fh.close()
        codes = {n: finish(procs[n], 90 if n == "plant-secure" else 30)
                 for n in ("plant-secure", "controller-secure", "recorder-secure")}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        if spoofer is not None:
            spoofer.close()
        router.close()
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in procs}
    assert codes == {"plant-secure": 0, "controller-secure": 0, "recorder-secure": 0}, logs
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
