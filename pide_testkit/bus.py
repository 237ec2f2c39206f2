"""Bus helpers of the service tests and the benchmarks: free loopback ports, node subprocesses, peer sessions.

Every test opens real Zenoh sessions in peer mode on 127.0.0.1 with explicit endpoints and
multicast scouting off (the default of :mod:`services.session`).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

from pide_cli.local import free_ports, single_threaded_env, stop_process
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


def spawn(args: list[str], log: Path, env: dict | None = None, cwd: Path | None = None) -> subprocess.Popen:
    """``python -m pide_cli ARGS`` (in ``cwd``) with stdout+stderr to ``log``."""
    fh = open(log, "wb")
    e = single_threaded_env()
    if env:
        e.update(env)
    p = subprocess.Popen([sys.executable, "-m", "pide_cli", *args], stdout=fh, stderr=subprocess.STDOUT, env=e,
                         cwd=cwd)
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


# ----------------------------------------------------------------- compose files
def compose_services(path: Path) -> dict[str, dict]:
    """service -> {"command": [...], "environment": {...}} of a compose file with one-line JSON commands."""
    out: dict[str, dict] = {}
    current, in_env = None, False
    for line in path.read_text().splitlines():
        m = re.match(r"^  ([a-z][a-z0-9_-]*):\s*$", line)
        if m:
            current, in_env = m.group(1), False
            out[current] = {"command": None, "environment": {}}
            continue
        if current is None:
            continue
        m = re.match(r"^    command: (\[.*\])\s*$", line)
        if m:
            out[current]["command"] = json.loads(m.group(1))
        in_env = line.startswith("    environment:") or (in_env and line.startswith("      "))
        m = re.match(r"^      (PIDE_[A-Z_]+): \"?([^\"]*)\"?$", line)
        if in_env and m:
            out[current]["environment"][m.group(1)] = m.group(2)
    return out


def interpolate(word: str, env: dict[str, str]) -> str:
    """Compose's ``${VAR:-default}`` and ``${VAR:?message}`` interpolation (a missing required one fails)."""

    def sub(m):
        name, op, arg = m.group(1), m.group(2), m.group(3)
        if op == ":-":
            return env.get(name) or arg
        assert env.get(name), f"{name} is required: {arg}"
        return env[name]

    return re.sub(r"\$\{(\w+)(:-|:\?)([^}]*)\}", sub, word)
