"""Helpers for the service tests: free loopback ports, node subprocesses, peer sessions.

Every test opens real Zenoh sessions in peer mode on 127.0.0.1 with explicit endpoints and
multicast scouting off (the default of :mod:`services.session`).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from services.local import free_ports, single_threaded_env, stop_process
from services.session import SessionOptions, open_session


def ports(k: int) -> list[int]:
    """``k`` distinct free TCP ports."""
    return free_ports(k)


def ep(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{port}"


def peer(listen: list[str] | None = None, connect: list[str] | None = None):
    """A Zenoh peer session on loopback."""
    return open_session(SessionOptions(listen=list(listen or []), connect=list(connect or [])))


def spawn(args: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
    """``python -m pide_cli ARGS`` with stdout+stderr to ``log``."""
    fh = open(log, "wb")
    e = single_threaded_env()
    if env:
        e.update(env)
    p = subprocess.Popen([sys.executable, "-m", "pide_cli", *args], stdout=fh, stderr=subprocess.STDOUT, env=e)
    fh.close()
    return p


def finish(p: subprocess.Popen, timeout: float = 20.0) -> int:
    """Wait for ``p``; SIGTERM then SIGKILL it if it does not exit in time. Returns the exit code."""
    return stop_process(p, timeout)


def wait_until(pred, timeout: float, what: str, step: float = 0.05):
    """Poll ``pred()`` until truthy; raise AssertionError naming ``what`` on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
