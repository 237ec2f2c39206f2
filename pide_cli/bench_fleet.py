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
import multiprocessing
import os
import signal
import subprocess
import threading
import time
from collections import defaultdict
from types import SimpleNamespace

from hdrh.histogram import HdrHistogram

from controller.backends import available
from controller.replicas import owner
from pide_cli.local import NODE_COMMAND, free_ports, single_threaded_env, stop_process
from plant_sim.fleet import FleetNode, fleet_scenarios
from services import keys, metrics, runtime
from services.deadline import HOPS
from services.enums import NodeStatus
from services.session import SessionOptions, open_session

#: the fleet waits this long for its controllers (their start-up, then a kernel solve per delay) [s]
CONTROLLER_WAIT_S = 120.0
#: --procs K > 1: the shares start ticking together this long after the children are started [s]
CHILD_START_S = 8.0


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
            "rtt_shed_us": {k: s["rtt_shed_us"].get(k) for k in ("p50", "p99", "max", "count")},
            "hops_us": {h: {k: v.get(k) for k in ("p50", "p99", "max")} for h, v in s["hops_us"].items()},
            "deadline_misses": s["deadline_misses"], "miss_rate": s["deadline_misses"] / max(1, s["steps"]),
            "lost": s["lost"], "overruns": s["overruns"], "controls_published": s["controls_published"],
            "controls_received": s["controls_received"],
            "runs_with_controller_summary": s["runs_with_controller_summary"], "shed": s["shed"],
            "runs_overloaded": s["runs_overloaded"], "reason": res.reason, **extra}


#: the histograms a fleet process hands back to be merged (round trips, shed round trips, hops)
MERGED_HISTOGRAMS = ("rtt", "rtt_shed", *(f"hop/{h}" for h in HOPS))


def _fleet_share(prefix: str, spec: dict, first: int, last: int, width: int, hold: float, listen: str,
                 connect: list[str], start_at: float):
    """One fleet process's share: its plants from number ``first``; returns (summary, status, reason, histograms).

    Runs in this process (``--procs 1``) or in a child process (the histograms come back HdrHistogram-encoded).
    """
    log = runtime.setup_logging("bench-fleet", level="WARNING")
    # (scenarios hold closures: each process builds them from the fleet's spec, then takes its share)
    sa = SimpleNamespace(**spec)
    scenarios = _steps_scenarios(sa, sa.seconds)[first:last]
    with FleetNode(open_session(SessionOptions(listen=[listen], connect=connect)), scenarios, prefix, sa.rate, hold,
                   log=log, first_index=first, width=width) as node:
        node.start()
        missing = node.wait_for_controllers(CONTROLLER_WAIT_S)
        if missing:
            raise RuntimeError(f"no controller served {len(missing)} runs within {CONTROLLER_WAIT_S} s")
        time.sleep(max(0.0, start_at - time.time()))   # the shares start ticking together
        res = node.serve()
        hists = {k: node.histograms[k].encode() for k in MERGED_HISTOGRAMS if k in node.histograms}
        return res.summary, res.status.value, res.reason, hists


def _share_child(conn, *a) -> None:
    """Child process of ``--procs K``: one share, its result sent back on ``conn``."""
    import sys

    from pide_cli.main import SWITCH_INTERVAL_S

    sys.setswitchinterval(SWITCH_INTERVAL_S)   # as the pide commands set it
    try:
        conn.send(("ok", _fleet_share(*a)))
    except Exception as exc:  # noqa: BLE001 - said by the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    conn.close()


def _merge(shares) -> SimpleNamespace:
    """One result of the fleet from its processes' shares: counts summed, histograms merged, the worst status."""
    sums = ("plants", "states", "steps", "deadline_misses", "overruns", "controls_received", "controls_published",
            "runs_with_controller_summary", "controller_summaries", "runs_late", "runs_overloaded", "runs_ok")
    out: dict = {k: sum(sh[0].get(k, 0) for sh in shares) for k in sums}
    out["rate_hz"] = shares[0][0]["rate_hz"]
    out["wall_s"] = max(sh[0]["wall_s"] for sh in shares)
    out["lost"] = None if any(sh[0]["lost"] is None for sh in shares) else sum(sh[0]["lost"] for sh in shares)
    out["shed"] = {k: sum(sh[0]["shed"][k] for sh in shares) for k in shares[0][0]["shed"]}
    hists: dict[str, HdrHistogram] = {}
    for _, _, _, hs in shares:
        for k, enc in hs.items():
            h = HdrHistogram.decode(enc)
            if k in hists:
                hists[k].add(h)
            else:
                hists[k] = h
    stats = {k: metrics.hist_stats(h) for k, h in hists.items()}
    out["rtt_us"] = stats.get("rtt", {"count": 0})
    out["rtt_shed_us"] = stats.get("rtt_shed", {"count": 0})
    out["hops_us"] = {h: stats.get(f"hop/{h}", {"count": 0}) for h in HOPS}
    rank = ["error", "timeout", "peer_lost", "overloaded", "diverged", "late", "stopped", "ok"]
    worst = min(shares, key=lambda sh: rank.index(sh[1]) if sh[1] in rank else 0)
    return SimpleNamespace(status=NodeStatus(worst[1]), reason=worst[2], summary=out)


def fleet(args) -> dict:
    """One fleet run in ``--procs`` processes against ``--replicas`` controller processes (peer mode, loopback)."""
    prefix = f"bench{int(time.time() * 1000) % 10**9}"
    procs = getattr(args, "procs", 1)
    ports = free_ports(procs + args.replicas)
    ctl_eps = [f"tcp/127.0.0.1:{p}" for p in ports[procs:]]
    names = [None] if args.replicas == 1 else [chr(ord("a") + i) for i in range(args.replicas)]
    spec = {"plants": args.plants, "seed": args.seed, "family": args.family, "rate": args.rate,
            "seconds": args.seconds}
    width = max(3, len(str(args.plants - 1)))
    cuts = [args.plants * j // procs for j in range(procs + 1)]
    ctls: list[subprocess.Popen] = []
    children = []
    try:   # all or nothing: whatever fails after the first controller started stops the ones started
        for i, (ep, nm) in enumerate(zip(ctl_eps, names, strict=True)):
            ctls.append(_controller(f"{prefix}/*", args.backend, ep, ctl_eps[:i], replica=nm))
        start_at = time.time() + (CHILD_START_S if procs > 1 else 0.0)
        shares_args = [(prefix, spec, cuts[j], cuts[j + 1], width, args.hold,
                        f"tcp/127.0.0.1:{ports[j]}", ctl_eps, start_at) for j in range(procs)]
        ctx = multiprocessing.get_context("spawn")
        for a in shares_args[1:]:
            here, there = ctx.Pipe()
            p = ctx.Process(target=_share_child, args=(there, *a), daemon=True)
            p.start()
            children.append((p, here))
        shares = [_fleet_share(*shares_args[0])]
        for _, conn in children:
            if not conn.poll(CONTROLLER_WAIT_S + args.seconds * 10 + 60):
                raise RuntimeError("a fleet process sent no result")
            kind, val = conn.recv()
            if kind != "ok":
                raise RuntimeError(f"a fleet process failed: {val}")
            shares.append(val)
    finally:
        for p, _ in children:
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
        for c in ctls:
            stop_process(c, 20)
    res = _merge(shares)
    return _result(res, {"backend": args.backend, "replicas": args.replicas, "procs": procs,
                         "load": os.getloadavg()[0]})


#: the targets a fleet point must hold (issue 24): round trip p99, share of deadlines missed, lost controls
TARGET_P99_US, TARGET_MISS = 2000.0, 0.01


def why_not(r: dict) -> str:
    """``""`` when a fleet result holds the targets, else what it missed (one phrase)."""
    p99 = r["rtt_us"].get("p99")
    out = []
    if p99 is None or p99 > TARGET_P99_US:
        out.append(f"p99 {p99:.4g} us > {TARGET_P99_US:g}" if p99 is not None else "no round trip")
    if r["miss_rate"] > TARGET_MISS:
        out.append(f"misses {100 * r['miss_rate']:.3g} % > {100 * TARGET_MISS:g} %")
    if r["lost"] != 0:
        out.append(f"lost {r['lost']}")
    if r["status"] != "ok" and not out:
        out.append(f"status {r['status']}")
    return ", ".join(out)


def capacity_search(holds, start: int, max_plants: int, max_points: int) -> tuple[int | None, list[int]]:
    """The largest number of plants for which ``holds(n)`` is true, by doubling then bisection.

    Doubles from ``start`` until a point fails (or ``max_plants``), then bisects between the largest that held
    and the smallest that failed until they are adjacent or within 10 % of each other; at most ``max_points``
    calls of ``holds`` in all. Returns (the largest that held or None, the numbers tried in order).
    """
    tried: list[int] = []
    good, bad = None, None
    n = max(1, start)
    while len(tried) < max_points:
        tried.append(n)
        if holds(n):
            good = n
            if n >= max_plants:
                return good, tried
            n = min(max_plants, 2 * n)
        else:
            bad = n
            break
    while bad is not None and len(tried) < max_points:
        lo = good if good is not None else 0
        if bad - lo <= max(1, lo // 10):
            break
        n = (lo + bad) // 2
        if n <= lo:
            break
        tried.append(n)
        if holds(n):
            good = n
        else:
            bad = n
    return good, tried


def find_capacity(args, run_point=None) -> dict:
    """``--find-capacity``: the largest fleet at ``--rate`` that holds the targets on this machine.

    Bounded: at most ``--max-points`` runs of ``--seconds`` each, plants from ``--plants`` (doubling) up to
    ``--max-plants``; every point tried is reported with what it missed.
    """
    run_point = run_point or fleet
    points: list[dict] = []

    def holds(n: int) -> bool:
        r = run_point(SimpleNamespace(**{**vars(args), "plants": n}))
        r["why_not"] = why_not(r)
        points.append(r)
        if not args.json:
            print(f"  tried {n} x {args.rate:g} Hz: p99 {r['rtt_us'].get('p99') or float('nan'):.4g} us, misses "
                  f"{100 * r['miss_rate']:.3g} %, lost {r['lost']}, status {r['status']} (load {r['load']:.1f}) -> "
                  + ("holds" if not r["why_not"] else f"misses: {r['why_not']}"), flush=True)
        return not r["why_not"]

    best, tried = capacity_search(holds, args.plants, args.max_plants, args.max_points)
    return {"capacity": {"plants": best, "rate_hz": args.rate, "states_per_s": best * args.rate if best else 0},
            "tried": tried, "points": points, "procs": getattr(args, "procs", 1), "replicas": args.replicas,
            "backend": args.backend, "seconds_per_point": args.seconds,
            "targets": {"rtt_p99_us": TARGET_P99_US, "miss_rate": TARGET_MISS, "lost": 0}}


def format_capacity(c: dict) -> str:
    """The last lines of ``--find-capacity``."""
    cap = c["capacity"]
    head = (f"capacity ({c['backend']}, {c['procs']} fleet process(es), {c['replicas']} controller(s), "
            f"{c['seconds_per_point']:g} s a point): ")
    if cap["plants"] is None:
        return head + f"no fleet at {cap['rate_hz']:g} Hz held the targets (tried {c['tried']})"
    return head + (f"{cap['plants']} x {cap['rate_hz']:g} Hz = {cap['states_per_s']:.0f} states/s holds p99 <= "
                   f"{TARGET_P99_US:g} us, <= {100 * TARGET_MISS:g} % misses, 0 lost (tried {c['tried']})")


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
    if not 1 <= getattr(args, "procs", 1) <= 16:
        raise ValueError(f"--procs must be between 1 and 16, got {args.procs}")
    if getattr(args, "procs", 1) > args.plants:
        raise ValueError(f"--procs {args.procs} is more fleet processes than --plants {args.plants}")
    if getattr(args, "find_capacity", False) and not (1 <= args.max_points <= 20 and args.max_plants >= args.plants):
        raise ValueError(f"--max-points must be 1 to 20 and --max-plants >= --plants, got {args.max_points} and "
                         f"{args.max_plants}")


def _lost_text(lost) -> str:
    return "unknown (controller summaries missing)" if lost is None else str(lost)


def format_result(r: dict) -> str:
    """One paragraph of a fleet or failover result."""
    rt = r["rtt_us"]
    lines = [f"{r['plants']} plants x {r['rate_hz']:g} Hz, backend {r['backend']}: {r['states']} states in "
             f"{r['wall_s']:.1f} s ({r['states_per_s']:.0f}/s)",
             f"  round trip [us]  p50 {rt['p50']:.4g}  p99 {rt['p99']:.4g}  p99.9 {rt['p99.9']:.4g}  "
             f"max {rt['max']:.4g}",
             "  hops p50/p99 [us] " + "  ".join(f"{h} {v['p50']:.4g}/{v['p99']:.4g}" for h, v in r["hops_us"].items()
                                                  if v.get("p50") is not None),
             f"  deadline misses  {r['deadline_misses']} ({100 * r['miss_rate']:.3g} %), lost {_lost_text(r['lost'])}, "
             f"overruns {r['overruns']}",
             f"  shed             {r['shed']['total']} (states expired {r['shed']['states_expired']}, replaced "
             f"{r['shed']['states_replaced']}; controls expired {r['shed']['controls_expired']}); shed round trip "
             f"p99 {r['rtt_shed_us'].get('p99') or float('nan'):.4g} us, "
             f"max {r['rtt_shed_us'].get('max') or float('nan'):.4g}",
             f"  status           {r['status']}" + (f": {r['reason']}" if r.get("reason") else "")]
    if "failover_s" in r:
        lines.append(f"  failover         {r['runs_moved']} runs moved, {r['failover_s']:.3g} s to the last one's "
                     f"first answer, {r['misses_during_failover']} deadline misses in the 2 s after the kill")
    return "\n".join(lines)


