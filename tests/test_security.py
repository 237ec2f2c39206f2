"""Secure mode with real certificates and real Zenoh sessions on loopback: ``pide certs``, the checks of
``--tls``, who can connect at all, and the access-control matrix (what each role's puts and liveliness
tokens reach)."""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import stat
import subprocess
import sys
import time

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID
from svc_util import ports, wait_until

from services import security
from services.session import SessionOptions, open_session


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """One CA with the node roles, ``viewer`` and ``mallory`` (signed by the CA, unknown to the policy)."""
    d = tmp_path_factory.mktemp("certs") / "pki"
    security.generate(d, ["viewer", "mallory"], days=2)
    return d


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory):
    """A second, unrelated CA with certificates for the same role names."""
    d = tmp_path_factory.mktemp("other") / "pki"
    security.generate(d)
    return d


def tls(port: int) -> str:
    return f"tls/127.0.0.1:{port}"


def secure(certs, role: str, listen=(), connect=()):
    return open_session(SessionOptions(listen=[tls(p) for p in listen], connect=[tls(p) for p in connect],
                                       tls_dir=str(certs), tls_role=role))


def pide(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "pide_cli", *args], capture_output=True, text=True, timeout=timeout)


# ----------------------------------------------------------------------------------------- pide certs
def test_pide_certs_writes_a_ca_and_one_owner_only_key_per_role(tmp_path):
    d = tmp_path / "pki"
    r = pide("certs", str(d), "--role", "viewer", "--days", "30", "--san", "DNS:pide.example", "--san", "10.1.2.3")
    assert r.returncode == 0, r.stderr
    roles = ["plant", "controller", "recorder", "viewer"]
    assert sorted(p.name for p in d.iterdir()) == sorted(["ca.pem"] + [f"{x}.{e}" for x in roles
                                                                         for e in ("pem", "key")])
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for role in roles:
        assert stat.S_IMODE((d / f"{role}.key").stat().st_mode) == 0o600
        cert = x509.load_pem_x509_certificate((d / f"{role}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "router", role, "pide.example"}
        assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.1.2.3"}
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        life = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert dt.timedelta(days=30) < life <= dt.timedelta(days=30, minutes=6)
        assert security.role_files(d, role).cert == (d / f"{role}.pem").resolve()
    before = (d / "ca.pem").read_bytes()
    r = pide("certs", str(d))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "refusing to replace the CA" in r.stderr
    assert (d / "ca.pem").read_bytes() == before
    assert pide("certs", str(d), "--force").returncode == 0
    assert (d / "ca.pem").read_bytes() != before
    with pytest.raises(security.SecurityError, match="not signed by the CA"):
        security.role_files(d, "viewer")  # left over from the old CA: no longer trusted


@pytest.mark.parametrize("args, message", [
    (["--role", "Plant"], "invalid role 'Plant'"),
    (["--days", "0"], "--days must be an integer from 1 to 3650"),
    (["--san", "IP:300.1.1.1"], "--san 'IP:300.1.1.1': not an IP address"),
    (["--san", "DNS:bad name"], "expected DNS:name"),
])
def test_pide_certs_refuses_bad_input_with_one_line(tmp_path, args, message):
    r = pide("certs", str(tmp_path / "pki"), *args)
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "pki").exists()


def test_role_files_name_what_is_wrong(tmp_path, certs, other_ca):
    d = tmp_path / "mixed"
    shutil.copytree(certs, d)
    shutil.copy(d / "plant.pem", d / "impostor.pem")
    shutil.copy(d / "plant.key", d / "impostor.key")
    with pytest.raises(security.SecurityError, match="has common name 'plant', expected the role 'impostor'"):
        security.role_files(d, "impostor")
    shutil.copy(other_ca / "controller.pem", d / "controller.pem")
    with pytest.raises(security.SecurityError, match="controller.pem is not signed by the CA"):
        security.role_files(d, "controller")
    shutil.copy(other_ca / "recorder.key", d / "recorder.key")
    with pytest.raises(security.SecurityError, match="recorder.key is not the private key of"):
        security.role_files(d, "recorder")
    os.remove(d / "viewer.key")
    with pytest.raises(security.SecurityError, match="cannot read the private key of role 'viewer'"):
        security.role_files(d, "viewer")
    (d / "plant.pem").write_text("garbage\n")
    with pytest.raises(security.SecurityError, match="plant.pem is not a PEM certificate"):
        security.role_files(d, "plant")
    late = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=3)  # the fixture's certificates last 2 days
    with pytest.raises(security.SecurityError, match="not now"):
        security.role_files(certs, "plant", now=late)


@pytest.mark.parametrize("args, message", [
    (["plant", "--listen", "tcp/127.0.0.1:7451"], "endpoint 'tcp/127.0.0.1:7451' is not allowed with --tls"),
    (["controller", "--connect", "tcp/127.0.0.1:7451"], "endpoint 'tcp/127.0.0.1:7451' is not allowed with --tls"),
    (["recorder", "--tls-role", "nobody"], "cannot read the certificate of role 'nobody'"),
])
@pytest.mark.slow
def test_nodes_refuse_plain_endpoints_and_missing_certificates_with_one_line(certs, tmp_path, args, message):
    extra = ["--out", str(tmp_path / "x.mcap")] if args[0] == "recorder" else []
    r = pide(*args, *extra, "--tls", str(certs))
    assert r.returncode == 2 and message in r.stderr and r.stderr.count("\n") == 1, (r.returncode, r.stderr)


def test_a_missing_certificate_directory_is_one_line(tmp_path):
    r = pide("controller", "--tls", str(tmp_path / "nowhere"))
    assert r.returncode == 2 and "no such directory" in r.stderr and r.stderr.count("\n") == 1, r.stderr


def test_secure_config_carries_mtls_and_the_shipped_policy(certs):
    cfg = json.loads(str(__import__("services.session", fromlist=["make_config"]).make_config(
        SessionOptions(listen=[tls(7999)], tls_dir=str(certs), tls_role="plant"))))
    t = cfg["transport"]["link"]["tls"]
    assert t["enable_mtls"] is True and t["verify_name_on_connect"] is True
    assert t["root_ca_certificate"] == str((certs / "ca.pem").resolve())
    assert t["listen_certificate"] == t["connect_certificate"] == str((certs / "plant.pem").resolve())
    assert t["listen_private_key"] == t["connect_private_key"] == str((certs / "plant.key").resolve())
    assert cfg["transport"]["link"]["protocols"] == ["tls"]
    acl = cfg["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert acl == security.load_policy()


# ------------------------------------------------------------------------------ who can connect at all
def _plain_config(endpoint: str):
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", "[]")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return c


@pytest.mark.slow
def test_only_a_certificate_of_the_ca_gets_a_link(certs, other_ca):
    """tcp to the tls port, TLS without a client certificate, and a full config with another CA's certificates
    (same role name) get no link at all: nothing they put arrives, nothing of the node reaches them. The same
    attempt with this CA's certificate, made at the same time, does get through (so the test can fail)."""
    (port,) = ports(1)
    node = secure(certs, "plant", listen=[port])
    arrived: list[bytes] = []
    node.declare_subscriber("pide/**/control", lambda smp: arrived.append(smp.payload.to_bytes()))
    no_cert = _plain_config(tls(port))
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
    foreign = _plain_config(tls(port))
    security.apply(foreign, security.role_files(other_ca, "controller"), security.load_policy())
    ours = _plain_config(tls(port))
    security.apply(ours, security.role_files(certs, "controller"), security.load_policy())
    attempts = {"tcp": _plain_config(f"tcp/127.0.0.1:{port}"), "tls without certificate": no_cert,
                "another CA": foreign, "this CA": ours}
    sessions, got = {}, {name: [] for name in attempts}
    try:
        for name, cfg in attempts.items():
            sessions[name] = s = zenoh.open(cfg)
            s.declare_subscriber("pide/**/state", lambda smp, name=name: got[name].append(smp.payload.to_bytes()))
        wait_until(lambda: list(sessions["this CA"].info.peers_zid()), 5, "the link with this CA's certificate")
        time.sleep(0.3)
        for name, s in sessions.items():
            s.put("pide/r1/control", name.encode())
        node.put("pide/r1/state", b"state")
        time.sleep(0.3)
        linked = {name: bool(list(s.info.peers_zid())) for name, s in sessions.items()}
    finally:
        for s in sessions.values():
            s.close()
        node.close()
    assert linked == {"tcp": False, "tls without certificate": False, "another CA": False, "this CA": True}
    assert arrived == [b"this CA"]
    assert got == {"tcp": [], "tls without certificate": [], "another CA": [], "this CA": [b"state"]}


# --------------------------------------------------------------------------------- the access matrix
RUNS = ("r1", "fleet/p003")  # run ids of one and of two key chunks
KINDS = ("state", "meta", "control", "shadow/exact", "end/plant", "end/controller", "end/recorder", "end/viewer",
         "event/plant", "event/controller", "event/recorder", "event/viewer")
WRITES = {
    "plant": {"state", "meta", "end/plant", "event/plant"},
    "controller": {"control", "shadow/exact", "end/controller", "event/controller"},
    "recorder": {"end/recorder", "event/recorder"},
    "viewer": set(),
}


@pytest.mark.slow
def test_each_role_reaches_exactly_its_own_keys_and_liveliness(certs):
    """A receiver subscribed to pide/** gets, from a sender holding role R's certificate, the puts on R's keys
    only (for run ids of one and two chunks), and sees R's liveliness token under R's name only. Each put is
    made after the sender's publisher matched the receiver's subscription, so a missing sample was dropped by
    the policy, not lost to timing."""
    p_rx, = ports(1)
    rx = secure(certs, "recorder", listen=[p_rx])
    arrived: list[str] = []
    rx.declare_subscriber("pide/**", lambda smp: arrived.append(str(smp.key_expr)))
    seen, expected = {}, {}
    try:
        for role in ("plant", "controller", "recorder", "viewer"):
            arrived.clear()
            tx = secure(certs, role, connect=[p_rx])
            try:
                keys = [f"pide/{run}/{kind}" for run in RUNS for kind in KINDS] + ["pide/a/shadow/state"]
                pubs = {k: tx.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys}
                for k, pub in pubs.items():
                    wait_until(lambda pub=pub: pub.matching_status.matching, 10, f"{role}'s publisher on {k} to match")
                tokens = [tx.liveliness().declare_token(f"pide/r1/alive/{name}/i1") for name in (role, "impostor")]
                if role != "plant":
                    tokens.append(tx.liveliness().declare_token("pide/r1/alive/plant/i1"))
                for pub in pubs.values():
                    pub.put(b"x")
                time.sleep(0.5)
                alive = {str(r.ok.key_expr) for r in rx.liveliness().get("pide/r1/alive/*/*", timeout=1.0)
                         if r.ok is not None}
                seen[role] = (sorted(arrived), alive)
                expected[role] = (sorted(f"pide/{run}/{kind}" for run in RUNS for kind in WRITES[role]),
                                  {f"pide/r1/alive/{role}/i1"} if role != "viewer" else set())
                for t in tokens:
                    t.undeclare()
            finally:
                tx.close()
    finally:
        rx.close()
    assert seen == expected


@pytest.mark.slow
def test_a_certificate_of_an_unknown_role_reads_and_writes_nothing(certs):
    """``mallory`` is signed by the CA but named in no policy subject: default deny both ways, so it does not
    even learn of the node's subscription (its publisher never matches) and receives none of the node's data."""
    p_rx, = ports(1)
    rx = secure(certs, "plant", listen=[p_rx])
    arrived: list[str] = []
    rx.declare_subscriber("pide/**/control", lambda smp: arrived.append(str(smp.key_expr)))
    tx = secure(certs, "mallory", connect=[p_rx])
    got: list[str] = []
    try:
        tx.declare_subscriber("pide/**/state", lambda smp: got.append(str(smp.key_expr)))
        pub = tx.declare_publisher("pide/r1/control")
        wait_until(lambda: list(tx.info.peers_zid()), 5, "mallory's link")  # the TLS link itself is up
        time.sleep(0.5)
        matched = pub.matching_status.matching
        pub.put(b"spoof")
        rx.put("pide/r1/state", b"state")
        time.sleep(0.3)
        replies = [r for r in tx.get("pide/r1/meta", timeout=0.5)]
    finally:
        tx.close()
        rx.close()
    assert (matched, arrived, got) == (False, [], [])
    assert all(r.ok is None for r in replies)


def test_only_the_plant_can_answer_a_meta_query(certs):
    """A viewer's queryable on pide/<run>/meta is never declared to the controller: its get sees the plant's
    RunMeta and nothing else."""
    p_plant, p_viewer = ports(2)
    plant = secure(certs, "plant", listen=[p_plant])
    viewer = secure(certs, "viewer", listen=[p_viewer], connect=[p_plant])
    ctl = secure(certs, "controller", connect=[p_plant, p_viewer])
    try:
        plant.declare_queryable("pide/r1/meta", lambda q: q.reply("pide/r1/meta", b"real"))
        viewer.declare_queryable("pide/r1/meta", lambda q: q.reply("pide/r1/meta", b"fake"))
        wait_until(lambda: len(list(ctl.info.peers_zid())) == 2, 5, "the controller's two links")
        time.sleep(0.3)
        answers = sorted(r.ok.payload.to_bytes() for r in ctl.get("pide/r1/meta", timeout=1.0) if r.ok is not None)
    finally:
        ctl.close()
        viewer.close()
        plant.close()
    assert answers == [b"real"]


# ------------------------------------------------------------------------------- pide up / bench
@pytest.mark.slow
def test_pide_up_secure_runs_the_whole_system_and_equals_simulate(tmp_path):
    from controller.backends import make_backend
    from controller.options import backend_options
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate
    from recorder.mcapfile import read_run

    r = pide("up", "--scenario", "paper-d2", "--T", "0.25", "--out", str(tmp_path), "--run", "up-sec", "--secure",
             "--json", timeout=180)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["secure"] is True and s["status"] == "ok" and s["lost"] == 0 and s["steps"] == 50
    certs = tmp_path / "up-sec.certs"
    assert s["certs"] == str(certs) and stat.S_IMODE((certs / "controller.key").stat().st_mode) == 0o600
    sc = load_scenario("paper-d2", T=0.25)
    ref = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    log = read_run(tmp_path / "up-sec.mcap")
    assert [c.u for c in log.controls()] == ref.U.tolist()  # lockstep over mTLS equals pide simulate bit for bit
    from pide_cli.up import format_summary

    assert f"bus                secure: mutual TLS + access control, certificates {certs}" in format_summary(s)


@pytest.mark.slow
@pytest.mark.realtime
def test_bench_latency_secure_measures_both_in_one_invocation():
    count = 30
    r = pide("bench", "latency", "--n", "8", "--count", str(count), "--secure", "--json", timeout=240)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["secure"] is True
    (row,) = out["results"]
    for v in (row, row["secure"]):
        loop, raw = v["loop_us"], v["raw_us"]
        assert loop["status"] == "ok" and loop["steps"] == count
        assert loop["count"] + loop["gain_solve_steps"] == count and raw["count"] == count and raw["lost"] == 0
        assert 0 < loop["p50"] <= loop["p99"] <= loop["max"] and 0 < raw["p50"] <= raw["p99"] <= raw["max"]
        assert v["lockstep_steps_per_s"] > 0 and v["state_bytes"] == row["state_bytes"]


def test_pide_up_secure_gives_every_node_tls_endpoints_and_the_certificates(tmp_path):
    import argparse

    from pide_cli import up

    p = argparse.ArgumentParser()
    up.configure(p)
    args = p.parse_args(["--secure"])
    cmds = up.node_commands(args, "r", [7001, 7002, 7003], tmp_path, tmp_path / "r.certs")
    assert set(cmds) == {"plant", "controller", "recorder"}
    for cmd in cmds.values():
        assert cmd[cmd.index("--tls") + 1] == str(tmp_path / "r.certs")
        endpoints = [cmd[i + 1] for i, a in enumerate(cmd) if a in ("--listen", "--connect")]
        assert endpoints and all(e.startswith("tls/127.0.0.1:") for e in endpoints)
    plain = up.node_commands(args, "r", [7001, 7002, 7003], tmp_path)
    assert all("--tls" not in c for c in plain.values())


def test_each_command_uses_its_own_role_unless_told_otherwise(certs):
    import importlib

    from pide_cli.main import COMMANDS, build_parser
    from pide_cli.session_args import options_from_args

    def role(*argv):
        argv = [*argv, "--tls", str(certs)]
        own = importlib.import_module(COMMANDS[argv[0]][0]).ROLE      # the role each node command declares
        return options_from_args(build_parser(argv).parse_args(argv), default_role=own).tls_role

    assert role("plant") == "plant" and role("controller") == "controller" and role("recorder") == "recorder"
    assert role("replay", "x.mcap") == "plant"  # a replay acts as the plant of its run
    assert role("recorder", "--tls-role", "viewer") == "viewer"


# --------------------------------------------------------------------------------- hygiene: permissions and expiry
def test_key_files_others_can_read_are_refused_in_one_line_unless_allowed(tmp_path, certs, monkeypatch, capsys):
    monkeypatch.delenv(security.ALLOW_LOOSE_KEYS_ENV, raising=False)
    d = tmp_path / "loose"
    shutil.copytree(certs, d)
    assert security.key_exposure(security.role_files(d, "plant")) is None
    os.chmod(d / "plant.key", 0o644)
    with pytest.raises(security.SecurityError) as exc:
        security.role_files(d, "plant")
    text = str(exc.value)
    assert "plant.key has mode 0644" in text and "--tls-allow-loose-keys" in text and "\n" not in text
    with pytest.raises(ValueError, match="plant.key has mode 0644"):   # what every node checks before its session
        SessionOptions(listen=["tls/127.0.0.1:0"], tls_dir=str(d), tls_role="plant").validate()
    warned = []
    assert security.role_files(d, "plant", allow_loose_keys=True, warn=warned.append).role == "plant"
    assert len(warned) == 1 and "warning" in warned[0] and "plant.key has mode 0644" in warned[0]
    monkeypatch.setenv(security.ALLOW_LOOSE_KEYS_ENV, "1")
    security.role_files(d, "plant")
    security.role_files(d, "plant")
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "plant.key has mode 0644" in err[0]   # one line, once per process
    monkeypatch.delenv(security.ALLOW_LOOSE_KEYS_ENV)
    # a directory anyone can write into: any file of the set can be replaced
    os.chmod(d / "plant.key", 0o600)
    os.chmod(d, 0o777)
    with pytest.raises(security.SecurityError, match="directory .* has mode 0777"):
        security.role_files(d, "controller")
    os.chmod(d, 0o1777)   # sticky, as /tmp: only the owner can replace the files
    assert security.role_files(d, "controller").role == "controller"
    os.chmod(d, 0o700)
    os.chmod(d / "ca.pem", 0o666)
    with pytest.raises(security.SecurityError, match="ca.pem has mode 0666 .group/others can replace it"):
        security.role_files(d, "recorder")


def test_expiry_before_the_run_ends_is_said_at_start_and_named_after(tmp_path):
    d = tmp_path / "pki"
    r = pide("certs", str(d), "--days", "1")
    assert r.returncode == 0, r.stderr
    files = security.role_files(d, "controller")
    now = dt.datetime.now(dt.timezone.utc)
    assert security.expiry_warning(files, now + dt.timedelta(hours=23)) is None
    line = security.expiry_warning(files, now + dt.timedelta(days=2))
    assert line is not None and "\n" not in line and "expires at" in line and "before the run's expected end" in line
    assert str(d.resolve()) in line
    assert security.expired_now(files, now) is None
    later = security.expired_now(files, now + dt.timedelta(days=1, minutes=6))
    assert later is not None and "expired at" in later and "not a failure of the peer" in later


def test_a_peer_certificate_of_the_set_expiring_first_is_the_one_named(tmp_path):
    """The set is the directory's certificates of one CA: the soonest expiry among them, a peer's included."""
    d = tmp_path / "pki"
    start = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=1) + dt.timedelta(minutes=30)
    security.generate(d, days=1, now=start)   # every certificate of this set expires in 30 minutes
    files = security.role_files(d, "plant")
    soon = dt.datetime.now(dt.timezone.utc) + dt.timedelta(hours=1)
    line = security.expiry_warning(files, soon)
    assert line is not None and "(and " in line and "more of the set" in line
    assert security.expired_now(files, soon) is not None


@pytest.mark.slow
def test_a_link_closed_by_certificate_expiry_is_named_as_such(tmp_path):
    """Real sessions with certificates that expire a few seconds after the link is up: the link closes at the
    expiry (close_link_on_expiration), and expired_now names the expiry, not a lost peer."""
    d = tmp_path / "pki"
    life = dt.timedelta(seconds=8)
    security.generate(d, days=1, now=dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=1) + life)
    expires = dt.datetime.now(dt.timezone.utc) + life
    plant_files = security.role_files(d, "plant")
    (port,) = ports(1)
    node = secure(d, "plant", listen=[port])
    peer_ = secure(d, "controller", connect=[port])
    try:
        wait_until(lambda: list(peer_.info.peers_zid()), 5, "the secure link")
        assert security.expired_now(plant_files) is None
        t0 = time.monotonic()
        wait_until(lambda: not list(peer_.info.peers_zid()), life.total_seconds() + 20, "the link to close at expiry")
        closed_at = dt.datetime.now(dt.timezone.utc)
        assert closed_at >= expires - dt.timedelta(seconds=1), (closed_at, expires, time.monotonic() - t0)
        line = security.expired_now(plant_files)
        assert line is not None and "expired at" in line
    finally:
        peer_.close()
        node.close()


def test_pide_certs_into_a_directory_others_can_write_says_so(tmp_path):
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, 0o777)
    r = pide("certs", str(d))
    assert r.returncode == 0 and r.stderr.count("\n") == 1 and "has mode 0777" in r.stderr, r.stderr
    with pytest.raises(security.SecurityError, match="has mode 0777"):
        security.role_files(d, "plant")
