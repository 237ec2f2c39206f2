"""``pide controller``: answers each plant state with U(t) over Zenoh.

Serves one run (``--run R``) or every run matching a pattern (``--runs 'fleet/*'``). For each
state on ``pide/<run>/state`` it validates the payload, admits only the newest seq of the run
(:class:`controller.seq_gate.SeqGate`: stale, duplicate and far-future seqs are dropped and
counted), computes ``U = backend.control(tau, x, u)`` and publishes a ``Control`` answering that
seq on ``pide/<run>/control``. With ``--shadow B`` it also computes backend B on the same input,
after publishing the applied U, and publishes it on ``pide/<run>/shadow/<B>`` (never applied).

Hot path: with one run the state is decoded, answered and its control published in the Zenoh
callback itself (no thread hand-off). A one-slot mailbox per run keeps the newest state only:
a state that arrives while the previous one is being computed replaces the waiting one, which is
counted as skipped. With a run pattern the Zenoh callback only keeps the newest raw state of each
run (replacing, and counting, an older one not yet taken) and a worker thread decodes, admits and
computes all that arrived together at once, so the learned backends evaluate them as one batch and
an overloaded controller sheds old states instead of queueing them in Zenoh's delivery thread.

A run's backends are built for the grid of its ``RunMeta`` (received on ``pide/<run>/meta`` or
fetched from the plant's queryable), with the same options as ``pide simulate``; backends without
per-run state are shared between the runs of the same plant coefficients, so gains are cached per
tau across a fleet. The first state with a new tau is timed as a gain solve and reported in
``Control.gain_solve_ns``.

Ends (``--exit-on-end``): when the plant's ``end/plant`` summary of the run arrives and decodes
(status ``ok``), or when the plant's liveliness token goes without one (status ``peer_lost``,
exit status 1, within about a second). With a pattern: when every run seen has ended.

Replicas (``--replica NAME``): controllers of the same ``--replica-group`` share the runs by
rendezvous hashing over their liveliness tokens (:mod:`controller.replicas`); when a replica
goes, its runs move to the others at once (events ``replica_takeover`` name who took over).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from controller.backends import LEARNED, available, make_backend
from controller.options import add_guard_arg, backend_options
from controller.replicas import Membership, owner
from controller.seq_gate import SeqGate, Verdict
from pide.scenario import Scenario
from services import keys, schema
from services.enums import LogLevel, NodeStatus
from services.node import Node, NodeResult, run_node
from services.rt_knobs import add_rt_args
from services.session import add_session_args

NODE = "controller"
DEFAULT_META_TIMEOUT_S = 5.0
#: how long a vanished plant may stay away before its run counts as lost (an end summary in flight wins)
PEER_GRACE_S = 0.5
#: pattern mode with --exit-on-end: wait this long after the last run ended for new ones
IDLE_GRACE_S = 1.0
#: gain builds recorded in the summary (all are counted)
GAIN_SOLVES_KEPT = 32
#: gains kept per backend: enough for a fleet with a delay per plant
CACHE_SIZE = 1024


@dataclass
class RunContext:
    """What the controller knows about one run."""

    run: str
    control_key: str = ""
    meta: schema.MetaData | None = None
    scenario: Scenario | None = None
    gate: SeqGate | None = None
    backends: dict[str, object] = field(default_factory=dict)
    error: str = ""                         # why this run cannot be served (bad metadata, backend refused)
    last_tau: dict[str, bytes] = field(default_factory=dict)
    pending_unowned: tuple | None = None    # replicas: newest admitted state of a run owned by another replica
    ended: bool = False
    end_status: NodeStatus | None = None
    plant_seen: bool = False
    plant_lost_at: int | None = None
    meta_asked_at: int = 0
    received: int = 0
    answered: int = 0
    shadowed: int = 0
    skipped: int = 0


class ControllerNode(Node):
    """The controller on a Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
    runs : str
        A run id, or a run pattern with ``*`` / ``**`` chunks.
    backend, shadow : str
        Applied and shadow backend names (shadow may be None).
    checkpoint, shadow_checkpoint : str or None
        Checkpoints of learned backends.
    kernel_n : int or None
        Exact backend's kernel grid.
    meta_timeout : float
        Seconds to wait for a run's RunMeta at a time [s].
    replica : str, optional
        This controller's replica name; runs are shared with the other replicas of ``group``.
    group : str
        Replica group.
    worker : bool, optional
        Compute on a worker thread that batches the states of all runs (default: for patterns).
    """

    def __init__(self, session, runs: str, backend: str = "exact", shadow: str | None = None,
                 checkpoint: str | None = None, shadow_checkpoint: str | None = None, kernel_n: int | None = None,
                 meta_timeout: float = DEFAULT_META_TIMEOUT_S, *, replica: str | None = None, group: str = "default",
                 worker: bool | None = None, guard: str | None = None, clock: Callable[[], int] = time.monotonic_ns,
                 log=None):
        super().__init__(session, NODE, log=log, clock=clock)
        check_backends(backend, shadow)
        self.pattern = keys.check_run_pattern(runs) if keys.is_pattern(runs) else keys.check_run(runs)
        self.single = not keys.is_pattern(runs)
        self.backend_name, self.shadow_name = backend, shadow
        self.checkpoint, self.shadow_checkpoint, self.kernel_n = checkpoint, shadow_checkpoint, kernel_n
        self.meta_timeout = meta_timeout
        self.replica = keys.check_chunk(replica, "replica name") if replica else None
        self.group = keys.check_chunk(group, "replica group")
        self.membership = Membership(self.replica, self._on_members) if self.replica else None
        self.use_worker = (not self.single) if worker is None else worker
        self.guard = guard
        self.runs: dict[str, RunContext] = {}
        self.gain_solves: list[dict] = []
        self.gain_solve_count = 0
        self.rejected = 0
        self._shared: dict[tuple, object] = {}
        self._lock = threading.RLock()            # runs, mailboxes, contexts
        self._compute_lock = threading.Lock()     # one computation at a time (backends are not thread-safe)
        self._mailbox: dict[str, tuple] = {}
        # worker mode: the newest raw state per key, ``(payload, recv_ns, replaced)``, decoded by the worker
        self._raw: dict[str, tuple[bytes, int, int]] = {}
        self._busy = False
        self._wake = threading.Condition(self._lock)
        self._stop_worker = False
        self._worker: threading.Thread | None = None
        self._tokens: set[str] = set()

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        """Declare the subscriptions and, for replicas, the replica token and its membership subscriber."""
        p = self.pattern
        self.subscribe(keys.state(p), self._on_state, "state subscriber")
        self.subscribe(keys.meta(p), self._on_meta, "meta subscriber")
        self.subscribe(keys.end(p, "plant"), self._on_end, "end subscriber")
        self.watch_alive(p, self._on_alive)
        if self.replica:
            self._own(self.session.liveliness().declare_token(keys.replica(self.group, self.replica)))

            def on_member(smp):
                name = str(smp.key_expr).rsplit("/", 1)[-1]
                self.membership.update(name, smp.kind == zenoh.SampleKind.PUT)

            self._own(self.session.liveliness().declare_subscriber(
                keys.replica(self.group), zenoh.handlers.Callback(self.guarded(on_member, "replica members"),
                                                                  indirect=False), history=True))
        if self.use_worker:
            self._worker = threading.Thread(target=self._work, name="controller-worker", daemon=True)
            self._worker.start()

    def close(self) -> None:
        with self._lock:
            self._stop_worker = True
            self._wake.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=5)
        super().close()

    # ------------------------------------------------------------------ runs, metadata, backends
    def _context(self, run: str) -> RunContext:
        with self._lock:
            ctx = self.runs.get(run)
            if ctx is None:
                ctx = self.runs[run] = RunContext(run, control_key=keys.control(run))
            return ctx

    def _on_alive(self, node: str, alive: bool, key: str) -> None:
        if node != "plant":
            return
        run = keys.parse(key)[0]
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
            self._wake.notify_all()
        if revived:
            self.note(run, LogLevel.INFO, "peer_back", f"the plant of run {run} is back: serving it again",
                      always=True)
        if alive and ctx.meta is None:
            self._ask_meta(ctx)

    def _ask_meta(self, ctx: RunContext) -> None:
        """Query the plant's RunMeta queryable without blocking (the reply goes through :meth:`_accept_meta`)."""
        now = self.clock()
        if now - ctx.meta_asked_at < 200_000_000:
            return
        ctx.meta_asked_at = now

        def on_reply(reply):
            if reply.ok is not None:
                self._accept_meta(ctx.run, reply.ok.payload.to_bytes())

        self.session.get(keys.meta(ctx.run), zenoh.handlers.Callback(self.guarded(on_reply, "meta reply"),
                                                                     indirect=False), timeout=self.meta_timeout)

    def _on_meta(self, smp) -> None:
        self._accept_meta(keys.parse(str(smp.key_expr))[0], smp.payload.to_bytes())

    def _accept_meta(self, run: str, payload: bytes) -> None:
        """Validate a RunMeta (first valid one wins) and build the run's backends; never raises."""
        ctx = self._context(run)
        try:
            meta = schema.decode_meta(payload, run_id=run)
            sc = Scenario.from_dict(meta.scenario)
            if sc.n != meta.n:
                raise schema.SchemaError(f"run metadata: scenario grid n = {sc.n} but RunMeta.n = {meta.n}")
            sc.validate()
        except (schema.SchemaError, ValueError) as exc:
            self.rejected += 1
            reason = exc.reason if isinstance(exc, schema.SchemaError) else "invalid scenario"
            self.note(run, LogLevel.WARNING, "rejected_meta", f"run metadata ignored: {exc}", reason=reason)
            return
        with self._lock:
            if ctx.meta is not None:
                if (meta.scenario, meta.n, meta.steps, meta.mode) != (ctx.meta.scenario, ctx.meta.n, ctx.meta.steps,
                                                                      ctx.meta.mode):
                    self.rejected += 1
                    self.note(run, LogLevel.WARNING, "rejected_meta", "run metadata that differs from the one in use "
                              "ignored (the first valid one wins)", reason="conflicting")
                return
            ctx.meta, ctx.scenario = meta, sc
            ctx.gate = SeqGate(meta.mode, meta.rate_hz, meta.steps)
        self._build_backends(ctx)
        if not ctx.error and ctx.run not in self._tokens:
            self._tokens.add(ctx.run)
            self.declare_alive(ctx.run)   # "a controller serves this run": the plant waits for it

    def _backend(self, name: str, sc: Scenario, ckpt: str | None, kernel_n: int | None, run: str,
                 guard: str | None = None):
        opts = backend_options(name, sc, ckpt, kernel_n, guard)
        if name in ("exact", "gain-operator") and not guard:
            opts["cache_size"] = CACHE_SIZE
        # a guarded backend follows one closed loop (its decay monitor): one per run; the others are shared
        key = (name, sc.n, sc.problem.c.text, sc.problem.f.text, ckpt, kernel_n) + ((run, guard) if guard else ())
        b = self._shared.get(key)
        if b is None:
            t0 = time.perf_counter()
            b = self._shared[key] = make_backend(name, **opts)
            self.log.info(f"backend {name} for n = {sc.n} built in {time.perf_counter() - t0:.3f} s")
        return b

    def _build_backends(self, ctx: RunContext) -> None:
        """Build (or share) and warm the run's backends; a failure makes the run unservable, with the reason."""
        sc = ctx.scenario
        try:
            with self._compute_lock:
                for name, ckpt in ((self.backend_name, self.checkpoint), (self.shadow_name, self.shadow_checkpoint)):
                    if name is not None:
                        applied = name == self.backend_name
                        ctx.backends[name] = self._backend(name, sc, ckpt, self.kernel_n if applied else None,
                                                           ctx.run, self.guard if applied else None)
        except (ValueError, OSError) as exc:  # e.g. a checkpoint for another grid
            ctx.error = (f"cannot serve run {ctx.run} with backend {self.backend_name}"
                         + (f" / shadow {self.shadow_name}" if self.shadow_name else "") + f": {exc}")
            self.note(ctx.run, LogLevel.ERROR, "backend_error", ctx.error, always=True)
            return
        tau = sc.tau_samples()
        n1 = sc.n + 1
        for name, b in ctx.backends.items():
            if self.guard and name == self.backend_name:
                continue            # a guarded backend is not warmed with a made-up state: it keeps the loop's history
            t0 = time.perf_counter()
            try:
                with self._compute_lock:
                    b.control(tau, np.zeros(n1), np.zeros((n1, n1)))
            except ValueError as exc:  # tau of the scenario not in D: its states will be rejected with the reason
                self.note(ctx.run, LogLevel.WARNING, "rejected_state", f"cannot prepare gains for the scenario's "
                          f"tau: {exc}", reason="tau not in D")
                continue
            ctx.last_tau[name] = np.ascontiguousarray(tau, dtype=np.float64).tobytes()
            self._solved(name, -1, time.perf_counter() - t0, ctx.run)

    def _solved(self, backend: str, seq: int, seconds: float, run: str) -> None:
        self.gain_solve_count += 1
        if len(self.gain_solves) < GAIN_SOLVES_KEPT:
            self.gain_solves.append({"backend": backend, "run": run, "seq": seq, "solve_s": seconds})

    def wait_meta(self, stop: threading.Event | None = None) -> bool:
        """Single run: block until its RunMeta arrived and its backends are ready (False if stopped first)."""
        ctx = self._context(self.pattern)
        while ctx.meta is None:
            if (stop is not None and stop.is_set()) or ctx.ended:
                return False
            self._ask_meta(ctx)
            with self._lock:
                self._wake.wait(0.25)
        return True

    # ------------------------------------------------------------------ replicas
    def owns(self, run: str) -> bool:
        """Whether this controller answers ``run`` (always, without replicas)."""
        return self.membership is None or self.membership.owns(run)

    def _on_members(self, old: frozenset, new: frozenset) -> None:
        with self._lock:
            runs = list(self.runs.values())
        for ctx in runs:
            before, after = owner(old, ctx.run), owner(new, ctx.run)
            if before == after:
                continue
            if after == self.replica:
                why = f"replica {before} left" if before not in new else f"members now {sorted(new)}"
                self.note(ctx.run, LogLevel.WARNING, "replica_takeover",
                          f"replica {self.replica} took over run {ctx.run} from {before} ({why})", always=True)
                pending, ctx.pending_unowned = ctx.pending_unowned, None
                if pending is not None:
                    self._submit(ctx, *pending)
            elif before == self.replica:
                self.note(ctx.run, LogLevel.INFO, "replica_handover",
                          f"replica {self.replica} hands run {ctx.run} to {after} (members now {sorted(new)})",
                          always=True)

    # ------------------------------------------------------------------ hot path
    def _on_state(self, smp) -> None:
        t_recv = self.clock()
        payload = smp.payload.to_bytes()
        if self.use_worker:
            # only keep the newest state of each run here: the worker decodes, so a backlog never builds up in
            # Zenoh's delivery thread when the worker falls behind; a replaced state is counted as skipped
            key = str(smp.key_expr)
            with self._lock:
                prev = self._raw.get(key)
                self._raw[key] = (payload, t_recv, 0 if prev is None else prev[2] + 1)
                self._wake.notify_all()
            return
        item = self._admit(self.pattern if self.single else keys.parse(str(smp.key_expr))[0], payload, t_recv)
        if item is not None:
            self._submit(*item)

    def _admit(self, run: str, payload: bytes, t_recv: int, replaced: int = 0):
        """Decode and check one state of ``run``; return ``(ctx, state, recv_ns)`` if it is to be answered here.

        ``replaced``: how many older states of the run this one replaced unseen (worker mode), counted as
        received and skipped.
        """
        ctx = self._context(run)
        ctx.received += 1 + replaced
        ctx.skipped += replaced
        try:
            st = schema.decode_state(payload, run_id=run, n=ctx.meta.n if ctx.meta is not None else None)
        except schema.SchemaError as exc:
            self._reject(run, exc.reason, f"state rejected: {exc}")
            return
        if st.final or ctx.ended:
            return
        if ctx.meta is None:
            self._ask_meta(ctx)
            self._reject(run, "no metadata", f"state seq {st.seq} rejected: no run metadata on {keys.meta(run)} yet",
                         seq=st.seq)
            return
        if ctx.error:
            self._reject(run, "backend error", f"state seq {st.seq} rejected: {ctx.error}", seq=st.seq)
            return
        with self._lock:
            verdict = ctx.gate.check(st.seq, st.attempt, t_recv)
            if verdict is Verdict.ANSWER:
                # admitted: newer than anything answered, so it may displace an older waiting state only
                ctx.gate.answered(st.seq, st.attempt, t_recv)
        if verdict is not Verdict.ANSWER:
            self._reject(run, f"{verdict.value} seq", f"state seq {st.seq} (attempt {st.attempt}) dropped: "
                         f"{verdict.value} (newest answered seq {ctx.gate.last_seq})", seq=st.seq,
                         kind="dropped_state")
            return
        if not self.owns(run):
            ctx.pending_unowned = (st, t_recv)
            return None
        return ctx, st, t_recv

    def _reject(self, run: str, reason: str, text: str, seq: int = 0, kind: str = "rejected_state") -> None:
        self.rejected += 1
        self.note(run, LogLevel.WARNING, kind, text, reason=reason, seq=seq)

    def _submit(self, ctx: RunContext, st, t_recv: int) -> None:
        """Put a state in its run's one-slot mailbox; compute now unless another thread already is."""
        with self._lock:
            if ctx.run in self._mailbox:
                ctx.skipped += 1
            self._mailbox[ctx.run] = (ctx, st, t_recv)
            if self.use_worker:
                self._wake.notify_all()
                return
            if self._busy:
                return
            self._busy = True
        try:
            while True:
                with self._lock:
                    if not self._mailbox:
                        self._busy = False
                        return
                    items = list(self._mailbox.values())
                    self._mailbox.clear()
                self._compute(items)
        except BaseException:
            with self._lock:
                self._busy = False
            raise

    def _work(self) -> None:
        """Worker thread (run patterns): drain every mailbox at once and compute the states as one batch."""
        while True:
            with self._lock:
                while not self._mailbox and not self._raw and not self._stop_worker:
                    self._wake.wait(0.5)
                if self._stop_worker:
                    return
                queued = dict(self._mailbox)
                self._mailbox.clear()
                raw, self._raw = self._raw, {}
            try:
                for key, (payload, t_recv, replaced) in raw.items():
                    item = self._admit(keys.parse(key)[0], payload, t_recv, replaced)
                    if item is not None:
                        queued[item[0].run] = item      # newer than a state queued by a takeover
                items = list(queued.values())
                if items:
                    self._compute(items)
            except Exception as exc:  # noqa: BLE001 - keep serving the other runs
                self.note(None, LogLevel.ERROR, "callback_error", f"computing controls failed: {exc!r}",
                          reason=type(exc).__name__)

    def _compute(self, items: list[tuple]) -> None:
        """Controls for a list of ``(ctx, state, recv_ns)``; applied ones first, then the shadows."""
        if self.use_worker:
            self.record("batch_size", len(items))
        with self._compute_lock:
            answered = self._compute_law(items, self.backend_name, shadow=False)
            if self.shadow_name:
                self._compute_law(answered, self.shadow_name, shadow=True)

    def _compute_law(self, items: list[tuple], name: str, shadow: bool) -> list[tuple]:
        if len(items) == 1:       # the one-run hot path: no grouping
            ctx = items[0][0]
            b = ctx.backends[name]
            return self._publish(items, [self._one(b, name, *items[0])], name, shadow, b)
        groups: dict[int, list[tuple]] = {}
        for it in items:
            groups.setdefault(id(it[0].backends[name]), []).append(it)
        done = []
        for group in groups.values():
            b = group[0][0].backends[name]
            results = [self._one(b, name, *group[0])] if len(group) == 1 else self._batch(b, name, group)
            done += self._publish(group, results, name, shadow, b)
        return done

    def _publish(self, group: list[tuple], results: list[tuple], name: str, shadow: bool, b) -> list[tuple]:
        """Publish the finite controls of a group (the others are rejected with the reason); return the answered."""
        done = []
        for (ctx, st, t_recv), (U, dt, gain_ns, err) in zip(group, results):
            if err is not None or not math.isfinite(U):
                why = err or f"backend {name} returned non-finite U = {U}"
                self._reject(ctx.run, "backend refused" if err else "non-finite U",
                             f"state seq {st.seq} rejected by {'shadow ' if shadow else ''}backend {name}: {why}"
                             + ("" if err else "; not published"), seq=st.seq)
                continue
            self.put(keys.shadow(ctx.run, name) if shadow else ctx.control_key, schema.encode_control(
                ctx.run, st.seq, U, name, compute_ns=dt, state_send_mono_ns=st.send_mono_ns,
                state_recv_mono_ns=t_recv, t=st.t, shadow=shadow, gain_solve_ns=gain_ns))
            if shadow:
                ctx.shadowed += 1
            else:
                ctx.answered += 1
                done.append((ctx, st, t_recv))
        for ev in b.drain_events():
            self.note(group[0][0].run, LogLevel.WARNING, ev.kind, ev.text, value=ev.value, always=True)
        return done

    def _one(self, b, name: str, ctx: RunContext, st, t_recv: int) -> tuple[float, int, int, str | None]:
        tau_key = st.tau.tobytes()
        solves = b.telemetry().solves
        t0 = time.perf_counter_ns()
        try:
            U = float(b.control(st.tau, st.x, st.u))
        except ValueError as exc:
            return math.nan, 0, 0, str(exc)
        dt = time.perf_counter_ns() - t0
        gain_ns = 0
        tel = b.telemetry()
        # backends that count their builds say so; for the others a new tau of the run means new gains
        solved = tel.solves != solves if (tel.solves or solves) else ctx.last_tau.get(name) != tau_key
        if solved:
            gain_ns = int(tel.last_solve_s * 1e9) if tel.solves != solves else dt
            self._solved(name, st.seq, gain_ns / 1e9, ctx.run)
            self.note(ctx.run, LogLevel.INFO, "gains", f"backend {name}: gains for a new tau solved in "
                      f"{gain_ns / 1e6:.2f} ms (seq {st.seq})", seq=st.seq, value=gain_ns / 1e9)
        else:
            self.record(f"compute/{name}", dt)
        ctx.last_tau[name] = tau_key
        return U, dt, gain_ns, None

    def _batch(self, b, name: str, group: list[tuple]) -> list[tuple[float, int, int, str | None]]:
        taus = np.stack([st.tau for _, st, _ in group])
        xs = np.stack([st.x for _, st, _ in group])
        us = np.stack([st.u for _, st, _ in group])
        solves = b.telemetry().solves
        t0 = time.perf_counter_ns()
        try:
            Us = np.asarray(b.control_batch(taus, xs, us), dtype=float)
        except ValueError:
            return [self._one(b, name, *it) for it in group]   # find the one that is refused, answer the rest
        dt = time.perf_counter_ns() - t0
        tel = b.telemetry()
        gain_ns = int(tel.last_solve_s * 1e9) if tel.solves != solves else 0
        if gain_ns:
            self._solved(name, group[0][1].seq, gain_ns / 1e9, group[0][0].run)
        else:
            self.record(f"compute/{name}", dt // len(group))
        return [(float(U), dt, gain_ns, None) for U in Us]

    # ------------------------------------------------------------------ end of runs
    def _on_end(self, smp) -> None:
        """``end/plant`` ends a run only when it decodes and names the run of its key."""
        run = keys.parse(str(smp.key_expr))[0]
        try:
            summ = schema.decode_summary(smp.payload.to_bytes(), run_id=run)
            if summ.node != "plant":
                raise schema.SchemaError(f"node summary: node {summ.node!r} on the plant's end key")
        except schema.SchemaError as exc:
            self._reject(run, exc.reason, f"end-of-run message ignored: {exc}", kind="rejected_end")
            return
        ctx = self._context(run)
        with self._lock:
            ctx.ended, ctx.end_status = True, NodeStatus.OK
            self._wake.notify_all()

    def _run_over(self, ctx: RunContext, now: int) -> NodeStatus | None:
        if ctx.ended:
            return ctx.end_status
        if ctx.plant_lost_at is not None and now - ctx.plant_lost_at > PEER_GRACE_S * 1e9:
            ctx.ended, ctx.end_status = True, NodeStatus.PEER_LOST
            self.note(ctx.run, LogLevel.ERROR, "peer_lost", f"the plant of run {ctx.run} went without an end-of-run "
                      f"summary (liveliness token gone for {PEER_GRACE_S} s)", always=True)
            return ctx.end_status
        return None

    def serve(self, stop: threading.Event | None = None, exit_on_end: bool = True) -> NodeResult:
        """Serve until stopped, or (``exit_on_end``) until every run seen has ended; publish the summaries."""
        if self.single and not self.wait_meta(stop):
            status = NodeStatus.STOPPED if stop is not None and stop.is_set() else NodeStatus.OK
            return self._finish(status, "stopped before the run metadata arrived"
                                if status is NodeStatus.STOPPED else "")
        if self.single and self.runs[self.pattern].error:
            return self._finish(NodeStatus.ERROR, self.runs[self.pattern].error)
        idle_since = None
        while True:
            if stop is not None and stop.is_set():
                return self._finish(NodeStatus.STOPPED, "stopped (signal)")
            now = self.clock()
            with self._lock:
                contexts = list(self.runs.values())
                over = [self._run_over(c, now) for c in contexts]
            if exit_on_end and contexts and all(o is not None for o in over):
                idle_since = idle_since or now
                if self.single or now - idle_since > IDLE_GRACE_S * 1e9:
                    lost = [c.run for c, o in zip(contexts, over) if o is NodeStatus.PEER_LOST]
                    if lost:
                        return self._finish(NodeStatus.PEER_LOST, f"the plant of run(s) {', '.join(lost[:5])} went "
                                            f"without an end-of-run summary")
                    return self._finish(NodeStatus.OK, "")
            else:
                idle_since = None
            with self._lock:
                self._wake.wait(0.1)

    def _finish(self, status: NodeStatus, reason: str) -> NodeResult:
        per_run = {}
        for run, ctx in sorted(self.runs.items()):
            per_run[run] = {"received": ctx.received, "answered": ctx.answered, "skipped": ctx.skipped,
                            "shadowed": ctx.shadowed, "resyncs": ctx.gate.resyncs if ctx.gate else 0,
                            "owned": self.owns(run)}
        stats = {
            "backend": self.backend_name, "shadow": self.shadow_name, "replica": self.replica,
            "received": sum(c.received for c in self.runs.values()),
            "answered": sum(c.answered for c in self.runs.values()),
            "skipped": sum(c.skipped for c in self.runs.values()),
            "shadowed": sum(c.shadowed for c in self.runs.values()), "rejected": self.rejected,
            "gain_solves": self.gain_solves, "gain_solve_count": self.gain_solve_count,
            "compute_us": {k.split("/", 1)[1]: self.histogram_stats(k) for k in list(self.histograms)
                           if k.startswith("compute/")},
            "batch_size": self.histogram_stats("batch_size", scale=1.0), "guard": self.guard,
            "steps_by_law": _steps_by_law(self.runs.values(), self.backend_name),
            "runs": per_run if len(per_run) <= 200 else {"count": len(per_run)},
        }
        for run, ctx in self.runs.items():
            if ctx.meta is not None or ctx.received:
                run_status = ctx.end_status if ctx.end_status is not None else status
                self.end(run, run_status if run_status is not NodeStatus.PEER_LOST else NodeStatus.PEER_LOST,
                         "" if run_status is NodeStatus.OK else reason, steps=ctx.answered,
                         stats={**stats, "runs": {run: per_run[run]}})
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


def check_backends(backend: str, shadow: str | None) -> None:
    """Refuse unknown or identical backend names (``ValueError`` naming the option)."""
    for nm, what in ((backend, "--backend"), (shadow, "--shadow")):
        if nm is not None and nm not in available():
            raise ValueError(f"{what} {nm!r}: unknown backend; available: {', '.join(available())}")
        if nm is not None:
            keys.check_chunk(nm, "backend name")
    if shadow is not None and shadow == backend:
        raise ValueError(f"--shadow {shadow!r} is the same backend as --backend")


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
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--run", default=None, help="run id to serve: key prefix pide/<run>/ (default: default)")
    g.add_argument("--runs", default=None, metavar="PATTERN",
                   help="serve every run matching PATTERN, with Zenoh wildcards: 'fleet/*' (default: one run)")
    parser.add_argument("--replica", default=None, metavar="NAME",
                        help="share the runs with other controllers of the same --replica-group by rendezvous "
                             "hashing (default: serve every run alone)")
    parser.add_argument("--replica-group", default="default", help="replica group (default: %(default)s)")
    parser.add_argument("--exit-on-end", action="store_true",
                        help="exit when the run ends (the plant's end summary, or its liveliness token gone); "
                             "with --runs, when every run seen has ended")
    parser.add_argument("--meta-timeout", type=float, default=DEFAULT_META_TIMEOUT_S,
                        help="seconds a run metadata query may take (default: %(default)s)")
    add_session_args(parser)
    add_rt_args(parser)


def _prepare(args):
    runs = args.runs or args.run or "default"
    if args.runs:
        keys.check_run_pattern(runs)
    else:
        keys.check_run(runs)
    check_backends(args.backend, args.shadow)
    if args.kernel_n is not None and args.backend != "exact":
        raise ValueError("--kernel-n applies to the exact backend only")
    if args.guard and args.backend not in LEARNED:
        raise ValueError(f"--guard applies to a learned backend ({', '.join(LEARNED)}), not {args.backend!r}")
    if not args.meta_timeout > 0:
        raise ValueError(f"--meta-timeout must be > 0 s, got {args.meta_timeout}")
    return runs


def _serve(session, args, runs, stop) -> NodeResult:
    with ControllerNode(session, runs, args.backend, args.shadow, args.checkpoint, args.shadow_checkpoint,
                        args.kernel_n, args.meta_timeout, replica=args.replica, group=args.replica_group,
                        guard=args.guard) as node:
        node.start()
        node.log.info(f"serving {keys.state(runs)} with backend {args.backend}"
                      + (f", shadow {args.shadow}" if args.shadow else "")
                      + (f", replica {args.replica} of group {args.replica_group}" if args.replica else ""))
        result = node.serve(stop, exit_on_end=args.exit_on_end)
        time.sleep(0.1)
    if result.status is NodeStatus.ERROR:
        print(f"pide controller: {result.reason}", file=sys.stderr)
    return result


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide controller``."""
    return run_node(NODE, args, _prepare, _serve)
