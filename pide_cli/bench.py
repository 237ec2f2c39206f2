"""``pide bench latency``: round trip plant -> controller -> plant against the raw Zenoh floor.

For each grid size n it measures, on loopback in peer mode:

- **loop**: the real nodes — an in-process :class:`plant_sim.node.PlantNode` (lockstep, or
  realtime with ``--rate``) and a ``pide controller`` subprocess with the exact backend —
  timing each state publication to the arrival of the control answering it;
- **raw floor**: a ping with the same payload size as that State message to a ``pide bench
  pong`` subprocess that answers every ping, from its Zenoh callback, with a payload the
  size of a Control message; the ping side waits exactly as the plant does.

Both use HdrHistogram (3 significant digits); the table gives p50/p90/p99/p99.9/max in
microseconds and the ratio loop/raw. ``pide bench pong`` is the echo half (internal).

``--secure`` measures both again, right after the plain ones in the same invocation, with
every session in secure mode (mutual TLS on ``tls/127.0.0.1`` endpoints and the access-control
policy; certificates made in a temporary directory): the cost of ``--tls``.
The raw floor uses the keys of a run (ping = ``state`` from the ``plant`` role, pong =
``control`` from the ``controller`` role) so that the policy allows it unchanged.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from pide import native
from pide.scenario import load_scenario
from pide_cli import bench_fleet
from pide_cli.local import NODE_COMMAND, free_ports, single_threaded_env
from pide_cli.session_args import session_argv
from plant_sim.node import PlantNode, PlantSettings
from services import keys, runtime, schema
from services.budget import PARTS_ENV, CpuBudget
from services.enums import RunMode
from services.metrics import hist_stats, new_histogram
from services.node import stop_on_signals
from services.session import SessionOptions, open_session


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the ``bench`` sub-commands."""
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    lat = sub.add_parser("latency", help="networked loop vs raw Zenoh ping-pong round trip")
    lat.add_argument("--n", type=int, nargs="+", default=[20, 40, 100], help="grid sizes (default 20 40 100)")
    lat.add_argument("--count", type=int, default=2000, help="round trips per measurement (default 2000)")
    lat.add_argument("--rate", type=float, default=0.0,
                     help="pace both measurements at this rate [Hz] (realtime plant); 0: back to back, lockstep "
                          "(default: %(default)s)")
    lat.add_argument("--backend", default="exact", help="controller backend of the loop (default: %(default)s)")
    lat.add_argument("--scenario", default="paper-d2", help="scenario of the loop (default: %(default)s)")
    lat.add_argument("--base-port", type=int, default=0, help="first loopback port (default: free ports)")
    lat.add_argument("--json", action="store_true", help="print the results as one JSON object")
    lat.add_argument("--secure", action="store_true",
                     help="also measure both with mutual TLS and access control (--tls), back to back with the plain "
                          "ones")
    lat.add_argument("--cpu-parts", action="store_true",
                     help="also run each loop once more with its hot paths' parts timed (decode, law, step, encode, "
                          "put) and report the CPU split per state (default: off)")
    lat.add_argument("--delay-state", choices=("grid", "history"), default="grid",
                     help="grid: the scenario's plant with the u grid; history: the characteristics plant with the "
                          "outlet history (default: %(default)s)")
    lat.add_argument("--compare-shm", action="store_true",
                     help="also measure both with Zenoh shared memory switched off, back to back with pide's default "
                          "(which moves messages >= 64 KiB through shared memory between processes of one host)")
    fl = sub.add_parser("fleet", help="N plants at a rate against a pide controller --runs process")
    bench_fleet.add_fleet_args(fl, plants=100, rate=100.0, seconds=120.0)
    fl.add_argument("--replicas", type=int, default=1,
                    help="controller processes sharing the runs as replicas (default: %(default)s)")
    fl.add_argument("--procs", type=int, default=1,
                    help="fleet processes sharing the plants (default: %(default)s)")
    fl.add_argument("--find-capacity", action="store_true",
                    help="search the largest number of plants at --rate that holds the targets (p99 <= 2 ms, "
                         "<= 1 %% misses, 0 lost): from --plants, doubling, then bisecting; each point --seconds")
    fl.add_argument("--max-plants", type=int, default=1000,
                    help="--find-capacity: the most plants tried (default: %(default)s)")
    fl.add_argument("--max-points", type=int, default=8,
                    help="--find-capacity: the most points run (default: %(default)s)")
    fo = sub.add_parser("failover", help="two routers, two controller replicas, one killed halfway")
    bench_fleet.add_fleet_args(fo, plants=20, rate=100.0, seconds=20.0)
    pong = sub.add_parser("pong", help="(internal) raw Zenoh echo for the latency floor")
    pong.add_argument("--listen", required=True, help="endpoint to listen on (required; no default)")
    pong.add_argument("--reply-bytes", type=int, default=96, help="size of each reply [bytes] (default: %(default)s)")
    pong.add_argument("--run", default="bench-raw",
                      help="answers pide/<run>/state on pide/<run>/control (default: %(default)s)")
    pong.add_argument("--tls", default=None, metavar="DIR",
                      help="secure mode with the controller certificate of DIR (default: off)")
    pong.add_argument("--zenoh-config", default=None, metavar="FILE",
                      help="Zenoh config file applied first (default: none)")


def _ports(base: int, k: int) -> list[int]:
    if base:
        return list(range(base, base + k))
    return free_ports(k)


def run_pong(args) -> int:
    """Answer every sample on ``--key`` with ``--reply-bytes`` bytes on ``<key>/pong`` until SIGTERM/SIGINT."""
    stop = stop_on_signals()
    s = open_session(SessionOptions(listen=[args.listen], tls_dir=args.tls, config_file=args.zenoh_config,
                                    tls_role="controller" if args.tls else None))
    pub = s.declare_publisher(keys.control(args.run), congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    reply = bytes(args.reply_bytes)
    sub = s.declare_subscriber(keys.state(args.run),
                               zenoh.handlers.Callback(lambda smp: pub.put(reply), indirect=False))
    tok = s.liveliness().declare_token(keys.alive(args.run, "controller", "bench-pong"))
    while not stop.wait(0.2):
        pass
    tok.undeclare()
    sub.undeclare()
    s.close()
    return 0


#: Zenoh config of the ``--compare-shm`` runs: shared memory (and with it the implicit transport through it of
#: messages >= services.session.SHM_MESSAGE_MIN_BYTES between processes of one host, on by default) switched off
NO_SHM_CONFIG = '{ transport: { shared_memory: { enabled: false } } }\n'


def _session_opts(role: str, tls: str | None, listen=(), connect=(), config: str | None = None):
    """Peer options on loopback: plain tcp, or secure mode as ``role`` with the certificates in ``tls``;
    ``config``: a Zenoh config file applied first."""
    proto = "tls" if tls else "tcp"
    return SessionOptions(listen=[f"{proto}/127.0.0.1:{p}" for p in listen],
                          connect=[f"{proto}/127.0.0.1:{p}" for p in connect],
                          tls_dir=tls, tls_role=role if tls else None, config_file=config)


def raw_floor(n: int, count: int, rate: float, port: int, state_bytes: int, reply_bytes: int,
              tls: str | None = None, config: str | None = None) -> dict:
    """Raw Zenoh ping-pong round trip with State-sized pings and Control-sized replies (``tls``: secure mode;
    ``config``: a Zenoh config file for both ends)."""
    run = f"bench-raw-n{n}"
    pong_opts = _session_opts("controller", tls, listen=[port])
    pong = subprocess.Popen([*NODE_COMMAND, "bench", "pong", "--listen", pong_opts.listen[0],
                             "--reply-bytes", str(reply_bytes), "--run", run] + (["--tls", tls] if tls else [])
                            + (["--zenoh-config", config] if config else []), env=single_threaded_env())
    s = open_session(_session_opts("plant", tls, connect=[port], config=config))
    try:
        q: queue.SimpleQueue = queue.SimpleQueue()
        sub = s.declare_subscriber(keys.control(run), zenoh.handlers.Callback(
            lambda smp: q.put(time.monotonic_ns()), indirect=False))
        pub = s.declare_publisher(keys.state(run), congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in s.liveliness().get(keys.alive(run, "controller"), timeout=0.5)):
                break
            time.sleep(0.05)
        else:
            raise RuntimeError("bench pong did not come up within 30 s")
        payload = bytes(state_bytes)
        h = new_histogram()
        period = int(1e9 / rate) if rate > 0 else 0
        lost = 0
        tick = time.monotonic_ns()
        for _ in range(count):
            if period:
                tick += period
                now = time.monotonic_ns()
                if now < tick:
                    time.sleep((tick - now) / 1e9)
            t0 = time.monotonic_ns()
            pub.put(payload)
            try:
                t1 = q.get(timeout=5)
            except queue.Empty:
                lost += 1
                continue
            h.record_value(max(1, t1 - t0))
        sub.undeclare()
        out = hist_stats(h)
        out["lost"] = lost
        return out
    finally:
        s.close()
        pong.terminate()
        try:
            pong.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pong.kill()
            pong.wait()


def loop_latency(n: int, count: int, rate: float, ports: list[int], backend: str, scenario: str,
                 tls: str | None = None, config: str | None = None, cpu_parts: bool = False,
                 delay_state: str | None = None) -> dict:
    """Round trip of the real plant node to a ``pide controller`` subprocess (``tls``: secure mode; ``config``:
    a Zenoh config file for both ends; ``cpu_parts``: time the parts of both hot paths; ``delay_state``: the
    plant's delay state, on the characteristics plant for ``history``).

    The result has each process's CPU per state (``cpu``: its own CPU clock over the loop, all threads)."""
    over = {"scheme": "characteristics", "delay_state": "history"} if delay_state == "history" else {}
    base = load_scenario(scenario, n=n, **over)
    sc = load_scenario(scenario, n=n, T=round(count * base.control_period, 12), **over)
    run = f"bench-n{n}-{int(time.time())}" + ("-tls" if tls else "")
    ctl_opts = _session_opts("controller", tls, listen=[ports[0]], config=config)
    env = single_threaded_env()
    if cpu_parts:
        env[PARTS_ENV] = "1"
    ctl = subprocess.Popen([*NODE_COMMAND, "controller", "--run", run, "--backend", backend,
                            "--exit-on-end", *session_argv(ctl_opts)], stdout=subprocess.PIPE,
                           stderr=subprocess.DEVNULL, env=env, text=True)
    log = runtime.setup_logging("bench-plant", level="WARNING")
    settings = PlantSettings(mode=RunMode.REALTIME if rate > 0 else RunMode.LOCKSTEP, rate_hz=rate or 1.0,
                             timeout_s=10.0)
    plant_opts = _session_opts("plant", tls, listen=[ports[1]], connect=[ports[0]], config=config)
    ctl_out = ""
    try:
        with PlantNode(open_session(plant_opts), sc, run, settings, log=log) as node:
            node.plant_run.budget = CpuBudget(parts=cpu_parts)
            node.start()
            if node.wait_for(run, ["controller"], 120):
                raise RuntimeError("controller did not come up within 120 s")
            res = node.run_loop()
            time.sleep(0.2)
        summ = res.summary
        out = dict(summ["rtt_us"])
        out.update({"steps": summ["steps"], "steps_per_s": summ["steps_per_s"], "status": res.status.value,
                    "deadline_misses": summ["deadline_misses"], "gain_solve_steps": summ["gain_solve_steps"],
                    "state_bytes": len(node.last_state_payload)})
        try:
            ctl_out, _ = ctl.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            ctl.kill()
            ctl_out, _ = ctl.communicate()
        ctl_cpu = _last_json(ctl_out).get("cpu", {})
        out["cpu"] = {"plant": summ["cpu"], "controller": ctl_cpu}
        return out
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()


def _last_json(text: str) -> dict:
    """The last line of ``text`` that is a JSON object ({} if none)."""
    for line in reversed((text or "").strip().splitlines()):
        try:
            v = json.loads(line)
        except ValueError:
            continue
        if isinstance(v, dict):
            return v
    return {}


def run(args) -> int:
    """Entry point of ``pide bench``."""
    if args.bench == "pong":
        return run_pong(args)
    if args.bench in ("fleet", "failover"):
        try:
            bench_fleet.check(args)
        except ValueError as exc:
            print(f"pide bench {args.bench}: {exc}", file=sys.stderr)
            return 2
        if args.bench == "fleet" and args.find_capacity:
            cap = bench_fleet.find_capacity(args)
            print(json.dumps(cap, sort_keys=True) if args.json else bench_fleet.format_capacity(cap))
            return 0
        out = bench_fleet.fleet(args) if args.bench == "fleet" else bench_fleet.failover(args)
        print(json.dumps(out, sort_keys=True) if args.json else bench_fleet.format_result(out))
        return 0

    if args.count < 10:
        print("pide bench latency: --count must be >= 10", file=sys.stderr)
        return 2
    if any(n < 4 for n in args.n):
        print(f"pide bench latency: --n {min(args.n)}: grid sizes must be >= 4", file=sys.stderr)
        return 2
    import tempfile

    results = []
    port_base = args.base_port
    k = 3 * (1 + bool(args.secure) + bool(args.compare_shm))  # ports per grid size
    with tempfile.TemporaryDirectory(prefix="pide-bench-certs-") as tmp:
        tls = None
        if args.secure:
            from services import security

            tls = str(Path(tmp) / "certs")
            security.generate(tls)
        no_shm = None
        if args.compare_shm:
            no_shm = str(Path(tmp) / "no-shm.json5")
            Path(no_shm).write_text(NO_SHM_CONFIG)
        for i, n in enumerate(args.n):
            ports = _ports(port_base + k * i if port_base else 0, k)
            now_mono, now_wall = time.monotonic_ns(), time.time_ns()
            reply = len(schema.encode_control("bench-run-id-0000000000", 123456, 1.0, args.backend, compute_ns=12345,
                                              state_send_mono_ns=now_mono, state_recv_mono_ns=now_mono, t=1.0,
                                              send_mono_ns=now_mono, send_wall_ns=now_wall))
            # plain and secure back to back: loop, loop (tls), raw, raw (tls)
            loop = loop_latency(n, args.count, args.rate, ports[:2], args.backend, args.scenario,
                                delay_state=args.delay_state)
            loop_s = (loop_latency(n, args.count, args.rate, ports[3:5], args.backend, args.scenario, tls)
                      if tls else None)
            state_bytes = loop["state_bytes"]
            raw = raw_floor(n, args.count, args.rate, ports[2], state_bytes, reply)
            raw_s = raw_floor(n, args.count, args.rate, ports[5], state_bytes, reply, tls) if tls else None
            row = _row(n, state_bytes, reply, loop, raw, args.rate)
            if args.cpu_parts:
                parts = loop_latency(n, args.count, args.rate, _ports(0, 2), args.backend, args.scenario,
                                     cpu_parts=True, delay_state=args.delay_state)
                row["cpu_parts"] = parts["cpu"]
                row["own_work_us"] = _own_work_us(parts["cpu"])
            if loop_s is not None and raw_s is not None:   # (measured when tls is set)
                row["secure"] = _row(n, state_bytes, reply, loop_s, raw_s, args.rate)
            if no_shm:
                j = 6 if tls else 3
                loop_n = loop_latency(n, args.count, args.rate, ports[j:j + 2], args.backend, args.scenario,
                                      config=no_shm)
                raw_n = raw_floor(n, args.count, args.rate, ports[j + 2], state_bytes, reply, config=no_shm)
                row["no_shm"] = _row(n, state_bytes, reply, loop_n, raw_n, args.rate)
            results.append(row)
            if not args.json:
                print(f"n={n}: loop p50 {loop['p50']:.0f} us, raw p50 {raw['p50']:.0f} us"
                      + (f"; secure: loop p50 {loop_s['p50']:.0f} us, raw p50 {raw_s['p50']:.0f} us"
                         if loop_s is not None and raw_s is not None else ""),
                      file=sys.stderr)
    out = {"count": args.count, "rate_hz": args.rate, "backend": args.backend, "secure": bool(args.secure),
           "compare_shm": bool(args.compare_shm), "hot_path": hot_path(), "results": results}
    if args.json:
        print(json.dumps(out, sort_keys=True))
        return 0
    print(f"round trip plant -> controller -> plant vs raw Zenoh ping-pong, {args.count} round trips each, "
          + (f"paced at {args.rate} Hz" if args.rate > 0 else "back to back (lockstep)") + ", loopback peer mode; "
          + "hot path: " + ", ".join(f"{what} {how}" for what, how in out["hot_path"].items()))
    hdr = f"{'n':>4} {'bytes':>6} | {'':10} {'p50':>7} {'p90':>7} {'p99':>7} {'p99.9':>7} {'max':>8} [us]"
    print(hdr)
    for r in results:
        variants = ([("", r)] + ([("tls ", r["secure"])] if "secure" in r else [])
                    + ([("noshm ", r["no_shm"])] if "no_shm" in r else []))
        for tag, v in variants:
            for label, d in ((tag + "loop", v["loop_us"]), (tag + "raw", v["raw_us"])):
                print(f"{r['n']:>4} {r['state_bytes']:>6} | {label:10} {d['p50']:7.0f} {d['p90']:7.0f} {d['p99']:7.0f} "
                      f"{d['p99.9']:7.0f} {d['max']:8.0f}")
        for tag, v in variants:
            extra = f", lockstep {v['lockstep_steps_per_s']:.0f} steps/s" if v["lockstep_steps_per_s"] else ""
            print(f"{'':>4} {'':>6} | {tag}ratio loop/raw: p50 {v['ratio_p50']:.2f}, p99 {v['ratio_p99']:.2f}{extra}")
            cpu = v.get("cpu_us_per_state") or {}
            if cpu:
                print(f"{'':>4} {'':>6} | {tag}CPU per state [us]: " + ", ".join(
                    f"{node} {val:.1f}" if val is not None else f"{node} -" for node, val in cpu.items()))
        for node, c in (r.get("cpu_parts") or {}).items():
            parts = c.get("parts_us_per_state") or {}
            split = ", ".join(f"{k} {v:.1f}" for k, v in parts.items())
            clock = c.get("clock_read_us")
            print(f"{'':>4} {'':>6} | {node} CPU split [us/state]: {split}"
                  + (f" (each part includes ~1 thread-clock read of {clock:.2f} us)" if clock is not None else ""))
        own = _own_work_us(r.get("cpu_parts") or {})
        if own is not None:
            print(f"{'':>4} {'':>6} | pide's own work per round trip [us]: {own:.1f} (every part but the puts, "
                  f"both nodes: decode, checks, step, law, encode; budget {OWN_WORK_BUDGET_US:g})")
    return 0


#: the compiled modules of the hot path (pide.native), by what they do
NATIVE_MODULES = {"wire codec": "services._wire_native", "weighted sums": "pide._sums_native",
                  "upwind step": "plant_sim._upwind_native",
                  "characteristics step": "plant_sim._characteristics_native",
                  "lockstep step": "plant_sim._lockstep_native"}


def hot_path() -> dict[str, str]:
    """``{what: "compiled" | "reference (not built)" | "reference (PIDE_NATIVE=0)"}`` for each compiled module, as
    this process (and the nodes it starts, which inherit its environment) finds them."""
    off = os.environ.get(native.NATIVE_ENV) == "0"
    return {what: f"reference ({native.NATIVE_ENV}=0)" if off else
            "compiled" if native.load(name) is not None else "reference (not built)"
            for what, name in NATIVE_MODULES.items()}


#: issue 24's budget of pide's own CPU per round trip at n = 20 (everything but the two puts and Zenoh's work) [us]
OWN_WORK_BUDGET_US = 30.0
#: the parts that make up pide's own work per round trip (a law part is named ``law/<backend>``): the full paths'
#: parts, the controller's express lane (``decode+law``; ``decode+law+encode`` in one call) and the plant's lockstep
#: lane (``decode+step+encode``)
OWN_PARTS = ("decode+validate", "decode+law", "encode", "step+observe", "decode+step+encode", "decode+law+encode")


def _own_work_us(cpu_parts: dict) -> float | None:
    """The sum of both nodes' parts that are pide's own work (:data:`OWN_PARTS` and the law), None if untimed."""
    total, seen = 0.0, False
    for c in cpu_parts.values():
        for k, v in (c.get("parts_us_per_state") or {}).items():
            if k in OWN_PARTS or k.startswith("law/"):
                total += v
                seen = True
    return total if seen else None


def _row(n: int, state_bytes: int, control_bytes: int, loop: dict, raw: dict, rate: float) -> dict:
    cpu = loop.pop("cpu", {})
    return {"n": n, "state_bytes": state_bytes, "control_bytes": control_bytes, "loop_us": loop, "raw_us": raw,
            "ratio_p50": loop["p50"] / raw["p50"], "ratio_p99": loop["p99"] / raw["p99"],
            "lockstep_steps_per_s": loop["steps_per_s"] if rate <= 0 else None,
            "cpu_us_per_state": {node: c.get("us_per_state") for node, c in cpu.items()}}
