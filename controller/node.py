"""``pide controller``: answers each plant state with U(t) over Zenoh.

Serves one run (``--run R``) or every run matching a pattern (``--runs 'fleet/*'``). For each
state on ``pide/<run>/state`` it validates the payload against the run's metadata, admits only
states newer than the newest one it *answered* (:class:`controller.seq_gate.SeqGate`: stale,
duplicate and far-future seqs are dropped and counted), computes ``U = backend.control(tau, x,
delay)`` and publishes a ``Control`` answering that seq on ``pide/<run>/control``. A state the
backend refuses is answered by nobody and moves nothing: the next genuine state is still newer
than the last answered one. With ``--shadow B`` it also computes backend B on the same input,
after publishing the applied U, and publishes it on ``pide/<run>/shadow/<B>`` (never applied).

The parts: :class:`~controller.config.ControllerConfig` (the settings),
:class:`~controller.runs.RunContext` (one run), :class:`~controller.mailbox.Mailbox` (the newest
waiting state per run), :class:`~controller.work.WorkItem` / :class:`~controller.work.Answer`
(what is computed and what comes back), the backends' declared
:class:`~controller.backends.base.BackendCapabilities` (sharing, warm-up, batching, gain solves).

Hot path: with one run the state is decoded, answered and its control published in the Zenoh
callback itself (no thread hand-off). With a run pattern the Zenoh callback only keeps the
newest raw state of each run and a worker thread decodes, admits and computes all that arrived
together at once: every backend evaluates the states of the runs it serves as one batch.

A run's backends are built for the grid of its ``RunMeta`` (received on ``pide/<run>/meta`` or
fetched from the plant's queryable), with the same options as ``pide simulate``; backends without
per-run state are shared between the runs of the same plant coefficients, so gains are cached per
tau across a fleet. A later RunMeta that describes another run (any field differs) is refused and
counted (``rejected_meta``, reason ``conflicting``).

Ends (``--exit-on-end``): when the plant's ``end/plant`` summary of the run arrives, decodes and
comes from the plant instance of the run's metadata (status ``ok``), or when the plant's
liveliness token goes without one (status ``peer_lost``, exit status 1, within about a second).
With a pattern: when every run seen has ended.

A second controller for a run that one already serves is refused (two would both answer every
state), unless ``--join`` or replicas (``--replica NAME``): controllers of the same
``--replica-group`` share the runs by rendezvous hashing over their liveliness tokens
(:mod:`controller.replicas`); when a replica goes, its runs move to the others at once.
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from typing import cast

import numpy as np
import zenoh

from controller.backends import available, make_backend
from controller.backends.base import Backend, DecodedStateBackend
from controller.config import DEFAULT_META_TIMEOUT_S, ControllerConfig
from controller.mailbox import Mailbox, RawState
from controller.options import add_guard_arg, add_tau_noise_arg, backend_options
from controller.replicas import Membership, owner
from controller.runs import RunContext
from controller.seq_gate import SeqGate, Verdict
from controller.work import Answer, WorkItem
from pide.delay_state import DelayStateKind, OutletHistory
from services import keys, schema
from services.budget import CpuBudget
from services.deadline import deadline_ns, expired, state_age_ns
from services.enums import LogLevel, NodeName, NodeStatus, Reason, Role, RunMode
from services.latest import LatestSubscriber
from services.node import NOBODY_HINT_S, Node, NodeResult, run_node
from services.rt_knobs import add_rt_args
from services.session import add_session_args

__all__ = ["ControllerNode", "configure", "run"]

#: the certificate role of this command in secure mode (``--tls``) unless ``--tls-role`` says otherwise
ROLE = Role.CONTROLLER

#: how long a vanished plant may stay away before its run counts as lost (an end summary in flight wins)
PEER_GRACE_S = 0.5
#: pattern mode with --exit-on-end: wait this long after the last run ended for new ones
IDLE_GRACE_S = 1.0
#: gain builds recorded in the summary (all are counted)
GAIN_SOLVES_KEPT = 32
#: after its summaries are out, the controller keeps its session this long so they drain [s]
LINGER_S = 0.1
_VERDICT_REASON = {Verdict.STALE: Reason.STALE_SEQ, Verdict.DUPLICATE: Reason.DUPLICATE_SEQ,
                   Verdict.FUTURE: Reason.FUTURE_SEQ}


#: run patterns: states the ring of the state subscriber holds (services.latest); the oldest is dropped past it
STATE_RING = 4096


#: RunMetas per run kept while their plant instance holds no live token (the oldest goes first)
MAX_WAITING_METAS = 8


class ControllerNode(Node):
    """The controller on a Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
    config : ControllerConfig
        The settings (validated here).
    clock, log, bus :
        As for :class:`services.node.Node`.
    """

    def __init__(self, session, config: ControllerConfig, *, clock=None, log=None, bus=None):
        super().__init__(session, NodeName.CONTROLLER, log=log, clock=clock, bus=bus)
        self.config = config.validate()
        self.pattern = config.runs
        self.single = config.single
        self.use_worker = config.use_worker
        self.membership = Membership(config.replica, self._on_members) if config.replica else None
        self.runs: dict[str, RunContext] = {}
        self.gain_solves: list[dict] = []
        self.gain_solve_count = 0
        self.rejected = 0
        self._shared: dict[tuple, Backend] = {}
        self._lock = threading.RLock()            # runs and contexts
        self._changed = threading.Condition(self._lock)
        self._compute_lock = threading.Lock()     # one computation at a time (backends are not thread-safe)
        self.mailbox = Mailbox()
        self.budget = CpuBudget()
        self._worker: threading.Thread | None = None
        self._tokens: set[str] = set()
        # replicas: run -> the newest admitted state of a run another replica owns (answered on a take-over)
        self._pending_unowned: dict[str, WorkItem] = {}
        # replicas, run patterns: run -> the newest undecoded state of a run another replica owns
        self._raw_unowned: dict[str, RawState] = {}
        # run -> plant instances holding a live token, and RunMetas of instances that held none when they came
        self._live_plants: dict[str, set[str]] = {}
        self._meta_waiting: dict[str, dict[str, bytes]] = {}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Declare the subscriptions and, for replicas, the replica token and its membership subscriber."""
        p = self.pattern
        if self.use_worker:   # a ring the delivery thread fills without Python; the newest state per run kept
            self._own(LatestSubscriber(self.session, keys.state(p), self._on_latest_states, capacity=STATE_RING,
                                       name="controller-states", on_error=self._drain_error, batch=True))
        else:
            self.subscribe(keys.state(p), self._on_state, "state subscriber")
        self.subscribe(keys.meta(p), self._on_meta, "meta subscriber")
        self.subscribe(keys.end(p, NodeName.PLANT), self._on_end, "end subscriber")
        self.watch_alive(p, self._on_alive)
        self.watch_alive(p, self._on_plant_instance, per_instance=True)
        if self.config.replica:
            g, me = self.config.group, self.config.replica
            self._own(self.session.liveliness().declare_token(keys.replica(g, me)))

            def on_member(smp):
                name = str(smp.key_expr).rsplit("/", 1)[-1]
                self.membership.update(name, smp.kind == zenoh.SampleKind.PUT)

            self._own(self.session.liveliness().declare_subscriber(
                keys.replica(g), zenoh.handlers.Callback(self.guarded(on_member, "replica members"),
                                                         indirect=False), history=True))
        if self.use_worker:
            self._worker = threading.Thread(target=self._work, name="controller-worker", daemon=True)
            self._worker.start()

    def close(self) -> None:
        self.mailbox.close()
        if self._worker is not None:
            self._worker.join(timeout=5)
        super().close()

    # ------------------------------------------------------------------ runs, metadata, backends
    def _context(self, run: str) -> RunContext:
        with self._lock:
            ctx = self.runs.get(run)
            if ctx is None:
                ctx = self.runs[run] = RunContext(run)
            return ctx

    def _on_alive(self, node: str, alive: bool, key: str) -> None:
        if node != NodeName.PLANT:
            return
        run = keys.parse_alive(key)[0]
        ctx = self._context(run)
        revived = False
        with self._lock:
            if alive:
                ctx.plant_seen, ctx.plant_lost_at = True, None
                if ctx.ended and ctx.end_status is NodeStatus.PEER_LOST:
                    # the plant is back (a router restart, a network blip): a run ended only by the loss of
                    # its token is served again; one ended by the plant's summary stays ended
                    ctx.ended, ctx.end_status, revived = False, None, True
            elif ctx.plant_seen and not ctx.ended:
                ctx.plant_lost_at = self.clock()
            self._changed.notify_all()
        if revived:
            self.note(run, LogLevel.INFO, "peer_back", f"the plant of run {run} is back: serving it again",
                      always=True)
        if alive and ctx.meta is None:
            self._ask_meta(ctx)

    def _on_plant_instance(self, node: str, alive: bool, key: str) -> None:
        """Track which plant instances of each run hold a live token; take a RunMeta that waited for its token."""
        if node != NodeName.PLANT:
            return
        run, _, instance = keys.parse_alive(key)
        with self._lock:
            live = self._live_plants.setdefault(run, set())
            (live.add if alive else live.discard)(instance)
            waiting = self._meta_waiting.get(run, {}).pop(instance, None) if alive else None
        if waiting is not None:
            self._accept_meta(run, waiting)

    def _meta_from_bus(self, run: str, payload: bytes) -> None:
        """A RunMeta from the bus is the run's only when its plant instance holds a live token (item 7 of issue 25).

        One naming an instance with no live token waits (at most :data:`MAX_WAITING_METAS` per run) until that
        token appears; a RunMeta without an instance (a version-2 plant) cannot be checked and is taken as before.
        """
        try:
            instance = schema.decode_meta(payload, run_id=run).instance
        except schema.SchemaError as exc:
            self._reject(run, exc.reason, f"run metadata ignored: {exc}", kind="rejected_meta")
            return
        with self._lock:
            held = not instance or instance in self._live_plants.get(run, set())
            if not held:
                waiting = self._meta_waiting.setdefault(run, {})
                if instance not in waiting and len(waiting) >= MAX_WAITING_METAS:
                    waiting.pop(next(iter(waiting)))
                waiting[instance] = payload
        if held:   # (one that waits is counted as rejected only if another is taken: _accept_meta)
            self._accept_meta(run, payload)

    def _ask_meta(self, ctx: RunContext) -> None:
        """Query the plant's RunMeta queryable without blocking (the reply goes through :meth:`_accept_meta`)."""
        now = self.clock()
        if now - ctx.meta_asked_at < 200_000_000:
            return
        ctx.meta_asked_at = now

        def on_reply(reply):
            if reply.ok is not None:
                self._meta_from_bus(ctx.run, reply.ok.payload.to_bytes())

        self.session.get(keys.meta(ctx.run), zenoh.handlers.Callback(self.guarded(on_reply, "meta reply"),
                                                                     indirect=False),
                         timeout=self.config.meta_timeout_s)

    def _on_meta(self, smp) -> None:
        self._meta_from_bus(keys.parse(str(smp.key_expr))[0], smp.payload.to_bytes())

    def _accept_meta(self, run: str, payload: bytes) -> None:
        """Validate a RunMeta (the first valid one wins; one for another run is refused) and build the backends."""
        ctx = self._context(run)
        try:
            meta = schema.decode_meta(payload, run_id=run)
        except schema.SchemaError as exc:
            self._reject(run, exc.reason, f"run metadata ignored: {exc}", kind="rejected_meta")
            return
        with self._lock:
            if ctx.meta is not None:
                diff = ctx.meta.differences(meta)
                if diff:
                    self._reject(run, Reason.CONFLICTING, f"run metadata that differs from the one in use in "
                                 f"{', '.join(diff)} ignored (the first valid one wins)", kind="rejected_meta")
                return
            ctx.meta = meta
            ctx.gate = SeqGate(meta.mode, meta.rate_hz, meta.steps)
            never = [i for i in self._meta_waiting.pop(run, {}) if i != meta.instance]
        for instance in never:
            self._reject(run, Reason.OTHER_INSTANCE, f"run metadata of plant instance {instance!r}, which held no "
                         f"live token on {keys.alive(run, NodeName.PLANT)} when the run's was taken: not the run's",
                         kind="rejected_meta")
        self._build_backends(ctx, meta)
        expected = meta.steps / meta.rate_hz if meta.rate_hz > 0 else meta.steps * 1e-3
        self.warn_if_certificates_expire(ctx.run, expected)
        if not ctx.error and ctx.run not in self._tokens:
            self._tokens.add(ctx.run)
            self.declare_alive(ctx.run)   # "a controller serves this run": the plant waits for it
        with self._lock:
            self._changed.notify_all()

    def _backend(self, name: str, meta: schema.MetaData, applied: bool) -> Backend:
        cfg, sc = self.config, meta.spec
        ckpt = cfg.checkpoint if applied else cfg.shadow_checkpoint
        kernel_n = cfg.kernel_n if applied else None
        guard = cfg.guard if applied else None
        tau_noise = cfg.tau_noise if applied else None
        opts = backend_options(name, sc, ckpt, kernel_n, guard, cache_size=cfg.cache_size, tau_noise=tau_noise)
        key = (name, sc.n, sc.problem.c.text, sc.problem.f.text, ckpt, kernel_n, guard, tau_noise)
        b = self._shared.get(key)
        if b is None:
            t0 = self.clock()
            b = make_backend(name, **opts)
            self.log.info(f"backend {name} for n = {sc.n} built in {(self.clock() - t0) / 1e9:.3f} s")
            if not b.capabilities.per_run_state:   # a guard follows one closed loop: one per run
                self._shared[key] = b
        return b

    def _build_backends(self, ctx: RunContext, meta: schema.MetaData) -> None:
        """Build (or share) and warm the run's backends (``meta``: the run's, accepted); a failure makes the run
        unservable, with the reason."""
        cfg = self.config
        try:
            with self._compute_lock:
                for name, applied in ((cfg.backend, True), (cfg.shadow, False)):
                    if name is not None:
                        ctx.backends[name] = self._backend(name, meta, applied)
        except (ValueError, OSError) as exc:  # e.g. a checkpoint for another grid
            ctx.error = (f"cannot serve run {ctx.run} with backend {cfg.backend}"
                         + (f" / shadow {cfg.shadow}" if cfg.shadow else "") + f": {exc}")
            self.note(ctx.run, LogLevel.ERROR, "backend_error", ctx.error, always=True)
            return
        tau = meta.spec.tau_samples()
        n1 = meta.n + 1
        zero = (OutletHistory(np.zeros(meta.history_len), meta.history_dt)
                if meta.delay_state is DelayStateKind.HISTORY else np.zeros((n1, n1)))
        for name, b in ctx.backends.items():
            if not b.capabilities.warm_up:
                continue            # e.g. a guard: not warmed with a made-up state, it keeps the loop's history
            solves = b.telemetry().solves
            t0 = self.clock()
            try:
                with self._compute_lock:
                    b.control(tau, np.zeros(n1), zero)
            except ValueError as exc:  # tau of the scenario not in D: its states will be rejected with the reason
                self.note(ctx.run, LogLevel.WARNING, "rejected_state", f"cannot prepare gains for the scenario's "
                          f"tau: {exc}", reason=Reason.BACKEND_REFUSED)
                continue
            tel = b.telemetry()
            if b.capabilities.reports_solves and tel.solves != solves:
                self._solved(name, -1, tel.last_solve_s or (self.clock() - t0) / 1e9, ctx.run)

    def _solved(self, backend: str, seq: int, seconds: float, run: str) -> None:
        self.gain_solve_count += 1
        if len(self.gain_solves) < GAIN_SOLVES_KEPT:
            self.gain_solves.append({"backend": backend, "run": run, "seq": seq, "solve_s": seconds})

    def wait_meta(self, stop: threading.Event | None = None) -> bool:
        """Single run: block until its RunMeta arrived and its backends are ready (False if stopped first).

        Says once, after :data:`services.node.NOBODY_HINT_S`, what it waits for and what to start.
        """
        ctx = self._context(self.pattern)
        t0 = self.clock()
        hinted = False
        while ctx.meta is None:
            if (stop is not None and stop.is_set()) or ctx.ended:
                return False
            if not hinted and self.clock() - t0 >= NOBODY_HINT_S * 1e9:
                hinted = True
                self.log.warning(self.nobody_hint(self.pattern, [NodeName.PLANT.value]))
            self._ask_meta(ctx)
            with self._lock:
                self._changed.wait(0.25)
        return True

    # ------------------------------------------------------------------ replicas
    def owns(self, run: str) -> bool:
        """Whether this controller answers ``run`` (always, without replicas)."""
        return self.membership is None or self.membership.owns(run)

    def _on_members(self, old: frozenset, new: frozenset) -> None:
        with self._lock:
            runs = list(self.runs.values())
        me = self.config.replica
        for ctx in runs:
            before, after = owner(old, ctx.run), owner(new, ctx.run)
            if before == after:
                continue
            if after == me:
                why = f"replica {before} left" if before not in new else f"members now {sorted(new)}"
                self.note(ctx.run, LogLevel.WARNING, "replica_takeover",
                          f"replica {me} took over run {ctx.run} from {before} ({why})", always=True)
                pending = self._pending_unowned.pop(ctx.run, None)
                raw = self._raw_unowned.pop(ctx.run, None)
                if raw is not None:   # the newest state that came while another replica owned the run
                    pending = self._admit(ctx.run, raw.payload, raw.recv_ns, raw.replaced) or pending
                if pending is not None:
                    self._submit(pending)
            elif before == me:
                self.note(ctx.run, LogLevel.INFO, "replica_handover",
                          f"replica {me} hands run {ctx.run} to {after} (members now {sorted(new)})", always=True)

    # ------------------------------------------------------------------ hot path
    def _on_latest_states(self, pairs) -> None:
        now = self.clock()
        self.mailbox.offer_raw_many([(str(smp.key_expr), smp.payload.to_bytes(), replaced) for smp, replaced in pairs],
                                    now)

    def _drain_error(self, exc: Exception) -> None:
        self.note(None, LogLevel.ERROR, "callback_error", f"state drain failed: {exc!r}", reason=type(exc).__name__)

    def _expired(self, it: WorkItem) -> bool:
        """Whether a realtime state is past its deadline already (its answer would be shed): counted, dropped.

        Run patterns only (the worker's batches, where a backlog of many runs builds up); one run is answered in
        Zenoh's callback as it comes, and the plant sheds a late answer itself.
        """
        meta = it.ctx.meta
        if not self.use_worker or meta is None or meta.mode is not RunMode.REALTIME or meta.rate_hz <= 0:
            return False
        st = it.state
        age = state_age_ns(st.send_mono_ns, st.send_wall_ns, it.recv_ns, self.clock(), self.wall_ns())
        if not expired(0, age, deadline_ns(meta.rate_hz)):
            return False
        it.ctx.expired += 1
        return True

    def _on_state(self, smp) -> None:
        t_recv = self.clock()
        payload = smp.payload.to_bytes()
        if self.use_worker:
            # only keep the newest state of each run here: the worker decodes, so a backlog never builds up in
            # Zenoh's delivery thread when the worker falls behind; a replaced state is counted as skipped
            self.mailbox.offer_raw(str(smp.key_expr), payload, t_recv)
            return
        item = self._admit(self.pattern if self.single else keys.parse(str(smp.key_expr))[0], payload, t_recv)
        if item is not None:
            self._submit(item)

    def _admit(self, run: str, payload: bytes, t_recv: int, replaced: int = 0) -> WorkItem | None:
        """Decode and check one state of ``run``; return it as a :class:`WorkItem` if it is to be answered here.

        ``replaced``: how many older states of the run this one replaced unseen (worker mode), counted as
        received and skipped.
        """
        ctx = self._context(run)
        ctx.received += 1 + replaced
        ctx.skipped += replaced
        t = self.budget.mark()
        try:
            st = schema.decode_state(payload, run_id=run, meta=ctx.meta)
        except schema.SchemaError as exc:
            self._reject(run, exc.reason, f"state rejected: {exc}")
            return None
        self.budget.lap("decode+validate", t)
        if st.final or ctx.ended:
            return None
        if ctx.meta is None:
            self._ask_meta(ctx)
            self._reject(run, Reason.NO_METADATA, f"state seq {st.seq} rejected: no run metadata on "
                         f"{keys.meta(run)} yet", seq=st.seq)
            return None
        if ctx.error:
            self._reject(run, Reason.BACKEND_ERROR, f"state seq {st.seq} rejected: {ctx.error}", seq=st.seq)
            return None
        with self._lock:
            gate = ctx.gate
            assert gate is not None   # built with ctx.meta, under this lock
            verdict = gate.check(st.seq, st.attempt, t_recv, st.send_mono_ns)
        if verdict is not Verdict.ANSWER:
            self._reject(run, _VERDICT_REASON[verdict], f"state seq {st.seq} (attempt {st.attempt}) dropped: "
                         f"{verdict.value} (newest answered seq {gate.last_seq})", seq=st.seq,
                         kind="dropped_state")
            return None
        item = WorkItem(ctx, st, t_recv)
        if not self.owns(run):
            self._pending_unowned[run] = item
            return None
        return item

    def _reject(self, run: str, reason: Reason, text: str, seq: int = 0, kind: str = "rejected_state") -> None:
        self.rejected += 1
        self.note(run, LogLevel.WARNING, kind, text, reason=reason, seq=seq)

    def _submit(self, item: WorkItem) -> None:
        """File a state in its run's slot; compute now unless another thread already is (or the worker will)."""
        if self.mailbox.put(item):
            item.ctx.skipped += 1
        if self.use_worker or not self.mailbox.claim():
            return
        try:
            while True:
                items = self.mailbox.take()
                if not items:
                    return
                self._compute(items)
        except BaseException:
            self.mailbox.release()
            raise

    def _work(self) -> None:
        """Worker thread (run patterns): decode what arrived, then compute every run's newest state as one batch."""
        while True:
            got = self.mailbox.take_all(0.5)
            if got is None:
                return
            raw, queued = got
            try:
                by_run = {it.ctx.run: it for it in queued}        # states queued by a takeover
                for key, r in raw.items():
                    run = keys.parse(key)[0]
                    if not self.owns(run):   # a replica decodes only its own runs' states (the rest: on a takeover)
                        self._raw_unowned[run] = r
                        continue
                    item = self._admit(run, r.payload, r.recv_ns, r.replaced)
                    if item is not None:
                        prev = by_run.get(item.ctx.run)
                        if prev is None or item.newer_than(prev):
                            by_run[item.ctx.run] = item
                if by_run:
                    self._compute(list(by_run.values()))
            except Exception as exc:  # noqa: BLE001 - keep serving the other runs
                self.note(None, LogLevel.ERROR, "callback_error", f"computing controls failed: {exc!r}",
                          reason=type(exc).__name__)

    def _compute(self, items: list[WorkItem]) -> None:
        """Controls for the items: the applied backend's first (published as they come), then the shadow's."""
        if self.use_worker:
            self.record("batch_size", len(items))
        with self._compute_lock:
            answered = self._answer(items, self.config.backend, shadow=False)
            if self.config.shadow:
                self._answer(answered, self.config.shadow, shadow=True)

    def _answer(self, items: list[WorkItem], name: str, shadow: bool) -> list[WorkItem]:
        """Compute and publish ``name``'s controls for ``items``; return the items answered."""
        if not shadow:
            # a state admitted twice (a duplicate that arrived while the first was computed) is answered once
            fresh = []
            for it in items:
                gate = it.ctx.gate
                assert gate is not None   # a work item passed its run's gate
                if gate.superseded(it.state.seq, it.state.attempt):
                    it.ctx.skipped += 1
                elif self._expired(it):
                    continue
                else:
                    fresh.append(it)
            items = fresh
            if not items:
                return []
        if len(items) == 1:       # the one-run hot path: no grouping
            it = items[0]
            b = it.ctx.backends[name]
            return self._publish([it], [self._one(b, name, it)], name, shadow, b)
        groups: dict[tuple, list[WorkItem]] = {}
        for it in items:
            st = it.state
            shape = (st.history.length, st.history.dt) if st.history is not None else None
            groups.setdefault((id(it.ctx.backends[name]), shape), []).append(it)
        done = []
        for group in groups.values():
            b = group[0].ctx.backends[name]
            answers = [self._one(b, name, group[0])] if len(group) == 1 else self._batch(b, name, group)
            done += self._publish(group, answers, name, shadow, b)
        return done

    def _publish(self, group: list[WorkItem], answers: list[Answer], name: str, shadow: bool,
                 b: Backend) -> list[WorkItem]:
        """Publish the finite controls of a group (the others are refused with the reason); return the answered."""
        done = []
        for it, a in zip(group, answers, strict=True):
            ctx, st = it.ctx, it.state
            if a.refused is not None:
                self._reject(ctx.run, a.refused, f"state seq {st.seq} rejected by {'shadow ' if shadow else ''}"
                             f"backend {name}: {a.why}", seq=st.seq)
                continue
            t = self.budget.mark()
            payload = schema.encode_control(
                ctx.run, st.seq, a.u, name, compute_ns=a.compute_ns, state_send_mono_ns=st.send_mono_ns,
                state_recv_mono_ns=it.recv_ns, t=st.t, shadow=shadow, gain_solve_ns=a.gain_solve_ns,
                send_mono_ns=self.clock(), send_wall_ns=self.wall_ns())
            t = self.budget.lap("encode", t)
            self.put(keys.shadow(ctx.run, name) if shadow else ctx.control_key, payload)
            self.budget.lap("put", t)
            if shadow:
                ctx.shadowed += 1
            else:
                self.budget.count()
                gate = ctx.gate
                assert gate is not None   # a work item passed its run's gate
                with self._lock:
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
        self._solved(name, st.seq, gain_ns / 1e9, it.ctx.run)
        self.note(it.ctx.run, LogLevel.INFO, "gains", f"backend {name}: gains for a new tau solved in "
                  f"{gain_ns / 1e6:.2f} ms (seq {st.seq})", seq=st.seq, value=gain_ns / 1e9)
        return gain_ns

    def _one(self, b: Backend, name: str, it: WorkItem) -> Answer:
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

    def _batch(self, b: Backend, name: str, group: list[WorkItem]) -> list[Answer]:
        states = [it.state for it in group]
        taus = np.stack([st.tau for st in states])
        xs = np.stack([st.x for st in states])
        # a group shares the form of its delay state (see _answer): one of these holds every state of it
        histories = [st.history for st in states if st.history is not None]
        delays: np.ndarray | OutletHistory
        if histories:
            # each row's time, as a state alone is answered: the history law's start-of-run correction needs it
            times = [h.t for h in histories]
            delays = OutletHistory(np.stack([h.y for h in histories]), histories[0].dt,
                                   t=None if any(v is None for v in times) else np.array(times, dtype=float))
        else:
            delays = np.stack([st.u for st in states if st.u is not None])
        solves = b.telemetry().solves
        t = self.budget.mark()
        t0 = time.perf_counter_ns()
        try:
            Us = np.asarray(b.control_batch(taus, xs, delays), dtype=float)
        except ValueError:
            return [self._one(b, name, it) for it in group]   # find the one that is refused, answer the rest
        dt = time.perf_counter_ns() - t0
        self.budget.lap(f"law/{name}", t)
        gain_ns = self._gain_solve_ns(b, solves, name, group[0])
        if not gain_ns:
            self.record(f"compute/{name}", dt // len(group))
        per = dt // len(group)
        return [Answer(float(U), per, gain_ns) if math.isfinite(U) else
                Answer(float(U), per, refused=Reason.NON_FINITE_U, why=f"it returned non-finite U = {U}; not published")
                for U in Us]

    # ------------------------------------------------------------------ end of runs
    def _on_end(self, smp) -> None:
        """``end/plant`` ends a run only when it decodes, names the run of its key and comes from its plant."""
        run = keys.parse(str(smp.key_expr))[0]
        ctx = self._context(run)
        try:
            summ = schema.decode_summary(smp.payload.to_bytes(), run_id=run)
            if summ.node != NodeName.PLANT:
                raise schema.SchemaError(f"node summary: node {summ.node!r} on the plant's end key", Reason.WRONG_NODE)
            plant = ctx.meta.instance if ctx.meta is not None else ""
            if plant and summ.instance != plant:
                raise schema.SchemaError(f"node summary from plant instance {summ.instance!r}, but the run's plant is "
                                         f"{plant!r}", Reason.OTHER_INSTANCE)
        except schema.SchemaError as exc:
            self._reject(run, exc.reason, f"end-of-run message ignored: {exc}", kind="rejected_end")
            return
        with self._lock:
            ctx.ended, ctx.end_status = True, NodeStatus.OK
            self._changed.notify_all()

    def _run_over(self, ctx: RunContext, now: int) -> NodeStatus | None:
        if ctx.ended:
            return ctx.end_status
        if ctx.plant_lost_at is not None and now - ctx.plant_lost_at > PEER_GRACE_S * 1e9:
            ctx.ended, ctx.end_status = True, NodeStatus.PEER_LOST
            self.note(ctx.run, LogLevel.ERROR, "peer_lost", f"the plant of run {ctx.run} went without an end-of-run "
                      f"summary (liveliness token gone for {PEER_GRACE_S} s){self.expiry_cause()}", always=True)
            return ctx.end_status
        return None

    refuse_before_start = True   # refused before its subscriptions exist: no callback runs into the closing session

    def refuse_taken_run(self) -> NodeResult | None:
        """A single run that another controller already serves, or waits to serve, is refused (unless ``join`` or
        replicas).

        A controller's liveliness token says "ready" (the plant waits for it), so it is declared only once the
        run's RunMeta came; before that a controller holds a claim token ``pide/_replica/_serves/<run>/<instance>``
        (the replica key space its certificate may declare), declared first and then compared with the
        others': a second controller started before any plant is refused too, in one line.
        """
        if not self.single or self.config.join or self.config.replica:
            return None
        claims = f"pide/_replica/_serves/{self.pattern}"
        self._own(self.session.liveliness().declare_token(f"{claims}/{self.instance}"))
        others = self.alive_elsewhere(self.pattern, NodeName.CONTROLLER)
        if not others:
            try:
                for reply in self.session.liveliness().get(f"{claims}/*", timeout=1.0):
                    inst = str(reply.ok.key_expr).rsplit("/", 1)[-1] if reply.ok is not None else self.instance
                    if inst != self.instance:
                        others.append(inst)
            except Exception as exc:  # noqa: BLE001 - a failed query is "nobody found", said in the log
                self.log.debug(f"liveliness query on {claims}/* failed: {exc}")
        if not others:
            return None
        return NodeResult(NodeStatus.ERROR, f"run {self.pattern} is already served by controller instance "
                          f"{others[0]} (two controllers would both answer every state); stop it, pick another "
                          f"--run, or add --join (or use --replica NAME to share runs)")

    def serve(self, stop: threading.Event | None = None) -> NodeResult:
        """Serve until stopped, or (``exit_on_end``) until every run seen has ended; publish the summaries."""
        taken = self.check_taken()
        if taken is not None:
            return taken
        try:
            return self._serve(stop)
        finally:
            time.sleep(LINGER_S)

    def _serve(self, stop) -> NodeResult:
        if self.single and not self.wait_meta(stop):
            status = NodeStatus.STOPPED if stop is not None and stop.is_set() else NodeStatus.OK
            return self.finish(status, "stopped before the run metadata arrived"
                               if status is NodeStatus.STOPPED else "")
        if self.single and self.runs[self.pattern].error:
            return self.finish(NodeStatus.ERROR, self.runs[self.pattern].error)
        self.budget.restart()
        self.log.info(f"serving {keys.state(self.pattern)} with backend {self.config.backend}"
                      + (f", shadow {self.config.shadow}" if self.config.shadow else "")
                      + (f", replica {self.config.replica} of group {self.config.group}" if self.config.replica
                         else ""))
        idle_since = None
        while True:
            if stop is not None and stop.is_set():
                return self.finish(NodeStatus.STOPPED, "stopped (signal)")
            now = self.clock()
            with self._lock:
                contexts = list(self.runs.values())
                over = [self._run_over(c, now) for c in contexts]
            if self.config.exit_on_end and contexts and all(o is not None for o in over):
                idle_since = idle_since or now
                if self.single or now - idle_since > IDLE_GRACE_S * 1e9:
                    lost = [c.run for c, o in zip(contexts, over, strict=True) if o is NodeStatus.PEER_LOST]
                    if lost:
                        return self.finish(NodeStatus.PEER_LOST, f"the plant of run(s) {', '.join(lost[:5])} went "
                                           f"without an end-of-run summary")
                    return self.finish(NodeStatus.OK, "")
            else:
                idle_since = None
            with self._lock:
                self._changed.wait(0.1)

    def summary(self) -> dict:
        """The controller's statistics: counts over every run, gain solves, compute times, the guard's share."""
        runs = self.runs.values()
        per_run = {run: {**ctx.counts(), "owned": self.owns(run)} for run, ctx in sorted(self.runs.items())}
        return {
            "backend": self.config.backend, "shadow": self.config.shadow, "replica": self.config.replica,
            "received": sum(c.received for c in runs), "answered": sum(c.answered for c in runs),
            "skipped": sum(c.skipped for c in runs), "shadowed": sum(c.shadowed for c in runs),
            "rejected": self.rejected, "gain_solves": self.gain_solves, "gain_solve_count": self.gain_solve_count,
            "compute_us": {k.split("/", 1)[1]: self.histogram_stats(k) for k in list(self.histograms)
                           if k.startswith("compute/")},
            "batch_size": self.histogram_stats("batch_size", scale=1.0), "guard": self.config.guard,
            "steps_by_law": _steps_by_law(runs, self.config.backend), "cpu": self.budget.report(),
            "runs": per_run if len(per_run) <= 200 else {"count": len(per_run)},
        }

    def finish(self, status: NodeStatus, reason: str) -> NodeResult:
        """Publish each run's end-of-run summary; return the node's result."""
        self.budget.stop()
        stats = self.summary()
        for run, ctx in list(self.runs.items()):
            if ctx.meta is not None or ctx.received:
                run_status = ctx.end_status if ctx.end_status is not None else status
                self.end(run, run_status, "" if run_status is NodeStatus.OK else reason, steps=ctx.answered,
                         stats={**stats, "runs": {run: {**ctx.counts(), "owned": self.owns(run)}}})
        stats["events"] = self.events.summary()
        return NodeResult(status, reason, {"published": dict(self.published), **stats}, stopped_is_ok=True)


def _steps_by_law(contexts, name: str) -> dict[str, int]:
    """Control steps answered by each law of the applied backend, over every run (a guard reports them)."""
    out: dict[str, int] = {}
    seen = set()
    for ctx in contexts:
        b = ctx.backends.get(name)
        if b is None or id(b) in seen:
            continue
        seen.add(id(b))
        for law, k in b.telemetry().steps_by_law.items():
            out[law] = out.get(law, 0) + k
    return out


# ---------------------------------------------------------------------- command
def configure(parser: argparse.ArgumentParser) -> None:
    """Add the controller's options."""
    parser.add_argument("--backend", default="exact",
                        help=f"backend applied: {', '.join(available())} (default: %(default)s)")
    parser.add_argument("--shadow", default=os.environ.get("PIDE_SHADOW") or None,
                        help="second backend computed on the same input, published on pide/<run>/shadow/<name> "
                             "and never applied (env PIDE_SHADOW; default: none)")
    parser.add_argument("--checkpoint", help="checkpoint of a learned --backend (default: the shipped one)")
    parser.add_argument("--shadow-checkpoint", help="checkpoint of a learned --shadow (default: the shipped one)")
    parser.add_argument("--kernel-n", type=int,
                        help="exact backend: grid on which the kernel is solved (default: the run's n)")
    add_guard_arg(parser)
    add_tau_noise_arg(parser)
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--run", default=None, help="run id to serve: key prefix pide/<run>/ (default: default)")
    g.add_argument("--runs", default=None, metavar="PATTERN",
                   help="serve every run matching PATTERN, with Zenoh wildcards: 'fleet/*' (default: one run)")
    parser.add_argument("--replica", default=None, metavar="NAME",
                        help="share the runs with other controllers of the same --replica-group by rendezvous "
                             "hashing (default: serve every run alone)")
    parser.add_argument("--replica-group", default="default", help="replica group (default: %(default)s)")
    parser.add_argument("--join", action="store_true",
                        help="serve the run even if another controller already does (default: refuse)")
    parser.add_argument("--exit-on-end", action="store_true",
                        help="exit when the run ends (the plant's end summary, or its liveliness token gone); "
                             "with --runs, when every run seen has ended (default: serve until stopped)")
    parser.add_argument("--meta-timeout", type=float, default=DEFAULT_META_TIMEOUT_S,
                        help="seconds a run metadata query may take (default: %(default)s)")
    add_session_args(parser)
    add_rt_args(parser)


def _make(session, args, config: ControllerConfig, bus) -> ControllerNode:
    return ControllerNode(session, config, bus=bus)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide controller``."""
    return run_node(NodeName.CONTROLLER, args, ControllerConfig.from_args, _make, role=ROLE)
