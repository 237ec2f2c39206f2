"""``pide replay RUN.mcap``: feed recorded states to a controller again.

Two ways:

``--offline --backend X``
    No middleware: evaluate backend X on every recorded state and compare with the
    recorded applied U (and with each recorded shadow): count, max and RMS difference.
on the bus (default)
    Act as the plant of a new run (``--run``, default ``<original>-replay``): publish the
    recorded RunMeta (also served by a queryable) and then every recorded state (re-encoded
    with the new run id, same seq, t, tau, x, u; one per seq) with the original timing
    (``--rate original``, from the recorded publish times), as fast as possible (``--rate max``)
    or at a fixed rate in Hz; count the live controller's answers and compare them with the
    recorded U. The last state is flagged final and the replay ends with
    ``pide/<run>/end/plant``, so a controller started with ``--exit-on-end`` exits.

A truncated or damaged file is replayed as far as it could be read (the output says so);
nothing readable is an error (exit status 2).
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import time

import numpy as np

from controller.backends import available, make_backend
from controller.options import backend_options
from pide.errors import InputError, PideError
from pide.scenario import Scenario
from recorder.mcapfile import read_run
from services import keys, runtime, schema
from services.enums import LogLevel, NodeStatus, RunMode
from services.node import Node
from services.session import add_session_args, open_session, options_from_args

DEFAULT_WAIT_TIMEOUT_S = 30.0
DEFAULT_ANSWER_TIMEOUT_S = 2.0


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide replay``."""
    parser.add_argument("mcap", help="recorded run (.mcap)")
    parser.add_argument("--offline", action="store_true", help="evaluate --backend on the states, no middleware")
    parser.add_argument("--backend", default="exact",
                        help=f"offline: backend to evaluate: {', '.join(available())} (default: %(default)s)")
    parser.add_argument("--checkpoint", help="offline: checkpoint of a learned backend (default: the shipped one)")
    parser.add_argument("--rate", default="original",
                        help="bus: 'original' timing, 'max', or a rate in Hz (default: %(default)s)")
    parser.add_argument("--run", default=None, help="bus: run id of the replay (default: <original>-replay)")
    parser.add_argument("--wait-for", default="controller",
                        help="bus: nodes to wait for before publishing, '' for none (default: %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=DEFAULT_WAIT_TIMEOUT_S,
                        help="bus: seconds to wait for the --wait-for nodes (default: %(default)s)")
    parser.add_argument("--answer-timeout", type=float, default=DEFAULT_ANSWER_TIMEOUT_S,
                        help="bus: seconds to wait for the last answers after the last state (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    add_session_args(parser)


def _diff(a: dict[int, float], b: dict[int, float]) -> dict:
    common = sorted(set(a) & set(b))
    d = np.array([a[k] - b[k] for k in common])
    return {"compared": len(common), "max_abs_diff": float(np.abs(d).max()) if d.size else None,
            "rms_diff": float(np.sqrt(np.mean(d**2))) if d.size else None}


def _readable(log) -> tuple[list, schema.MetaData]:
    """The recorded states (one per seq, the last publication) and metadata, or InputError saying what is missing."""
    states = {s.seq: s for s in log.states()}
    meta = log.meta()
    missing = []
    if meta is None:
        missing.append("no run metadata (pide/<run>/meta)")
    if not states:
        missing.append("no states")
    if missing:
        where = "" if log.complete else f" (read up to where {log.error})"
        raise InputError(f"{log.path}: nothing to replay: {' and '.join(missing)}{where}")
    return [states[k] for k in sorted(states)], meta


def offline(log, backend: str, checkpoint: str | None) -> dict:
    """Evaluate ``backend`` on every recorded state; compare with the recorded U and shadows."""
    states, meta = _readable(log)
    states = [s for s in states if not s.final]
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
    controls = log.controls()
    recorded = {c.seq: c.u for c in controls}
    out = {"mcap": log.path, "mode": "offline", "backend": backend, "states": len(states), "evaluated": len(ours),
           "rejected": len(rejected), "rejections": rejected[:10], "eval_wall_s": wall,
           "vs_recorded": _diff(ours, recorded), "recorded_backend": controls[0].backend if controls else None,
           "file_complete": log.complete, "file_error": log.error, "bad_samples": log.bad}
    out["vs_shadow"] = {sb: _diff(ours, {c.seq: c.u for c in log.controls(sb)}) for sb in log.shadow_backends()}
    return out


def on_bus(log, args) -> dict:
    """Publish the recorded states as a plant would; collect and compare the answers."""
    states, meta = _readable(log)
    run = keys.check_run(args.run or f"{meta.run_id}-replay")
    if args.rate not in ("original", "max"):
        try:
            rate = float(args.rate)
        except ValueError:
            raise InputError(f"--rate must be 'original', 'max' or a number of Hz, got {args.rate!r}") from None
        if not rate > 0:
            raise InputError(f"--rate must be > 0 Hz, got {rate}")
    rec_pub = {r.sequence: r.publish_time for r in log.of_kind("state")}
    meta_payload = schema.encode_meta(run, meta.scenario, n=meta.n, control_period=meta.control_period,
                                      steps=meta.steps, mode=RunMode.REPLAY, rate_hz=meta.rate_hz,
                                      versions=runtime.versions(), scheme=meta.scheme, domain=meta.domain)
    wait = [keys.check_chunk(w.strip(), "node name") for w in args.wait_for.split(",") if w.strip()]
    opts = options_from_args(args)
    answers: queue.SimpleQueue = queue.SimpleQueue()
    with Node(open_session(opts), "plant", log=runtime.setup_logging("replay")) as node:
        node.subscribe(keys.control(run), lambda smp: answers.put(smp.payload.to_bytes()), "control subscriber")
        node.queryable(keys.meta(run), lambda q: q.reply(keys.meta(run), meta_payload), "meta queryable")
        node.declare_alive(run)
        if wait:
            eps = ", ".join(opts.listen + opts.connect) or "(no endpoint)"
            print(f"pide replay: {len(states)} states of {log.path} as run {run}; waiting up to {args.wait_timeout} s "
                  f"for {', '.join(wait)} on pide/{run}/alive/*. Attach one with: pide controller --run {run} "
                  f"--exit-on-end --connect <an endpoint of this replay: {eps}>", file=sys.stderr, flush=True)
            missing = node.wait_for(run, wait, args.wait_timeout)
            if missing:
                raise InputError(f"node(s) {sorted(missing)} not alive on pide/{run}/alive/* after "
                                 f"{args.wait_timeout} s")
        node.put(keys.meta(run), meta_payload)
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
            node.put(keys.state(run), schema.encode_state(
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
            except schema.SchemaError as exc:
                bad += 1
                node.note(run, LogLevel.WARNING, "rejected_control", f"answer ignored: {exc}", reason=exc.reason)
        node.end(run, NodeStatus.OK, steps=len(states) - 1, stats={"replay_of": log.path, "rate": args.rate})
        time.sleep(0.1)
    recorded = {c.seq: c.u for c in log.controls()}
    return {"mcap": log.path, "mode": "bus", "run": run, "rate": args.rate, "states_sent": len(states),
            "answers_expected": expected, "answered": len(got), "bad_answers": bad, "send_wall_s": wall,
            "vs_recorded": _diff(got, recorded), "file_complete": log.complete, "file_error": log.error}


def _num(v, fmt: str = "{:.4g}") -> str:
    return "-" if v is None else fmt.format(v)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide replay``."""
    try:
        log = read_run(args.mcap)
        out = offline(log, args.backend, args.checkpoint) if args.offline else on_bus(log, args)
    except (PideError, ValueError, OSError) as exc:
        print(f"pide replay: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out, sort_keys=True))
        return 0
    if not out["file_complete"]:
        print(f"pide replay: {log.path}: {out['file_error']}; replayed what was readable", file=sys.stderr)
    v = out["vs_recorded"]
    head = (f"offline {out['backend']} on {out['states']} states" if args.offline
            else f"bus replay as run {out['run']} ({out['rate']}): {out['answered']}/{out['answers_expected']} answered")
    if v["compared"]:
        print(f"{head}; vs recorded U: {v['compared']} compared, max |dU| = {_num(v['max_abs_diff'])}, "
              f"rms = {_num(v['rms_diff'])}")
    else:
        print(f"{head}; no recorded U to compare with")
    for sb, d in out.get("vs_shadow", {}).items():
        print(f"  vs recorded shadow {sb}: max |dU| = {_num(d['max_abs_diff'])}, rms = {_num(d['rms_diff'])}")
    return 0
