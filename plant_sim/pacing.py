"""How a plant run is paced: lockstep (each state waits for its control) or realtime (a fixed-rate clock).

:class:`LockstepPacing` and :class:`RealtimePacing` are the two halves of :class:`plant_sim.node.PlantRun` that
differ by mode: how a control is taken when it arrives (on the Zenoh thread) and how the run advances (on the
run's thread). They use the run's state (``node``, ``plant``, ``settings``, ``fallback``, its lock and condition,
:class:`LockstepProgress`, :class:`~plant_sim.realtime_inbox.RealtimeInbox`) and its bookkeeping methods.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from pide.sums import weighted_square_sum
from plant_sim.fallback import FallbackMode
from plant_sim.lockstep_lane import open_lane
from plant_sim.realtime_inbox import SEND_TIMES_KEEP, ControlRoute
from services import keys
from services.deadline import HOPS, hops_ns
from services.enums import LogLevel, NodeStatus, Reason

if TYPE_CHECKING:
    from plant_sim.fallback import Fallback
    from plant_sim.lockstep_lane import LaneRun, LockstepLane
    from plant_sim.realtime_inbox import RealtimeInbox
    from plant_sim.settings import PlantSettings
    from services.budget import CpuBudget
    from services.node import Node
    from services.peer_watch import PeerWatch

__all__ = ["LockstepProgress", "LockstepPacing", "RealtimePacing"]


class _RunParts:
    """What both pacings use of the run (set by :class:`plant_sim.node.PlantRun`)."""

    node: Node
    sc: Any
    plant: Any
    _observe_live: Callable[[], Any]
    settings: PlantSettings
    run: str
    diverged_at: float | None
    _lock: threading.Lock
    _cond: threading.Condition
    _note: Callable[..., bool]
    _reject: Callable[..., None]
    _publish_state: Callable[..., int]
    _record_rtt: Callable[..., None]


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
    obs : Observation or None
        State k (republished as is); None: the plant's live state (:mod:`plant_sim.lockstep_lane` keeps no
        Observation).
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
    obs: object | None
    u_prev: float
    attempt: int = 0
    rtt_ns: int = -1
    status: NodeStatus | None = None
    reason: str = ""


class LockstepPacing(_RunParts):
    """Lockstep: state k is published, its control applied when it comes; republished, timed out, or the run
    ended ``peer_lost`` when the controller's token stays away (a part of :class:`plant_sim.node.PlantRun`)."""

    _ls: LockstepProgress | None
    lane: LockstepLane | None
    controller_watch: PeerWatch
    republished: int
    _apply: Callable[[float], Any]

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
            obs = self._apply(ctrl.u)  # finite: decode_control rejected anything else
            k += 1
            final = k == self.sc.steps or self.diverged_at is not None
            t = self._publish_state(obs, ctrl.u, rtt, final=final)
            ls.k, ls.t_send, ls.t_first, ls.attempt, ls.obs, ls.u_prev, ls.rtt_ns = k, t, t, 0, obs, ctrl.u, rtt
            self._record_rtt(rtt, ctrl)   # after the next state is out: bookkeeping off the loop's critical path
            if self.lane is not None:
                self.lane.backend = ctrl.backend    # a name the full path accepted: the lane takes its controls
            if final:
                ls.status = NodeStatus.OK
                self._cond.notify_all()

    def _lockstep_begin(self, u0: float) -> LockstepProgress:
        """Open the lane (where it applies), publish state 0 (``u_applied`` = ``u0``) and await its control (the
        caller holds the run's lock)."""
        self.lane = open_lane(cast("LaneRun", self))
        obs = self.plant.observe()
        t = self._publish_state(obs, u0, -1)
        self._ls = ls = LockstepProgress(k=0, t_send=t, t_first=t, obs=obs, u_prev=u0)
        return ls

    def _lockstep(self, stop) -> tuple[NodeStatus, str]:
        s = self.settings
        u0 = float(self.sc.problem.x0(np.array([0.0]))[0])
        if self.sc.steps == 0:
            self._publish_state(self.plant.observe(), u0, -1, final=True)
            return NodeStatus.OK, ""
        timeout_ns = int(s.timeout_s * 1e9)
        republish_ns = int(s.republish_s * 1e9) if s.republish_s > 0 else None
        with self._cond:
            ls = self._lockstep_begin(u0)
            while ls.status is None:
                now = self.node.clock()
                k = ls.k
                watch = self.controller_watch
                if stop is not None and stop.is_set():
                    ls.status, ls.reason = NodeStatus.STOPPED, f"stopped at seq {k} (signal)"
                elif watch.away and (watch.lost(now) or now - ls.t_first > timeout_ns):
                    # no control because the controller is gone: say that, whichever deadline came first
                    ls.status = NodeStatus.PEER_LOST
                    ls.reason = (f"the controller's liveliness token went {watch.away_s(now):.2f} s ago (at seq {k}) "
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
                    obs = ls.obs if ls.obs is not None else self._observe_live()    # (the lane keeps none)
                    ls.t_send = self._publish_state(obs, ls.u_prev, ls.rtt_ns, attempt=ls.attempt)
                else:
                    deadlines = [ls.t_first + timeout_ns]
                    if republish_ns is not None:
                        deadlines.append(ls.t_send + republish_ns)
                    back_by = watch.deadline()
                    if back_by is not None:
                        deadlines.append(back_by)
                    # sleep until the next deadline; a control, a liveliness change or the end wakes it earlier.
                    # The 0.25 s cap only bounds how late a stop signal (set in a signal handler) is seen.
                    self._cond.wait(min(0.25, max(0.0, (min(deadlines) - now) / 1e9)))
            self._ls = None
            return ls.status, ls.reason


class RealtimePacing(_RunParts):
    """Realtime: a tick per period applies the newest answer or the fallback's choice, then publishes the next
    state (a part of :class:`plant_sim.node.PlantRun`; a fleet drives :meth:`realtime_choose` and
    :meth:`realtime_publish` itself)."""

    _rt: RealtimeInbox
    fallback: Fallback
    budget: CpuBudget
    meta_payload: bytes
    overruns: int
    _episode_hold: tuple[int, float, int] | None
    _episode_published: bool
    _norm_w: np.ndarray
    record_step: Callable[[float, float, float], None]
    rtt_name: str
    record_hops: bool
    controls_received: int
    controls_replaced: int
    _on_control: Callable[[Any], None]

    def on_latest_control(self, smp, replaced: int) -> None:
        """A control from its node's :class:`~services.latest.LatestSubscriber`, which dropped ``replaced`` older
        ones of the run unseen (received, and shed: they answered older states)."""
        self.controls_received += replaced
        self.controls_replaced += replaced
        self._on_control(smp)

    def _record_hops(self, rtt_ns: int, ctrl) -> None:
        """Each hop of a round trip (uplink, controller, downlink) into its histogram ``hop/<name>``."""
        hops = hops_ns(ctrl.state_send_mono_ns, ctrl.state_recv_mono_ns, ctrl.send_mono_ns, rtt_ns)
        if hops is not None:
            for name, v in zip(HOPS, hops, strict=True):
                self.node.record(f"hop/{name}", v)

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
        self.record_step(U, obs.t, math.sqrt(weighted_square_sum(self._norm_w, obs.x)))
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
        obs = self._observe_live()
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
