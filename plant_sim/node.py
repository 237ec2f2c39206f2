"""``pide plant``: the plant simulator as a Zenoh node.

Publishes ``State`` on ``pide/<run>/state`` once per control period (seq k = 0..K, the last
one, at t = T, flagged ``final`` and not answered), applies ``Control`` from
``pide/<run>/control``, publishes ``RunMeta`` on ``pide/<run>/meta`` (put at start and served
by a queryable for late joiners), events on ``pide/<run>/event/plant`` and, at the end, its
``NodeSummary`` on ``pide/<run>/end/plant`` (the end-of-run signal).

Modes
-----
lockstep (default)
    After publishing state k it waits (``--timeout`` seconds) for the control answering seq
    k and applies exactly that one: the run is deterministic and its trajectory equals
    ``pide simulate`` of the same scenario. Controls answering another seq, or with a
    non-finite U, are rejected (logged) and never applied. Without an answer the same state is
    published again every ``--republish`` seconds (so a restarted controller picks the run up
    where it was); ``--timeout`` seconds after its first publication the run ends with an
    error status.
realtime ``--rate HZ``
    A fixed-rate monotonic clock: state k is published at ``t0 + k/HZ``; at the next tick
    the newest valid U received so far is applied. A tick without the control answering
    the previous state is a deadline miss; the plant then holds the newest valid U for at
    most ``--hold`` seconds (since it arrived), then applies U = 0 — both logged as events —
    and logs the recovery when answers come back.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time

import numpy as np

# the scenario flags and their parsing are shared with ``pide simulate`` (re-exported for ``pide up``)
from pide.cli_args import add_scenario_args, scenario_from_args
from pide.norms import l2_norm
from services import keys, runtime, schema
from services.metrics import hist_stats, new_histogram
from services.session import add_session_args, open_session, options_from_args

NODE = "plant"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the plant's options."""
    add_scenario_args(parser)
    parser.add_argument("--run", default="default", help="run id (key prefix pide/<run>/)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--rate", type=float, default=200.0, help="realtime: control periods per wall second [Hz]")
    parser.add_argument("--timeout", type=float, default=5.0, help="lockstep: seconds to wait for each control")
    parser.add_argument("--republish", type=float, default=1.0,
                        help="lockstep: publish the awaited state again after this many seconds (0: never)")
    parser.add_argument("--hold", type=float, default=0.25,
                        help="realtime fallback: hold the newest valid U at most this long [s], then U = 0")
    parser.add_argument("--wait-for", default="controller",
                        help="comma-separated nodes to wait for before starting (liveliness), '' for none")
    parser.add_argument("--wait-timeout", type=float, default=30.0, help="seconds to wait for --wait-for nodes")
    parser.add_argument("--linger", type=float, default=0.2,
                        help="seconds to keep the session after the end message (lets it drain)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_session_args(parser)


class PlantNode:
    """The plant loop on a :class:`services.runtime.Bus`.

    Parameters
    ----------
    bus : services.runtime.Bus
    scenario : pide.scenario.Scenario
    mode : {"lockstep", "realtime"}
    rate : float
        Realtime ticks per second [Hz].
    timeout : float
        Lockstep wait per control [s].
    hold : float
        Realtime: longest hold of the newest valid U [s] before U = 0.
    republish : float
        Lockstep: publish the awaited state again after this many seconds without its control
        (0: never), so a controller (re)started after the state went out still answers it.
    """

    MAX_EVENTS_PER_KIND = 20  # events of one kind published per run (all are counted)
    LOG_EVERY_FALLBACK = 20   # fallback episodes logged even when they last one missed deadline

    def __init__(self, bus, scenario, mode: str = "lockstep", rate: float = 200.0, timeout: float = 5.0,
                 hold: float = 0.25, republish: float = 1.0):
        from plant_sim import make_plant

        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"plant mode must be 'lockstep' or 'realtime', got {mode!r}")
        if mode == "realtime" and not (rate > 0 and math.isfinite(rate)):
            raise ValueError(f"--rate must be a positive number of Hz, got {rate}")
        if not timeout > 0:
            raise ValueError(f"--timeout must be > 0 s, got {timeout}")
        if not hold >= 0:
            raise ValueError(f"--hold must be >= 0 s, got {hold}")
        self.bus, self.sc, self.mode, self.rate, self.timeout, self.hold = bus, scenario, mode, rate, timeout, hold
        self.republish = republish
        self.republished = 0
        self.plant = make_plant(scenario)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.event_counts: dict[str, int] = {}
        self.rtt = new_histogram()
        self.rejected = 0
        self.stale = 0
        self.deadline_misses = 0
        self.overruns = 0
        self.fallbacks = 0
        self.gain_solve_steps = 0
        self.U_applied: list[float] = []
        self.last_state_payload = b""
        import threading

        self._ls_lock = threading.Lock()
        self._ls = None  # lockstep progress, shared with the Zenoh callback
        self._subs = []
        self.meta_payload = schema.encode_meta(
            bus.run, scenario.to_dict(), n=scenario.n, control_period=scenario.control_period,
            steps=scenario.steps, mode=mode, rate_hz=rate if mode == "realtime" else 0.0,
            versions=runtime.versions(), scheme=scenario.scheme, domain=scenario.domain)

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        """Declare the control subscriber and the meta queryable, then the liveliness token."""
        import zenoh

        run = self.bus.run

        lockstep = self.mode == "lockstep"

        def on_control(smp):
            t = time.monotonic_ns()
            try:
                item = (t, schema.decode_control(smp.payload.to_bytes(), run_id=run), None)
            except schema.SchemaError as exc:
                item = (t, None, str(exc))
            if lockstep:
                self._lockstep_on_control(*item)
            else:
                self.q.put(item)

        def on_query(query):
            query.reply(keys.meta(run), self.meta_payload)

        s = self.bus.session
        self._subs.append(s.declare_subscriber(keys.control(run), zenoh.handlers.Callback(on_control, indirect=False)))
        self._subs.append(s.declare_queryable(keys.meta(run), zenoh.handlers.Callback(on_query, indirect=False)))
        self.bus.publisher(keys.state(run))
        self.bus.declare_alive()

    #: event kinds that are always published (fallback transitions); others are capped per run
    ALWAYS = ("fallback_hold", "fallback_zero", "recovered", "timeout", "republish")

    def _event(self, level: str, kind: str, text: str, seq: int = 0, value: float = 0.0) -> None:
        c = self.event_counts.get(kind, 0)
        self.event_counts[kind] = c + 1
        if c < self.MAX_EVENTS_PER_KIND or kind in self.ALWAYS:
            self.bus.event(level, kind, text, seq=seq, value=value)
        elif c == self.MAX_EVENTS_PER_KIND:
            self.bus.event(level, kind, f"more '{kind}' events suppressed (all are counted in the summary)", seq=seq)

    def _record_rtt(self, rtt_ns: int, ctrl) -> None:
        # a step whose control re-solved gains (new tau) is timed apart, as a solve, not as latency
        if ctrl.gain_solve_ns > 0:
            self.gain_solve_steps += 1
        else:
            self.rtt.record_value(max(1, rtt_ns))

    def _publish_state(self, obs, u_prev: float, last_rtt: int, final: bool = False) -> int:
        t_send = time.monotonic_ns()
        payload = schema.encode_state(self.bus.run, obs.k, obs.t, obs.tau, obs.x, obs.u, u_applied=u_prev,
                                      last_rtt_ns=last_rtt, send_mono_ns=t_send, final=final)
        self.bus.put(keys.state(self.bus.run), payload)
        self.last_state_payload = payload
        return t_send

    # ------------------------------------------------------------------ loops
    def run(self, stop=None) -> dict:
        """Run the scenario to T (or until ``stop`` is set / a lockstep timeout); return the summary dict."""
        self.bus.put(keys.meta(self.bus.run), self.meta_payload)
        t0 = time.perf_counter()
        if self.mode == "lockstep":
            status = self._lockstep(stop)
        else:
            status = self._realtime(stop)
        wall = time.perf_counter() - t0
        obs = self.plant.observe()
        steps = len(self.U_applied)
        stats = {
            "mode": self.mode, "rate_hz": self.rate if self.mode == "realtime" else 0.0, "wall_s": wall,
            "steps_per_s": steps / wall if wall > 0 else 0.0, "rtt_us": hist_stats(self.rtt),
            "rejected_controls": self.rejected, "gain_solve_steps": self.gain_solve_steps,
            "republished": self.republished, "stale_controls": self.stale, "overruns": self.overruns,
            "events": dict(self.event_counts), "scenario": self.sc.name, "n": self.sc.n,
            "scheme": self.sc.scheme, "domain": self.sc.domain, "t_final": obs.t, "steps_planned": self.sc.steps,
        }
        final_norm = l2_norm(obs.x)
        self.bus.end(status, steps=steps, deadline_misses=self.deadline_misses, fallbacks=self.fallbacks,
                     final_x_norm=final_norm, stats=stats)
        return {"status": status, "steps": steps, "deadline_misses": self.deadline_misses,
                "fallbacks": self.fallbacks, "final_x_norm": final_norm, "published": dict(self.bus.published),
                **stats}

    def _lockstep_on_control(self, t_recv: int, ctrl, err) -> None:
        """Lockstep, on the Zenoh thread: apply the control answering the current seq and publish the next state.

        Stepping right in the subscriber callback saves a thread hand-off per step; the main
        thread only watches for the end, a timeout or a stop signal.
        """
        with self._ls_lock:
            ls = self._ls
            if ls is None or ls["status"] is not None:
                return
            k = ls["k"]
            if err is not None:
                self.rejected += 1
                self._event("warning", "rejected_control", f"control rejected, not applied: {err}", seq=k)
                return
            if ctrl.seq != k:
                self.stale += 1
                self._event("warning", "stale_control",
                            f"control answering seq {ctrl.seq} ignored while waiting for seq {k}", seq=k)
                return
            rtt = t_recv - ls["t_send"]
            self._record_rtt(rtt, ctrl)
            self.plant.step(ctrl.u)  # finite: decode_control rejected anything else
            self.U_applied.append(ctrl.u)
            ls["k"] = k = k + 1
            obs = self.plant.observe()
            final = k == self.sc.steps
            ls["t_send"] = ls["t_first"] = self._publish_state(obs, ctrl.u, rtt, final=final)
            ls["obs"], ls["u_prev"], ls["rtt"] = obs, ctrl.u, rtt
            if final:
                ls["status"] = "ok"
                ls["done"].set()

    def _lockstep(self, stop) -> str:
        import threading

        if self.sc.steps == 0:
            self._publish_state(self.plant.observe(), float(self.sc.problem.x0(np.array([0.0]))[0]), -1, final=True)
            return "ok"
        u_prev = float(self.sc.problem.x0(np.array([0.0]))[0])
        timeout_ns = int(self.timeout * 1e9)
        done = threading.Event()
        republish_ns = int(self.republish * 1e9) if self.republish > 0 else None
        with self._ls_lock:
            obs = self.plant.observe()
            t = self._publish_state(obs, u_prev, -1)
            self._ls = {"k": 0, "t_send": t, "t_first": t, "status": None, "done": done, "obs": obs,
                        "u_prev": u_prev, "rtt": -1}
        while not done.wait(0.02):
            with self._ls_lock:
                ls = self._ls
                if ls["status"] is not None:
                    break
                k = ls["k"]
                now = time.monotonic_ns()
                if stop is not None and stop.is_set():
                    ls["status"] = f"stopped at seq {k} (signal)"
                elif now - ls["t_first"] > timeout_ns:
                    ls["status"] = f"timeout: no valid control for seq {k} within {self.timeout} s"
                    self._event("error", "timeout", f"no valid control for seq {k} within {self.timeout} s; "
                                                    "run stopped", seq=k)
                elif republish_ns is not None and now - ls["t_send"] > republish_ns:
                    # e.g. a controller restarted after the state went out: publish the same state again
                    self.republished += 1
                    self._event("warning", "republish", f"no control for seq {k} after "
                                f"{(now - ls['t_first']) / 1e9:.2f} s: publishing state {k} again", seq=k)
                    ls["t_send"] = self._publish_state(ls["obs"], ls["u_prev"], ls["rtt"])
        with self._ls_lock:
            status = self._ls["status"]
            self._ls = None
        return status

    def _realtime(self, stop) -> str:
        K = self.sc.steps
        plant = self.plant
        period_ns = int(round(1e9 / self.rate))
        hold_ns = int(self.hold * 1e9)
        send_times: dict[int, int] = {}
        newest = None           # (recv_ns, ControlData): valid control with the highest seq so far
        in_fallback = None      # None | "hold" | "zero"
        miss_streak = 0
        logged = False          # whether the current fallback episode was logged
        u_prev = float(self.sc.problem.x0(np.array([0.0]))[0])
        last_rtt = -1
        tick = time.monotonic_ns()
        obs = plant.observe()
        send_times[0] = self._publish_state(obs, u_prev, last_rtt)
        for k in range(1, K + 1):
            if stop is not None and stop.is_set():
                return f"stopped at seq {k - 1} (signal)"
            tick += period_ns
            now = time.monotonic_ns()
            if now < tick:
                time.sleep((tick - now) / 1e9)
            elif now - tick > period_ns:
                self.overruns += 1
                tick = now  # re-phase; the schedule does not try to catch up
            now = time.monotonic_ns()
            # drain everything received before this deadline
            fresh = None
            while True:
                try:
                    t, ctrl, err = self.q.get_nowait()
                except queue.Empty:
                    break
                if err is not None:
                    self.rejected += 1
                    self._event("warning", "rejected_control", f"control rejected, not applied: {err}", seq=k - 1)
                    continue
                if ctrl.seq > k - 1:
                    self.rejected += 1
                    self._event("warning", "rejected_control",
                                f"control answers seq {ctrl.seq}, which was not published yet", seq=k - 1)
                    continue
                if ctrl.seq in send_times:
                    rtt = t - send_times.pop(ctrl.seq)
                    self._record_rtt(rtt, ctrl)
                    last_rtt = rtt
                if newest is None or ctrl.seq > newest[1].seq:
                    newest = (t, ctrl)
                if ctrl.seq == k - 1:
                    fresh = ctrl
            for old in [s for s in send_times if s < k - 64]:
                del send_times[old]
            if fresh is not None:
                U = fresh.u
                if in_fallback is not None:
                    if logged:
                        self._event("info", "recovered",
                                    f"control back at seq {k - 1} after {miss_streak} missed deadline(s)",
                                    seq=k - 1, value=miss_streak)
                    in_fallback, miss_streak = None, 0
            else:
                self.deadline_misses += 1
                miss_streak += 1
                if newest is not None and now - newest[0] <= hold_ns:
                    U = newest[1].u
                    if in_fallback is None:
                        self.fallbacks += 1
                        in_fallback = "hold"
                        # every episode is counted; after the first LOG_EVERY_FALLBACK ones, an episode of a
                        # single missed deadline is not logged (at 1 kHz on a loaded machine there are thousands)
                        logged = self.fallbacks <= self.LOG_EVERY_FALLBACK
                    if not logged and miss_streak == 2:
                        logged = True
                    if logged and (miss_streak == 1 or (miss_streak == 2 and self.fallbacks > self.LOG_EVERY_FALLBACK)):
                        self._event("warning", "fallback_hold",
                                    f"no control for seq {k - miss_streak} by its deadline: holding U = {U:.6g} "
                                    f"(answer to seq {newest[1].seq}) for at most {self.hold} s",
                                    seq=k - miss_streak, value=self.hold)
                else:
                    U = 0.0
                    if in_fallback != "zero":
                        if in_fallback is None:
                            self.fallbacks += 1
                        logged = True
                        self._event("warning", "fallback_zero",
                                    f"no valid control for {self.hold} s (seq {k - 1}): applying U = 0", seq=k - 1)
                        in_fallback = "zero"
            plant.step(U)
            u_prev = U
            self.U_applied.append(U)
            obs = plant.observe()
            send_times[k] = self._publish_state(obs, u_prev, last_rtt, final=(k == K))
        return "ok"


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide plant``."""
    from pide.scenario import ScenarioError

    log = runtime.setup_logging(NODE)
    try:
        keys.check_chunk(args.run, "run id")
        sc = scenario_from_args(args)
        opts = options_from_args(args)
    except (ScenarioError, ValueError) as exc:
        print(f"pide plant: {exc}", file=sys.stderr)
        return 2
    stop = runtime.stop_event()
    bus = runtime.Bus(open_session(opts), args.run, NODE, log)
    try:
        node = PlantNode(bus, sc, mode=args.mode, rate=args.rate, timeout=args.timeout, hold=args.hold,
                         republish=args.republish)
    except ValueError as exc:
        bus.close()
        print(f"pide plant: {exc}", file=sys.stderr)
        return 2
    try:
        node.start()
        wait = [w.strip() for w in args.wait_for.split(",") if w.strip()]
        if wait:
            missing = bus.wait_for(wait, args.wait_timeout, stop)
            if missing:
                msg = f"node(s) {sorted(missing)} not alive on pide/{args.run}/alive/* after {args.wait_timeout} s"
                if args.mode == "lockstep":
                    node._event("error", "timeout", msg + "; not starting")
                    bus.end(f"error: {msg}")
                    print(f"pide plant: {msg}", file=sys.stderr)
                    return 1
                log.warning(msg + "; starting anyway (realtime)")
        log.info(f"run {args.run}: {sc.name} [{sc.domain}] n={sc.n} scheme={sc.scheme} steps={sc.steps} "
                 f"mode={args.mode}" + (f" rate={args.rate} Hz" if args.mode == "realtime" else ""))
        summary = node.run(stop)
        time.sleep(args.linger)
    finally:
        bus.close()
    log.info(f"run {args.run} {summary['status']}: {summary['steps']} steps in {summary['wall_s']:.3f} s "
             f"({summary['steps_per_s']:.0f} steps/s), deadline misses {summary['deadline_misses']}, "
             f"final ||x|| {summary['final_x_norm']:.3e}, rtt p50 {summary['rtt_us'].get('p50', float('nan')):.1f} us")
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    return 0 if summary["status"] == "ok" else 1
