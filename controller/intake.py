"""The controller's intake: what it knows of each run, and which of its states are to be answered here.

:class:`Intake` keeps one :class:`~controller.runs.RunContext` per run and decides, without a
session, on everything that arrives:

- RunMeta: the first valid one of a run wins (one that describes another run is refused,
  ``conflicting``); one whose plant instance holds no live token waits for that token;
- plant liveliness: the run's :class:`~services.peer_watch.PeerWatch` (a plant gone for
  :data:`~services.peer_watch.PEER_GRACE_S` ends the run ``peer_lost``; one that comes back revives it);
- the plant's end summary, accepted only from the run's plant instance;
- states: decoded against the run's metadata, admitted by its :class:`~controller.seq_gate.SeqGate`,
  and, with replicas, answered only by the owner (the newest state of a run owned elsewhere is
  kept for a take-over).

What it refuses goes to the ``reject`` sink with its reason; what needs the bus (asking a plant
for its RunMeta, building backends once a RunMeta is accepted, answering a state on a take-over)
goes to the callbacks the node gives it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from controller.config import ControllerConfig
from controller.mailbox import RawState
from controller.replicas import Membership, owner
from controller.runs import RunContext
from controller.seq_gate import SeqGate, Verdict
from controller.work import WorkItem
from services import keys, schema
from services.budget import CpuBudget
from services.enums import LogLevel, NodeName, NodeStatus, Reason
from services.peer_watch import PEER_GRACE_S, PeerWatch

__all__ = ["MAX_WAITING_METAS", "Intake"]

#: RunMetas per run kept while their plant instance holds no live token (the oldest goes first)
MAX_WAITING_METAS = 8
_VERDICT_REASON = {Verdict.STALE: Reason.STALE_SEQ, Verdict.DUPLICATE: Reason.DUPLICATE_SEQ,
                   Verdict.FUTURE: Reason.FUTURE_SEQ}


def _nothing(*_args) -> None:
    return None


class Intake:
    """Run metadata, admission, the seq gate and replicas of a controller.

    Parameters
    ----------
    config : ControllerConfig
        The runs served and the replica name.
    clock : callable
        Monotonic clock [ns].
    reject : callable
        ``reject(run, reason, text, seq=0, kind="rejected_state")``: the sink of what is refused.
    note : callable
        ``note(run, level, kind, text, always=...)``: an event (a plant back, a replica take-over).
    ask_meta : callable, optional
        ``ask_meta(ctx)``: query the run's RunMeta (a state came before it, or the plant appeared).
    accepted : callable, optional
        ``accepted(ctx, meta)``: a RunMeta was accepted (the node builds the run's backends).
    submit : callable, optional
        ``submit(item)``: answer a state now (a run taken over from another replica).
    budget : CpuBudget, optional
        Where the decode time goes (``decode+validate``).
    why_lost : callable, optional
        ``why_lost()``: what may explain a plant's lost link (``"; <why>"``, e.g. an expired certificate), or "".
    """

    def __init__(self, config: ControllerConfig, clock: Callable[[], int], *, reject: Callable[..., None],
                 note: Callable[..., bool], ask_meta: Callable[[RunContext], None] = _nothing,
                 accepted: Callable[[RunContext, schema.MetaData], None] = _nothing,
                 submit: Callable[[WorkItem], None] = _nothing, budget: CpuBudget | None = None,
                 why_lost: Callable[[], str] = str):
        self.config = config
        self.clock = clock
        self.reject, self.note = reject, note
        self.ask_meta, self.accepted, self.submit = ask_meta, accepted, submit
        self.budget = budget or CpuBudget()
        self.why_lost = why_lost
        self.membership = Membership(config.replica, self.on_members) if config.replica else None
        self.runs: dict[str, RunContext] = {}
        self.lock = threading.RLock()            # runs and contexts
        self.changed = threading.Condition(self.lock)
        # replicas: run -> the newest admitted state of a run another replica owns (answered on a take-over)
        self.pending_unowned: dict[str, WorkItem] = {}
        # replicas, run patterns: run -> the newest undecoded state of a run another replica owns
        self.raw_unowned: dict[str, RawState] = {}
        # run -> plant instances holding a live token, and RunMetas of instances that held none when they came
        self.live_plants: dict[str, set[str]] = {}
        self.meta_waiting: dict[str, dict[str, bytes]] = {}

    def context(self, run: str) -> RunContext:
        """The run's context (created on first sight)."""
        with self.lock:
            ctx = self.runs.get(run)
            if ctx is None:
                ctx = self.runs[run] = RunContext(run, plant=PeerWatch(PEER_GRACE_S, self.clock))
            return ctx

    # ------------------------------------------------------------------ plants: liveliness and end
    def on_plant(self, run: str, alive: bool) -> None:
        """The run's plant appeared (its first token) or went (its last one)."""
        ctx = self.context(run)
        revived = False
        with self.lock:
            if alive:
                ctx.plant.back()
                if ctx.ended and ctx.end_status is NodeStatus.PEER_LOST:
                    # the plant is back (a router restart, a network blip): a run ended only by the loss of
                    # its token is served again; one ended by the plant's summary stays ended
                    ctx.ended, ctx.end_status, revived = False, None, True
            elif not ctx.ended:
                ctx.plant.gone()
            self.changed.notify_all()
        if revived:
            self.note(run, LogLevel.INFO, "peer_back", f"the plant of run {run} is back: serving it again",
                      always=True)
        if alive and ctx.meta is None:
            self.ask_meta(ctx)

    def on_plant_instance(self, run: str, instance: str, alive: bool) -> None:
        """Track which plant instances of each run hold a live token; take a RunMeta that waited for its token."""
        with self.lock:
            live = self.live_plants.setdefault(run, set())
            (live.add if alive else live.discard)(instance)
            waiting = self.meta_waiting.get(run, {}).pop(instance, None) if alive else None
        if waiting is not None:
            self.accept_meta(run, waiting)

    def on_end(self, run: str, payload: bytes) -> None:
        """``end/plant`` ends a run only when it decodes, names the run of its key and comes from its plant."""
        ctx = self.context(run)
        try:
            summ = schema.decode_summary(payload, run_id=run)
            if summ.node != NodeName.PLANT:
                raise schema.SchemaError(f"node summary: node {summ.node!r} on the plant's end key", Reason.WRONG_NODE)
            plant = ctx.meta.instance if ctx.meta is not None else ""
            if plant and summ.instance != plant:
                raise schema.SchemaError(f"node summary from plant instance {summ.instance!r}, but the run's plant is "
                                         f"{plant!r}", Reason.OTHER_INSTANCE)
        except schema.SchemaError as exc:
            self.reject(run, exc.reason, f"end-of-run message ignored: {exc}", kind="rejected_end")
            return
        with self.lock:
            ctx.ended, ctx.end_status = True, NodeStatus.OK
            self.changed.notify_all()

    def run_over(self, ctx: RunContext, now: int) -> NodeStatus | None:
        """How the run ended (None while it goes on); a plant lost past the grace period ends it ``peer_lost``."""
        if ctx.ended:
            return ctx.end_status
        if ctx.plant.lost(now):
            ctx.ended, ctx.end_status = True, NodeStatus.PEER_LOST
            self.note(ctx.run, LogLevel.ERROR, "peer_lost", f"the plant of run {ctx.run} went without an end-of-run "
                      f"summary (liveliness token gone for {PEER_GRACE_S} s){self.why_lost()}", always=True)
            return ctx.end_status
        return None

    # ------------------------------------------------------------------ run metadata
    def meta_from_bus(self, run: str, payload: bytes) -> None:
        """A RunMeta from the bus is the run's only when its plant instance holds a live token (item 7 of issue 25).

        One naming an instance with no live token waits (at most :data:`MAX_WAITING_METAS` per run) until that
        token appears. A RunMeta without an instance (a version-2 plant, which declares no token) cannot be checked:
        it is taken only while no plant instance of the run holds a live token, and refused otherwise.
        """
        try:
            instance = schema.decode_meta(payload, run_id=run).instance
        except schema.SchemaError as exc:
            self.reject(run, exc.reason, f"run metadata ignored: {exc}", kind="rejected_meta")
            return
        with self.lock:
            live = sorted(self.live_plants.get(run, set()))
            if not instance and live:
                unchecked = live[0]
            else:
                unchecked = ""
            held = instance in live if instance else not live
            if not held and instance:
                waiting = self.meta_waiting.setdefault(run, {})
                if instance not in waiting and len(waiting) >= MAX_WAITING_METAS:
                    waiting.pop(next(iter(waiting)))
                waiting[instance] = payload
        if unchecked:
            self.reject(run, Reason.OTHER_INSTANCE, f"run metadata without a plant instance ignored: plant instance "
                        f"{unchecked!r} of the run holds a live token", kind="rejected_meta")
        elif held:   # (one that waits is counted as rejected only if another is taken: accept_meta)
            self.accept_meta(run, payload)

    def accept_meta(self, run: str, payload: bytes) -> None:
        """Validate a RunMeta (the first valid one wins; one for another run is refused); then ``accepted``."""
        ctx = self.context(run)
        try:
            meta = schema.decode_meta(payload, run_id=run)
        except schema.SchemaError as exc:
            self.reject(run, exc.reason, f"run metadata ignored: {exc}", kind="rejected_meta")
            return
        with self.lock:
            if ctx.meta is not None:
                diff = ctx.meta.differences(meta)
                if diff:
                    self.reject(run, Reason.CONFLICTING, f"run metadata that differs from the one in use in "
                                f"{', '.join(diff)} ignored (the first valid one wins)", kind="rejected_meta")
                return
            ctx.meta = meta
            ctx.gate = SeqGate(meta.mode, meta.rate_hz, meta.steps)
            never = [i for i in self.meta_waiting.pop(run, {}) if i != meta.instance]
        for instance in never:
            self.reject(run, Reason.OTHER_INSTANCE, f"run metadata of plant instance {instance!r}, which held no "
                        f"live token on {keys.alive(run, NodeName.PLANT)} when the run's was taken: not the run's",
                        kind="rejected_meta")
        self.accepted(ctx, meta)
        with self.lock:
            self.changed.notify_all()

    # ------------------------------------------------------------------ states
    def admit(self, run: str, payload: bytes, t_recv: int, replaced: int = 0) -> WorkItem | None:
        """Decode and check one state of ``run``; return it as a :class:`WorkItem` if it is to be answered here.

        ``replaced``: how many older states of the run this one replaced unseen (worker mode), counted as
        received and skipped.
        """
        ctx = self.context(run)
        ctx.received += 1 + replaced
        ctx.skipped += replaced
        t = self.budget.mark()
        try:
            st = schema.decode_state(payload, run_id=run, meta=ctx.meta)
        except schema.SchemaError as exc:
            self.reject(run, exc.reason, f"state rejected: {exc}")
            return None
        self.budget.lap("decode+validate", t)
        if not self.admit_fields(ctx, st.seq, st.attempt, st.final, st.send_mono_ns, t_recv):
            return None
        item = WorkItem(ctx, st, t_recv)
        if not self.owns(run):
            self.pending_unowned[run] = item
            return None
        return item

    def admit_fields(self, ctx: RunContext, seq: int, attempt: int, final: bool, send_mono_ns: int,
                     t_recv: int) -> bool:
        """The run's checks and its seq gate for a state of ``seq`` (its ``attempt``, ``final`` flag and send time
        [ns]) received at ``t_recv`` [ns]: whether to answer it (else it was refused, dropped or final, each said and
        counted here). Ownership among replicas is the caller's (:meth:`admit`)."""
        run = ctx.run
        if final or ctx.ended:
            return False
        if ctx.meta is None:
            self.ask_meta(ctx)
            self.reject(run, Reason.NO_METADATA, f"state seq {seq} rejected: no run metadata on "
                        f"{keys.meta(run)} yet", seq=seq)
            return False
        if ctx.error:
            self.reject(run, Reason.BACKEND_ERROR, f"state seq {seq} rejected: {ctx.error}", seq=seq)
            return False
        with self.lock:
            gate = ctx.gate
            assert gate is not None   # built with ctx.meta, under this lock
            verdict = gate.check(seq, attempt, t_recv, send_mono_ns)
        if verdict is not Verdict.ANSWER:
            self.reject(run, _VERDICT_REASON[verdict], f"state seq {seq} (attempt {attempt}) dropped: "
                        f"{verdict.value} (newest answered seq {gate.last_seq})", seq=seq, kind="dropped_state")
            return False
        return True

    # ------------------------------------------------------------------ replicas
    def owns(self, run: str) -> bool:
        """Whether this controller answers ``run`` (always, without replicas)."""
        return self.membership is None or self.membership.owns(run)

    def on_members(self, old: frozenset, new: frozenset) -> None:
        """The replica group changed: take over (and answer the pending state of) the runs that move here."""
        with self.lock:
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
                pending = self.pending_unowned.pop(ctx.run, None)
                raw = self.raw_unowned.pop(ctx.run, None)
                if raw is not None:   # the newest state that came while another replica owned the run
                    pending = self.admit(ctx.run, raw.payload, raw.recv_ns, raw.replaced) or pending
                if pending is not None:
                    self.submit(pending)
            elif before == me:
                self.note(ctx.run, LogLevel.INFO, "replica_handover",
                          f"replica {me} hands run {ctx.run} to {after} (members now {sorted(new)})", always=True)
