"""Fault injection on real node processes on loopback, with figures (docs/RELIABILITY.md).

Usage::

    python benchmarks/faults.py [--only NAME ...] [--json] [--out DIR] [--soak-seconds 600]
                                [--flood-seconds 10] [--flood-rate 10000]

Scenarios (``--only``; default: all but ``soak``, which takes ten minutes):

controller-kill
    realtime: SIGKILL the controller mid-run, start a new one 1 s later; the plant's fallback events
    (hold, zero, recovered) and the seconds from the kill to each, and from the restart to recovery.
    lockstep: SIGKILL and restart; the plant republishes the awaited state and the run equals
    ``pide simulate`` bit for bit.
controller-stop
    realtime: SIGSTOP the controller for 1 s (and 6 s), then SIGCONT: the fallback, late answers, seconds to
    recover.
recorder-kill
    SIGKILL the recorder mid-run: seconds of data before the kill missing from the file, and the file read
    back by the mcap library's stream reader and by ``recorder.mcapfile.read_run``.
plant-kill
    SIGKILL the plant mid-run: seconds until the controller and the recorder (``--exit-on-end``) exit.
router
    every node in client mode through ``pide router``; the router killed and restarted on the same port:
    with ``--exit-on-end`` (as ``pide up`` runs them) and as long-running servers.
spoof
    the spoofing probe of tests/test_security_spoof.py (pide_testkit.probes) on a plain bus and with ``--secure``.
stops
    one-message stops: forged end/meta/summary/state messages (plain bus, and secure mode from sessions
    holding the viewer and recorder certificates); nodes still serving afterwards.
flood
    ``--flood-rate`` messages/s for ``--flood-seconds`` of random bytes onto every key of the run, and of
    valid states of another run onto the state key, against a realtime run; a run without flood as baseline.
soak
    ``pide up --mode realtime --rate 1000`` for ``--soak-seconds`` with the recorder; RSS of each node
    sampled every 5 s (psutil); published = recorded.
damaged-chunk
    a realtime ``pide up`` recording (10 s, a chunk closed every second), one byte flipped in the middle of each
    chunk in turn: chunks and messages ``read_run`` still reads, the chunk it names, and what the mcap
    library's stream reader (how ``read_run`` read before) gets from the same file.
disk-full
    (root: a small tmpfs) ``pide up`` recording onto a file system with 1 MiB free: what the recorder says, the
    file left, what ``read_run`` reads of it; and ``McapLog`` alone filling it (the error's text, kept = read).
second-writer
    a second ``pide recorder`` on the file of a recording in progress (with and without ``--overwrite``) and on a
    finished recording: refused in one line, the file byte for byte intact (sha256 before and after).
replay-live-id
    ``pide replay`` of another recording and a second ``pide plant``, both with the id of a live realtime run:
    each refused in one line (exit 2); the live run's status, misses and recording as without them.

The machine these figures come from is shared: the load average is recorded with each scenario.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import psutil  # noqa: E402

from pide_cli.local import NODE_COMMAND, free_ports, single_threaded_env, stop_process  # noqa: E402
from pide_testkit.bus import wait_until  # noqa: E402  (the one poll-until-a-condition helper)

#: nodes of a run and the verbs that start them
NODES = ("recorder", "controller", "plant")


def load() -> list[float]:
    """The 1, 5 and 15 minute load averages."""
    return [round(v, 2) for v in os.getloadavg()]


def spawn(args: list[str], log: Path) -> subprocess.Popen:
    """``python -m pide_cli ARGS`` with stdout and stderr to ``log``."""
    fh = open(log, "wb")
    p = subprocess.Popen([*NODE_COMMAND, *args], stdout=fh, stderr=subprocess.STDOUT, env=single_threaded_env())
    fh.close()
    return p


def last_json(log: Path) -> dict:
    """The JSON object a node prints last (its result), or {} if none."""
    for line in reversed(log.read_text(errors="replace").strip().splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                return {}
    return {}


# ----------------------------------------------------------------------------- soak
def _node_of(proc: psutil.Process) -> str | None:
    try:
        cmd = proc.cmdline()
    except psutil.Error:
        return None
    for i, part in enumerate(cmd[:-1]):
        if part == "pide_cli" and cmd[i + 1] in NODES:
            return cmd[i + 1]
    return None


def soak(out: Path, seconds: float, rate: float = 1000.0, sample_s: float = 5.0, extra: tuple = ()) -> dict:
    """``pide up`` realtime at ``rate`` Hz for ``seconds`` of wall time; RSS of each node every ``sample_s``.

    ``extra``: more ``pide up`` options (the realtime knobs of benchmarks/bench_realtime.py).
    """
    steps = int(round(seconds * rate))
    T = steps * 0.005                      # the preset's control period: steps = T / 0.005
    cmd = [*NODE_COMMAND, "up", "--mode", "realtime", "--rate", repr(rate), "--T", repr(T), "--out", str(out),
           "--run", "soak", "--json", *extra]
    t0 = time.monotonic()
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=single_threaded_env(), text=True)
    samples: dict[str, list[tuple[float, float]]] = {n: [] for n in NODES}
    loads = []
    stdout: list[str] = []
    reader = threading.Thread(target=lambda: stdout.append(up.stdout.read()), daemon=True)
    reader.start()
    parent = psutil.Process(up.pid)
    limit = seconds + 300
    while up.poll() is None and time.monotonic() - t0 < limit:
        now = time.monotonic() - t0
        try:
            children = parent.children()
        except psutil.Error:
            children = []
        for ch in children:
            node = _node_of(ch)
            if node is None:
                continue
            try:
                samples[node].append((round(now, 1), ch.memory_info().rss / 2**20))
            except psutil.Error:
                pass
        loads.append(load()[0])
        time.sleep(sample_s)
    if up.poll() is None:
        up.send_signal(signal.SIGINT)
    code = stop_process(up, 60)
    reader.join(timeout=10)
    err = up.stderr.read()
    try:
        summary = json.loads(stdout[0].strip().splitlines()[-1]) if stdout and stdout[0].strip() else {}
    except json.JSONDecodeError:
        summary = {}
    rss = {}
    for node, ser in samples.items():
        # from the first sample after 30 s (start-up: imports, kernel solve, first chunks) to the end
        steady = [(t, m) for t, m in ser if t >= 30.0]
        if len(steady) < 2:
            rss[node] = {"samples": len(ser)}
            continue
        ts, ms = np.array([t for t, _ in steady]), np.array([m for _, m in steady])
        slope = float(np.polyfit(ts, ms, 1)[0]) * 60.0
        rss[node] = {"samples": len(ser), "first_mb": round(float(ms[0]), 2), "last_mb": round(float(ms[-1]), 2),
                     "min_mb": round(float(ms.min()), 2), "max_mb": round(float(ms.max()), 2),
                     "spread_mb": round(float(ms.max() - ms.min()), 2),
                     "growth_mb_per_min": round(slope, 3), "series": [(t, round(m, 2)) for t, m in ser]}
    keep = ("status", "steps", "published", "recorded", "lost", "deadline_misses", "fallbacks", "rtt_us",
            "steps_per_s", "wall_s", "controller_skipped", "bad_samples", "exit_codes", "abnormal", "events")
    return {"command": " ".join(["pide", *cmd[len(NODE_COMMAND):]]), "exit_code": code, "steps_planned": steps,
            "rss": rss, "load_avg_1min": {"min": min(loads, default=None), "max": max(loads, default=None),
                                           "mean": round(float(np.mean(loads)), 2) if loads else None},
            **{k: summary.get(k) for k in keep}, "stderr_tail": err.strip().splitlines()[-5:] if code else []}


# ----------------------------------------------------------------------------- helpers of the run scenarios
_EVENT_KINDS = ("fallback_hold", "fallback_zero", "recovered", "peer_lost", "republish", "timeout")


def plant_events(log: Path) -> list[tuple[float, str, str]]:
    """``(unix time [s], kind, text)`` of the plant's logged events (log lines carry ms timestamps, UTC)."""
    import calendar

    out = []
    for line in log.read_text(errors="replace").splitlines():
        parts = line.split(" ", 4)
        if len(parts) < 5 or not parts[4].startswith("["):
            continue
        kind = parts[4][1:parts[4].find("]")]
        if kind not in _EVENT_KINDS:
            continue
        try:
            day, clock = parts[0], parts[1]
            hms, ms = clock.split(",")
            t = calendar.timegm(time.strptime(f"{day} {hms}", "%Y-%m-%d %H:%M:%S")) + int(ms) / 1000.0
        except ValueError:
            continue
        out.append((t, kind, parts[4]))
    return out


def first_after(events, kind: str, t: float) -> float | None:
    """Time of the first event of ``kind`` at or after ``t`` (None if none)."""
    return next((te for te, k, _ in events if k == kind and te >= t - 0.002), None)


def since(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else round(a - b, 3)


class Run:
    """A plant, a controller (or several) and a recorder as processes on loopback (peer mode, or client mode
    through a router when ``router`` is a port)."""

    def __init__(self, d: Path, run: str, *, mode: str = "realtime", rate: float = 200.0, wall_s: float = 6.0,
                 steps: int | None = None, controllers: int = 1, router: int | None = None, exit_on_end: bool = True,
                 hold: float = 0.25, plant_extra: tuple[str, ...] = (), tls: Path | None = None):
        """``wall_s``: realtime length of the run [s] (``steps`` = ``wall_s * rate``, or given for lockstep)."""
        self.d, self.run, self.mode, self.rate = d, run, mode, rate
        self.steps = steps if steps is not None else int(round(wall_s * rate))
        self.T = self.steps * 0.005
        proto = "tls" if tls else "tcp"
        self.ports = free_ports(2 + controllers)
        self.ep = [f"{proto}/127.0.0.1:{p}" for p in self.ports]
        self.router = router
        self.exit = ["--exit-on-end"] if exit_on_end else []
        self.tls = ["--tls", str(tls)] if tls else []
        self.plant_extra = list(plant_extra)
        self.hold = hold
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def _session(self, listen_ep: str | None, connect: list[str]) -> list[str]:
        if self.router is not None:
            return ["--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{self.router}"]
        out = ["--listen", listen_ep] if listen_ep else []
        for c in connect:
            out += ["--connect", c]
        return out + self.tls

    def start_recorder(self) -> None:
        self._spawn("recorder", ["recorder", "--run", self.run, "--out", str(self.mcap), *self.exit,
                                 *self._session(self.ep[0], [])])

    def start_controller(self, i: int = 0) -> subprocess.Popen:
        return self._spawn(f"controller{i}", ["controller", "--run", self.run, "--backend", "exact", *self.exit,
                                              *self._session(self.ep[2 + i], [self.ep[0]])])

    def start_plant(self) -> None:
        self._spawn("plant", ["plant", "--run", self.run, "--scenario", "paper-d2", "--T", repr(self.T),
                              "--mode", self.mode, "--rate", repr(self.rate), "--hold", repr(self.hold), "--json",
                              "--wait-for", "controller,recorder", *self.plant_extra,
                              *self._session(self.ep[1], [self.ep[0], *self.ep[2:]])])

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        self.logs[name] = self.d / f"{self.run}.{name}.log"
        self.procs[name] = p = spawn(args, self.logs[name])
        return p

    @property
    def mcap(self) -> Path:
        return self.d / f"{self.run}.mcap"

    def start(self) -> None:
        self.start_recorder()
        self.start_controller(0)
        self.start_plant()

    def wait_started(self, timeout: float = 90.0) -> float:
        """Block until the plant logged its start; return that moment (unix s)."""
        wait_until(lambda: f"mode={self.mode}" in self.logs["plant"].read_text(errors="replace"), timeout,
                   f"the plant of {self.run} to start")
        return time.time()

    def finish(self, grace: float = 60.0) -> dict[str, int]:
        """Wait for every process (SIGTERM then SIGKILL past ``grace``); exit codes by name."""
        codes = {"plant": stop_process(self.procs["plant"], grace)} if "plant" in self.procs else {}
        for name, p in self.procs.items():
            if name != "plant":
                codes[name] = stop_process(p, 20)
        return codes

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


def _plant_result(r: Run) -> dict:
    res = last_json(r.logs["plant"])
    keep = ("status", "reason", "steps", "deadline_misses", "fallbacks", "republished", "rejected_controls",
            "stale_controls", "overruns", "final_x_norm")
    out = {k: res.get(k) for k in keep}
    out["rtt_us"] = {k: round(v, 1) for k, v in (res.get("rtt_us") or {}).items() if k in ("p50", "p99", "max")}
    return out


# ----------------------------------------------------------------------------- controller
def controller_kill(d: Path, args) -> dict:
    """SIGKILL the controller, restart it 1 s later: realtime fallback timings, and lockstep equality."""
    out = {}
    r = Run(d, "ck-rt", wall_s=6.0, controllers=2)
    try:
        r.start()
        t_start = r.wait_started()
        time.sleep(max(0.0, t_start + 2.0 - time.time()))
        t_kill = time.time()
        r.procs["controller0"].kill()
        r.procs["controller0"].wait()
        time.sleep(1.0)
        t_restart = time.time()
        r.start_controller(1)
        codes = r.finish()
    finally:
        r.kill_all()
    ev = plant_events(r.logs["plant"])
    hold, zero = first_after(ev, "fallback_hold", t_kill), first_after(ev, "fallback_zero", t_kill)
    rec = first_after(ev, "recovered", t_restart)
    rec_text = next((txt for te, k, txt in ev if k == "recovered" and te == rec), "")
    out["realtime"] = {
        "rate_hz": r.rate, "hold_s": r.hold, "codes": codes, **_plant_result(r),
        "kill_to_hold_s": since(hold, t_kill), "kill_to_zero_s": since(zero, t_kill),
        "restart_to_recovered_s": since(rec, t_restart), "kill_to_recovered_s": since(rec, t_kill),
        "recovered_event": rec_text[:120]}
    from controller.backends import make_backend
    from controller.options import backend_options
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate
    from recorder.mcapfile import read_run

    r = Run(d, "ck-ls", mode="lockstep", steps=2400, controllers=2, plant_extra=("--republish", "0.5",
                                                                                    "--timeout", "30"))
    try:
        r.start()
        r.wait_started()
        time.sleep(1.0)
        t_kill = time.time()
        r.procs["controller0"].kill()
        r.procs["controller0"].wait()
        time.sleep(1.0)
        t_restart = time.time()
        r.start_controller(1)
        codes = r.finish(120)
    finally:
        r.kill_all()
    log = read_run(r.mcap)
    states = {}
    for s in log.states():
        states.setdefault(s.seq, s)     # the first publication of each seq (republished ones carry attempt > 0)
    sc = load_scenario("paper-d2", T=r.T)
    ref = simulate(sc, make_backend("exact", **backend_options("exact", sc)))
    applied = np.array([states[k + 1].u_applied for k in range(r.steps) if k + 1 in states])
    controls = log.controls()
    gap = [c for c in controls if c.send_wall_ns / 1e9 > t_kill]
    ev = plant_events(r.logs["plant"])
    out["lockstep"] = {
        "codes": codes, **_plant_result(r), "steps_planned": r.steps,
        "kill_to_first_control_after_restart_s": since(gap[0].send_wall_ns / 1e9 if gap else None, t_kill),
        "restart_to_first_control_s": since(gap[0].send_wall_ns / 1e9 if gap else None, t_restart),
        "republish_events": sum(1 for _, k, _ in ev if k == "republish"),
        "U_equals_simulate_bit_for_bit": bool(applied.shape == ref.U.shape and np.array_equal(applied, ref.U)),
        "final_x_norm_simulate": float(ref.x_norm()[-1])}
    return out


def controller_stop(d: Path, args) -> dict:
    """SIGSTOP the controller for 1 s and for 6 s, then SIGCONT (realtime, 200 Hz)."""
    out = {}
    for stop_s in (1.0, 6.0):
        r = Run(d, f"cs-{int(stop_s)}", wall_s=6.0 + stop_s)
        try:
            r.start()
            t_start = r.wait_started()
            time.sleep(max(0.0, t_start + 2.0 - time.time()))
            t_stop = time.time()
            r.procs["controller0"].send_signal(signal.SIGSTOP)
            time.sleep(stop_s)
            t_cont = time.time()
            r.procs["controller0"].send_signal(signal.SIGCONT)
            codes = r.finish()
        finally:
            if r.procs["controller0"].poll() is None:
                r.procs["controller0"].send_signal(signal.SIGCONT)
            r.kill_all()
        ev = plant_events(r.logs["plant"])
        rec = first_after(ev, "recovered", t_cont)
        ctl = last_json(r.logs["controller0"])
        out[f"{stop_s:g}s"] = {
            "rate_hz": r.rate, "hold_s": r.hold, "stopped_s": round(t_cont - t_stop, 3), "codes": codes,
            **_plant_result(r), "stop_to_hold_s": since(first_after(ev, "fallback_hold", t_stop), t_stop),
            "stop_to_zero_s": since(first_after(ev, "fallback_zero", t_stop), t_stop),
            "cont_to_recovered_s": since(rec, t_cont),
            "recovered_event": next((txt for te, k, txt in ev if k == "recovered" and te == rec), "")[:120],
            "controller_answered": ctl.get("answered"), "controller_skipped": ctl.get("skipped"),
            "controller_status": ctl.get("status"), "controller_reason": (ctl.get("reason") or "")[:160]}
    return out


# ----------------------------------------------------------------------------- recorder, plant
def recorder_kill(d: Path, args) -> dict:
    """SIGKILL the recorder 3 s into a realtime run; what the file keeps."""
    from mcap.stream_reader import StreamReader

    from recorder.mcapfile import read_run
    from services import keys

    r = Run(d, "rk", wall_s=6.0)
    try:
        r.start()
        t_start = r.wait_started()
        time.sleep(max(0.0, t_start + 3.0 - time.time()))
        t_kill = time.time()
        r.procs["recorder"].kill()
        r.procs["recorder"].wait()
        codes = r.finish()
    finally:
        r.kill_all()
    log = read_run(r.mcap)
    states = log.states()
    first_send = states[0].send_wall_ns / 1e9 if states else None
    last_log = max((rec.log_time for rec in log.records), default=0) / 1e9
    published_before_kill = 1 + int((t_kill - first_send) * r.rate) if first_send else None
    got, err = 0, None
    with open(r.mcap, "rb") as f:
        try:
            for _rec in StreamReader(f, validate_crcs=True).records:
                got += 1
        except Exception as exc:  # noqa: BLE001 - the cut end of a killed writer's file
            err = f"{type(exc).__name__}: {str(exc)[:100]}"
    return {"codes": codes, "flush_interval_s": 1.0, "file_bytes": r.mcap.stat().st_size,
            "read_run": {"complete": log.complete, "messages": len(log.records), "states": len(states),
                         "state_seqs_contiguous": [s.seq for s in states] == list(range(len(states))),
                         "error": log.error[:160]},
            "mcap_stream_reader": {"records": got, "error_at_end": err},
            "states_published_before_kill": published_before_kill,
            "states_lost_before_kill": (published_before_kill - len(states)) if published_before_kill else None,
            "seconds_lost_before_kill": round(t_kill - last_log, 3) if last_log else None,
            "plant_status": _plant_result(r)["status"], "state_key": keys.state(r.run)}


def plant_kill(d: Path, args) -> dict:
    """SIGKILL the plant 2 s into a realtime run; how long the controller and the recorder take to exit."""
    from recorder.mcapfile import read_run

    r = Run(d, "pk", wall_s=30.0)
    exits: dict[str, float] = {}
    try:
        r.start()
        t_start = r.wait_started()
        time.sleep(max(0.0, t_start + 2.0 - time.time()))
        t_kill = time.monotonic()
        r.procs["plant"].kill()
        r.procs["plant"].wait()
        deadline = t_kill + 15.0
        while len(exits) < 2 and time.monotonic() < deadline:
            for name in ("controller0", "recorder"):
                if name not in exits and r.procs[name].poll() is not None:
                    exits[name] = round(time.monotonic() - t_kill, 3)
            time.sleep(0.005)
        codes = {n: p.poll() for n, p in r.procs.items()}
    finally:
        r.kill_all()
    ctl = last_json(r.logs["controller0"])
    log = read_run(r.mcap)
    return {"seconds_to_exit": exits, "codes": codes, "controller_status": ctl.get("status"),
            "controller_reason": ctl.get("reason", "")[:120], "recorder_file_complete": log.complete,
            "recorder_reason": log.metadata.get("pide.recorder", {}).get("reason", "")[:120]}


# ----------------------------------------------------------------------------- router
def _router(port: int, log: Path) -> subprocess.Popen:
    return spawn(["router", "--listen", f"tcp/127.0.0.1:{port}"], log)


def router(d: Path, args) -> dict:
    """Every node a client of ``pide router``; the router killed 2 s into the run and restarted 1 s later."""
    from recorder.mcapfile import read_run

    out = {}
    for exit_on_end in (True, False):
        (port,) = free_ports(1)
        name = "rt-exit" if exit_on_end else "rt-serve"
        rlog = d / f"{name}.router.log"
        rt = _router(port, rlog)
        wait_until(lambda log=rlog: "routing on" in log.read_text(errors="replace"), 60, "the router")
        r = Run(d, name, wall_s=8.0, router=port, exit_on_end=exit_on_end)
        exits: dict[str, float] = {}
        rt2 = None
        try:
            r.start()
            t_start = r.wait_started()
            time.sleep(max(0.0, t_start + 2.0 - time.time()))
            t_kill = time.time()
            rt.kill()
            rt.wait()
            t_mono = time.monotonic()
            while time.monotonic() - t_mono < 1.0:
                for n in ("controller0", "recorder"):
                    if n not in exits and r.procs[n].poll() is not None:
                        exits[n] = round(time.monotonic() - t_mono, 3)
                time.sleep(0.005)
            t_restart = time.time()
            rt2 = _router(port, d / f"{name}.router2.log")
            while r.procs["plant"].poll() is None and time.monotonic() - t_mono < 60:
                for n in ("controller0", "recorder"):
                    if n not in exits and r.procs[n].poll() is not None:
                        exits[n] = round(time.monotonic() - t_mono, 3)
                time.sleep(0.005)
            if not exit_on_end:
                time.sleep(1.0)       # let the summaries arrive, then stop the servers as an operator would
                for n in ("controller0", "recorder"):
                    r.procs[n].send_signal(signal.SIGINT)
            codes = r.finish()
        finally:
            r.kill_all()
            for p in (rt, rt2):
                if p is not None and p.poll() is None:
                    p.send_signal(signal.SIGINT)
                    stop_process(p, 10)
        ev = plant_events(r.logs["plant"])
        rec = first_after(ev, "recovered", t_restart)
        log = read_run(r.mcap) if r.mcap.exists() else None
        states = log.states() if log else []
        res = {"codes": codes, **_plant_result(r), "seconds_to_exit_after_router_kill": exits,
               "kill_to_zero_s": since(first_after(ev, "fallback_zero", t_kill), t_kill),
               "restart_to_recovered_s": since(rec, t_restart),
               "controller_status": last_json(r.logs["controller0"]).get("status"),
               "recorded_states": len(states), "states_published": r.steps + 1,
               "recorded_after_restart": sum(1 for s in states if s.send_wall_ns / 1e9 > t_restart),
               "recorder_reason": (log.metadata.get("pide.recorder", {}).get("reason", "") if log else "")[:100]}
        out["exit_on_end" if exit_on_end else "servers"] = res
    return out


# ----------------------------------------------------------------------------- spoofing, one-message stops
def spoof(d: Path, args) -> dict:
    """The spoofing probe of tests/test_security_spoof.py, plain and secure, 4 s of plant time (800 lockstep steps)."""
    from pide_testkit.probes import spoof_probe
    from services import security

    certs = d / "pki"
    security.generate(certs, ["viewer"])
    out = {}
    for c in (None, certs):
        res = spoof_probe(d, c, T=4.0)
        res.pop("recorded_state_seqs", None)
        out["secure" if c else "plain"] = res
    return out


def stops(d: Path, args) -> dict:
    """Forged end/meta/summary/state messages against a realtime run, plain and secure: nodes still serving?"""
    from pide_testkit.probes import forgeries, fuzzed_forgeries
    from services import keys, security
    from services.node import Node
    from services.session import SessionOptions, open_session

    certs = d / "pki"
    security.generate(certs, ["viewer"])
    out = {}
    for secure in (False, True):
        run = "stops-" + ("tls" if secure else "tcp")
        r = Run(d, run, wall_s=6.0, tls=certs if secure else None)
        forged = forgeries(run) + fuzzed_forgeries(run)
        attackers, answered = [], []
        try:
            r.start()
            r.wait_started()
            roles = ("viewer", "recorder") if secure else (None,)
            for role in roles:
                opts = SessionOptions(connect=list(r.ep), tls_dir=str(certs) if secure else None,
                                      tls_role=role if secure else None)
                attackers.append(Node(open_session(opts), "viewer"))
            # a plain reader of the controls (secure: the viewer's certificate may read them)
            attackers[0].subscribe(keys.control(run), lambda smp, seen=answered: seen.append(time.monotonic()))
            wait_until(lambda seen=answered: len(seen) > 20, 30, "controls to be seen")
            t_forge = time.monotonic()
            for a in attackers:
                for key, payload in forged * 3:
                    a.put(key, payload)
            time.sleep(1.0)
            after = sum(1 for t in answered if t > t_forge + 0.5)
            alive = {n: r.procs[n].poll() is None for n in ("controller0", "recorder")}
            codes = r.finish()
        finally:
            for a in attackers:
                a.close()
            r.kill_all()
        ctl = last_json(r.logs["controller0"])
        plant = _plant_result(r)
        ev = ctl.get("events", {})
        out["secure" if secure else "plain"] = {
            "forged_messages": len(forged) * 3 * len(attackers), "kinds": len(forged),
            "controls_seen_0.5_to_1_s_after": after, "alive_1_s_after": alive, "codes": codes,
            "stops": sum(1 for v in alive.values() if not v) + sum(1 for c in codes.values() if c != 0),
            "plant_status": plant["status"], "plant_steps": plant["steps"], "steps_planned": r.steps,
            "controller_rejected": {k: v.get("count") for k, v in ev.items() if k.startswith(("rejected", "dropped"))},
        }
    return out


# ----------------------------------------------------------------------------- floods
def _flood(session, run: str, kind: str, rate: float, seconds: float) -> dict:
    """Put ``rate * seconds`` messages in 10 ms batches (a bounded loop); return what was sent and how fast."""
    from services import keys, schema

    rng = np.random.default_rng(7)
    total = int(rate * seconds)
    batch = max(1, int(rate / 100))
    if kind == "random":
        targets = [keys.state(run), keys.control(run), keys.meta(run), keys.end(run, "plant"),
                   keys.end(run, "controller"), keys.event(run, "plant"), keys.shadow(run, "exact")]
        payloads = [rng.bytes(int(k)) for k in rng.integers(1, 600, size=256)]
    else:
        targets = [keys.state(run)]
        m = 21
        payloads = [schema.encode_state("other-run", int(k), 0.005 * int(k), np.full(m, 0.3), rng.normal(size=m),
                                        rng.normal(size=(m, m)), send_mono_ns=time.monotonic_ns(),
                                        send_wall_ns=time.time_ns()) for k in range(256)]
    pubs = [session.declare_publisher(k) for k in targets]
    t0 = time.monotonic()
    sent = 0
    for i in range(0, total, batch):
        for j in range(i, min(total, i + batch)):
            pubs[j % len(pubs)].put(payloads[j % len(payloads)])
        sent = min(total, i + batch)
        wait = t0 + sent / rate - time.monotonic()
        if wait > 0:
            time.sleep(wait)
    took = time.monotonic() - t0
    for p in pubs:
        p.undeclare()
    return {"sent": sent, "seconds": round(took, 2), "achieved_rate": round(sent / took) if took else None}


def flood(d: Path, args) -> dict:
    """A realtime run (200 Hz) under a flood of random bytes / foreign-run states, and one without."""
    from recorder.mcapfile import decode_metadata_json, read_run
    from services.session import SessionOptions, open_session

    out = {}
    for kind in ("none", "random", "foreign_states"):
        run = f"flood-{kind.replace('_', '-')}"
        r = Run(d, run, wall_s=args.flood_seconds + 5.0)
        sent = {}
        try:
            r.start()
            t_start = r.wait_started()
            if kind != "none":
                time.sleep(max(0.0, t_start + 2.0 - time.time()))
                s = open_session(SessionOptions(connect=list(r.ep)))
                try:
                    sent = _flood(s, run, "random" if kind == "random" else "foreign", args.flood_rate,
                                  args.flood_seconds)
                finally:
                    s.close()
            codes = r.finish(120)
        finally:
            r.kill_all()
        log = read_run(r.mcap)
        counts = decode_metadata_json(log, "pide.recorder", "counts") or {}
        states, controls = log.states(), log.controls()
        real_u = {c.seq: c.u for c in controls}
        # nothing forged applied: each state's U was the real controller's answer to the previous seq, a held
        # earlier real answer, or 0 (fallback)
        applied_ok = all(s.u_applied == 0.0 or s.u_applied in real_u.values() for s in states[1:])
        ctl = last_json(r.logs["controller0"])
        ev = ctl.get("events", {})
        out[kind] = {
            "flood": sent, "codes": codes, **_plant_result(r), "steps_planned": r.steps,
            "controller_received": ctl.get("received"), "controller_answered": ctl.get("answered"),
            "controller_rejected_by_reason": {f"{k}/{reason}": v["count"] for k, e in ev.items()
                                              if k.startswith(("rejected", "dropped"))
                                              for reason, v in e.get("reasons", {}).items()},
            "recorder": {k: counts.get(k) for k in ("rejected", "rejected_kept", "dropped_queue_full", "lost_total",
                                                    "recorded_total", "published_total")},
            "recorded_states_all_this_run": all(s.run_id == run for s in states),
            "recorded_state_seqs_ok": [s.seq for s in states] == list(range(r.steps + 1)),
            "nothing_forged_applied": applied_ok, "file_bytes": r.mcap.stat().st_size}
    return out


# ----------------------------------------------------------------------------- files
def _flip(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0x5A
    return bytes(b)


def _stream_reader_messages(path: Path) -> int:
    """Messages the mcap library's StreamReader yields before it stops (how read_run read until the fix)."""
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    got = 0
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                got += isinstance(rec, Message)
        except Exception:  # noqa: BLE001 - where it stops is the figure
            pass
    return got


def damaged_chunk(d: Path, args) -> dict:
    """One flipped byte in each chunk of a real recording in turn: what is read, what is lost, what is named."""
    import io

    from mcap.reader import make_reader

    from recorder.mcapfile import read_run

    run = "dc"
    r = subprocess.run([*NODE_COMMAND, "up", "--T", "10", "--mode", "realtime", "--rate", "200", "--out", str(d),
                        "--run", run, "--json"], capture_output=True, text=True, timeout=300,
                       env=single_threaded_env())
    if r.returncode != 0:
        return {"error": f"pide up exited {r.returncode}: {r.stderr.strip()[-300:]}"}
    data = (d / f"{run}.mcap").read_bytes()
    whole = read_run(d / f"{run}.mcap")
    total = len(whole.records)
    cis = sorted(make_reader(io.BytesIO(data)).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    rows = []
    for i, ci in enumerate(cis):
        p = d / f"flip{i}.mcap"
        p.write_bytes(_flip(data, ci.chunk_start_offset + ci.chunk_length // 2))
        log = read_run(p)
        dmg = log.damaged_chunks
        rows.append({"chunk": i + 1, "offset": ci.chunk_start_offset, "messages_read": len(log.records),
                     "messages_lost": total - len(log.records), "lost_pct": round(100 * (total - len(log.records))
                                                                                  / total, 1),
                     "chunks_read": len(cis) - len(dmg), "named": [x.index + 1 for x in dmg],
                     "named_count_matches": bool(dmg) and dmg[0].messages == total - len(log.records),
                     "stream_reader_messages": _stream_reader_messages(p)})
        p.unlink()
    return {"chunks": len(cis), "messages": total, "file_bytes": len(data), "per_chunk": rows,
            "max_lost_pct": max(x["lost_pct"] for x in rows),
            "all_named_exactly": all(x["named"] == [x["chunk"]] and x["named_count_matches"] for x in rows)}


def disk_full(d: Path, args) -> dict:
    """A recording onto a full file system (a 1 MiB tmpfs): what is said, what is kept, what is read."""
    from pide.errors import RecordingError
    from recorder.mcapfile import McapLog, read_run
    from services import keys, schema

    if os.geteuid() != 0:
        return {"skipped": "needs root to mount a tmpfs"}
    mnt = d / "small"
    mnt.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True,
                       timeout=30)
    if m.returncode != 0:
        return {"skipped": f"mount failed: {m.stderr.strip()[:200]}"}
    out: dict = {}
    try:
        run = "df"
        r = subprocess.run([*NODE_COMMAND, "up", "--T", "15", "--mode", "realtime", "--rate", "200", "--out", str(mnt),
                            "--run", run, "--json"], capture_output=True, text=True, timeout=300,
                           env=single_threaded_env())
        f = mnt / f"{run}.mcap"
        log = read_run(f) if f.is_file() and f.stat().st_size else None
        rec_log = (mnt / f"{run}.recorder.log")
        out["pide_up"] = {"exit": r.returncode, "stderr_last_lines": r.stderr.strip().splitlines()[-3:],
                          "recorder_log_last_lines": (rec_log.read_text(errors="replace").strip().splitlines()[-3:]
                                                      if rec_log.is_file() else None),
                          "file_bytes": f.stat().st_size if f.is_file() else None,
                          "states_readable": len(log.states()) if log else 0,
                          "file_error": log.error[:200] if log else None}
        for p in mnt.iterdir():
            p.unlink()
        rng = np.random.default_rng(0)
        lg = McapLog(mnt / "direct.mcap", chunk_size=64 * 1024)
        err = None
        for k in range(1_000_000):
            x = rng.normal(size=21)
            data = schema.encode_state(run, k, k * 0.005, np.full(21, 0.5), x, np.zeros((21, 21)), send_mono_ns=k,
                                       send_wall_ns=k)
            try:
                lg.write(keys.state(run), "pide.v1.State", data, log_time=k + 1, publish_time=k + 1, sequence=k)
                if k % 200 == 0:
                    lg.sync_closed_chunks()
            except RecordingError as exc:
                err = exc
                break
        lg.finish()
        back = read_run(mnt / "direct.mcap")
        kept = int(str(err).split(" complete chunk(s) with ")[1].split()[0]) if err else None
        out["mcap_log"] = {"error": str(err), "errno": err.errno if err else None, "written": lg.messages_written,
                           "kept_said": kept, "read_back": len(back.records),
                           "kept_equals_read": kept == len(back.records)}
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)
    return out


def second_writer(d: Path, args) -> dict:
    """A second recorder on a recording in progress and on a finished one: refused, the file intact."""
    import hashlib

    run = "sw"
    target = d / f"{run}.mcap"
    up = subprocess.Popen([*NODE_COMMAND, "up", "--T", "6", "--mode", "realtime", "--rate", "200", "--out", str(d),
                           "--run", run, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          env=single_threaded_env())

    def second(*extra):
        r = subprocess.run([*NODE_COMMAND, "recorder", "--run", run, "--out", str(target), "--listen",
                            "tcp/127.0.0.1:0", *extra], capture_output=True, text=True, timeout=60,
                           env=single_threaded_env())
        return {"exit": r.returncode, "stderr_lines": len(r.stderr.strip().splitlines()),
                "stderr": r.stderr.strip()[:300]}

    out = {}
    try:
        wait_until(lambda: target.is_file() and target.stat().st_size > 0, 90, "the first recording to start")
        time.sleep(1.0)
        out["during_run"] = second()
        out["during_run_overwrite"] = second("--overwrite")
        stdout, stderr = up.communicate(timeout=120)
    finally:
        if up.poll() is None:
            up.kill()
            up.communicate()
    from recorder.mcapfile import read_run

    out["first_run_exit"] = up.returncode
    before = hashlib.sha256(target.read_bytes()).hexdigest()
    out["after_run"] = second()
    out["file_intact"] = hashlib.sha256(target.read_bytes()).hexdigest() == before
    log = read_run(target)
    out["first_recording"] = {"complete": log.complete, "states": len(log.states()), "bytes": target.stat().st_size,
                              "summary_lost": json.loads(stdout).get("lost") if stdout.strip() else None}
    return out


def replay_live_id(d: Path, args) -> dict:
    """``pide replay`` of another recording, and a second ``pide plant``, aimed at the id of a live realtime run.

    Both must be refused in one line (exit 2) and the live run must end as if they had not been started.
    """
    base_dir = d / "base"
    subprocess.run([*NODE_COMMAND, "up", "--run", "base", "--T", "0.5", "--out", str(base_dir)], capture_output=True,
                   timeout=180, env=single_threaded_env(), check=True)
    base = next(base_dir.glob("base*.mcap"))
    r = Run(d, "live", wall_s=6.0)
    out: dict = {"load_before": load()}
    try:
        r.start()
        r.wait_started()
        connect = [a for e in r.ep for a in ("--connect", e)]
        for name, argv in (("replay", ["replay", str(base), "--run", r.run, "--rate", "max", *connect]),
                           ("plant2", ["plant", "--run", r.run, "--T", "1", "--wait-for", "", *connect])):
            t0 = time.monotonic()
            res = subprocess.run([*NODE_COMMAND, *argv], capture_output=True, text=True, timeout=60,
                                 env=single_threaded_env())
            lines = [ln for ln in res.stderr.splitlines() + res.stdout.splitlines() if ln.startswith("pide ")]
            out[name] = {"exit": res.returncode, "refusal_lines": len(lines), "line": lines[0][:240] if lines else "",
                         "traceback": "Traceback" in res.stderr, "seconds": round(time.monotonic() - t0, 2)}
        out["codes"] = r.finish()
    finally:
        r.kill_all()
    out["plant"] = _plant_result(r)
    from recorder.mcapfile import read_run

    log = read_run(r.mcap)
    out["recording"] = {"complete": log.complete, "states": len(log.states()),
                        "seqs_in_order": [s.seq for s in log.states()] == list(range(len(log.states())))}
    return out


SCENARIOS = {"controller-kill": controller_kill, "controller-stop": controller_stop, "recorder-kill": recorder_kill,
             "plant-kill": plant_kill, "router": router, "spoof": spoof, "stops": stops, "flood": flood,
             "damaged-chunk": damaged_chunk, "disk-full": disk_full, "second-writer": second_writer,
             "replay-live-id": replay_live_id,
             "soak": None}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="*", help=f"scenarios to run (default: all but soak): {', '.join(SCENARIOS)}")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on stdout")
    p.add_argument("--out", default=None, help="directory for the runs' files (default: a temporary one)")
    p.add_argument("--soak-seconds", type=float, default=600.0, help="wall seconds of the soak (default: %(default)s)")
    p.add_argument("--flood-seconds", type=float, default=10.0, help="seconds of each flood (default: %(default)s)")
    p.add_argument("--flood-rate", type=float, default=10000.0, help="flood messages per second (default: %(default)s)")
    args = p.parse_args(argv)
    names = args.only or [n for n in SCENARIOS if n != "soak"]
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        print(f"faults: unknown scenario(s) {unknown}; choose from {', '.join(SCENARIOS)}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        out.mkdir(parents=True, exist_ok=True)
        results = {}
        for name in names:
            t0 = time.monotonic()
            d = out / name
            d.mkdir(exist_ok=True)
            print(f"faults: {name} ...", file=sys.stderr, flush=True)
            if name == "soak":
                r = soak(d, args.soak_seconds)
            else:
                r = SCENARIOS[name](d, args)
            r["load_avg_at_end"] = load()
            r["scenario_wall_s"] = round(time.monotonic() - t0, 1)
            results[name] = r
            print(f"faults: {name}: {json.dumps(r, default=str)[:2000]}", file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps({"results": results, "cpus": os.cpu_count()}, sort_keys=True, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
