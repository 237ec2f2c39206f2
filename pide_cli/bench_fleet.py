"""``pide bench fleet`` and ``pide bench failover``: a fleet of plants against controller processes.

fleet
    N plants (:class:`plant_sim.fleet.FleetNode`, in this process) at ``--rate`` Hz for ``--seconds``
    against one ``pide controller --runs`` process (or ``--replicas 2``), on loopback in peer mode.
    Reports the round trip over all plants (p50, p99, p99.9, max), states, deadline misses and lost
    controls (the controller's published counts against the plants' received counts).
failover
    Two Zenoh routers connected to each other (``pide router``), the fleet in client mode on the
    first, two controller replicas in client mode on the second; replica ``a`` is SIGKILLed halfway.
    Reports how long the runs it served went unanswered (``failover_s``: kill to the first control
    of every moved run, the largest), the plants' deadline misses in the 2 s after the kill and the
    number of runs moved.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import threading
import time
from collections import defaultdict

from controller.backends import available
from controller.replicas import owner
from pide_cli.local import NODE_COMMAND, free_ports, single_threaded_env, stop_process
from plant_sim.fleet import FleetNode, fleet_scenarios
from services import keys, runtime
from services.session import SessionOptions, open_session

#: the fleet waits this long for its controllers (their start-up, then a kernel solve per delay) [s]
CONTROLLER_WAIT_S = 120.0


def add_fleet_args(p: argparse.ArgumentParser, plants: int, rate: float, seconds: float) -> None:
    """Options shared by both benchmarks."""
    p.add_argument("--plants", type=int, default=plants, help="number of plants (default: %(default)s)")
    p.add_argument("--rate", type=float, default=rate, help="rate of every plant [Hz] (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=seconds, help="wall seconds of the run (default: %(default)s)")
    p.add_argument("--backend", default="exact",
                   help=f"controller backend: {', '.join(available())} (default: %(default)s)")
    p.add_argument("--family", choices=("D1", "D2", "both"), default="both",
                   help="delay family of the plants (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the plants (default: %(default)s)")
    p.add_argument("--hold", type=float, default=0.25, help="fallback hold of every plant [s] (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def _controller(run_pattern: str, backend: str, listen: str, connect: list[str], mode: str = "peer",
                replica: str | None = None, log=None) -> subprocess.Popen:
    cmd = [*NODE_COMMAND, "controller", "--runs", run_pattern, "--backend", backend, "--exit-on-end",
           "--zenoh-mode", mode]
    if listen:
        cmd += ["--listen", listen]
    for c in connect:
        cmd += ["--connect", c]
    if replica:
        cmd += ["--replica", replica]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log or subprocess.DEVNULL,
                            env=single_threaded_env())


def _steps_scenarios(args, seconds: float):
    steps = max(1, int(round(seconds * args.rate)))
    base = fleet_scenarios(args.plants, args.seed, args.family)
    # every plant runs `steps` control periods, whatever its family's period
    return [sc.with_overrides(T=round(steps * sc.control_period, 12)) for sc in base]


def _result(res, extra: dict) -> dict:
    s = res.summary
    r = s["rtt_us"]
    return {"status": res.status.value, "plants": s["plants"], "rate_hz": s["rate_hz"], "wall_s": s["wall_s"],
            "states": s["states"], "states_per_s": s["states"] / s["wall_s"] if s["wall_s"] else 0.0,
            "rtt_us": {k: r.get(k) for k in ("p50", "p99", "p99.9", "max", "count")},
            "deadline_misses": s["deadline_misses"], "miss_rate": s["deadline_misses"] / max(1, s["steps"]),
            "lost": s["lost"], "overruns": s["overruns"], "controls_published": s["controls_published"],
            "controls_received": s["controls_received"],
            "runs_with_controller_summary": s["runs_with_controller_summary"], **extra}


def fleet(args) -> dict:
    """One fleet run against ``--replicas`` controller processes (peer mode, loopback)."""
    prefix = f"bench{int(time.time() * 1000) % 10**9}"
    ports = free_ports(1 + args.replicas)
    ctl_eps = [f"tcp/127.0.0.1:{p}" for p in ports[1:]]
    names = [None] if args.replicas == 1 else [chr(ord("a") + i) for i in range(args.replicas)]
    log = runtime.setup_logging("bench-fleet", level="WARNING")
    ctls: list[subprocess.Popen] = []
    try:   # all or nothing: whatever fails after the first controller started stops the ones started
        for i, (ep, nm) in enumerate(zip(ctl_eps, names, strict=True)):
            ctls.append(_controller(f"{prefix}/*", args.backend, ep, ctl_eps[:i], replica=nm))
        with FleetNode(open_session(SessionOptions(listen=[f"tcp/127.0.0.1:{ports[0]}"], connect=ctl_eps)),
                       _steps_scenarios(args, args.seconds), prefix, args.rate, args.hold, log=log) as node:
            node.start()
            missing = node.wait_for_controllers(CONTROLLER_WAIT_S)
            if missing:
                raise RuntimeError(f"no controller served {len(missing)} runs within {CONTROLLER_WAIT_S} s")
            res = node.serve()
    finally:
        for c in ctls:
            stop_process(c, 20)
    return _result(res, {"backend": args.backend, "replicas": args.replicas})


def failover(args) -> dict:
    """Fleet on router A, replicas a and b on router B; SIGKILL a halfway; see the module docstring."""
    prefix = f"failover{int(time.time() * 1000) % 10**9}"
    p_ra, p_rb = free_ports(2)
    ra, rb = f"tcp/127.0.0.1:{p_ra}", f"tcp/127.0.0.1:{p_rb}"
    env = single_threaded_env()
    scenarios = _steps_scenarios(args, args.seconds)
    log = runtime.setup_logging("bench-failover", level="WARNING")
    seen: dict[str, list[float]] = defaultdict(list)
    lock = threading.Lock()
    t: dict[str, float] = {}
    routers: list[subprocess.Popen] = []
    ctl: dict[str, subprocess.Popen] = {}
    try:   # all or nothing: a router that does not listen, a controller that fails, stops everything started
        routers.append(subprocess.Popen([*NODE_COMMAND, "router", "--listen", ra], stderr=subprocess.DEVNULL,
                                        env=env))
        routers.append(subprocess.Popen([*NODE_COMMAND, "router", "--listen", rb, "--connect", ra],
                                        stderr=subprocess.DEVNULL, env=env))
        for port in (p_ra, p_rb):   # a Zenoh client fails at once without its router: wait until both listen
            _wait_listening(port, 30.0)
        for nm in ("a", "b"):
            ctl[nm] = _controller(f"{prefix}/*", args.backend, "", [rb], mode="client", replica=nm)
        with FleetNode(open_session(SessionOptions(mode="client", connect=[ra])), scenarios, prefix, args.rate,
                       args.hold, log=log) as node:

            def on_control(smp):
                run = keys.parse(str(smp.key_expr))[0]
                with lock:
                    seen[run].append(time.monotonic())

            node.subscribe(keys.control(f"{prefix}/*"), on_control, "bench control tap")
            node.start()
            missing = node.wait_for_controllers(CONTROLLER_WAIT_S)
            if missing:
                raise RuntimeError(f"no controller served {len(missing)} runs within {CONTROLLER_WAIT_S} s")
            moved = [r.run for r in node.runs if owner({"a", "b"}, r.run) == "a"]

            def kill_halfway():
                time.sleep(args.seconds / 2)
                t["misses_before"] = sum(r.deadline_misses for r in node.runs)
                ctl["a"].send_signal(signal.SIGKILL)
                t["kill"] = time.monotonic()
                time.sleep(2.0)
                t["misses_after"] = sum(r.deadline_misses for r in node.runs)

            th = threading.Thread(target=kill_halfway, daemon=True)
            th.start()
            res = node.serve()
            th.join(timeout=10)
    finally:
        for p in (*ctl.values(), *routers):
            stop_process(p, 10)
    with lock:
        gaps = []
        for run in moved:
            after = [x for x in seen[run] if x > t.get("kill", float("inf"))]
            gaps.append(after[0] - t["kill"] if after else float("inf"))
    return _result(res, {"backend": args.backend, "runs_moved": len(moved),
                         "failover_s": max(gaps) if gaps else None,
                         "failover_s_median": sorted(gaps)[len(gaps) // 2] if gaps else None,
                         "misses_during_failover": t.get("misses_after", 0) - t.get("misses_before", 0),
                         "topology": "fleet (client) -> router A <-> router B <- replicas a, b (client)"})


def _wait_listening(port: int, timeout: float) -> None:
    """Block until something accepts TCP connections on 127.0.0.1:port (RuntimeError after ``timeout`` s)."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"no router listening on 127.0.0.1:{port} after {timeout} s")


def check(args) -> None:
    """Refuse bad sizes (``ValueError`` naming the option)."""
    if not 1 <= args.plants <= 10_000:
        raise ValueError(f"--plants must be between 1 and 10000, got {args.plants}")
    if not (args.rate > 0 and args.seconds > 0):
        raise ValueError(f"--rate and --seconds must be > 0, got {args.rate} and {args.seconds}")
    if args.backend not in available():
        raise ValueError(f"unknown backend {args.backend!r}; available: {', '.join(available())}")
    if getattr(args, "replicas", 1) not in (1, 2, 3, 4):
        raise ValueError(f"--replicas must be 1 to 4, got {args.replicas}")


def _lost_text(lost) -> str:
    return "unknown (controller summaries missing)" if lost is None else str(lost)


def format_result(r: dict) -> str:
    """One paragraph of a fleet or failover result."""
    rt = r["rtt_us"]
    lines = [f"{r['plants']} plants x {r['rate_hz']:g} Hz, backend {r['backend']}: {r['states']} states in "
             f"{r['wall_s']:.1f} s ({r['states_per_s']:.0f}/s)",
             f"  round trip [us]  p50 {rt['p50']:.4g}  p99 {rt['p99']:.4g}  p99.9 {rt['p99.9']:.4g}  "
             f"max {rt['max']:.4g}",
             f"  deadline misses  {r['deadline_misses']} ({100 * r['miss_rate']:.3g} %), lost {_lost_text(r['lost'])}, "
             f"overruns {r['overruns']}"]
    if "failover_s" in r:
        lines.append(f"  failover         {r['runs_moved']} runs moved, {r['failover_s']:.3g} s to the last one's "
                     f"first answer, {r['misses_during_failover']} deadline misses in the 2 s after the kill")
    return "\n".join(lines)


