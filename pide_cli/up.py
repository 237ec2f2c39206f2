"""``pide up``: plant, controller and recorder as three local processes, then a run summary.

No Docker, no router: the three nodes are Zenoh peers on loopback with explicit endpoints
(recorder listens on R; controller listens on C and connects to R; plant listens on P and
connects to R and C), multicast scouting off. Each node is ``python -m pide_cli <node> ...``
with its log in ``<out>/<run>.<node>.log``. The plant waits for the controller and the
recorder, runs the scenario, publishes its end-of-run summary; controller and recorder
exit on it; the MCAP file is then read back and summarised: steps, messages published /
recorded / lost, round-trip latency percentiles, deadline misses, final ||x||,
max |U - U_shadow| and the MCAP path (``--json``: one JSON object).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pide.cli_args import add_scenario_args, scenario_from_args
from services.local import free_ports, single_threaded_env, stop_process

NODES = ("recorder", "controller", "plant")


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide up``."""
    add_scenario_args(parser)
    parser.add_argument("--backend", default="exact", help="applied backend (exact, zero, deeponet, gain-operator)")
    parser.add_argument("--shadow", default=None, help="shadow backend compared on the same inputs (e.g. deeponet)")
    parser.add_argument("--checkpoint", help="checkpoint for a learned --backend")
    parser.add_argument("--shadow-checkpoint", help="checkpoint for a learned --shadow")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--rate", type=float, default=200.0, help="realtime rate [Hz]")
    parser.add_argument("--hold", type=float, default=0.25, help="realtime fallback hold [s]")
    parser.add_argument("--timeout", type=float, default=5.0, help="lockstep wait per control [s]")
    parser.add_argument("--out", default="runs/", help="directory for the MCAP file and the node logs")
    parser.add_argument("--run", default=None, help="run id (default: up-<date>-<time>-<pid>)")
    parser.add_argument("--ports", type=int, nargs=3, metavar=("REC", "CTL", "PLANT"),
                        help="loopback TCP ports of recorder, controller and plant (default: free ports)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    parser.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                        help="serve the run live to Foxglove on ws://127.0.0.1:PORT (default when given: 8765; "
                             "0: a free port) through the recorder (docs/FOXGLOVE.md)")


def node_commands(args: argparse.Namespace, run: str, ports: list[int], out: Path) -> dict[str, list[str]]:
    """The three node command lines (``python -m pide_cli ...``) for this run."""
    ep = {n: f"tcp/127.0.0.1:{p}" for n, p in zip(NODES, ports)}
    base = [sys.executable, "-m", "pide_cli"]
    common = ["--run", run, "--zenoh-mode", "peer"]
    rec = base + ["recorder", *common, "--out", str(out / f"{run}.mcap"), "--exit-on-end",
                  "--listen", ep["recorder"]]
    ctl = base + ["controller", *common, "--backend", args.backend, "--exit-on-end",
                  "--listen", ep["controller"], "--connect", ep["recorder"]]
    if getattr(args, "foxglove", None) is not None:
        rec += ["--foxglove", str(args.foxglove)]
    if args.shadow:
        ctl += ["--shadow", args.shadow]
    if args.checkpoint:
        ctl += ["--checkpoint", args.checkpoint]
    if args.shadow_checkpoint:
        ctl += ["--shadow-checkpoint", args.shadow_checkpoint]
    plant = base + ["plant", *common, "--scenario", str(args.scenario), "--mode", args.mode,
                    "--rate", repr(args.rate), "--hold", repr(args.hold), "--timeout", repr(args.timeout),
                    "--wait-for", "controller,recorder", "--listen", ep["plant"],
                    "--connect", ep["recorder"], "--connect", ep["controller"]]
    for flag in ("scheme", "n", "T", "control_period", "dt", "plant_cells", "sensor"):
        v = getattr(args, flag, None)
        if v is not None:
            plant += [f"--{flag.replace('_', '-')}", str(v)]
    return {"recorder": rec, "controller": ctl, "plant": plant}


def summarize(mcap_path: str | Path) -> dict:
    """The run summary computed from a recorded MCAP file (see the module docstring)."""
    from recorder.mcapfile import read_run

    log = read_run(mcap_path)
    summ = log.summaries()
    plant = summ.get("plant")
    states = log.states()
    controls = log.controls()
    topics = log.topics()
    published: dict[str, int] = {}
    for s in summ.values():
        if s.node == "recorder":
            continue
        for k, v in s.published.items():
            published[k] = published.get(k, 0) + v
    recorded = {k: topics.get(k, 0) for k in published}
    lost = {k: published[k] - recorded[k] for k in published}
    out: dict = {
        "mcap": str(mcap_path), "file_complete": log.complete,
        "status": plant.status if plant else "no plant summary recorded",
        "steps": plant.steps if plant else 0,
        "states_recorded": len(states), "controls_recorded": len(controls),
        "published": sum(published.values()), "recorded": sum(recorded.values()),
        "lost": int(sum(max(0, v) for v in lost.values())), "lost_by_key": {k: v for k, v in lost.items() if v},
        "messages_in_file": sum(topics.values()),
    }
    if plant:
        st = plant.stats
        out.update({
            "mode": st.get("mode"), "scenario": st.get("scenario"), "domain": st.get("domain"), "n": st.get("n"),
            "rtt_us": st.get("rtt_us", {}), "deadline_misses": plant.deadline_misses, "fallbacks": plant.fallbacks,
            "final_x_norm": plant.final_x_norm, "wall_s": st.get("wall_s"), "steps_per_s": st.get("steps_per_s"),
            "rejected_controls": st.get("rejected_controls"), "gain_solve_steps": st.get("gain_solve_steps"),
        })
    ctl = summ.get("controller")
    if ctl:
        out["backend"] = ctl.stats.get("backend")
        out["controller_compute_us"] = ctl.stats.get("compute_us")
        out["controller_rejected"] = ctl.stats.get("rejected")
        out["controller_skipped"] = ctl.stats.get("skipped")
    shadows = {}
    by_seq = {c.seq: c.u for c in controls}
    for b in log.shadow_backends():
        d = [abs(by_seq[c.seq] - c.u) for c in log.controls(b) if c.seq in by_seq]
        shadows[b] = {"compared": len(d), "max_abs_diff": float(max(d)) if d else None,
                      "rms_diff": float(np.sqrt(np.mean(np.square(d)))) if d else None}
    out["shadow"] = shadows
    out["max_abs_U_minus_shadow"] = max((v["max_abs_diff"] for v in shadows.values()
                                         if v["max_abs_diff"] is not None), default=None)
    out["events"] = {}
    for e in log.events():
        out["events"][e.kind] = out["events"].get(e.kind, 0) + 1
    return out


def format_summary(s: dict) -> str:
    """Human-readable summary lines."""
    r = s.get("rtt_us", {}) or {}

    def f(v, fmt="{:.1f}"):
        return "-" if v is None else fmt.format(v)

    lines = [
        f"run {s.get('run', '')}: {s.get('scenario')} [{s.get('domain')}] n={s.get('n')} mode={s.get('mode')} "
        f"backend={s.get('backend')} status={s.get('status')}",
        f"  steps              {s.get('steps')}  ({f(s.get('steps_per_s'), '{:.0f}')} steps/s, "
        f"wall {f(s.get('wall_s'), '{:.2f}')} s)",
        f"  messages           published {s['published']}, recorded {s['recorded']}, lost {s['lost']}"
        f"  (states {s['states_recorded']}, controls {s['controls_recorded']})",
        f"  round trip [us]    p50 {f(r.get('p50'))}  p90 {f(r.get('p90'))}  p99 {f(r.get('p99'))}  "
        f"p99.9 {f(r.get('p99.9'))}  max {f(r.get('max'))}  (n={r.get('count', 0)})",
        f"  deadline misses    {s.get('deadline_misses')}  (fallbacks {s.get('fallbacks')})",
        f"  final ||x||        {f(s.get('final_x_norm'), '{:.3e}')}",
    ]
    for b, v in (s.get("shadow") or {}).items():
        lines.append(f"  max |U - U_{b}|   {f(v['max_abs_diff'], '{:.3e}')}  (rms {f(v['rms_diff'], '{:.3e}')}, "
                     f"{v['compared']} steps)")
    if not s.get("shadow"):
        lines.append("  max |U - U_shadow| - (no --shadow)")
    if s.get("events"):
        lines.append("  events             " + ", ".join(f"{k} x{v}" for k, v in sorted(s["events"].items())))
    lines.append(f"  MCAP               {s['mcap']}")
    lines.append(f"  logs               {s.get('logs', '')}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide up``."""
    from services import keys

    run_id = args.run or time.strftime("up-%Y%m%d-%H%M%S-") + str(os.getpid())
    try:
        keys.check_chunk(run_id, "run id")
        if args.mode == "realtime" and not args.rate > 0:
            raise ValueError(f"--rate must be > 0 Hz, got {args.rate}")
        from controller.backends import available

        for nm in (args.backend, args.shadow):
            if nm is not None and nm not in available():
                raise ValueError(f"unknown backend {nm!r}; available: {', '.join(available())}")
        sc = scenario_from_args(args)
        if args.foxglove is not None:
            from recorder.foxglove.live import check_sdk

            check_sdk()
            if not 0 <= args.foxglove <= 65535:
                raise ValueError(f"--foxglove PORT must be in 0..65535, got {args.foxglove}")
    except ValueError as exc:
        print(f"pide up: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ports = list(args.ports) if args.ports else free_ports(3)
    if args.foxglove is not None:
        args.foxglove = args.foxglove or free_ports(1)[0]
        print(f"pide up: live view on ws://127.0.0.1:{args.foxglove} (Foxglove: Open connection, Foxglove WebSocket; "
              f"layout docs/foxglove/pide-layout.json)", file=sys.stderr, flush=True)
    cmds = node_commands(args, run_id, ports, out)
    env = single_threaded_env()
    procs: dict[str, subprocess.Popen] = {}
    logs = {n: out / f"{run_id}.{n}.log" for n in NODES}
    t0 = time.monotonic()
    codes: dict[str, int] = {}
    failed_early: list[str] = []

    def _on_term(signum, frame):  # SIGTERM: the same clean shutdown as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _on_term)
    try:
        for name in NODES:  # recorder first, plant last
            fh = open(logs[name], "wb")
            procs[name] = subprocess.Popen(cmds[name], stdout=fh, stderr=subprocess.STDOUT, env=env)
            fh.close()
        budget = 120 + sc.steps * (1.0 / args.rate if args.mode == "realtime" else 0.02)
        deadline = time.monotonic() + budget
        while procs["plant"].poll() is None and time.monotonic() < deadline:
            # (exit code 0 is a node that saw the end of the run before the plant process exited)
            dead = [n for n in ("controller", "recorder") if procs[n].poll() not in (None, 0)]
            if dead:  # a node died before the run ended: stop now rather than wait for the plant's timeout
                failed_early = dead
                procs["plant"].send_signal(signal.SIGTERM)
                break
            time.sleep(0.05)
        codes["plant"] = stop_process(procs["plant"], max(1.0, deadline - time.monotonic()))
        codes["controller"] = stop_process(procs["controller"], 15)
        codes["recorder"] = stop_process(procs["recorder"], 30)
    except KeyboardInterrupt:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name, p in procs.items():
            codes[name] = stop_process(p, 10)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    mcap = out / f"{run_id}.mcap"
    if failed_early:
        for n in failed_early:
            tail = logs[n].read_text(errors="replace").strip().splitlines()[-5:]
            print(f"pide up: the {n} exited (code {codes.get(n)}) before the run ended; last lines of {logs[n]}:",
                  *("    " + t for t in tail), sep="\n", file=sys.stderr)
        return 1
    if not mcap.exists():
        print(f"pide up: no MCAP file was written ({mcap}); see {logs['recorder']}", file=sys.stderr)
        return 1
    s = summarize(mcap)
    s.update({"run": run_id, "exit_codes": codes, "logs": str(out / f"{run_id}.*.log"),
              "up_wall_s": time.monotonic() - t0})
    if args.json:
        print(json.dumps(s, sort_keys=True, default=float))
    else:
        print(format_summary(s))
    ok = all(c == 0 for c in codes.values()) and s["lost"] == 0 and s["status"] == "ok"
    if not ok and not args.json:
        print(f"pide up: run not clean (exit codes {codes}, lost {s['lost']}, status {s['status']}); "
              f"see the logs {s['logs']}", file=sys.stderr)
    return 0 if ok else 1
