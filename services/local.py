"""Nodes as local processes on loopback: free ports, child environments, orderly stops.

Used by ``pide up``, ``pide bench`` and the tests; nothing here opens a Zenoh session.
"""

from __future__ import annotations

import argparse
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


#: the options that name an input file or text (the line of an error that cannot name its file itself names them)
INPUT_OPTIONS = ("scenario", "mcap", "data", "checkpoint", "shadow_checkpoint", "zenoh_config", "tls_acl")


def input_options(args: argparse.Namespace) -> list[str]:
    """``--opt value`` of each input option given in ``args`` (:data:`INPUT_OPTIONS`)."""
    return [f"--{k.replace('_', '-')} {v}" for k, v in sorted(vars(args).items())
            if k in INPUT_OPTIONS and v not in (None, "")]


def error_line(exc: BaseException, args: argparse.Namespace | None = None) -> str:
    """The one line of a bad-input error; a text that is not UTF-8 names the input it came from."""
    if isinstance(exc, UnicodeDecodeError):
        inputs = input_options(args) if args is not None else []
        where = " or ".join(inputs) if inputs else "an input"
        return (f"{where}: not UTF-8 text ({exc.encoding} cannot decode byte 0x{exc.object[exc.start]:02x} "
                f"at position {exc.start}: {exc.reason})")
    return " ".join(str(exc).split()) or type(exc).__name__
