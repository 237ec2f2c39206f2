"""pide across three hosts made of Linux network namespaces: the deployment of deploy/*.yml, for real links.

    sudo .venv/bin/python deploy/netns/multihost.py                      # plain, then secure; figures on stdout
    sudo .venv/bin/python deploy/netns/multihost.py --modes plain --seconds 60 --json out.json

The hosts (namespaces ``pide<pid>a``, ``b``, ``c``) and their links (veth pairs, one /24 each)::

    a: plants host          b: controllers host            c: recorder host
    plant (client)          replica (client)               replica, recorder (clients)
      |                       |                              |
    router a  <--- veth 10.201.1.0/24 --- relay b <-- router b
    (listens)  <--- veth 10.201.2.0/24 --- relay c <-- router c

Each host runs a ``pide router``; the nodes are clients of their own host's router (as in deploy/*.yml).
Routers b and c connect to router a through a relay on their own host (deploy/netns/relay.py) that delays
every byte by ``--delay-ms`` +- ``--jitter-ms`` each way: the links are slower than loopback, as between
machines (this kernel has no netem). Secure mode: every router and node with ``--tls`` (one certificate
set, a role each; the routers hold the ``router`` role) and TLS through the relays.

What is measured, for each mode:

1. ``link``: the round trip of 64-byte TCP messages from host b to host a, straight over the veth and
   through the relay (deploy/netns/echo.py): what the link adds.
2. ``clean``: one realtime run at ``--rate`` Hz for ``--seconds``, the replicas on b and c, the
   recorder on c: deadline misses, the plant's round trips, every state recorded (lost 0).
3. ``faults``: one realtime run during which the replica that owns the run (on c) is SIGKILLed and the
   one on b takes it over, then the link a-b is cut (``ip link set ... down`` on a's side) for
   ``--cut-s`` seconds: the failover time (the kill to the first control of the other replica), the
   plant's fallback (hold, then U = 0 after ``--hold`` s) and its recovery after the cut, and the
   deadline misses outside those two windows.

Every namespace, veth and process is removed at the end, on failure or Ctrl-C too (deploy/netns/topology.py).
tests/test_netns.py runs a short version of 3 in the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(1, str(HERE.parents[1]))   # the repository, for a Python without the project installed
import topology  # noqa: E402

ROUTER_PORT = 7447
RELAY_PORT = 7500
ECHO_PORT = 7600
#: the plants host's addresses on its two links, and the controllers' and recorder's ends
ADDR = {("a", "b"): "10.201.1.1", ("b", "a"): "10.201.1.2", ("a", "c"): "10.201.2.1", ("c", "a"): "10.201.2.2"}
CONTROL_PERIOD = 0.005   # the presets' control period [time units]: T = seconds at 200 Hz


@dataclass
class Mesh:
    """The three hosts with their routers up."""

    net: topology.Topology
    hosts: dict
    tmp: Path
    proto: str
    tls: list[str]
    delay_ms: float
    jitter_ms: float
    fifo: int = 0

    def cmd(self, argv: list[str]) -> list[str]:
        """``argv`` under SCHED_FIFO at priority :attr:`fifo` (chrt), or as it is with 0."""
        return ["chrt", "-f", str(self.fifo), *argv] if self.fifo else argv

    def client(self, node: str) -> list[str]:
        """Session options of a node on any host: a client of its own host's router."""
        return ["--zenoh-mode", "client", "--connect", f"{self.proto}/127.0.0.1:{ROUTER_PORT}", *self.tls_for(node)]

    def tls_for(self, role: str) -> list[str]:
        return [*self.tls, "--tls-role", role] if self.tls else []


def _env() -> dict:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(v, "1")
    return env


def _pide(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "pide_cli", *args]


def _wait_log(path: Path, text: str, timeout: float, proc=None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        if proc is not None and proc.poll() is not None:
            break
        time.sleep(0.05)
    tail = path.read_text(errors="replace")[-1500:] if path.exists() else "(no log)"
    raise RuntimeError(f"timed out after {timeout} s waiting for {text!r} in {path.name}:\n{tail}")


def start_mesh(net: topology.Topology, tmp: Path, secure: bool, delay_ms: float, jitter_ms: float,
               fifo: int = 0) -> Mesh:
    """Hosts a, b, c, their links, relays and routers (each router listening, b and c connecting to a)."""
    hosts = {x: net.host(x) for x in "abc"}
    net.link(hosts["a"], hosts["b"], ADDR["a", "b"], ADDR["b", "a"])
    net.link(hosts["a"], hosts["c"], ADDR["a", "c"], ADDR["c", "a"])
    tls: list[str] = []
    if secure:
        from services import security

        certs = tmp / "certs"
        security.generate(certs, ["router"])
        tls = ["--tls", str(certs)]
    proto = "tls" if secure else "tcp"
    mesh = Mesh(net, hosts, tmp, proto, tls, delay_ms, jitter_ms, fifo)
    env = _env()
    routers = [("a", ["--listen", f"{proto}/0.0.0.0:{ROUTER_PORT}"])]
    relays = []
    for x in "bc":
        relay = [sys.executable, str(HERE / "relay.py"), "--listen", f"127.0.0.1:{RELAY_PORT}",
                 "--to", f"{ADDR['a', x]}:{ROUTER_PORT}", "--delay-ms", str(delay_ms), "--jitter-ms", str(jitter_ms)]
        relays.append((x, net.spawn(hosts[x], mesh.cmd(relay), tmp / f"relay-{x}.log", env)))
        routers.append((x, ["--listen", f"{proto}/127.0.0.1:{ROUTER_PORT}",
                            "--connect", f"{proto}/127.0.0.1:{RELAY_PORT}"]))
    procs = []
    for x, args in routers:   # (routers b and c retry until their relay, and router a behind it, accept)
        procs.append((x, net.spawn(hosts[x], mesh.cmd(_pide(["router", *args, *mesh.tls_for("router")])),
                                   tmp / f"router-{x}.log", env)))
    for x, p in relays:
        _wait_log(tmp / f"relay-{x}.log", "relay:", 30, p)
    for x, p in procs:
        _wait_log(tmp / f"router-{x}.log", "routing on", 60, p)
    return mesh


def link_rtt(mesh: Mesh, count: int = 500) -> dict:
    """TCP round trips [ms] from host b to host a: straight over the veth, and through a second relay like b's."""
    net, a, b = mesh.net, mesh.hosts["a"], mesh.hosts["b"]
    env = _env()
    echo = net.spawn(a, [sys.executable, str(HERE / "echo.py"), "serve", f"0.0.0.0:{ECHO_PORT}"],
                     mesh.tmp / "echo.log", env)
    _wait_log(mesh.tmp / "echo.log", "echo: serving", 30, echo)
    relay_log = mesh.tmp / "relay-echo.log"
    relay = net.spawn(b, [sys.executable, str(HERE / "relay.py"), "--listen", f"127.0.0.1:{RELAY_PORT + 1}",
                          "--to", f"{ADDR['a', 'b']}:{ECHO_PORT}",
                          "--delay-ms", str(mesh.delay_ms), "--jitter-ms", str(mesh.jitter_ms)], relay_log, env)
    _wait_log(relay_log, "relay:", 30, relay)
    out = {}
    for name, target in (("direct", f"{ADDR['a', 'b']}:{ECHO_PORT}"), ("relay", f"127.0.0.1:{RELAY_PORT + 1}")):
        log = mesh.tmp / f"probe-{name}.log"
        p = net.spawn(b, [sys.executable, str(HERE / "echo.py"), "probe", target, "--count", str(count)], log, env)
        p.wait(timeout=120)
        out[name] = json.loads(log.read_text().strip().splitlines()[-1])
    net.stop(relay)
    net.stop(echo)
    out["added_p50_ms"] = out["relay"]["p50_ms"] - out["direct"]["p50_ms"]
    return out


def replica_names(run: str) -> tuple[str, str]:
    """Replica names for hosts b and c such that c's owns ``run`` (so killing it moves the run to b)."""
    from controller.replicas import owner

    for i in range(100):
        names = (f"b{i}", f"c{i}")
        if owner(set(names), run) == names[1]:
            return names
    raise RuntimeError("no replica names found")   # rendezvous weights make this practically impossible


def run_once(mesh: Mesh, run: str, seconds: float, rate: float, hold: float, faults: bool,
             kill_at: float = 2.0, cut_at: float = 4.5, cut_s: float = 2.0) -> dict:
    """One realtime run across the hosts; with ``faults`` the owner replica is killed and the link a-b cut."""
    net, h, tmp = mesh.net, mesh.hosts, mesh.tmp
    env = _env()
    from services.keys import file_stem

    tag = file_stem(run)   # the recorder's file of the run is <tag>.mcap
    name_b, name_c = replica_names(run)
    group = tag.replace(".", "-")
    pattern = run.rsplit("/", 1)[0] + "/*"
    rep = {}
    for x, name in (("b", name_b), ("c", name_c)):
        argv = _pide(["controller", "--runs", pattern, "--replica", name, "--replica-group", group,
                      *mesh.client("controller")])
        rep[x] = net.spawn(h[x], mesh.cmd(argv), tmp / f"{tag}-replica-{x}.log", env)
    rec = net.spawn(h["c"], mesh.cmd(_pide(["recorder", "--run", run, "--out", str(tmp) + "/", "--exit-on-end",
                                            *mesh.client("recorder")])), tmp / f"{tag}-recorder.log", env)
    T = seconds * rate * CONTROL_PERIOD
    plant_log = tmp / f"{tag}-plant.log"
    argv = _pide(["plant", "--run", run, "--mode", "realtime", "--rate", str(rate), "--T", str(T), "--hold", str(hold),
                  "--miss-budget", "100",   # the misses are measured here (miss_pct), not judged by the plant
                  "--wait-for", "controller,recorder", "--wait-timeout", "60", "--json", *mesh.client("plant")])
    plant = net.spawn(h["a"], mesh.cmd(argv), plant_log, env)
    _wait_log(plant_log, "mode=realtime", 90, plant)
    t_start = time.time()
    marks: dict[str, float] = {}
    if faults:
        time.sleep(max(0.0, t_start + kill_at - time.time()))
        rep["c"].kill()
        marks["kill"] = time.time()
        time.sleep(max(0.0, t_start + cut_at - time.time()))
        net.set_link(h["a"], h["b"], up=False)
        marks["cut"] = time.time()
        time.sleep(cut_s)
        net.set_link(h["a"], h["b"], up=True)
        marks["up"] = time.time()
    code = plant.wait(timeout=seconds + 120)
    for p in rep.values():   # servers: SIGTERM ends them (both at once); their end summaries let the recorder finish
        if p.poll() is None:
            p.terminate()
    for p in rep.values():
        net.stop(p)
    rec_code = rec.wait(timeout=60)
    summary = json.loads(plant_log.read_text().strip().splitlines()[-1])
    return analyse(tmp / f"{tag}.mcap", run, summary, code, rec_code, marks, rate, hold)


def analyse(path: Path, run: str, summary: dict, code: int, rec_code: int, marks: dict, rate: float,
            hold: float) -> dict:
    """Figures of one run from its recording and the plant's summary (wall times of the faults in ``marks``)."""
    from recorder.mcapfile import read_run
    from services import keys, schema

    log = read_run(path)
    states = log.states()
    controls = {c.seq: c for c in log.controls()}
    counts = json.loads(log.metadata["pide.recorder"]["counts"])
    events = [schema.decode_event(r.data) for r in log.of_kind("event")]
    K = summary["steps"]
    # state k carries the U applied over the period before it: the answer to state k - 1 when it came in time
    on_time = {s.seq - 1: s.seq - 1 in controls and s.u_applied == controls[s.seq - 1].u for s in states if s.seq}
    t_of = {s.seq: s.send_wall_ns / 1e9 for s in states}
    out = {
        "plant_exit": code, "recorder_exit": rec_code, "status": summary["status"], "steps": K,
        "states_recorded": len(states), "states_seqs_complete": [s.seq for s in states] == list(range(K + 1)),
        "lost_states": counts["lost"].get(keys.state(run)), "recording_complete": log.complete,
        "deadline_misses": summary["deadline_misses"], "miss_pct": 100.0 * summary["deadline_misses"] / max(K, 1),
        "rtt_p50_ms": summary["rtt_us"]["p50"] / 1e3, "rtt_p99_ms": summary["rtt_us"]["p99"] / 1e3,
        "fallbacks": summary["fallbacks"],
    }
    if marks:
        after_kill = sorted(c.send_wall_ns / 1e9 for c in controls.values() if c.send_wall_ns / 1e9 > marks["kill"])
        out["failover_s"] = after_kill[0] - marks["kill"] if after_kill else None
        takeover = [e for e in events if e.kind == "replica_takeover"]
        out["takeover_event_s"] = takeover[0].send_wall_ns / 1e9 - marks["kill"] if takeover else None
        ev = {k: [e.send_wall_ns / 1e9 for e in events if e.kind == k and e.node == "plant"]
              for k in ("fallback_hold", "fallback_zero", "recovered")}
        out["cut_fallback_zero_s"] = next((t - marks["cut"] for t in ev["fallback_zero"] if t > marks["cut"]), None)
        out["recovered_after_up_s"] = next((t - marks["up"] for t in ev["recovered"] if t > marks["up"]), None)
        # deadline misses outside the two fault windows: the kill to 1 s after it, the cut to 2 s after the link is up
        windows = [(marks["kill"], marks["kill"] + 1.0), (marks["cut"], marks["up"] + 2.0)]
        outside = [k for k in on_time if not any(a <= t_of.get(k, 0) <= b for a, b in windows)]
        out["steps_outside_faults"] = len(outside)
        out["misses_outside_faults"] = sum(1 for k in outside if not on_time[k])
        out["answered_outside_faults"] = sum(1 for k in outside if k in controls)
        inside = [k for k in on_time if k not in set(outside)]
        out["misses_in_fault_windows"] = sum(1 for k in inside if not on_time[k])
    else:
        out["misses_by_applied_u"] = sum(1 for v in on_time.values() if not v)
        out["answered"] = sum(1 for k in on_time if k in controls)
    return out


def measure(modes: list[str], seconds: float, fault_seconds: float, rate: float, hold: float, delay_ms: float,
            jitter_ms: float, cut_s: float, tmp_root: Path, fifo: int = 0) -> dict:
    """Every figure of the module docstring, for each mode."""
    results = {"machine": {"cpus": os.cpu_count(), "kernel": platform.release(),
                           "loadavg_start": os.getloadavg()[0]},
               "settings": {"rate_hz": rate, "seconds": seconds, "fault_seconds": fault_seconds, "hold_s": hold,
                            "delay_ms": delay_ms, "jitter_ms": jitter_ms, "cut_s": cut_s, "fifo": fifo}}
    for mode in modes:
        tmp = tmp_root / mode
        tmp.mkdir(parents=True, exist_ok=True)
        with topology.Topology() as net:
            mesh = start_mesh(net, tmp, mode == "secure", delay_ms, jitter_ms, fifo)
            r = {"link": link_rtt(mesh)}
            r["clean"] = run_once(mesh, f"net/{mode}-clean", seconds, rate, hold, faults=False)
            r["faults"] = run_once(mesh, f"net/{mode}-faults", fault_seconds, rate, hold, faults=True, cut_s=cut_s)
        results[mode] = r
        print(f"{mode}: {json.dumps(r)}", file=sys.stderr, flush=True)
    results["machine"]["loadavg_end"] = os.getloadavg()[0]
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--modes", default="plain,secure", help="plain, secure or both (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=30.0, help="the clean run [s] (default: %(default)s)")
    p.add_argument("--fault-seconds", type=float, default=12.0, help="the run with faults [s] (default: %(default)s)")
    p.add_argument("--rate", type=float, default=200.0, help="control rate [Hz] (default: %(default)s)")
    p.add_argument("--hold", type=float, default=0.25, help="the plant's hold [s] (default: %(default)s)")
    p.add_argument("--delay-ms", type=float, default=1.0, help="one-way delay of each link [ms] (default: 1)")
    p.add_argument("--jitter-ms", type=float, default=0.2, help="its standard deviation [ms] (default: 0.2)")
    p.add_argument("--cut-s", type=float, default=2.0, help="how long the link a-b is cut [s] (default: 2)")
    p.add_argument("--fifo", type=int, default=0, metavar="PRIO",
                   help="run every router, relay and node under SCHED_FIFO at PRIO (chrt; default: 0, off)")
    p.add_argument("--out", default=None, help="keep logs and recordings in this directory (default: a temporary one)")
    p.add_argument("--json", default=None, metavar="FILE", help="write the figures as JSON to FILE")
    a = p.parse_args(argv)
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    if not modes or any(m not in ("plain", "secure") for m in modes):
        print(f"multihost: --modes must name plain and/or secure, got {a.modes!r}", file=sys.stderr)
        return 2
    why = topology.available()
    if why:
        print(f"multihost: {why}", file=sys.stderr)
        return 2
    import tempfile

    tmp_root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="pide-multihost-"))
    if not 0 <= a.fifo <= 99:
        print(f"multihost: --fifo must be 0 (off) or a priority 1..99, got {a.fifo}", file=sys.stderr)
        return 2
    results = measure(modes, a.seconds, a.fault_seconds, a.rate, a.hold, a.delay_ms, a.jitter_ms, a.cut_s, tmp_root,
                      a.fifo)
    text = json.dumps(results, indent=1)
    if a.json:
        Path(a.json).write_text(text + "\n")
    print(text)
    print(f"logs and recordings: {tmp_root}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
