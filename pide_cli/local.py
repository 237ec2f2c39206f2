"""Nodes as local processes on loopback: free ports, child environments, orderly stops.

Used by ``pide up``, ``pide bench``, the test kit and the tests; nothing here opens a Zenoh session.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable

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


def wait_while_progressing(proc: subprocess.Popen, progress: Callable[[], int], stall_s: float,
                           limit_s: float) -> int:
    """Wait for ``proc`` to exit for as long as ``progress()`` (e.g. the bytes it has written) keeps growing; once it
    has not grown for ``stall_s`` seconds, or ``limit_s`` seconds have passed, SIGTERM it, then SIGKILL it 5 s later.

    For a node that finishes its work after the others (the recorder drains its queue and closes its file): a slow
    one that still writes is waited for, a stuck one is not. Returns the exit code.
    """
    start = last_change = time.monotonic()
    seen = progress()
    while True:
        try:
            return proc.wait(timeout=0.25)
        except subprocess.TimeoutExpired:
            pass
        now = time.monotonic()
        got = progress()
        if got != seen:
            seen, last_change = got, now
        if now - last_change > stall_s or now - start > limit_s:
            return stop_process(proc, 0)


def lift_idle(pid: int) -> int:
    """Move every thread of process ``pid`` that runs at ``SCHED_IDLE`` back to ``SCHED_OTHER`` (its niceness
    kept): for a recorder that yielded the CPU to a realtime loop that has ended. Linux lets only a process with
    ``CAP_SYS_NICE`` (or a raised ``RLIMIT_NICE``) leave ``SCHED_IDLE``; elsewhere this does nothing.

    Returns the number of threads moved.
    """
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except (OSError, ValueError):
        return 0
    moved = 0
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) == os.SCHED_IDLE:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                moved += 1
        except PermissionError:
            return moved      # not permitted: no other thread will be either
        except (OSError, AttributeError):
            continue          # a thread that exited meanwhile; no sched_* on this platform
    return moved
