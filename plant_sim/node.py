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

import math
import os
import threading
import time

import numpy as np

from pide.delay_state import DelayStateKind
from pide.norms import divergence_bound, l2_norm, trapezoid_weights
from pide.sums import weighted_square_sum
from plant_sim import make_plant
from plant_sim.fallback import Fallback
from plant_sim.lockstep_lane import LockstepLane
from plant_sim.pacing import LockstepPacing, LockstepProgress, RealtimePacing
from plant_sim.realtime_inbox import RealtimeInbox
from plant_sim.run_stats import run_stats
from plant_sim.settings import (
    DEFAULT_LINGER_S,
    DEFAULT_WAIT_TIMEOUT_S,
    PlantSettings,
)
from services import keys, runtime, schema
from services.budget import CpuBudget
from services.deadline import deadline_ns, overloaded
from services.enums import LogLevel, NodeName, NodeStatus, Reason, Role, RunMode
from services.events import EventBook
from services.node import Node, NodeResult
from services.peer_watch import PeerWatch

__all__ = ["PlantSettings", "PlantRun", "PlantNode", "LockstepProgress", "expected_duration_s", "late_reason",
           "machine_load"]

#: the certificate role of this command in secure mode (``--tls``) unless ``--tls-role`` says otherwise
ROLE = Role.PLANT

#: applied controls kept in memory, in a ring buffer allocated once (800 kB); older ones are only counted
APPLIED_KEEP = 100_000


def expected_duration_s(scenario, settings: PlantSettings) -> float:
    """How long a run is expected to take [s of wall time]: ``steps / rate`` in realtime; in lockstep an
    estimate at 1 ms per step (the loop runs at 700-3000 steps/s on the project's machines)."""
    if settings.mode is RunMode.REALTIME:
        return scenario.steps / settings.rate_hz
    return scenario.steps * 1e-3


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


class PlantRun(LockstepPacing, RealtimePacing):
    """One plant's run on a node's session: the plant node hosts one, a fleet many.

    What is common to both modes is here (validation of controls, bookkeeping, the end-of-run summary); how the
    run is paced is :class:`~plant_sim.pacing.LockstepPacing` or :class:`~plant_sim.pacing.RealtimePacing`.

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
        self._observe_live = getattr(self.plant, "observe_live", self.plant.observe)   # encoded at once: no copies
        # a fixed float64 ring (step k at k % APPLIED_KEEP), not a deque of Python floats: 8 bytes per step
        # instead of 32, allocated at the start, so the plant's memory does not grow over a long run
        self.applied = np.zeros(APPLIED_KEEP)
        self.steps = 0
        self.rejected = self.stale = 0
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
        #: the lockstep lane (plant_sim.lockstep_lane), opened when a lockstep run starts where it applies
        self.lane: LockstepLane | None = None
        # realtime: a control later than one period after its state is shed (services.deadline)
        self._rt = RealtimeInbox(deadline_ns=deadline_ns(self.settings.rate_hz)
                                 if self.settings.mode is RunMode.REALTIME else 0)
        # the controller of a lockstep run: lost when its token stays away for the run's --timeout
        self.controller_watch = PeerWatch(self.settings.timeout_s, node.clock)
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
                self.controller_watch.back()
            else:
                self.controller_watch.gone()
            self._cond.notify_all()

    def _reject(self, kind: str, reason: Reason, text: str, seq: int) -> None:
        if kind == "stale_control":
            self.stale += 1
        else:
            self.rejected += 1
        self._note(LogLevel.WARNING, kind, text, reason=reason, seq=seq)

    def _on_control(self, smp) -> None:
        """Zenoh thread: validate a control, then hand it to the mode's logic (never applies anything invalid); in
        lockstep the lane (:mod:`plant_sim.lockstep_lane`) takes what it can first."""
        t = self.node.clock()
        mark = self.budget.mark()
        payload = smp.payload.to_bytes()
        lane = self.lane
        if lane is not None and lane.offer(payload, t, mark):
            return
        try:
            ctrl = schema.decode_control(payload, run_id=self.run)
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
        self.record_rtt(rtt_ns, ctrl.gain_solve_ns)
        if self.record_hops:
            self._record_hops(rtt_ns, ctrl)

    def record_rtt(self, rtt_ns: int, gain_solve_ns: int) -> None:
        """A round trip of ``rtt_ns`` [ns] whose control took ``gain_solve_ns`` [ns] to re-solve gains: a step that
        re-solved (a new tau) is counted apart, as a solve, not as latency."""
        if gain_solve_ns > 0:
            self.gain_solve_steps += 1
        else:
            self.node.record(self.rtt_name, rtt_ns)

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
        obs = self._observe_live()
        self.record_step(U, obs.t, math.sqrt(weighted_square_sum(self._norm_w, obs.x)))   # NaN or inf if x is not
        self.budget.lap("step+observe", mark)
        return obs

    def record_step(self, U: float, t: float, xn: float) -> None:
        """A control period under ``U`` is done, the plant at time ``t`` with ``||x||`` = ``xn`` (NaN or inf when x
        is not finite): keep U, check ``xn`` against the divergence bound."""
        self.applied[self.steps % APPLIED_KEEP] = U
        self.steps += 1
        if not xn <= self.bound:       # pide.norms.is_diverged, inline on the hot path (also True for NaN)
            if self.diverged_at is None:
                self.diverged_at = t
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
        stats = run_stats(self, wall)
        self.node.end(self.run, status, reason, steps=self.steps, deadline_misses=self.deadline_misses,
                      fallbacks=self.fallback.episodes, final_x_norm=self.last_norm,
                      stats={**stats, "events": self.book.summary()})
        summary = {"steps": self.steps, "deadline_misses": self.deadline_misses, "fallbacks": self.fallback.episodes,
                   "final_x_norm": self.last_norm, "published": self.node.published_in(self.run), **stats,
                   "events": self.book.summary()}
        return NodeResult(status, reason, summary)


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
        return self.refuse_if_taken(self.run, NodeName.PLANT, lambda other: f"run {self.run} already has a live "
                                    f"plant (instance {other}); a second plant would publish the same run: stop it "
                                    f"or pick another --run")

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
