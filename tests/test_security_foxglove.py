"""Issue 25 item 4: a secure run stays secure in its views. The Foxglove SDK's WebSocket server (foxglove-sdk 0.30.3)
authenticates no client (no token, no client certificate), so ``--foxglove`` with ``--tls`` is refused unless the
user accepts an unauthenticated view bound to loopback (``--foxglove-insecure-view``), acknowledged in one line."""

from __future__ import annotations

import inspect
import subprocess
import sys

import pytest

from services import security

pytest.importorskip("foxglove")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("fx") / "pki"
    security.generate(d, days=2)
    return d


def recorder(certs, tmp_path, *extra, timeout=60):
    argv = [sys.executable, "-m", "pide_cli", "recorder", "--run", "r1", "--tls", str(certs), "--listen",
            "tls/127.0.0.1:0", "--out", str(tmp_path / "r1.mcap"), *extra]
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_foxglove_with_tls_is_refused_in_one_line(certs, tmp_path):
    r = recorder(certs, tmp_path, "--foxglove", "0")
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "unauthenticated WebSocket" in lines[0] and "--foxglove-insecure-view" in lines[0]
    assert not (tmp_path / "r1.mcap").exists()


@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.1", "::"])
@pytest.mark.slow
def test_the_insecure_view_must_bind_to_loopback(certs, tmp_path, host):
    r = recorder(certs, tmp_path, "--foxglove", "0", "--foxglove-insecure-view", "--foxglove-host", host)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "must bind to loopback" in lines[0], r.stderr


@pytest.mark.slow
def test_the_insecure_view_on_loopback_starts_with_one_warning_line(certs, tmp_path):
    r = recorder(certs, tmp_path, "--foxglove", "0", "--foxglove-insecure-view", "--max-duration", "1")
    assert r.returncode == 0, r.stderr
    warnings = [ln for ln in r.stderr.splitlines() if "--foxglove-insecure-view" in ln]
    assert len(warnings) == 1 and "without a certificate" in warnings[0]
    assert "live view on ws://127.0.0.1:" in r.stderr


def test_the_sdk_server_takes_no_token_or_client_certificate():
    """What docs/SECURITY.md says, checked against the installed SDK: ``start_server`` has no parameter that
    authenticates a client (only ``tls_cert`` / ``tls_key`` for the server's own ``wss://``)."""
    import foxglove

    params = set(inspect.signature(foxglove.start_server).parameters)
    assert not {p for p in params if any(w in p for w in ("token", "auth", "password", "client_ca", "verify"))}
    assert {"tls_cert", "tls_key"} <= params


@pytest.mark.slow
def test_pide_up_secure_with_foxglove_is_refused_before_any_node_starts(tmp_path):
    """`pide up --secure --foxglove`: one line, exit 2, and nothing started (no certificates, no node log, no MCAP);
    `--foxglove-insecure-view` without `--foxglove` is a mistake too."""
    out = tmp_path / "runs"
    for extra, word in ((["--secure", "--foxglove"], "unauthenticated WebSocket"),
                        (["--foxglove-insecure-view"], "needs --foxglove")):
        r = subprocess.run([sys.executable, "-m", "pide_cli", "up", *extra, "--out", str(out)], capture_output=True,
                           text=True, timeout=60)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and word in lines[0], r.stderr
        assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())
