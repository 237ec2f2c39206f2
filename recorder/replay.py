"""``pide replay RUN.mcap``: feed recorded states to a controller again.

Two ways:

``--offline --backend X``
    No middleware: evaluate backend X on every recorded state and compare with the
    recorded applied U (and with each recorded shadow): count, max and RMS difference.
on the bus (default)
    Act as the plant of a new run (``--run``, default ``<original>-replay``): publish the
    recorded RunMeta (also served by a queryable) and then every recorded state (re-encoded
    with the new run id, same seq, t, tau, x, u) with the original timing (``--rate
    original``, from the recorded publish times), as fast as possible (``--rate max``) or at
    a fixed rate in Hz; count the live controller's answers and compare them with the
    recorded U. The last state is flagged final and the replay ends with
    ``pide/<run>/end/plant``, so a controller started with ``--exit-on-end`` exits.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time

import numpy as np

from services.session import add_session_args


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide replay``."""
    parser.add_argument("mcap", help="recorded run (.mcap)")
    parser.add_argument("--offline", action="store_true", help="evaluate --backend on the states, no middleware")
    parser.add_argument("--backend", default="exact", help="offline: backend to evaluate")
    parser.add_argument("--checkpoint", help="offline: checkpoint of a learned backend")
    parser.add_argument("--rate", default="original", help="bus: 'original' timing, 'max', or a rate in Hz")
    parser.add_argument("--run", default=None, help="bus: run id of the replay (default <original>-replay)")
    parser.add_argument("--wait-for", default="controller", help="bus: nodes to wait for ('' for none)")
    parser.add_argument("--wait-timeout", type=float, default=30.0)
    parser.add_argument("--answer-timeout", type=float, default=2.0,
                        help="bus: seconds to wait for the last answers after the last state")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_session_args(parser)


def _diff(a: dict[int, float], b: dict[int, float]) -> dict:
    common = sorted(set(a) & set(b))
    d = np.array([a[k] - b[k] for k in common])
    return {"compared": len(common), "max_abs_diff": float(np.abs(d).max()) if d.size else None,
            "rms_diff": float(np.sqrt(np.mean(d**2))) if d.size else None}


def offline(log, backend: str, checkpoint: str | None) -> dict:
    """Evaluate ``backend`` on every recorded state; compare with the recorded U and shadows."""
    from controller.backends import make_backend
    from controller.options import backend_options

    from pide.scenario import Scenario

    states = [s for s in log.states() if not s.final]
    if not states:
        raise ValueError(f"{log.path}: no recorded states to replay")
    meta = log.meta()
    if meta is None:
        raise ValueError(f"{log.path}: no recorded run metadata (pide/<run>/meta): the scenario is unknown")
    b = make_backend(backend, **backend_options(backend, Scenario.from_dict(meta.scenario), checkpoint))
    ours: dict[int, float] = {}
    rejected: list[str] = []
    t0 = time.perf_counter()
    for s in states:
        try:
            ours[s.seq] = float(b.control(s.tau, s.x, s.u))
        except ValueError as exc:
            rejected.append(f"seq {s.seq}: {exc}")
    wall = time.perf_counter() - t0
    recorded = {c.seq: c.u for c in log.controls()}
    out = {"mcap": log.path, "mode": "offline", "backend": backend, "states": len(states), "evaluated": len(ours),
           "rejected": len(rejected), "rejections": rejected[:10], "eval_wall_s": wall,
           "vs_recorded": _diff(ours, recorded),
           "recorded_backend": (log.controls()[0].backend if recorded else None)}
    out["vs_shadow"] = {sb: _diff(ours, {c.seq: c.u for c in log.controls(sb)}) for sb in log.shadow_backends()}
    return out


def on_bus(log, args) -> dict:
    """Publish the recorded states as a plant would; collect and compare the answers."""
    import zenoh

    from services import keys, runtime, schema
    from services.session import open_session, options_from_args

    meta = log.meta()
    states = log.states()
    if meta is None or not states:
        raise ValueError(f"{log.path}: needs the recorded run metadata and states to replay on the bus")
    run = args.run or f"{meta.run_id}-replay"
    keys.check_chunk(run, "run id")
    if args.rate not in ("original", "max"):
        try:
            rate = float(args.rate)
        except ValueError:
            raise ValueError(f"--rate must be 'original', 'max' or a number of Hz, got {args.rate!r}") from None
        if not rate > 0:
            raise ValueError(f"--rate must be > 0 Hz, got {rate}")
    rec_pub = {r.sequence: r.publish_time for r in log.of_kind("state")}
    meta_payload = schema.encode_meta(run, meta.scenario, n=meta.n, control_period=meta.control_period,
                                      steps=meta.steps, mode="replay", rate_hz=meta.rate_hz,
                                      versions=runtime.versions(), scheme=meta.scheme, domain=meta.domain)
    log_ = runtime.setup_logging("replay")
    bus = runtime.Bus(open_session(options_from_args(args)), run, "plant", log_)
    answers: queue.SimpleQueue = queue.SimpleQueue()
    try:
        s = bus.session
        sub = s.declare_subscriber(keys.control(run), zenoh.handlers.Callback(
            lambda smp: answers.put(smp.payload.to_bytes()), indirect=False))
        qbl = s.declare_queryable(keys.meta(run), zenoh.handlers.Callback(
            lambda q: q.reply(keys.meta(run), meta_payload), indirect=False))
        bus.declare_alive()
        wait = [w.strip() for w in args.wait_for.split(",") if w.strip()]
        missing = bus.wait_for(wait, args.wait_timeout) if wait else set()
        if missing:
            raise RuntimeError(f"node(s) {sorted(missing)} not alive on pide/{run}/alive/* after {args.wait_timeout} s")
        bus.put(keys.meta(run), meta_payload)
        t_start = time.monotonic()
        first_pub = states[0].send_wall_ns or rec_pub.get(states[0].seq, 0)
        for i, st in enumerate(states):
            if args.rate == "original":
                target = t_start + ((st.send_wall_ns or rec_pub.get(st.seq, first_pub)) - first_pub) / 1e9
            elif args.rate == "max":
                target = 0.0
            else:
                target = t_start + i / float(args.rate)
            now = time.monotonic()
            if target > now:
                time.sleep(target - now)
            bus.put(keys.state(run), schema.encode_state(
                run, st.seq, st.t, st.tau, st.x, st.u, u_applied=st.u_applied, last_rtt_ns=st.last_rtt_ns,
                final=(i == len(states) - 1)))
        wall = time.monotonic() - t_start
        expected = len(states) - 1  # the last one is flagged final and not answered
        got: dict[int, float] = {}
        bad = 0
        deadline = time.monotonic() + args.answer_timeout
        while time.monotonic() < deadline and len(got) < expected:
            try:
                payload = answers.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                c = schema.decode_control(payload, run_id=run)
                got[c.seq] = c.u
            except schema.SchemaError:
                bad += 1
        while True:
            try:
                c = schema.decode_control(answers.get_nowait(), run_id=run, require_finite=False)
                got[c.seq] = c.u
            except queue.Empty:
                break
        bus.end("ok", steps=len(states) - 1, stats={"replay_of": log.path, "rate": args.rate})
        time.sleep(0.1)
        sub.undeclare()
        qbl.undeclare()
    finally:
        bus.close()
    recorded = {c.seq: c.u for c in log.controls()}
    return {"mcap": log.path, "mode": "bus", "run": run, "rate": args.rate, "states_sent": len(states),
            "answers_expected": expected, "answered": len(got), "bad_answers": bad, "send_wall_s": wall,
            "vs_recorded": _diff(got, recorded)}


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide replay``."""
    from recorder.mcapfile import read_run

    try:
        log = read_run(args.mcap)
        out = offline(log, args.backend, args.checkpoint) if args.offline else on_bus(log, args)
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"pide replay: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out, sort_keys=True))
    else:
        v = out["vs_recorded"]
        head = (f"offline {out['backend']} on {out['states']} states" if args.offline
                else f"bus replay as run {out['run']} ({out['rate']}): {out['answered']}/{out['answers_expected']} answered")
        print(f"{head}; vs recorded U: {v['compared']} compared, max |dU| = {v['max_abs_diff']}, rms = {v['rms_diff']}")
        for sb, d in out.get("vs_shadow", {}).items():
            print(f"  vs recorded shadow {sb}: max |dU| = {d['max_abs_diff']}, rms = {d['rms_diff']}")
    return 0
