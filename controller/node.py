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
:class:`~controller.intake.Intake` (run metadata, admission, the seq gate, replicas; one
:class:`~controller.runs.RunContext` per run), :class:`~controller.backend_pool.BackendPool` (the
backends, built, shared and warmed), :class:`~controller.responder.Responder` (grouping, one or a
batch of states -> published controls), :class:`~controller.mailbox.Mailbox` (the newest waiting
state per run), :class:`~controller.work.WorkItem` / :class:`~controller.work.Answer` (what is
computed and what comes back). :class:`ControllerNode` wires them to the bus.

Hot path: with one run the state is decoded, answered and its control published in the Zenoh
callback itself (no thread hand-off), through the express lane where it applies
(:mod:`controller.express`). With a run pattern the states wait in a ring that keeps the newest
raw state of each run, and the ring's drain thread decodes, admits and computes all that waited
together at once (:mod:`controller.rounds`): every backend evaluates the states of the runs it
serves as one batch.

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

import threading
import time

import zenoh

from controller.backend_pool import BackendPool
from controller.config import ControllerConfig
from controller.express import ExpressLane, open_lane
from controller.intake import Intake
from controller.mailbox import Mailbox
from controller.responder import Responder
from controller.rounds import Rounds
from controller.runs import RunContext
from controller.serve_gate import ServeGate
from controller.work import WorkItem
from services import keys, schema
from services.budget import CpuBudget
from services.enums import LogLevel, NodeName, NodeStatus, Reason, Role
from services.latest import LatestSubscriber
from services.node import NOBODY_HINT_S, Node, NodeResult

__all__ = ["ControllerNode", "ROLE"]

#: the certificate role of this command in secure mode (``--tls``) unless ``--tls-role`` says otherwise
ROLE = Role.CONTROLLER

#: pattern mode with --exit-on-end: wait this long after the last run ended for new ones
IDLE_GRACE_S = 1.0
#: after its summaries are out, the controller keeps its session this long so they drain [s]
LINGER_S = 0.1
#: a run's RunMeta is asked for at most this often [ns]
META_ASK_EVERY_NS = 200_000_000
#: run patterns: states the ring of the state subscriber holds (services.latest); the oldest is dropped past it
STATE_RING = 4096


class ControllerNode(Node):
    """The controller on a Zenoh session: its intake, backends and responder wired to the bus.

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
        self.rejected = 0
        self.budget = CpuBudget()
        self.mailbox = Mailbox()
        self.intake = Intake(config, self.clock, reject=self._reject, note=self.note, ask_meta=self._ask_meta,
                             accepted=self._accepted, submit=self._submit, budget=self.budget,
                             why_lost=self.expiry_cause)
        self.responder = Responder(config, publish=self.put, reject=self._reject, note=self.note,
                                   record=self.record, clock=self.clock, wall_ns=self.wall_ns, budget=self.budget,
                                   lock=self.intake.lock)
        self.backends = BackendPool(config, self.clock, self.log, note=self.note, solved=self.responder.solved,
                                    compute_lock=self.responder.compute_lock)
        self.rounds = Rounds(self.intake, self.responder, self.mailbox, clock=self.clock, record=self.record,
                             note=self.note)
        self._worker: threading.Thread | None = None
        #: the one-run express lane (controller.express), set when the run's backends are built and it applies
        self.lane: ExpressLane | None = None
        self.gate = ServeGate(config.wait_for, self.declare_alive, say=self.log.info)

    @property
    def runs(self) -> dict[str, RunContext]:
        """Run id -> what the controller knows of the run."""
        return self.intake.runs

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Declare the subscriptions and, for replicas, the replica token and its membership subscriber."""
        p, intake = self.pattern, self.intake
        if self.use_worker:   # a ring the delivery thread fills without Python; the newest state per run kept
            self._own(LatestSubscriber(self.session, keys.state(p), self.rounds.drained, capacity=STATE_RING,
                                       name="controller-states", batch=True, on_error=lambda exc: self.note(
                    None, LogLevel.ERROR, "callback_error", f"state drain failed: {exc!r}", reason=type(exc).__name__)))
        else:
            self.subscribe(keys.state(p), self._on_state, "state subscriber")
        self.subscribe(keys.meta(p), lambda smp: intake.meta_from_bus(keys.parse(str(smp.key_expr))[0],
                                                                      smp.payload.to_bytes()), "meta subscriber")
        self.subscribe(keys.end(p, NodeName.PLANT), lambda smp: intake.on_end(keys.parse(str(smp.key_expr))[0],
                                                                               smp.payload.to_bytes()),
                       "end subscriber")
        self.watch_alive(p, lambda node, alive, key: intake.on_plant(keys.parse_alive(key)[0], alive)
                         if node == NodeName.PLANT else None)
        self.watch_alive(p, lambda node, alive, key: intake.on_plant_instance(*keys.parse_alive(key)[::2], alive)
                         if node == NodeName.PLANT else None, per_instance=True)
        self.watch_alive(p, lambda node, alive, key: self.gate.peer(keys.parse_alive(key)[0], node, alive))
        if self.config.replica and intake.membership is not None:
            g, me, members = self.config.group, self.config.replica, intake.membership
            self._own(self.session.liveliness().declare_token(keys.replica(g, me)))

            def on_member(smp):
                members.update(keys.parse_replica(str(smp.key_expr))[1], smp.kind == zenoh.SampleKind.PUT)

            self._own(self.session.liveliness().declare_subscriber(
                keys.replica(g), zenoh.handlers.Callback(self.guarded(on_member, "replica members"),
                                                         indirect=False), history=True))
        if self.use_worker:
            self._worker = threading.Thread(target=self.rounds.work, name="controller-worker", daemon=True)
            self._worker.start()

    def close(self) -> None:
        self.mailbox.close()
        if self._worker is not None:
            self._worker.join(timeout=5)
        super().close()

    # ------------------------------------------------------------------ what the intake asks of the bus
    def _ask_meta(self, ctx: RunContext) -> None:
        """Query the plant's RunMeta queryable without blocking (the reply goes through the intake)."""
        now = self.clock()
        if now - ctx.meta_asked_at < META_ASK_EVERY_NS:
            return
        ctx.meta_asked_at = now

        def on_reply(reply):
            if reply.ok is not None:
                self.intake.meta_from_bus(ctx.run, reply.ok.payload.to_bytes())

        self.session.get(keys.meta(ctx.run), zenoh.handlers.Callback(self.guarded(on_reply, "meta reply"),
                                                                     indirect=False),
                         timeout=self.config.meta_timeout_s)

    def _accepted(self, ctx: RunContext, meta: schema.MetaData) -> None:
        """A run's RunMeta was accepted: its backends, and then this controller's token on the run."""
        self.backends.build(ctx, meta)
        expected = meta.steps / meta.rate_hz if meta.rate_hz > 0 else meta.steps * 1e-3
        self.warn_if_certificates_expire(ctx.run, expected)
        if not ctx.error:
            self.lane = open_lane(ctx, self.config, intake=self.intake, responder=self.responder, mailbox=self.mailbox,
                                  publish=self.put, record=self.record, clock=self.clock, wall_ns=self.wall_ns,
                                  budget=self.budget)
            self.gate.accepted(ctx.run)   # "a controller serves this run": the plant waits for it

    def _reject(self, run: str, reason: Reason, text: str, seq: int = 0, kind: str = "rejected_state") -> None:
        self.rejected += 1
        self.note(run, LogLevel.WARNING, kind, text, reason=reason, seq=seq)

    # ------------------------------------------------------------------ hot path
    def _on_state(self, smp) -> None:
        t_recv = self.clock()
        payload = smp.payload.to_bytes()
        if self.use_worker:
            # only keep the newest state of each run here: the worker decodes, so a backlog never builds up in
            # Zenoh's delivery thread when the worker falls behind; a replaced state is counted as skipped
            self.mailbox.offer_raw(str(smp.key_expr), payload, t_recv)
            return
        if self.lane is not None:
            self.lane.offer(payload, t_recv, self._submit)
            return
        item = self.intake.admit(self.pattern if self.single else keys.parse(str(smp.key_expr))[0], payload, t_recv)
        if item is not None:
            self._submit(item)

    def _submit(self, item: WorkItem) -> None:
        """File a state in its run's slot; compute now unless another thread already is (or the worker will)."""
        if self.mailbox.put(item):
            item.ctx.skipped += 1
        if self.use_worker or not self.mailbox.claim():
            return
        self.mailbox.drain(self.responder.compute)

    # ------------------------------------------------------------------ serving and ending
    refuse_before_start = True   # refused before its subscriptions exist: no callback runs into the closing session

    def refuse_taken_run(self) -> NodeResult | None:
        """A single run that another controller already serves, or waits to serve (its claim token), is refused
        (unless ``join`` or replicas)."""
        if not self.single or self.config.join or self.config.replica:
            return None
        return self.refuse_if_taken(
            self.pattern, NodeName.CONTROLLER, lambda other: f"run {self.pattern} is already served by controller "
            f"instance {other} (two controllers would both answer every state); stop it, pick another --run, or "
            f"add --join (or use --replica NAME to share runs)", claim=True)

    def wait_meta(self, stop: threading.Event | None = None) -> bool:
        """Single run: block until its RunMeta arrived and its backends are ready (False if stopped first); says
        once, after :data:`services.node.NOBODY_HINT_S`, what it waits for and what to start."""
        ctx = self.intake.context(self.pattern)
        t0 = self.clock()
        hinted = False
        while ctx.meta is None:
            if (stop is not None and stop.is_set()) or ctx.ended:
                return False
            if not hinted and self.clock() - t0 >= NOBODY_HINT_S * 1e9:
                hinted = True
                self.log.warning(self.nobody_hint(self.pattern, [NodeName.PLANT.value]))
            self._ask_meta(ctx)
            with self.intake.lock:
                self.intake.changed.wait(0.25)
        return True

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
        intake = self.intake
        while True:
            if stop is not None and stop.is_set():
                return self.finish(NodeStatus.STOPPED, "stopped (signal)")
            now = self.clock()
            with intake.lock:
                contexts = list(intake.runs.values())
                over = [intake.run_over(c, now) for c in contexts]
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
            with intake.lock:
                intake.changed.wait(0.1)

    def summary(self) -> dict:
        """The controller's statistics: counts over every run, gain solves, compute times, the guard's share."""
        return _summary(self)

    def finish(self, status: NodeStatus, reason: str) -> NodeResult:
        """Publish each run's end-of-run summary; return the node's result."""
        self.budget.stop()
        stats = self.summary()
        for run, ctx in list(self.runs.items()):
            if ctx.meta is not None or ctx.received:
                run_status = ctx.end_status if ctx.end_status is not None else status
                self.end(run, run_status, "" if run_status is NodeStatus.OK else reason, steps=ctx.answered,
                         stats={**stats, "runs": {run: {**ctx.counts(), "owned": self.intake.owns(run)}}})
        stats["events"] = self.events.summary()
        return NodeResult(status, reason, {"published": dict(self.published), **stats}, stopped_is_ok=True)


def _summary(node: ControllerNode) -> dict:
    runs, cfg = node.runs.values(), node.config
    per_run = {run: {**ctx.counts(), "owned": node.intake.owns(run)} for run, ctx in sorted(node.runs.items())}
    return {
        "backend": cfg.backend, "shadow": cfg.shadow, "replica": cfg.replica,
        "received": sum(c.received for c in runs), "answered": sum(c.answered for c in runs),
        "skipped": sum(c.skipped for c in runs), "shadowed": sum(c.shadowed for c in runs),
        "rejected": node.rejected, "express_answered": node.lane.answered if node.lane is not None else 0,
        "gain_solves": node.responder.gain_solves,
        "gain_solve_count": node.responder.gain_solve_count,
        "compute_us": {k.split("/", 1)[1]: node.histogram_stats(k) for k in list(node.histograms)
                       if k.startswith("compute/")},
        "batch_size": node.histogram_stats("batch_size", scale=1.0), "guard": cfg.guard,
        "steps_by_law": _steps_by_law(runs, cfg.backend), "cpu": node.budget.report(),
        "runs": per_run if len(per_run) <= 200 else {"count": len(per_run)},
    }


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
