"""``pide plant``: the plant simulator as a Zenoh node.

Publishes ``State`` on ``pide/<run>/state`` once per control period (seq k = 0..K, the last
one, at t = T, flagged ``final`` and not answered), applies ``Control`` from
``pide/<run>/control``, publishes ``RunMeta`` on ``pide/<run>/meta`` (put at start and served
by a queryable for late joiners), events on ``pide/<run>/event/plant`` and, at the end, its
``NodeSummary`` on ``pide/<run>/end/plant`` (the end-of-run signal).

Every control is decoded and validated first; only a finite control of this run answering the
seq the plant awaits is ever applied. Everything else is counted per reason and never applied.

Modes
-----
lockstep (default)
    After publishing state k it waits (``--timeout`` seconds) for the control answering seq
    k and applies exactly that one: the run is deterministic and its trajectory equals
    ``pide simulate`` of the same scenario. Without an answer the same state is published again
    every ``--republish`` seconds with ``attempt`` counting up (so a restarted controller picks
    the run up where it was); ``--timeout`` seconds after its first publication the run ends with
    status ``timeout``. If the controller's liveliness token goes and does not come back within
    ``--timeout`` seconds, the run ends with status ``peer_lost``.
realtime ``--rate HZ``
    A fixed-rate monotonic clock: state k is published at ``t0 + k/HZ``; at the next tick
    the control answering state k is applied if it arrived. A tick without it is a deadline
    miss; the plant then holds the newest valid U for at most ``--hold`` seconds (since it
    arrived), then applies U = 0, and recovers when answers come back
    (:class:`plant_sim.fallback.Fallback`; each transition is an event).
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from pide.cli_args import add_scenario_args, scenario_from_args
from pide.delay_state import DelayStateKind
from pide.norms import divergence_bound, is_diverged, l2_norm, trapezoid_weights
from plant_sim import make_plant
from plant_sim.fallback import Fallback, FallbackMode
from plant_sim.realtime_inbox import SEND_TIMES_KEEP, ControlRoute, RealtimeInbox
from services import keys, runtime, schema
from services.budget import CpuBudget
from services.deadline import HOPS, deadline_ns, hops_ns, overloaded
from services.enums import LogLevel, NodeName, NodeStatus, Reason, Role, RunMode
from services.events import EventBook
from services.node import Node, NodeResult, run_node
from services.rt_knobs import add_rt_args
from services.session import add_session_args

__all__ = ["PlantSettings", "PlantRun", "PlantNode", "LockstepProgress", "add_run_args", "settings_from_args",
           "late_reason", "machine_load", "configure", "run"]

#: the certificate role of this command in secure mode (``--tls``) unless ``--tls-role`` says otherwise
ROLE = Role.PLANT

#: defaults of the run settings (``pide plant`` and ``pide up`` take them from here)
DEFAULT_RATE_HZ = 200.0
DEFAULT_TIMEOUT_S = 5.0
DEFAULT_HOLD_S = 0.25
DEFAULT_REPUBLISH_S = 1.0
DEFAULT_WAIT_TIMEOUT_S = 30.0
DEFAULT_LINGER_S = 0.2
#: realtime deadline budget: a run that misses more than this share of its deadlines ends ``late`` [%]
DEFAULT_MISS_BUDGET_PCT = 1.0
#: applied controls kept in memory, in a ring buffer allocated once (800 kB); older ones are only counted
APPLIED_KEEP = 100_000


@dataclass
class PlantSettings:
    """How the plant paces and guards a run (defaults above).

    Attributes
    ----------
    mode : RunMode
        ``LOCKSTEP`` or ``REALTIME``.
    rate_hz : float
        Realtime: control periods per wall second [Hz].
    timeout_s : float
        Lockstep: longest wait for the control answering a state [s]; also how long a vanished
        controller may stay away.
    hold_s : float
        Realtime: longest hold of the newest valid U after it arrived [s], then U = 0.
    republish_s : float
        Lockstep: publish the awaited state again after this long without its control [s]
        (0: never).
    miss_budget_pct : float
        Realtime: the share of deadlines a run may miss and still end ``ok`` [%]; past it the run ends
        ``late`` (0: not one miss; 100: never late).
    """

    mode: RunMode = RunMode.LOCKSTEP
    rate_hz: float = DEFAULT_RATE_HZ
    timeout_s: float = DEFAULT_TIMEOUT_S
    hold_s: float = DEFAULT_HOLD_S
    republish_s: float = DEFAULT_REPUBLISH_S
    miss_budget_pct: float = DEFAULT_MISS_BUDGET_PCT

    def validate(self) -> "PlantSettings":
        """Raise ``ValueError`` naming the option that is wrong; return self."""
        try:
            self.mode = RunMode(self.mode)
        except ValueError:
            raise ValueError(f"plant mode must be lockstep or realtime, got {self.mode!r}") from None
        if self.mode not in (RunMode.LOCKSTEP, RunMode.REALTIME):
            raise ValueError(f"--mode must be lockstep or realtime, got {self.mode.value!r}")
        if self.mode is RunMode.REALTIME and not (self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"--rate must be a positive number of Hz, got {self.rate_hz}")
        if not (self.timeout_s > 0 and math.isfinite(self.timeout_s)):
            raise ValueError(f"--timeout must be > 0 s, got {self.timeout_s}")
        if not (self.hold_s >= 0 and math.isfinite(self.hold_s)):
            raise ValueError(f"--hold must be >= 0 s, got {self.hold_s}")
        if not (self.republish_s >= 0 and math.isfinite(self.republish_s)):
            raise ValueError(f"--republish must be >= 0 s, got {self.republish_s}")
        if not 0 <= self.miss_budget_pct <= 100:   # also refuses NaN
            raise ValueError(f"--miss-budget must be a share of the deadlines between 0 and 100 %, "
                             f"got {self.miss_budget_pct}")
        return self


def add_run_args(parser: argparse.ArgumentParser) -> None:
    """The run-pacing options shared by ``pide plant`` and ``pide up``."""
    parser.add_argument("--mode", choices=[m.value for m in (RunMode.LOCKSTEP, RunMode.REALTIME)],
                        default=RunMode.LOCKSTEP.value,
                        help="lockstep: each state waits for its control (deterministic, equals pide simulate); "
                             "realtime: a fixed-rate clock with deadline misses and fallback (default: %(default)s)")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                        help="realtime: control periods per wall second [Hz] (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                        help="lockstep: seconds to wait for each control, and for a vanished controller to come "
                             "back (default: %(default)s)")
    parser.add_argument("--hold", type=float, default=DEFAULT_HOLD_S,
                        help="realtime fallback: hold the newest valid U at most this long [s], then U = 0 "
                             "(default: %(default)s)")
    parser.add_argument("--miss-budget", type=float, default=DEFAULT_MISS_BUDGET_PCT, metavar="PCT",
                        help="realtime: the share of deadlines a run may miss [%%]; past it the run ends 'late' "
                             "(exit status 1) (default: %(default)s)")


def expected_duration_s(scenario, settings: PlantSettings) -> float:
    """How long a run is expected to take [s of wall time]: ``steps / rate`` in realtime; in lockstep an
    estimate at 1 ms per step (the loop runs at 700-3000 steps/s on the project's machines)."""
    if settings.mode is RunMode.REALTIME:
        return scenario.steps / settings.rate_hz
    return scenario.steps * 1e-3


def settings_from_args(args: argparse.Namespace) -> PlantSettings:
    """Validated :class:`PlantSettings` from parsed options."""
    return PlantSettings(mode=RunMode(args.mode), rate_hz=args.rate, timeout_s=args.timeout, hold_s=args.hold,
                         republish_s=getattr(args, "republish", DEFAULT_REPUBLISH_S),
                         miss_budget_pct=getattr(args, "miss_budget", DEFAULT_MISS_BUDGET_PCT)).validate()


def late_reason(misses: int, ticks: int, settings: PlantSettings, rtt_us: dict | None = None, overruns: int = 0,
                load: tuple[float, int] | None = None) -> str:
    """Why a realtime run is ``late``, or ``""`` when its misses are within the budget.

    Parameters
    ----------
    misses, ticks : int
        Deadlines missed, and deadlines the run had (its ticks).
    settings : PlantSettings
        The run's rate and ``miss_budget_pct``.
    rtt_us : dict, optional
        The round-trip percentiles [us] (:func:`services.metrics.hist_stats`): where the time went.
    overruns : int
        Ticks the plant itself started more than a period late (its own CPU was behind).
    load : (float, int), optional
        The 1-minute load average and the CPU count of the machine.

    Returns
    -------
    str
        One line: how many deadlines were missed against the budget, at which rate, and what is known of why.
    """
    if settings.mode is not RunMode.REALTIME or ticks <= 0 or misses * 100 <= settings.miss_budget_pct * ticks:
        return ""
    period_ms = 1e3 / settings.rate_hz
    parts = [f"{misses} of {ticks} deadlines missed ({100 * misses / ticks:.1f} %, budget "
             f"{settings.miss_budget_pct:g} %, --miss-budget) at {settings.rate_hz:g} Hz (period {period_ms:.3g} ms)"]
    r = rtt_us or {}
    if r.get("count"):
        parts.append(f"round trip p50 {r['p50'] / 1e3:.3g} ms, p99 {r['p99'] / 1e3:.3g} ms"
                     + (" (longer than the period: the controller or the bus is too slow for this rate)"
                        if r["p50"] / 1e3 > period_ms else ""))
    else:
        parts.append("no control arrived in time (is a controller serving the run?)")
    if overruns:
        parts.append(f"{overruns} tick(s) of the plant itself over a period late (its own step or a busy CPU)")
    if load is not None:
        parts.append(f"load average {load[0]:.2f} on {load[1]} CPU(s)")
    return "; ".join(parts)


def machine_load() -> tuple[float, int] | None:
    """The 1-minute load average and the CPU count, or None where the system does not say."""
    try:
        return os.getloadavg()[0], os.cpu_count() or 1
    except (OSError, AttributeError):
        return None


@dataclass
class LockstepProgress:
    """Where a lockstep run is, shared between the Zenoh callback and the main thread.

    Attributes
    ----------
    k : int
        Seq of the state awaiting its control.
    t_send : int
        Monotonic time of the latest publication of state k [ns].
    t_first : int
        Monotonic time of the first publication of state k [ns].
    attempt : int
        Publications of state k so far minus one.
    obs : Observation
        State k (republished as is).
    u_prev : float
        Control applied over the previous period (``State.u_applied``).
    rtt_ns : int
        Round trip of the previous step [ns] (-1 before the first).
    status, reason :
        Set when the run ends.
    """

    k: int
    t_send: int
    t_first: int
    obs: object
    u_prev: float
    attempt: int = 0
    rtt_ns: int = -1
    status: NodeStatus | None = None
    reason: str = ""


class PlantRun:
    """One plant's run on a node's session: the plant node hosts one, a fleet many.

    Parameters
    ----------
    node : services.node.Node
        The node whose session, clock, counters and histograms the run uses (its latency goes
        into the node's ``rtt`` histogram).
    scenario : pide.scenario.Scenario
    run : str
        Run id.
    settings : PlantSettings
    plant : optional
        The plant (default: :func:`plant_sim.make_plant` of the scenario); a fleet passes a member of its
        :class:`~plant_sim.batch.UpwindBatch`, which it steps itself (:meth:`realtime_choose`,
        :meth:`realtime_publish`).
    """

    def __init__(self, node: Node, scenario, run: str, settings: PlantSettings | None = None, *, plant=None):
        self.node = node
        self.book = EventBook(clock=node.clock)   # events of this run (a fleet node hosts many runs)
        self.rtt_name = "rtt"                      # the node histogram the round trips go to
        self.record_hops = False                   # also record each hop (histograms hop/<name>; services.deadline)
        self.subscribe_controls = True             # False: its node hands it the controls (a fleet's one subscriber)
        # realtime: states published with congestion control DROP (a full queue drops a state rather than making
        # the plant and every later state wait; a recorder then misses it): a fleet's, not a recorded run's
        self.drop_late_states = False
        self.controls_replaced = 0                 # controls a newer one of the run replaced before they were decoded
        self.controls_received = 0                 # valid controls of this run, answering any seq
        self.sc = scenario
        self.run = keys.check_run(run)
        self.state_key = keys.state(self.run)
        self.settings = (settings or PlantSettings()).validate()
        self.plant = make_plant(scenario) if plant is None else plant
        # a fixed float64 ring (step k at k % APPLIED_KEEP), not a deque of Python floats: 8 bytes per step
        # instead of 32, allocated at the start, so the plant's memory does not grow over a long run
        self.applied = np.zeros(APPLIED_KEEP)
        self.steps = 0
        self.rejected = 0
        self.stale = 0
        self.gain_solve_steps = 0
        self.overruns = 0
        self.republished = 0
        self.fallback = Fallback(int(self.settings.hold_s * 1e9))
        self.budget = CpuBudget()
        self.last_state_payload = b""
        obs0 = self.plant.observe()
        self.x0_norm = float(l2_norm(obs0.x))
        self.bound = divergence_bound(self.x0_norm)
        self._norm_w = trapezoid_weights(scenario.n)        # ||x||^2 = w @ x^2, checked every step
        self.last_norm = self.x0_norm              # the newest finite ||x|| (what the summary reports)
        self.diverged_at: float | None = None      # plant time at which ||x|| left the bound
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._ls: LockstepProgress | None = None
        # realtime: a control later than one period after its state is shed (services.deadline)
        self._rt = RealtimeInbox(deadline_ns=deadline_ns(self.settings.rate_hz)
                                 if self.settings.mode is RunMode.REALTIME else 0)
        self._controller_lost_at: int | None = None
        self._controller_seen = False
        self._episode_published = False       # whether the current fallback episode's events are on the bus
        # (seq, U, held_seq) of a hold event the rate limit kept back
        self._episode_hold: tuple[int, float, int] | None = None
        mode = self.settings.mode
        hist = getattr(obs0, "history", None)
        self.delay_state = DelayStateKind.HISTORY if hist is not None else DelayStateKind.GRID
        self.meta_payload = schema.encode_meta(
            run, scenario.to_dict(), n=scenario.n, control_period=scenario.control_period,
            steps=scenario.steps, mode=mode, rate_hz=self.settings.rate_hz if mode is RunMode.REALTIME else 0.0,
            versions=runtime.versions(), scheme=scenario.scheme, domain=scenario.domain,
            start_wall_ns=node.wall_ns(), delay_state=self.delay_state,
            history_len=hist.length if hist is not None else 0, history_dt=hist.dt if hist is not None else 0.0,
            instance=node.instance)

    def _note(self, level: LogLevel, kind: str, text: str, **kw) -> bool:
        return self.node.note(self.run, level, kind, text, book=self.book, **kw)

    @property
    def U_applied(self) -> list[float]:
        """The applied controls kept in memory (the last :data:`APPLIED_KEEP`), in order."""
        k = self.steps
        if k <= APPLIED_KEEP:
            return self.applied[:k].tolist()
        i = k % APPLIED_KEEP
        return np.concatenate((self.applied[i:], self.applied[:i])).tolist()

    @property
    def shed_controls(self) -> int:
        """Controls received but not applied for being too old: past their deadline, or replaced unseen."""
        return self._rt.expired + self.controls_replaced

    @property
    def deadline_misses(self) -> int:
        """Realtime ticks without the control answering the previous state."""
        return self.fallback.total_misses

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        """Declare the control subscriber, the meta queryable and the state publisher, then the liveliness token."""
        run = self.run
        if self.subscribe_controls:
            self.node.subscribe(keys.control(run), self._on_control, "control subscriber")
        self.node.queryable(keys.meta(run), lambda q: q.reply(keys.meta(run), self.meta_payload), "meta queryable")
        if self.settings.mode is RunMode.LOCKSTEP:   # realtime falls back on its own; lockstep must notice
            self.node.watch_alive(run, self._on_alive)
        self.node.publisher(keys.state(run), drop=self.drop_late_states and self.settings.mode is RunMode.REALTIME)
        self.node.declare_alive(run)

    def _on_alive(self, node: str, alive: bool, _key: str) -> None:
        if node != NodeName.CONTROLLER:
            return
        with self._cond:
            if alive:
                self._controller_seen = True
                self._controller_lost_at = None
            elif self._controller_seen and self._controller_lost_at is None:
                self._controller_lost_at = self.node.clock()
            self._cond.notify_all()

    def _reject(self, kind: str, reason: Reason, text: str, seq: int) -> None:
        if kind == "stale_control":
            self.stale += 1
        else:
            self.rejected += 1
        self._note(LogLevel.WARNING, kind, text, reason=reason, seq=seq)

    def on_latest_control(self, smp, replaced: int) -> None:
        """A control from its node's :class:`~services.latest.LatestSubscriber`, which dropped ``replaced`` older
        ones of the run unseen (received, and shed: they answered older states)."""
        self.controls_received += replaced
        self.controls_replaced += replaced
        self._on_control(smp)

    def _on_control(self, smp) -> None:
        """Zenoh thread: validate a control, then hand it to the mode's logic (never applies anything invalid)."""
        t = self.node.clock()
        mark = self.budget.mark()
        try:
            ctrl = schema.decode_control(smp.payload.to_bytes(), run_id=self.run)
        except schema.SchemaError as exc:
            self._reject("rejected_control", exc.reason, f"control rejected, not applied: {exc}", -1)
            return
        self.budget.lap("decode+validate", mark)
        self.controls_received += 1
        if self.settings.mode is RunMode.LOCKSTEP:
            self._lockstep_on_control(t, ctrl)
        else:
            self._realtime_on_control(t, ctrl)

    def _record_rtt(self, rtt_ns: int, ctrl) -> None:
        # a step whose control re-solved gains (new tau) is counted apart, as a solve, not as latency
        if ctrl.gain_solve_ns > 0:
            self.gain_solve_steps += 1
        else:
            self.node.record(self.rtt_name, rtt_ns)
        if self.record_hops:
            self._record_hops(rtt_ns, ctrl)

    def _record_hops(self, rtt_ns: int, ctrl) -> None:
        hops = hops_ns(ctrl.state_send_mono_ns, ctrl.state_recv_mono_ns, ctrl.send_mono_ns, rtt_ns)
        if hops is not None:
            for name, v in zip(HOPS, hops, strict=True):
                self.node.record(f"hop/{name}", v)

    def _publish_state(self, obs, u_prev: float, last_rtt: int, final: bool = False, attempt: int = 0) -> int:
        mark = self.budget.mark()
        t_send = self.node.clock()
        hist = getattr(obs, "history", None)
        payload = schema.encode_state(self.run, obs.k, obs.t, obs.tau, obs.x, hist if hist is not None else obs.u,
                                      u_applied=u_prev, last_rtt_ns=last_rtt, send_mono_ns=t_send,
                                      send_wall_ns=self.node.wall_ns(), final=final, attempt=attempt)
        mark = self.budget.lap("encode", mark)
        self.node.put(self.state_key, payload)
        self.budget.lap("put", mark)
        self.budget.count()
        self.last_state_payload = payload
        return t_send

    def _apply(self, U: float):
        """Step the plant under ``U``; return the new observation (its ``||x||`` checked against the bound)."""
        mark = self.budget.mark()
        self.plant.step(U)
        obs = self.plant.observe()
        self._record_step(U, obs)
        self.budget.lap("step+observe", mark)
        return obs

    def _record_step(self, U: float, obs) -> None:
        """A control period under ``U`` is done and ``obs`` is the new state: keep U, check ``||x||``."""
        self.applied[self.steps % APPLIED_KEEP] = U
        self.steps += 1
        x = obs.x
        xn = math.sqrt(float(np.dot(self._norm_w, x * x)))     # NaN or inf when x is not finite
        if is_diverged(xn, self.bound):
            if self.diverged_at is None:
                self.diverged_at = obs.t
        else:
            self.last_norm = xn

    def _diverged_reason(self) -> str:
        return (f"the loop diverged: ||x|| left the bound {self.bound:.3g} (1e3 x max(||x0||, 1)) at t = "
                f"{self.diverged_at:.6g} (last finite ||x|| {self.last_norm:.3e}); run stopped")

    # ------------------------------------------------------------------ run
    def run_loop(self, stop: threading.Event | None = None) -> NodeResult:
        """Run the scenario to T (or until ``stop``, a timeout, a lost controller, divergence); publish the summary."""
        self.node.put(keys.meta(self.run), self.meta_payload)
        t0 = self.node.clock()
        self.budget.restart()
        if self.settings.mode is RunMode.LOCKSTEP:
            status, reason = self._lockstep(stop)
        else:
            status, reason = self._realtime(stop)
        return self.finish(status, reason, (self.node.clock() - t0) / 1e9)

    def late_reason(self, overruns: int | None = None) -> str:
        """Why this realtime run is ``late`` (:func:`late_reason`), ``""`` when it is within its miss budget."""
        return late_reason(self.deadline_misses, self.steps, self.settings,
                           self.node.histogram_stats(self.rtt_name), self.overruns if overruns is None else overruns,
                           machine_load())

    def finish(self, status: NodeStatus, reason: str, wall: float, overruns: int | None = None) -> NodeResult:
        """Publish the run's end-of-run summary; return it as a :class:`NodeResult`.

        A run that ended ``ok`` is ``diverged`` when ``||x||`` left the bound, and a realtime one ``late`` when it
        missed more deadlines than ``settings.miss_budget_pct`` allows (``overruns``: the plant's own late ticks,
        default this run's).
        """
        s = self.settings
        if self.diverged_at is not None and status is not NodeStatus.STOPPED:
            status, reason = NodeStatus.DIVERGED, self._diverged_reason()
        elif status is NodeStatus.OK:
            late = self.late_reason(overruns)
            if late:
                status, reason = NodeStatus.LATE, late
                shed = self.shed_controls
                if overloaded(shed, self.steps, s.miss_budget_pct):
                    status = NodeStatus.OVERLOADED
                    reason = f"{late}; {shed} control(s) arrived past their deadline (one period) and were shed"
        self.budget.stop()
        obs = self.plant.observe()
        stats = {
            "mode": s.mode.value, "rate_hz": s.rate_hz if s.mode is RunMode.REALTIME else 0.0, "wall_s": wall,
            "steps_per_s": self.steps / wall if wall > 0 else 0.0, "rtt_us": self.node.histogram_stats(self.rtt_name),
            "rejected_controls": self.rejected, "stale_controls": self.stale,
            "gain_solve_steps": self.gain_solve_steps, "republished": self.republished, "overruns": self.overruns,
            "controls_received": self.controls_received, "controls_expired": self._rt.expired,
            "controls_replaced": self.controls_replaced,
            "rtt_shed_us": self.node.histogram_stats(self.rtt_name + "_shed"), "divergence_bound": self.bound,
            "diverged_at": self.diverged_at, "delay_state": self.delay_state.value, "cpu": self.budget.report(),
            "scenario": self.sc.name, "n": self.sc.n, "scheme": self.sc.scheme, "domain": self.sc.domain,
            "t_final": obs.t, "steps_planned": self.sc.steps,
            "miss_budget_pct": s.miss_budget_pct if s.mode is RunMode.REALTIME else None,
        }
        self.node.end(self.run, status, reason, steps=self.steps, deadline_misses=self.deadline_misses,
                      fallbacks=self.fallback.episodes, final_x_norm=self.last_norm,
                      stats={**stats, "events": self.book.summary()})
        summary = {"steps": self.steps, "deadline_misses": self.deadline_misses, "fallbacks": self.fallback.episodes,
                   "final_x_norm": self.last_norm, "published": self.node.published_in(self.run), **stats,
                   "events": self.book.summary()}
        return NodeResult(status, reason, summary)

    # ------------------------------------------------------------------ lockstep
    def _lockstep_on_control(self, t_recv: int, ctrl) -> None:
        """Lockstep, on the Zenoh thread: apply the control answering the awaited seq and publish the next state.

        Stepping right in the subscriber callback saves a thread hand-off per step; the main
        thread only watches for the end, a timeout, a lost controller or a stop signal.
        """
        with self._cond:
            ls = self._ls
            if ls is None or ls.status is not None:
                return
            k = ls.k
            if ctrl.seq != k:
                if ctrl.seq < k:
                    self._reject("stale_control", Reason.OLDER_SEQ,
                                 f"control answering seq {ctrl.seq} ignored while waiting for seq {k}", k)
                else:
                    self._reject("rejected_control", Reason.FUTURE_SEQ,
                                 f"control answers seq {ctrl.seq}, which was not published yet (waiting for {k})", k)
                return
            rtt = t_recv - ls.t_send
            self._record_rtt(rtt, ctrl)
            obs = self._apply(ctrl.u)  # finite: decode_control rejected anything else
            k += 1
            final = k == self.sc.steps or self.diverged_at is not None
            t = self._publish_state(obs, ctrl.u, rtt, final=final)
            ls.k, ls.t_send, ls.t_first, ls.attempt, ls.obs, ls.u_prev, ls.rtt_ns = k, t, t, 0, obs, ctrl.u, rtt
            if final:
                ls.status = NodeStatus.OK
                self._cond.notify_all()

    def _lockstep(self, stop) -> tuple[NodeStatus, str]:
        s = self.settings
        u0 = float(self.sc.problem.x0(np.array([0.0]))[0])
        if self.sc.steps == 0:
            self._publish_state(self.plant.observe(), u0, -1, final=True)
            return NodeStatus.OK, ""
        timeout_ns = int(s.timeout_s * 1e9)
        republish_ns = int(s.republish_s * 1e9) if s.republish_s > 0 else None
        with self._cond:
            obs = self.plant.observe()
            t = self._publish_state(obs, u0, -1)
            self._ls = ls = LockstepProgress(k=0, t_send=t, t_first=t, obs=obs, u_prev=u0)
            while ls.status is None:
                now = self.node.clock()
                k = ls.k
                lost = self._controller_lost_at
                if stop is not None and stop.is_set():
                    ls.status, ls.reason = NodeStatus.STOPPED, f"stopped at seq {k} (signal)"
                elif lost is not None and (now - lost > timeout_ns or now - ls.t_first > timeout_ns):
                    # no control because the controller is gone: say that, whichever deadline came first
                    ls.status = NodeStatus.PEER_LOST
                    ls.reason = (f"the controller's liveliness token went {(now - lost) / 1e9:.2f} s ago (at seq {k}) "
                                 f"and did not come back; no valid control for seq {k} within {s.timeout_s} s"
                                 + self.node.expiry_cause())
                    self._note(LogLevel.ERROR, "peer_lost", ls.reason, seq=k, always=True)
                elif now - ls.t_first > timeout_ns:
                    ls.status = NodeStatus.TIMEOUT
                    ls.reason = f"no valid control for seq {k} within {s.timeout_s} s"
                    self._note(LogLevel.ERROR, "timeout", ls.reason + "; run stopped", seq=k, always=True)
                elif republish_ns is not None and now - ls.t_send > republish_ns:
                    # e.g. a controller restarted after the state went out: publish the same state again
                    self.republished += 1
                    ls.attempt += 1
                    self._note(LogLevel.WARNING, "republish",
                               f"no control for seq {k} after {(now - ls.t_first) / 1e9:.2f} s: publishing state {k} "
                               f"again (attempt {ls.attempt})", seq=k, always=True)
                    ls.t_send = self._publish_state(ls.obs, ls.u_prev, ls.rtt_ns, attempt=ls.attempt)
                else:
                    deadlines = [ls.t_first + timeout_ns]
                    if republish_ns is not None:
                        deadlines.append(ls.t_send + republish_ns)
                    if lost is not None:
                        deadlines.append(lost + timeout_ns)
                    # sleep until the next deadline; a control, a liveliness change or the end wakes it earlier.
                    # The 0.25 s cap only bounds how late a stop signal (set in a signal handler) is seen.
                    self._cond.wait(min(0.25, max(0.0, (min(deadlines) - now) / 1e9)))
            self._ls = None
            return ls.status, ls.reason

    # ------------------------------------------------------------------ realtime
    def _realtime_on_control(self, t_recv: int, ctrl) -> None:
        """Realtime, on the Zenoh thread: route the control (:class:`~plant_sim.realtime_inbox.RealtimeInbox`)."""
        with self._lock:
            route, rtt = self._rt.on_control(ctrl.seq, ctrl.u, t_recv)
            published = self._rt.published
        if route is ControlRoute.FUTURE:
            self._reject("rejected_control", Reason.FUTURE_SEQ,
                         f"control answers seq {ctrl.seq}, which was not published yet", published)
        elif route is ControlRoute.STALE:
            self._reject("stale_control", Reason.OLDER_SEQ,
                         f"control answering seq {ctrl.seq} arrived after {SEND_TIMES_KEEP} newer states or twice; "
                         f"ignored", published)
        elif route is ControlRoute.EXPIRED:
            self.node.record(self.rtt_name + "_shed", rtt)   # counted in _rt.expired, never applied
            if self.record_hops:
                self._record_hops(rtt, ctrl)
        else:
            self._record_rtt(rtt, ctrl)

    def _publish_realtime(self, obs, u_prev: float, final: bool) -> None:
        with self._lock:
            t = self._publish_state(obs, u_prev, self._rt.last_rtt_ns, final=final)
            self._rt.on_published(obs.k, t, final)

    def realtime_begin(self) -> None:
        """Realtime: publish the RunMeta and state 0 (the ticks that follow are :meth:`realtime_tick`)."""
        self.node.put(keys.meta(self.run), self.meta_payload)
        u0 = float(self.sc.problem.x0(np.array([0.0]))[0])
        self._publish_realtime(self.plant.observe(), u0, final=self.sc.steps == 0)

    def realtime_choose(self, k: int) -> float:
        """Realtime tick k (1..K), first half: the control answering state k-1, or the fallback's choice."""
        now = self.node.clock()
        with self._lock:
            fresh = self._rt.take_fresh(k - 1)
            newest = self._rt.newest
        U, tr = self.fallback.tick(now, fresh, newest)
        if tr is not None:
            self._note_transition(tr, k, U, self.settings.hold_s)
        return U

    def realtime_publish(self, k: int, U: float, obs) -> bool:
        """Realtime tick k, second half, after the plant stepped under ``U`` to ``obs``: bookkeeping, state k out.

        Returns False when the run is over at this tick (its last step, or the loop diverged).
        """
        self._record_step(U, obs)
        last = k == self.sc.steps or self.diverged_at is not None
        self._publish_realtime(obs, U, final=last)
        return not last

    def realtime_tick(self, k: int) -> bool:
        """Realtime tick k (1..K): apply the control answering state k-1 (or the fallback's), publish state k.

        Returns False when the run is over at this tick (its last step, or the loop diverged).
        """
        U = self.realtime_choose(k)
        mark = self.budget.mark()
        self.plant.step(U)
        obs = self.plant.observe()
        self.budget.lap("step+observe", mark)
        return self.realtime_publish(k, U, obs)

    def _realtime(self, stop) -> tuple[NodeStatus, str]:
        K = self.sc.steps
        period_ns = int(round(1e9 / self.settings.rate_hz))
        clock, sleep = self.node.clock, self.node.clocks.sleep
        tick = clock()
        self.realtime_begin()
        for k in range(1, K + 1):
            if stop is not None and stop.is_set():
                return NodeStatus.STOPPED, f"stopped at seq {k - 1} (signal)"
            tick += period_ns
            now = clock()
            if now < tick:
                sleep((tick - now) / 1e9)
            elif now - tick > period_ns:
                self.overruns += 1
                tick = now  # re-phase; the schedule does not try to catch up
            if not self.realtime_tick(k):
                break
        return NodeStatus.OK, ""

    def _note_transition(self, tr, k: int, U: float, hold: float) -> None:
        """Events of fallback transitions: a hold may be rate-limited (isolated misses under load are many), but
        an episode that reaches U = 0 is always published whole (hold, zero, recovered), and a published episode
        always gets its recovery."""
        seq = k - 1
        if tr.to is FallbackMode.HOLD:
            self._episode_hold = (seq, U, tr.held_seq)
            self._episode_published = self._note_hold(seq, U, tr.held_seq, hold, always=False)
        elif tr.to is FallbackMode.ZERO:
            if self._episode_hold is not None and not self._episode_published:
                self._note_hold(*self._episode_hold, hold, always=True)
            self._episode_hold = None
            self._episode_published = True
            with self._lock:
                never = self._rt.newest is None
            text = (f"no control received yet (seq {seq}): applying U = 0" if never
                    else f"no valid control for {hold} s (seq {seq}): applying U = 0")
            self._note(LogLevel.WARNING, "fallback_zero", text, seq=seq, always=True)
        else:
            self._note(LogLevel.INFO, "recovered",
                       f"control back at seq {seq} after {tr.misses} missed deadline(s)", seq=seq, value=tr.misses,
                       always=self._episode_published)
            self._episode_hold, self._episode_published = None, False

    def _note_hold(self, seq: int, U: float, held_seq: int, hold: float, always: bool) -> bool:
        return self._note(LogLevel.WARNING, "fallback_hold",
                          f"no control for seq {seq} by its deadline: holding U = {U:.6g} (answer to seq {held_seq}) "
                          f"for at most {hold} s", seq=seq, value=hold, always=always)


class PlantNode(Node):
    """The plant node: one :class:`PlantRun` on its own Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
    scenario : pide.scenario.Scenario
    run : str
        Run id.
    settings : PlantSettings
    clock : Clock or callable
        The node's clocks (a bare callable: the monotonic clock [ns]); its ``sleep`` paces the realtime ticks.
    wait : list of str
        Nodes to wait for (liveliness) before the run starts.
    wait_timeout_s : float or None
        How long to wait for them [s]; None: until stopped.
    linger_s : float
        How long to keep the session after the end message, so it drains [s].
    name : str
        Node name (default ``plant``).
    """

    def __init__(self, session, scenario, run: str, settings: PlantSettings | None = None, *,
                 clock=None, name: str = NodeName.PLANT, log=None, bus=None, wait: list[str] | None = None,
                 wait_timeout_s: float | None = DEFAULT_WAIT_TIMEOUT_S, linger_s: float = DEFAULT_LINGER_S):
        super().__init__(session, name, log=log, clock=clock, bus=bus)
        self.run = keys.check_run(run)
        self.plant_run = PlantRun(self, scenario, run, settings)
        self.wait = list(wait or [])
        self.wait_timeout_s = wait_timeout_s
        self.linger_s = linger_s

    def start(self) -> None:
        """Declare the run's subscriber, queryable, publisher and liveliness token."""
        self.plant_run.start()

    def run_loop(self, stop: threading.Event | None = None) -> NodeResult:
        """Run the scenario to T (or until ``stop`` / a timeout / a lost controller); publish the summary."""
        return self.plant_run.run_loop(stop)

    refuse_before_start = True

    def refuse_taken_run(self) -> NodeResult | None:
        """A run id whose plant is already alive elsewhere is refused: two plants would publish one run."""
        others = self.alive_elsewhere(self.run, NodeName.PLANT)
        if not others:
            return None
        return NodeResult(NodeStatus.ERROR, f"run {self.run} already has a live plant (instance {others[0]}); "
                          f"a second plant would publish the same run: stop it or pick another --run")

    def serve(self, stop: threading.Event | None = None) -> NodeResult:
        """Wait for the ``wait`` nodes, run the scenario, linger; return the run's result."""
        taken = self.check_taken()
        if taken is not None:
            return taken
        sc, settings = self.plant_run.sc, self.plant_run.settings
        if self.wait:
            missing = self.wait_for(self.run, self.wait, math.inf if self.wait_timeout_s is None
                                    else self.wait_timeout_s, stop)
            if missing:
                msg = (f"node(s) {sorted(missing)} not alive on {keys.alive_all(self.run)} after "
                       f"{self.wait_timeout_s} s (--wait-timeout; without it the plant waits until stopped)")
                if stop is not None and stop.is_set():
                    return NodeResult(NodeStatus.STOPPED, "stopped (signal) before the run started")
                if settings.mode is RunMode.LOCKSTEP:
                    self.note(self.run, LogLevel.ERROR, "timeout", msg + "; not starting", always=True)
                    self.end(self.run, NodeStatus.TIMEOUT, msg, final_x_norm=self.plant_run.last_norm)
                    return NodeResult(NodeStatus.TIMEOUT, msg)
                self.log.warning(msg + "; starting anyway (realtime)")
        self.warn_if_certificates_expire(self.run, expected_duration_s(sc, settings))
        self.log.info(f"run {self.run}: {sc.name} [{sc.domain}] n={sc.n} scheme={sc.scheme} steps={sc.steps} "
                      f"mode={settings.mode.value} delay state={self.plant_run.delay_state.value}"
                      + (f" rate={settings.rate_hz} Hz" if settings.mode is RunMode.REALTIME else ""))
        result = self.run_loop(stop)
        time.sleep(self.linger_s)
        s = result.summary
        self.log.info(f"run {self.run} {result.status.value}: {s['steps']} steps in {s['wall_s']:.3f} s "
                      f"({s['steps_per_s']:.0f} steps/s), deadline misses {s['deadline_misses']}, "
                      f"final ||x|| {s['final_x_norm']:.3e}, rtt p50 {s['rtt_us'].get('p50', float('nan')):.1f} us"
                      + (f": {result.reason}" if result.reason else ""))
        return result

    def summary(self) -> dict:
        """The run's statistics (as in its end-of-run summary)."""
        return {**self.base_stats(), "steps": self.steps}

    @property
    def plant(self):
        """The plant simulator."""
        return self.plant_run.plant

    @property
    def U_applied(self) -> list[float]:
        """The applied controls kept in memory, in order."""
        return self.plant_run.U_applied

    @property
    def steps(self) -> int:
        """Controls applied so far."""
        return self.plant_run.steps

    @property
    def last_state_payload(self) -> bytes:
        """The latest State published."""
        return self.plant_run.last_state_payload


# ---------------------------------------------------------------------- command
def configure(parser: argparse.ArgumentParser) -> None:
    """Add the plant's options."""
    add_scenario_args(parser)
    parser.add_argument("--run", default="default", help="run id: key prefix pide/<run>/ (default: %(default)s)")
    add_run_args(parser)
    parser.add_argument("--republish", type=float, default=DEFAULT_REPUBLISH_S,
                        help="lockstep: publish the awaited state again after this many seconds, 0: never "
                             "(default: %(default)s)")
    parser.add_argument("--wait-for", default="controller",
                        help="comma-separated nodes to wait for before starting (liveliness), '' for none "
                             "(default: %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=None,
                        help="seconds to wait for the --wait-for nodes, then give up (default: wait until stopped)")
    parser.add_argument("--linger", type=float, default=DEFAULT_LINGER_S,
                        help="seconds to keep the session after the end message, so it drains (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    add_session_args(parser)
    add_rt_args(parser)


def _prepare(args):
    keys.check_run(args.run)
    wait = [keys.check_chunk(w.strip(), "node name") for w in args.wait_for.split(",") if w.strip()]
    if args.wait_timeout is not None and not (args.wait_timeout > 0 and math.isfinite(args.wait_timeout)):
        raise ValueError(f"--wait-timeout must be a finite number of seconds > 0, got {args.wait_timeout}")
    if not (args.linger >= 0 and math.isfinite(args.linger)):
        raise ValueError(f"--linger must be a finite number of seconds >= 0, got {args.linger}")
    return scenario_from_args(args), settings_from_args(args), wait


def _make(session, args, prepared, bus) -> PlantNode:
    sc, settings, wait = prepared
    return PlantNode(session, sc, args.run, settings, bus=bus, wait=wait, wait_timeout_s=args.wait_timeout,
                     linger_s=args.linger)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide plant``."""
    return run_node(NodeName.PLANT, args, _prepare, _make, role=ROLE, print_json=args.json)
