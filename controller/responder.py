"""The controller's responder: admitted states in, published controls out.

Given the states to answer (:class:`~controller.work.WorkItem`), the :class:`Responder` groups
them by the backend instance and the form of their delay state, computes each group as one
batch (or one state alone), and publishes every finite U as a ``Control`` through ``publish``:
the applied backend first, then the shadow on the states the applied one answered. What a
backend refuses (or answers with a non-finite U) goes to the ``reject`` sink with its reason and
is never published. It holds no session: the node hands it its publisher, its rejection sink,
its event and histogram recorders.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import cast

import numpy as np

from controller.backends.base import Backend, DecodedStateBackend
from controller.config import ControllerConfig
from controller.work import Answer, WorkItem
from pide.delay_state import OutletHistory
from services import keys, schema
from services.budget import CpuBudget
from services.deadline import deadline_ns, expired, state_age_ns
from services.enums import LogLevel, Reason, RunMode

__all__ = ["GAIN_SOLVES_KEPT", "Responder"]

#: gain builds recorded in the summary (all are counted)
GAIN_SOLVES_KEPT = 32


class Responder:
    """Computes and publishes the controls of admitted states.

    Parameters
    ----------
    config : ControllerConfig
        The applied backend's and the shadow's names.
    publish : callable
        ``publish(key, payload)``: put one encoded ``Control`` on the bus (and count it).
    reject : callable
        ``reject(run, reason, text, seq)``: the sink of the states no control is published for.
    note : callable
        ``note(run, level, kind, text, seq=..., value=..., always=...)``: an event (gain solves, backend events).
    record : callable
        ``record(name, ns)``: a latency histogram sample (``compute/<backend>``).
    clock, wall_ns : callable
        Monotonic and Unix clocks [ns] (the Control's send times).
    budget : CpuBudget
        Where the CPU per state goes (``law/<backend>``, ``encode``, ``put``).
    lock : lock
        The lock under which a run's seq gate is updated (shared with the intake).
    """

    def __init__(self, config: ControllerConfig, *, publish: Callable[[str, bytes], None],
                 reject: Callable[..., None], note: Callable[..., bool], record: Callable[[str, int], None],
                 clock: Callable[[], int], wall_ns: Callable[[], int], budget: CpuBudget | None = None,
                 lock=None):
        self.config = config
        self.publish = publish
        self.reject = reject
        self.note = note
        self.record = record
        self.clock = clock
        self.wall_ns = wall_ns
        self.budget = budget or CpuBudget()
        self.lock = lock or threading.RLock()
        self.compute_lock = threading.Lock()     # one computation at a time (backends are not thread-safe)
        self.gain_solves: list[dict] = []
        self.gain_solve_count = 0

    def solved(self, backend: str, seq: int, seconds: float, run: str) -> None:
        """Count a gain build (the first :data:`GAIN_SOLVES_KEPT` are kept for the summary)."""
        self.gain_solve_count += 1
        if len(self.gain_solves) < GAIN_SOLVES_KEPT:
            self.gain_solves.append({"backend": backend, "run": run, "seq": seq, "solve_s": seconds})

    def compute(self, items: list[WorkItem]) -> None:
        """Controls for the items: the applied backend's first (published as they come), then the shadow's."""
        with self.compute_lock:
            answered = self.answer(items, self.config.backend, shadow=False)
            if self.config.shadow:
                self.answer(answered, self.config.shadow, shadow=True)

    def answer(self, items: list[WorkItem], name: str, shadow: bool) -> list[WorkItem]:
        """Compute and publish ``name``'s controls for ``items``; return the items answered."""
        if not shadow:
            items = self._fresh(items)
            if not items:
                return []
        if len(items) == 1:       # the one-run hot path: no grouping
            it = items[0]
            b = it.ctx.backends[name]
            return self._publish([it], [self.one(b, name, it)], name, shadow, b)
        done = []
        for group in group_items(items, name):
            b = group[0].ctx.backends[name]
            answers = [self.one(b, name, group[0])] if len(group) == 1 else self.batch(b, name, group)
            done += self._publish(group, answers, name, shadow, b)
        return done

    def _fresh(self, items: list[WorkItem]) -> list[WorkItem]:
        """A state admitted twice (a duplicate that arrived while the first was computed) is answered once; a
        realtime state already past its deadline is dropped and counted (:meth:`_expired`)."""
        fresh = []
        for it in items:
            gate = it.ctx.gate
            assert gate is not None   # a work item passed its run's gate
            if gate.superseded(it.state.seq, it.state.attempt):
                it.ctx.skipped += 1
            elif not self._expired(it):
                fresh.append(it)
        return fresh

    def _expired(self, it: WorkItem) -> bool:
        """Whether a realtime state is past its deadline already (its answer would be shed): counted, dropped.

        Run patterns only (the worker's batches, where a backlog of many runs builds up); one run is answered in
        Zenoh's callback as it comes, and the plant sheds a late answer itself.
        """
        meta = it.ctx.meta
        if not self.config.use_worker or meta is None or meta.mode is not RunMode.REALTIME or meta.rate_hz <= 0:
            return False
        st = it.state
        age = state_age_ns(st.send_mono_ns, st.send_wall_ns, it.recv_ns, self.clock(), self.wall_ns())
        if not expired(0, age, deadline_ns(meta.rate_hz)):
            return False
        it.ctx.expired += 1
        return True

    def _publish(self, group: list[WorkItem], answers: list[Answer], name: str, shadow: bool,
                 b: Backend) -> list[WorkItem]:
        """Publish the finite controls of a group (the others are refused with the reason); return the answered."""
        done = []
        for it, a in zip(group, answers, strict=True):
            ctx, st = it.ctx, it.state
            if a.refused is not None:
                self.reject(ctx.run, a.refused, f"state seq {st.seq} rejected by {'shadow ' if shadow else ''}"
                            f"backend {name}: {a.why}", seq=st.seq)
                continue
            t = self.budget.mark()
            payload = schema.encode_control(
                ctx.run, st.seq, a.u, name, compute_ns=a.compute_ns, state_send_mono_ns=st.send_mono_ns,
                state_recv_mono_ns=it.recv_ns, t=st.t, shadow=shadow, gain_solve_ns=a.gain_solve_ns,
                send_mono_ns=self.clock(), send_wall_ns=self.wall_ns())
            t = self.budget.lap("encode", t)
            self.publish(keys.shadow(ctx.run, name) if shadow else ctx.control_key, payload)
            self.budget.lap("put", t)
            if shadow:
                ctx.shadowed += 1
            else:
                self.budget.count()
                gate = ctx.gate
                assert gate is not None   # a work item passed its run's gate
                with self.lock:
                    gate.answered(st.seq, st.attempt, it.recv_ns, st.send_mono_ns)   # what was answered
                ctx.answered += 1
                done.append(it)
        for ev in b.drain_events():
            self.note(group[0].ctx.run, LogLevel.WARNING, ev.kind, ev.text, value=ev.value, always=True)
        return done

    def _gain_solve_ns(self, b: Backend, solves_before: int, name: str, it: WorkItem) -> int:
        """The gain solve this step did, as the backend reports it (0 when none, or when it reports none)."""
        if not b.capabilities.reports_solves:
            return 0
        tel = b.telemetry()
        if tel.solves == solves_before:
            return 0
        gain_ns = max(1, int(tel.last_solve_s * 1e9))
        st = it.state
        self.solved(name, st.seq, gain_ns / 1e9, it.ctx.run)
        self.note(it.ctx.run, LogLevel.INFO, "gains", f"backend {name}: gains for a new tau solved in "
                  f"{gain_ns / 1e6:.2f} ms (seq {st.seq})", seq=st.seq, value=gain_ns / 1e9)
        return gain_ns

    def one(self, b: Backend, name: str, it: WorkItem) -> Answer:
        """Backend ``name``'s answer to one state."""
        st = it.state
        solves = b.telemetry().solves
        t = self.budget.mark()
        t0 = time.perf_counter_ns()
        try:
            if b.capabilities.takes_decoded_state:
                U = float(cast(DecodedStateBackend, b).control_decoded(st))
            else:
                U = float(b.control(st.tau, st.x, st.delay))
        except ValueError as exc:
            return Answer(math.nan, refused=Reason.BACKEND_REFUSED, why=str(exc))
        dt = time.perf_counter_ns() - t0
        self.budget.lap(f"law/{name}", t)
        if not math.isfinite(U):
            return Answer(U, dt, refused=Reason.NON_FINITE_U, why=f"it returned non-finite U = {U}; not published")
        gain_ns = self._gain_solve_ns(b, solves, name, it)
        if not gain_ns:
            self.record(f"compute/{name}", dt)
        return Answer(U, dt, gain_ns)

    def batch(self, b: Backend, name: str, group: list[WorkItem]) -> list[Answer]:
        """Backend ``name``'s answers to a group of states of one delay-state form, as one batch."""
        tau, x, delays = stack_states(group)
        solves = b.telemetry().solves
        t = self.budget.mark()
        t0 = time.perf_counter_ns()
        try:
            Us = np.asarray(b.control_batch(tau, x, delays), dtype=float)
        except ValueError:
            return [self.one(b, name, it) for it in group]   # find the one that is refused, answer the rest
        dt = time.perf_counter_ns() - t0
        self.budget.lap(f"law/{name}", t)
        gain_ns = self._gain_solve_ns(b, solves, name, group[0])
        if not gain_ns:
            self.record(f"compute/{name}", dt // len(group))
        per = dt // len(group)
        return [Answer(float(U), per, gain_ns) if math.isfinite(U) else
                Answer(float(U), per, refused=Reason.NON_FINITE_U, why=f"it returned non-finite U = {U}; not published")
                for U in Us]


def group_items(items: list[WorkItem], name: str) -> list[list[WorkItem]]:
    """The items grouped by backend ``name``'s instance and the form of their delay state (grid, or a history's
    length and spacing): each group is one batch."""
    groups: dict[tuple, list[WorkItem]] = {}
    for it in items:
        st = it.state
        shape = (st.history.length, st.history.dt) if st.history is not None else None
        groups.setdefault((id(it.ctx.backends[name]), shape), []).append(it)
    return list(groups.values())


def stack_states(group: list[WorkItem]) -> tuple[np.ndarray, np.ndarray, np.ndarray | OutletHistory]:
    """``(tau (B, n+1), x (B, n+1), delay state)`` of a group that shares the form of its delay state: the grids
    stacked (B, n+1, n+1), or one history with ``y`` (B, H) and each row's time."""
    states = [it.state for it in group]
    taus = np.stack([st.tau for st in states])
    xs = np.stack([st.x for st in states])
    histories = [st.history for st in states if st.history is not None]
    if histories:
        # each row's time, as a state alone is answered: the history law's start-of-run correction needs it
        times = [h.t for h in histories]
        return taus, xs, OutletHistory(np.stack([h.y for h in histories]), histories[0].dt,
                                       t=None if any(v is None for v in times) else np.array(times, dtype=float))
    return taus, xs, np.stack([st.u for st in states if st.u is not None])
