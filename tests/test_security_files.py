"""Issue 25 items 3 and 5: trust exactly what the certificates say, and every TLS file is what it claims to be.

Real certificates (``services.security.generate``, as ``pide certs``), real files, real Zenoh sessions on loopback:
a ``ca.pem`` holding a second CA is refused unless ``--tls-allow-ca-bundle`` (and then the node's certificate is
checked against every CA of it); files or directories another user owns are refused unless
``--tls-allow-other-owner``; a TLS file that is a link to ``/dev/zero``, a FIFO or too large is refused in one line,
never read without bound and never waited on.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest
import zenoh
from svc_util import ports, wait_until

from services import security
from services.session import SessionOptions

ROOT = os.geteuid() == 0


@pytest.fixture(scope="module")
def ours(tmp_path_factory):
    d = tmp_path_factory.mktemp("ours") / "pki"
    security.generate(d, days=2)
    return d


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    d = tmp_path_factory.mktemp("foreign") / "pki"
    security.generate(d, days=2)
    return d


@pytest.fixture(autouse=True)
def _no_env_overrides(monkeypatch):
    for env in ("PIDE_TLS_ALLOW_LOOSE_KEYS", "PIDE_TLS_ALLOW_OTHER_OWNER", "PIDE_TLS_ALLOW_CA_BUNDLE"):
        monkeypatch.delenv(env, raising=False)


def _copy(src, dst):
    shutil.copytree(src, dst)
    os.chmod(dst, 0o700)
    return dst


def pide(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "pide_cli", *args], capture_output=True, text=True, timeout=timeout)


def _one_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


# ----------------------------------------------------------------------------------------- CA bundles
def test_a_ca_file_with_a_foreign_ca_appended_is_refused_in_one_line(tmp_path, ours, foreign):
    d = _copy(ours, tmp_path / "bundle")
    with open(d / "ca.pem", "ab") as f:
        f.write((foreign / "ca.pem").read_bytes())
    with pytest.raises(security.SecurityError) as exc:
        security.role_files(d, "recorder")
    text = str(exc.value)
    assert "holds 2 CA certificates" in text and "--tls-allow-ca-bundle" in text and "\n" not in text
    # what the node commands do with it: one line, exit 2, before any session
    line = _one_line(pide("recorder", "--run", "r1", "--tls", str(d), "--listen", "tls/127.0.0.1:0",
                          "--out", str(tmp_path / "r.mcap")))
    assert "holds 2 CA certificates" in line
    warned: list[str] = []
    assert security.role_files(d, "recorder", allow_ca_bundle=True, warn=warned.append).role == "recorder"
    assert len(warned) == 1 and "accepted as told" in warned[0]
    with pytest.raises(ValueError, match="holds 2 CA certificates"):
        SessionOptions(listen=["tls/127.0.0.1:0"], tls_dir=str(d), tls_role="recorder").validate()
    SessionOptions(listen=["tls/127.0.0.1:0"], tls_dir=str(d), tls_role="recorder", tls_allow_ca_bundle=True)\
        .validate()


def test_the_certificate_is_checked_against_every_ca_of_the_bundle(tmp_path, ours, foreign):
    """A certificate of the *second* CA of the file is one Zenoh trusts: with the bundle allowed it is accepted
    (before, only the first CA was tried, so the check and Zenoh disagreed); one of neither CA is refused."""
    d = _copy(ours, tmp_path / "second")
    (d / "ca.pem").write_bytes((ours / "ca.pem").read_bytes() + (foreign / "ca.pem").read_bytes())
    shutil.copy(foreign / "plant.pem", d / "plant.pem")
    shutil.copy(foreign / "plant.key", d / "plant.key")
    assert security.role_files(d, "plant", allow_ca_bundle=True, warn=lambda _m: None).role == "plant"
    third = tmp_path / "third-ca"
    security.generate(third)
    shutil.copy(third / "plant.pem", d / "plant.pem")
    shutil.copy(third / "plant.key", d / "plant.key")
    with pytest.raises(security.SecurityError, match="not signed by any of the 2 CAs"):
        security.role_files(d, "plant", allow_ca_bundle=True, warn=lambda _m: None)


@pytest.mark.slow
def test_zenoh_trusts_every_ca_of_the_file_which_is_why_a_bundle_is_refused(tmp_path, ours, foreign):
    """Measured with real sessions: a node whose ca.pem also holds a foreign CA (accepted only as told) links with a
    peer holding only a foreign-CA certificate and receives its puts; the same node with a one-CA file does not."""
    d = _copy(ours, tmp_path / "victim")
    (d / "ca.pem").write_bytes((ours / "ca.pem").read_bytes() + (foreign / "ca.pem").read_bytes())

    def node(tls_dir, port, allow_bundle):
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        security.apply(cfg, security.role_files(tls_dir, "recorder", allow_ca_bundle=allow_bundle,
                                                warn=lambda _m: None), security.load_policy())
        return zenoh.open(cfg)

    def intruder(port):
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        files = security.role_files(foreign, "plant")
        # the intruder trusts our CA too, so that it accepts the victim's certificate
        both = tmp_path / f"intruder-ca-{port}.pem"
        both.write_bytes((foreign / "ca.pem").read_bytes() + (ours / "ca.pem").read_bytes())
        security.apply(cfg, security.RoleFiles("plant", both, files.cert, files.key), security.load_policy())
        return zenoh.open(cfg)

    got: dict[str, list[bytes]] = {"bundle": [], "one CA": []}
    p1, p2 = ports(2)
    victims = {"bundle": node(d, p1, True), "one CA": node(ours, p2, None)}
    intruders = {"bundle": intruder(p1), "one CA": intruder(p2)}
    try:
        for name, v in victims.items():
            v.declare_subscriber("pide/**/state", lambda smp, name=name: got[name].append(smp.payload.to_bytes()))
        wait_until(lambda: list(intruders["bundle"].info.peers_zid()), 5, "the intruder's link through the bundle")
        time.sleep(0.5)
        for s in intruders.values():
            s.put("pide/r1/state", b"forged")
        wait_until(lambda: got["bundle"], 5, "the forged state through the bundle")
        time.sleep(0.3)
        linked = {name: bool(list(s.info.peers_zid())) for name, s in intruders.items()}
    finally:
        for s in [*intruders.values(), *victims.values()]:
            s.close()
    assert linked == {"bundle": True, "one CA": False}
    assert got == {"bundle": [b"forged"], "one CA": []}


# ----------------------------------------------------------------------------------------- owners
@pytest.mark.skipif(not ROOT, reason="needs root to give a file to another user")
@pytest.mark.parametrize("target", ["ca.pem", "plant.pem", "plant.key", "."])
@pytest.mark.slow
def test_a_tls_file_or_directory_another_user_owns_is_refused_unless_allowed(tmp_path, ours, target):
    d = _copy(ours, tmp_path / "owned")
    os.chown(d / target, 4242, -1)
    with pytest.raises(security.SecurityError) as exc:
        security.role_files(d, "plant")
    text = str(exc.value)
    assert "owned by uid 4242" in text and "--tls-allow-other-owner" in text and "\n" not in text
    warned: list[str] = []
    assert security.role_files(d, "plant", allow_other_owner=True, warn=warned.append).role == "plant"
    assert len(warned) == 1 and "owned by uid 4242" in warned[0]
    line = _one_line(pide("plant", "--run", "r1", "--tls", str(d), "--listen", "tls/127.0.0.1:0"))
    assert "owned by uid 4242" in line
    with pytest.raises(ValueError, match="owned by uid 4242"):
        SessionOptions(listen=["tls/127.0.0.1:0"], tls_dir=str(d), tls_role="plant").validate()
    SessionOptions(listen=["tls/127.0.0.1:0"], tls_dir=str(d), tls_role="plant", tls_allow_other_owner=True)\
        .validate()


def test_a_ca_linked_into_a_directory_others_can_write_is_refused(tmp_path, ours):
    """The directory of a file a link leads to counts as much as the ``--tls DIR`` itself: anyone who can write
    there can replace the CA."""
    d = _copy(ours, tmp_path / "linked")
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    shutil.move(d / "ca.pem", shared / "ca.pem")
    os.symlink(shared / "ca.pem", d / "ca.pem")
    with pytest.raises(security.SecurityError, match=f"its directory {shared} has mode 0777"):
        security.role_files(d, "plant")
    os.chmod(shared, 0o755)
    assert security.role_files(d, "plant").role == "plant"
    os.chmod(d, 0o777)   # the DIR given, where the links themselves can be replaced
    with pytest.raises(security.SecurityError, match="has mode 0777"):
        security.role_files(d, "plant")


# ----------------------------------------------------------------------------------------- what a file is
@pytest.mark.parametrize("name", ["ca.pem", "plant.pem", "plant.key"])
@pytest.mark.slow
def test_a_tls_file_linked_to_dev_zero_is_refused_at_once(tmp_path, ours, name):
    d = _copy(ours, tmp_path / "zero")
    os.remove(d / name)
    os.symlink("/dev/zero", d / name)
    t0 = time.perf_counter()
    with pytest.raises(security.SecurityError, match="is a character device, not a regular"):
        security.role_files(d, "plant")
    assert time.perf_counter() - t0 < 1.0
    line = _one_line(pide("plant", "--run", "r1", "--tls", str(d), "--listen", "tls/127.0.0.1:0"))
    assert "character device" in line


@pytest.mark.parametrize("name", ["ca.pem", "plant.key"])
@pytest.mark.slow
def test_a_tls_file_that_is_a_fifo_is_refused_and_never_blocks(tmp_path, ours, name):
    d = _copy(ours, tmp_path / "fifo")
    os.remove(d / name)
    os.mkfifo(d / name, 0o600)
    t0 = time.perf_counter()
    line = _one_line(pide("plant", "--run", "r1", "--tls", str(d), "--listen", "tls/127.0.0.1:0", timeout=20))
    assert "is a FIFO (named pipe)" in line and name in line
    assert time.perf_counter() - t0 < 15.0


def test_a_tls_file_over_the_size_limit_is_refused(tmp_path, ours):
    d = _copy(ours, tmp_path / "big")
    with open(d / "ca.pem", "ab") as f:
        f.write(b"\n" * security.MAX_TLS_FILE_BYTES)
    with pytest.raises(security.SecurityError, match="MAX_TLS_FILE_BYTES"):
        security.role_files(d, "plant")


def test_a_zenoh_config_that_is_a_fifo_is_refused_in_one_line(tmp_path):
    fifo = tmp_path / "z.json5"
    os.mkfifo(fifo)
    with pytest.raises(ValueError, match="is a FIFO"):
        SessionOptions(listen=["tcp/127.0.0.1:0"], config_file=str(fifo)).validate()
