"""CPU per state of the plant and the controller processes, against a bare Zenoh ping-pong, for any checkout.

Usage::

    python benchmarks/cpu_per_state.py [--repo PATH ...] [--n 20] [--short 4] [--long 16] [--pairs 3] [--json F]

For each repository (default: this one) it runs ``pide plant`` and ``pide controller`` as two processes in
lockstep on loopback (explicit endpoints, multicast off) twice, with horizons ``--short`` and ``--long``
(paper-d2, control period 0.005: 800 and 3200 states by default), and reads each process's own CPU time
(user + system, all threads, Zenoh's included) from ``os.wait4`` when it exits. The difference between the
two runs divided by the difference in states is the CPU per state with start-up (imports, session, gain
build) cancelled out. Repositories are measured alternately, ``--pairs`` times, so a change of load hits
both alike; the median of the pairs is reported. The floor is measured the same way in the same passes: two
bare zenoh-python processes (no pide code), a ping of the State's size answered by a pong of the Control's
size, with the nodes' session and publisher settings. A checkout is run from its own tree (``PYTHONPATH``), so
an older commit (``git worktree add /tmp/old COMMIT``) is measured with the same method and interpreter.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
CONTROL_PERIOD = 0.005   # paper-d2

#: the floor: two bare zenoh-python processes, a ping of the State's size answered by a pong of the Control's
#: size, ``count`` times, with the sessions and publishers the nodes use (peer, loopback, express puts)
RAW = r"""
import sys, threading, time, zenoh
role, port, count, size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
conf = zenoh.Config()
conf.insert_json5("scouting/multicast/enabled", "false")
ep = f'["tcp/127.0.0.1:{port}"]'
conf.insert_json5("listen/endpoints" if role == "pong" else "connect/endpoints", ep)
s = zenoh.open(conf)
out, inp = ("raw/pong", "raw/ping") if role == "pong" else ("raw/ping", "raw/pong")
pub = s.declare_publisher(out, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
payload = bytes(size)
got = threading.Semaphore(0)
done = threading.Event()
def on(smp):
    if role == "pong":
        if len(smp.payload) == 1:
            done.set()
        else:
            pub.put(payload)
    else:
        got.release()
sub = s.declare_subscriber(inp, zenoh.handlers.Callback(on, indirect=False))
if role == "pong":
    done.wait(300)
else:
    deadline = time.monotonic() + 30
    while not got.acquire(timeout=0.1):          # until the pong is there
        pub.put(payload)
        if time.monotonic() > deadline:
            sys.exit("no pong")
    while got.acquire(timeout=0.05):
        pass
    for _ in range(count):
        pub.put(payload)
        if not got.acquire(timeout=5):
            sys.exit("a pong was lost")
    pub.put(b"x")
    time.sleep(0.2)
s.close()
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(repo: Path, args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(repo), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               MKL_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", "pide_cli", *args], cwd=repo, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _cpu_s(p: subprocess.Popen, timeout: float) -> float:
    """Wait for ``p`` (bounded) and return its user + system CPU seconds; raise if it failed."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        pid, status, ru = os.wait4(p.pid, os.WNOHANG)
        if pid:
            p.returncode = os.waitstatus_to_exitcode(status)
            if p.returncode != 0:
                err = p.stderr.read().decode(errors="replace") if p.stderr else ""
                raise RuntimeError(f"{p.args[3:5]} exited {p.returncode}: {err[-500:]}")
            return ru.ru_utime + ru.ru_stime
        time.sleep(0.02)
    p.kill()
    p.wait()
    raise RuntimeError(f"{p.args[3:5]} did not finish within {timeout} s")


def one_run(repo: Path, n: int, T: float) -> dict:
    """One lockstep run of horizon ``T``: the CPU seconds of each process and the number of states."""
    pc, pp = _free_port(), _free_port()
    ctl = _spawn(repo, ["controller", "--run", "cpu", "--listen", f"tcp/127.0.0.1:{pc}", "--exit-on-end"])
    time.sleep(0.5)
    plant = _spawn(repo, ["plant", "--run", "cpu", "--scenario", "paper-d2", "--n", str(n), "--T", str(T),
                          "--listen", f"tcp/127.0.0.1:{pp}", "--connect", f"tcp/127.0.0.1:{pc}"])
    try:
        cpu_plant = _cpu_s(plant, 300)
        cpu_ctl = _cpu_s(ctl, 60)
    finally:
        for p in (plant, ctl):
            if p.returncode is None and p.poll() is None:
                p.kill()
                p.wait()
    return {"plant_s": cpu_plant, "controller_s": cpu_ctl, "states": int(round(T / CONTROL_PERIOD))}


def raw_run(count: int, ping_bytes: int, pong_bytes: int) -> dict:
    """One bare ping-pong of ``count`` round trips: the CPU seconds of each process."""
    port = _free_port()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    pong = subprocess.Popen([sys.executable, "-c", RAW, "pong", str(port), str(count), str(pong_bytes)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(0.5)
    ping = subprocess.Popen([sys.executable, "-c", RAW, "ping", str(port), str(count), str(ping_bytes)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        return {"plant_s": _cpu_s(ping, 300), "controller_s": _cpu_s(pong, 60), "states": count}
    finally:
        for p in (ping, pong):
            if p.returncode is None and p.poll() is None:
                p.kill()
                p.wait()


def raw_per_state(short: int, long: int, ping_bytes: int, pong_bytes: int) -> dict:
    a, b = raw_run(short, ping_bytes, pong_bytes), raw_run(long, ping_bytes, pong_bytes)
    d = long - short
    return {"plant_us": 1e6 * (b["plant_s"] - a["plant_s"]) / d,
            "controller_us": 1e6 * (b["controller_s"] - a["controller_s"]) / d}


def per_state(repo: Path, n: int, short: float, long: float) -> dict:
    a, b = one_run(repo, n, short), one_run(repo, n, long)
    d = b["states"] - a["states"]
    return {"plant_us": 1e6 * (b["plant_s"] - a["plant_s"]) / d,
            "controller_us": 1e6 * (b["controller_s"] - a["controller_s"]) / d}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", nargs="+", type=Path, default=[HERE], help="checkouts to measure (default: this one)")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--short", type=float, default=4.0, help="horizon of the short run (default: %(default)s)")
    ap.add_argument("--long", type=float, default=16.0, help="horizon of the long run (default: %(default)s)")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--ping-bytes", type=int, default=3957, help="raw floor: ping size (default: the n = 20 "
                    "grid State, %(default)s B)")
    ap.add_argument("--pong-bytes", type=int, default=120, help="raw floor: pong size (default: %(default)s B)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if not args.long > args.short > 0:
        print("cpu_per_state: need --long > --short > 0", file=sys.stderr)
        return 2
    samples: dict[str, list[dict]] = {str(r): [] for r in args.repo}
    samples["raw zenoh ping-pong"] = []
    k_short, k_long = int(round(args.short / CONTROL_PERIOD)), int(round(args.long / CONTROL_PERIOD))
    for i in range(args.pairs):
        s = raw_per_state(k_short, k_long, args.ping_bytes, args.pong_bytes)
        samples["raw zenoh ping-pong"].append(s)
        print(f"pass {i + 1} raw: ping {s['plant_us']:.0f} us/message, pong {s['controller_us']:.0f} us/message",
              flush=True)
        for repo in args.repo:
            s = per_state(repo.resolve(), args.n, args.short, args.long)
            samples[str(repo)].append(s)
            print(f"pass {i + 1} {repo}: plant {s['plant_us']:.0f} us/state, controller {s['controller_us']:.0f} "
                  f"us/state", flush=True)
    out = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load": os.getloadavg()[0]},
           "n": args.n, "short": args.short, "long": args.long, "results": {}}
    for repo, ss in samples.items():
        med = {k: statistics.median(s[k] for s in ss) for k in ("plant_us", "controller_us")}
        out["results"][repo] = {"median": med, "passes": ss}
        print(f"{repo}: median plant {med['plant_us']:.0f} us/state, controller {med['controller_us']:.0f} us/state")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
