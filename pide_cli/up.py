"""``pide up``: plant, controller and recorder as three local processes, then a run summary.

No Docker, no router: the three nodes are Zenoh peers on loopback with explicit endpoints
(recorder listens on R; controller listens on C and connects to R; plant listens on P and
connects to R and C), multicast scouting off. Each node is ``python -m pide_cli <node> ...``
with its log in ``<out>/<run>.<node>.log``. The plant waits for the controller and the
recorder, runs the scenario, publishes its end-of-run summary; controller and recorder
exit on it; the MCAP file is then read back and summarised: steps, messages published /
recorded / lost, round-trip latency percentiles, deadline misses, final ||x||,
max |U - U_shadow| and the MCAP path (``--json``: one JSON object).

``--secure``: the certificates of the run are made in ``<out>/<run>.certs/`` and every node
runs with ``--tls`` on ``tls/127.0.0.1`` endpoints (mutual TLS, access control by role;
docs/SECURITY.md).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from controller.backends import available, make_backend
from controller.options import backend_options, check_backend_flags
from pide.errors import PideError
from pide.jsonable import dumps as json_dumps
from pide_cli.backend_args import add_guard_arg
from pide_cli.error_lines import error_line
from pide_cli.local import (
    NODE_COMMAND,
    free_ports,
    lift_idle,
    single_threaded_env,
    stop_process,
    wait_while_progressing,
)
from pide_cli.plant import add_run_args, settings_from_args
from pide_cli.rt_args import knob_argv
from pide_cli.scenario_args import add_scenario_args, scenario_from_args
from pide_cli.warnings import settle_warnings
from recorder.accounting import loss
from recorder.compare import control_difference
from recorder.mcapfile import read_run
from recorder.node import output_path
from services import keys, schema
from services.enums import NodeName, NodeStatus, RunMode
from services.rt_knobs import RtKnobs
from services.summary_book import SummaryBook

NODES = ("recorder", "controller", "plant")
#: how long the plant ``pide up`` starts waits for the controller and the recorder it starts beside it [s]
UP_WAIT_TIMEOUT_S = 60.0
#: exit status of a run stopped by Ctrl-C or SIGTERM: not a clean run, as every status but ok
EXIT_INTERRUPTED = 1


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide up``."""
    add_scenario_args(parser)
    parser.add_argument("--backend", default="exact",
                        help=f"applied backend: {', '.join(available())} (default: %(default)s)")
    parser.add_argument("--shadow", default=None,
                        help="shadow backend computed on the same inputs and compared, never applied (default: none)")
    parser.add_argument("--checkpoint", help="checkpoint of a learned --backend (default: the shipped one)")
    parser.add_argument("--shadow-checkpoint", help="checkpoint of a learned --shadow (default: the shipped one)")
    add_guard_arg(parser)
    add_run_args(parser)
    parser.add_argument("--out", default="runs/",
                        help="directory for the MCAP file and the node logs (default: %(default)s)")
    parser.add_argument("--run", default=None, help="run id (default: up-<date>-<time>-<pid>)")
    parser.add_argument("--ports", type=int, nargs=3, metavar=("REC", "CTL", "PLANT"),
                        help="loopback TCP ports of recorder, controller and plant (default: free ports)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    parser.add_argument("--secure", action="store_true",
                        help="make certificates in <out>/<run>.certs/ and run every node with mutual TLS and "
                             "access control (--tls)")
    g = parser.add_argument_group("realtime knobs (Linux), applied to the plant and the controller")
    g.add_argument("--pin", action="store_true",
                   help="pin the plant to CPU 0 and the controller to CPU 1 (default: off)")
    g.add_argument("--fifo", type=int, default=0, metavar="PRIO",
                   help="plant and controller under SCHED_FIFO at this priority, needs CAP_SYS_NICE (default: 0, off)")
    g.add_argument("--mlockall", action="store_true", help="plant and controller lock their memory (default: off)")
    g.add_argument("--gc-freeze", action="store_true",
                   help="plant and controller freeze their start-up objects out of the garbage collector "
                        "(default: off)")
    g.add_argument("--recorder-niced", action="store_true",
                   help="realtime: keep the recorder at its niceness instead of SCHED_IDLE (pide recorder --idle, "
                        "no privilege needed: the default with --mode realtime, so that the recorder never takes the "
                        "CPU from the loop; it queues, and counts what its bound drops)")
    parser.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                        help="serve the run live to Foxglove on ws://127.0.0.1:PORT (default when given: 8765; "
                             "0: a free port) through the recorder (docs/FOXGLOVE.md)")
    parser.add_argument("--foxglove-insecure-view", action="store_true",
                        help="with --secure: accept that the live view (loopback only) has no authentication, as the "
                             "Foxglove SDK's WebSocket takes no token or client certificate (default: refused, "
                             "docs/SECURITY.md)")


def node_commands(args: argparse.Namespace, run: str, ports: list[int], out: Path,
                  certs: Path | None = None) -> dict[str, list[str]]:
    """The three node command lines (``python -m pide_cli ...``) for this run (``certs``: secure mode)."""
    proto = "tls" if certs is not None else "tcp"
    ep = {n: f"{proto}/127.0.0.1:{p}" for n, p in zip(NODES, ports, strict=True)}
    base = list(NODE_COMMAND)
    common = ["--run", run, "--zenoh-mode", "peer"] + (["--tls", str(certs)] if certs is not None else [])
    rec = base + ["recorder", *common, "--out", str(output_path(str(out), run)), "--exit-on-end",
                  "--listen", ep["recorder"]]
    ctl = base + ["controller", *common, "--backend", args.backend, "--exit-on-end", "--wait-for", "recorder",
                  "--listen", ep["controller"], "--connect", ep["recorder"]]
    if args.mode == "realtime" and not args.recorder_niced:
        rec += ["--idle"]        # the recorder only on the CPU the realtime loop leaves (docs/BENCHMARKS.md)
    if getattr(args, "foxglove", None) is not None:
        rec += ["--foxglove", str(args.foxglove)]
        if getattr(args, "foxglove_insecure_view", False):
            rec += ["--foxglove-insecure-view"]
    if args.shadow:
        ctl += ["--shadow", args.shadow]
    if args.checkpoint:
        ctl += ["--checkpoint", args.checkpoint]
    if args.shadow_checkpoint:
        ctl += ["--shadow-checkpoint", args.shadow_checkpoint]
    if args.guard:
        ctl += ["--guard", args.guard]
    plant = base + ["plant", *common, "--scenario", str(args.scenario), "--mode", args.mode,
                    "--rate", repr(args.rate), "--hold", repr(args.hold), "--timeout", repr(args.timeout),
                    "--miss-budget", repr(args.miss_budget),
                    "--wait-for", "controller,recorder", "--wait-timeout", repr(UP_WAIT_TIMEOUT_S),
                    "--listen", ep["plant"],
                    "--connect", ep["recorder"], "--connect", ep["controller"]]
    knobs = knob_argv(RtKnobs(cpus=[], fifo_priority=args.fifo, mlockall=args.mlockall, gc_freeze=args.gc_freeze))
    ctl += knobs + (["--cpus", "1"] if args.pin and (os.cpu_count() or 1) > 1 else [])
    plant += knobs + (["--cpus", "0"] if args.pin else [])
    for flag in ("scheme", "n", "T", "control_period", "dt", "plant_cells", "sensor"):
        v = getattr(args, flag, None)
        if v is not None:
            plant += [f"--{flag.replace('_', '-')}", str(v)]
    return {"recorder": rec, "controller": ctl, "plant": plant}


def _own_summaries(log, instances: dict[str, str] | None) -> dict[str, schema.SummaryData]:
    """node -> its end-of-run summary, only from the node instances this ``pide up`` started (when known; else the
    one recorded last of each node)."""
    book = SummaryBook()
    for rec in log.of_kind("end"):
        try:
            book.add(schema.decode_summary(rec.data))
        except schema.SchemaError:
            continue
    if instances is None:
        return book.latest()
    # another instance's summary is not one of our nodes: another process publishing on this run
    return {node: sm for node in book.latest() if (sm := book.get(node, instances.get(node, ""))) is not None}


def summarize(mcap_path: str | Path, instances: dict[str, str] | None = None) -> dict:
    """The run summary computed from a recorded MCAP file (see the module docstring).

    ``instances``: node -> the instance id of the node this ``pide up`` started; summaries from any
    other instance are not counted.
    """
    log = read_run(mcap_path)
    summ = _own_summaries(log, instances)
    plant = summ.get("plant")
    states = log.states()
    controls = log.controls()
    topics = log.topics()
    # a producer whose summary never arrived did not say what it published: the loss is unknown, not 0
    unsummarized = [n for n in (NodeName.PLANT.value, NodeName.CONTROLLER.value) if n not in summ]
    acc = loss((s.published for s in summ.values() if s.node != NodeName.RECORDER), topics, unsummarized)
    out: dict = {
        "mcap": str(mcap_path), "file_complete": log.complete,
        "status": plant.status.value if plant else "no plant summary recorded",
        "reason": plant.reason if plant else "",
        "node_status": {n: {"status": sm.status.value, "reason": sm.reason} for n, sm in summ.items()},
        "steps": plant.steps if plant else 0,
        "states_recorded": len(states), "controls_recorded": len(controls),
        "published": acc["published_total"], "recorded": acc["recorded_total"], "lost": acc["lost_total"],
        "lost_events": acc["lost_events"],
        "lost_unknown_without": acc["summaries_missing"], "lost_by_key": {k: v for k, v in acc["lost"].items() if v},
        "messages_in_file": sum(topics.values()),
    }
    if plant:
        st = plant.stats
        out.update({
            "mode": st.get("mode"), "scenario": st.get("scenario"), "domain": st.get("domain"), "n": st.get("n"),
            "rtt_us": st.get("rtt_us", {}), "deadline_misses": plant.deadline_misses, "fallbacks": plant.fallbacks,
            "final_x_norm": plant.final_x_norm, "wall_s": st.get("wall_s"), "steps_per_s": st.get("steps_per_s"),
            "rejected_controls": st.get("rejected_controls"), "gain_solve_steps": st.get("gain_solve_steps"),
            "miss_budget_pct": st.get("miss_budget_pct"),
        })
    ctl = summ.get("controller")
    if ctl:
        out["backend"] = ctl.stats.get("backend")
        out["controller_compute_us"] = ctl.stats.get("compute_us")
        out["controller_rejected"] = ctl.stats.get("rejected")
        out["controller_skipped"] = ctl.stats.get("skipped")
        out["steps_by_law"] = ctl.stats.get("steps_by_law") or {}
    shadows = {}
    by_seq = {c.seq: c.u for c in controls}
    for b in log.shadow_backends():
        shadows[b] = control_difference(by_seq, {c.seq: c.u for c in log.controls(b)})
    out["shadow"] = shadows
    out["max_abs_U_minus_shadow"] = max((v["max_abs_diff"] for v in shadows.values()
                                         if v["max_abs_diff"] is not None), default=None)
    # every event counted by the nodes (also the ones their rate limit did not publish), by kind
    out["events"] = {}
    for sm in summ.values():
        for kind, d in (sm.stats.get("events") or {}).items():
            if isinstance(d, dict):
                out["events"][kind] = out["events"].get(kind, 0) + int(d.get("count", 0))
    out["bad_samples"] = log.bad_total()
    return out


def _misses(s: dict) -> str:
    """``672 of 3200 (21.0 %, budget 1 %)`` in realtime, the bare count otherwise."""
    misses, steps, budget = s.get("deadline_misses"), s.get("steps"), s.get("miss_budget_pct")
    if s.get("mode") != RunMode.REALTIME.value or budget is None or not steps or misses is None:
        return str(misses)
    return f"{misses} of {steps} ({100 * misses / steps:.1f} %, budget {budget:g} %)"


def _compute_note(s: dict) -> str:
    """``; controller compute p50 .. p99 .. ms`` of the applied backend: the part of the round trip spent computing."""
    stats = (s.get("controller_compute_us") or {}).get(s.get("backend") or "", {})
    if not stats.get("count"):
        return ""
    return (f"; of the round trip, the controller's compute took p50 {stats['p50'] / 1e3:.3g} ms, p99 "
            f"{stats['p99'] / 1e3:.3g} ms (the rest is the bus, the scheduling and the plant)")


def verdict(s: dict, interrupted: bool = False) -> str:
    """The word of the last line of a run that is not ok: ``stopped`` (Ctrl-C or SIGTERM), ``late`` (only the
    miss budget was exceeded: the plant ended ``late`` or ``overloaded``), else ``failed``."""
    if interrupted:
        return "stopped"
    abnormal = s.get("abnormal") or {}
    if set(abnormal) == {"plant"} and s.get("status") in (NodeStatus.LATE.value, NodeStatus.OVERLOADED.value) \
            and s.get("lost") == 0:
        return "late"
    return "failed"


def format_summary(s: dict) -> str:
    """Human-readable summary lines."""
    r = s.get("rtt_us", {}) or {}

    def f(v, fmt="{:.1f}"):
        return "-" if v is None else fmt.format(v)

    lines = [
        f"run {s.get('run', '')}: {s.get('scenario')} [{s.get('domain')}] n={s.get('n')} mode={s.get('mode')} "
        f"backend={s.get('backend')} status={s.get('status')}",
        "  bus                " + (f"secure: mutual TLS + access control, certificates {s['certs']}" if s.get("secure")
                                 else "plain TCP, unauthenticated (--secure for mutual TLS + access control)"),
        f"  steps              {s.get('steps')}  ({f(s.get('steps_per_s'), '{:.0f}')} steps/s, "
        f"wall {f(s.get('wall_s'), '{:.2f}')} s)",
        f"  messages           published {s['published']}, recorded {s['recorded']}, lost "
        + (f"{s['lost']}" + (f" (+{s['lost_events']} event(s))" if s.get("lost_events") else "")
           if s.get("lost") is not None else
           f"unknown (no summary from the {' and '.join(s.get('lost_unknown_without') or ['producers'])})") +
        f"  (states {s['states_recorded']}, controls {s['controls_recorded']})",
        f"  round trip [us]    p50 {f(r.get('p50'))}  p90 {f(r.get('p90'))}  p99 {f(r.get('p99'))}  "
        f"p99.9 {f(r.get('p99.9'))}  max {f(r.get('max'))}  (n={r.get('count', 0)})",
        f"  deadline misses    {_misses(s)}  (fallbacks {s.get('fallbacks')})",
        f"  final ||x||        {f(s.get('final_x_norm'), '{:.3e}')}",
    ]
    for b, v in (s.get("shadow") or {}).items():
        lines.append(f"  max |U - U_{b}|   {f(v['max_abs_diff'], '{:.3e}')}  (rms {f(v['rms_diff'], '{:.3e}')}, "
                     f"{v['compared']} steps)")
    if not s.get("shadow"):
        lines.append("  max |U - U_shadow| - (no --shadow)")
    if s.get("steps_by_law"):
        total = sum(s["steps_by_law"].values()) or 1
        lines.append("  guard              " + ", ".join(f"{law} {100 * k / total:.1f} %"
                                                    for law, k in s["steps_by_law"].items()) + " of the steps")
    if s.get("events"):
        lines.append("  events             " + ", ".join(f"{k} x{v}" for k, v in sorted(s["events"].items())))
    lines.append(f"  MCAP               {s['mcap']}")
    lines.append(f"  logs               {s.get('logs', '')}")
    return "\n".join(lines)


#: the backend flags ``pide up`` has (a hint names only these)
UP_BACKEND_FLAGS = frozenset({"--checkpoint", "--shadow-checkpoint", "--guard"})


def check_options(args: argparse.Namespace, run_id: str):
    """Phase 1: everything that can be refused before a process starts; returns ``(scenario, settings)``.

    The backends are built here once, so that one that cannot serve this scenario (a checkpoint of
    another grid, an unknown option) is refused in one line before any process starts.
    """
    keys.check_run(run_id)
    settings = settings_from_args(args)
    sc = scenario_from_args(args)
    check_backend_flags(args.backend, args.shadow, checkpoint=args.checkpoint, guard=args.guard,
                        shadow_checkpoint=args.shadow_checkpoint, flags=UP_BACKEND_FLAGS)
    for nm, ckpt in ((args.backend, args.checkpoint), (args.shadow, args.shadow_checkpoint)):
        if nm is not None:
            make_backend(nm, **backend_options(nm, sc, ckpt, guard=args.guard if nm == args.backend else None))
    if args.foxglove is not None:
        from recorder.foxglove.live import check_sdk, check_secure_view  # only this option needs the SDK

        check_sdk()
        if not 0 <= args.foxglove <= 65535:
            raise ValueError(f"--foxglove PORT must be in 0..65535, got {args.foxglove}")
        # refused here, before any node starts, in the recorder's words (the view binds 127.0.0.1)
        check_secure_view(bool(args.secure), "127.0.0.1", bool(args.foxglove_insecure_view))
    elif args.foxglove_insecure_view:
        raise ValueError("--foxglove-insecure-view needs --foxglove")
    mcap = output_path(str(args.out), run_id)
    if mcap.exists():
        raise ValueError(f"{mcap}: a recording of run {run_id} exists; not replaced (pick another --run)")
    return sc, settings


def check_logs(logs: dict[str, Path]) -> None:
    """Refuse, before any process starts, a node log that exists already (it is never overwritten)."""
    for name, path in logs.items():
        if path.exists() or path.is_symlink():
            raise FileExistsError(f"{path}: the {name}'s log of this run exists; not replaced (pick another --run "
                                  f"or --out, or remove it)")


def start_nodes(cmds: dict[str, list[str]], logs: dict[str, Path], instances: dict[str, str],
                procs: dict[str, subprocess.Popen] | None = None) -> dict:
    """Phase 2: the three node processes, recorder first, plant last (each with its instance id).

    All or nothing: when one cannot be started (its log cannot be created, the command fails to spawn), the
    ones already started are stopped before the error goes on. ``procs`` is filled as they start.
    """
    procs = {} if procs is None else procs
    try:
        for name in NODES:
            env = single_threaded_env()
            env["PIDE_INSTANCE"] = instances[name]
            with open(logs[name], "xb") as fh:
                procs[name] = subprocess.Popen(cmds[name], stdout=fh, stderr=subprocess.STDOUT, env=env)
    except BaseException:
        stop_started(procs)
        raise
    return procs


def stop_started(procs: dict[str, subprocess.Popen]) -> None:
    """Stop every node process of ``procs`` that still runs (SIGINT, then SIGKILL after 10 s), and reap it."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs.values():
        stop_process(p, 10)


def announce_live_view(log: Path, procs: dict, timeout_s: float = 20.0) -> None:
    """Print the live view's URL once the recorder says it is bound (nothing if the recorder failed first)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and procs["recorder"].poll() is None:
        text = log.read_text(errors="replace") if log.exists() else ""
        for line in text.splitlines():
            if "live view on " in line:
                print(f"pide up: live view on {line.split('live view on ', 1)[1]}", file=sys.stderr, flush=True)
                return
        time.sleep(0.05)


#: after the run, how long the recorder may go without writing before it is stopped, and how long it may take in all
#: to drain its queue and close its file [s]
RECORDER_STALL_S, RECORDER_LIMIT_S = 30.0, 300.0


def wait_for_the_run(procs: dict, budget_s: float, recorder_output: Callable[[], int] = lambda: 0
                     ) -> tuple[dict[str, int], list[str]]:
    """Phase 3: wait for the plant to end (a node that dies first stops the run); return exit codes, early deaths.

    Then the recorder, which may still be writing what it queued: it leaves ``SCHED_IDLE`` where that is permitted
    (the loop it yielded to is over) and is waited for as long as ``recorder_output()`` (the bytes of its file and
    log) keeps growing, at most :data:`RECORDER_LIMIT_S`."""
    codes: dict[str, int] = {}
    failed_early: list[str] = []
    deadline = time.monotonic() + budget_s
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
    if procs["recorder"].poll() is None:
        lift_idle(procs["recorder"].pid)
    codes["recorder"] = wait_while_progressing(procs["recorder"], recorder_output, RECORDER_STALL_S, RECORDER_LIMIT_S)
    return codes, failed_early


def judge(s: dict, codes: dict[str, int]) -> dict[str, str]:
    """Phase 4: what went wrong, per node (exit codes, statuses, missing summaries)."""
    abnormal = {n: f"exit code {c}" for n, c in codes.items() if c != 0}
    for n, st in s["node_status"].items():
        if st["status"] != NodeStatus.OK.value:
            abnormal[n] = f"status {st['status']}" + (f": {st['reason']}" if st["reason"] else "")
    for n in ("plant", "controller"):   # the recorder's own summary follows its file: its exit code says it
        if n not in s["node_status"] and n not in abnormal:
            abnormal[n] = "no end-of-run summary recorded"
    return abnormal


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide up``: check, start, wait, read the recording back, judge, report."""
    run_id = args.run or time.strftime("up-%Y%m%d-%H%M%S-") + str(os.getpid())
    try:
        sc, settings = check_options(args, run_id)
    except (PideError, ValueError, OSError) as exc:
        print(f"pide up: {error_line(exc, args)}", file=sys.stderr)
        return 2
    for warning in settle_warnings(sc, args.backend):
        print(f"pide up: warning: {warning}", file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ports = list(args.ports) if args.ports else free_ports(3)
    certs = None
    if args.secure:
        from services import security

        certs = out / f"{output_path(str(out), run_id).stem}.certs"
        try:
            security.generate(certs)
        except security.SecurityError as exc:
            print(f"pide up: {exc}", file=sys.stderr)
            return 2
    if args.foxglove is not None:
        args.foxglove = args.foxglove or free_ports(1)[0]
    cmds = node_commands(args, run_id, ports, out, certs)
    stem = output_path(str(out), run_id).stem      # a run id of several parts: '/' becomes '.'
    logs = {n: out / f"{stem}.{n}.log" for n in NODES}
    try:
        check_logs(logs)
    except OSError as exc:
        print(f"pide up: {exc}", file=sys.stderr)
        return 2
    instances = {n: f"{n}-{os.getpid()}-{keys.new_instance().rsplit('-', 1)[1]}" for n in NODES}
    t0 = time.monotonic()

    def _on_term(signum, frame):  # SIGTERM: the same clean shutdown as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _on_term)
    # SIGINT too, also when it came ignored (a job started with `&` from a script, `nohup`): Python then installs no
    # handler of its own, and a `kill -INT` would leave the run and its nodes going; the nodes honour it the same way
    # (services.node.STOP_SIGNALS)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    procs: dict[str, subprocess.Popen] = {}
    failed_early: list[str] = []
    interrupted = False
    try:
        try:
            start_nodes(cmds, logs, instances, procs)
        except OSError as exc:   # a log made in the meantime, a command that cannot be spawned: none left running
            what = f"{exc.filename}: {(exc.strerror or str(exc)).lower()}" if exc.filename else str(exc)
            print(f"pide up: {what}; not started (no node left running)", file=sys.stderr)
            return 2
        if args.foxglove is not None:
            announce_live_view(logs["recorder"], procs)
        budget = 120 + sc.steps * (1.0 / settings.rate_hz if settings.mode is RunMode.REALTIME else 0.02)
        mcap_path = output_path(str(out), run_id)

        def written() -> int:
            return sum(p.stat().st_size for p in (mcap_path, logs["recorder"]) if p.exists())

        codes, failed_early = wait_for_the_run(procs, budget, written)
    except KeyboardInterrupt:
        interrupted = True
        stop_started(procs)
        codes = {name: p.returncode for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    mcap = output_path(str(out), run_id)
    if failed_early:
        for n in failed_early:
            tail = logs[n].read_text(errors="replace").strip().splitlines()[-5:]
            print(f"pide up: the {n} exited (code {codes.get(n)}) before the run ended; last lines of {logs[n]}:",
                  *("    " + t for t in tail), sep="\n", file=sys.stderr)
        return 1
    if not mcap.exists():
        if interrupted:
            print(f"pide up: stopped (signal) before anything was recorded; see the logs {out / f'{stem}.*.log'}",
                  file=sys.stderr)
            return EXIT_INTERRUPTED
        print(f"pide up: no MCAP file was written ({mcap}); see {logs['recorder']}", file=sys.stderr)
        return 1
    try:
        s = summarize(mcap, instances)
    except PideError as exc:
        print(f"pide up: cannot read the recording: {exc}; see {logs['recorder']}", file=sys.stderr)
        return 1
    s.update({"run": run_id, "exit_codes": codes, "logs": str(out / f"{stem}.*.log"),
              "up_wall_s": time.monotonic() - t0, "secure": certs is not None,
              "certs": str(certs) if certs is not None else None})
    s["abnormal"] = abnormal = judge(s, codes)
    if args.json:
        print(json_dumps(s, sort_keys=True))
    else:
        print(format_summary(s))
    ok = not abnormal and s["lost"] == 0 and not interrupted
    if not ok:
        word = verdict(s, interrupted)
        if word == "stopped":
            why = f"signal; the plant ended {s.get('status')} after {s.get('steps')} of its steps"
        elif word == "late":
            why = (s.get("reason") or "past the miss budget") + _compute_note(s)
        else:
            why = "; ".join(f"{n}: {w}" for n, w in sorted(abnormal.items())) or (
                f"{s['lost']} message(s) lost" if s["lost"] is not None else "the number of lost messages is unknown")
        print(f"pide up: run {word} ({why}); see the logs {s['logs']}", file=sys.stderr)
        return EXIT_INTERRUPTED if interrupted else 1
    return 0
