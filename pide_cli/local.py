"""Nodes as local processes on loopback: free ports, child environments, orderly stops.

Used by ``pide up``, ``pide bench``, the test kit and the tests; nothing here opens a Zenoh session.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

#: BLAS/OpenMP pool sizes pinned to 1 for latency-bound commands: each step is one small
#: matrix-vector product, where worker threads only add wake-up time (measured: controller compute
#: p90 7 ms instead of 54 us at n = 100 on 2 cores).
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

#: how a node process is started: ``[*NODE_COMMAND, "<verb>", ...]``
NODE_COMMAND = (sys.executable, "-m", "pide_cli")


def single_threaded_env(env: dict | None = None) -> dict:
    """``env`` (default: this process's environment) with single-threaded BLAS/OpenMP unless set.

    :func:`pide_cli.main.limit_math_threads` does the same for a command started directly.
    """
    out = dict(os.environ if env is None else env)
    for v in THREAD_VARS:
        out.setdefault(v, "1")
    out.setdefault("PYTHONUNBUFFERED", "1")
    return out


def free_ports(k: int) -> list[int]:
    """``k`` distinct free TCP ports on 127.0.0.1 (all bound at once, so they differ)."""
    socks, ports = [], []
    for _ in range(k):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def stop_process(proc: subprocess.Popen, grace: float) -> int:
    """Wait ``grace`` s for ``proc`` to exit, then SIGTERM, then (5 s later) SIGKILL; return the exit code."""
    try:
        return proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()
