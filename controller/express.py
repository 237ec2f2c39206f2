"""The controller's express lane: one run's state decoded and answered by the exact law in one compiled call.

With one run (``--run R``), no shadow, no replicas and no worker, and an applied backend whose law is a weighted
sum of the state's values (:class:`~controller.backends.base.SummedLawBackend`: the exact law), the lane hands the
weights of the delay it answered last to the codec. Its one call (:func:`services.schema.answer_state`) checks the
state, makes the sum over its values and writes the Control that answers it with U = the sum, building no decoded
state; the state's seq, attempt, flag and send time then pass the intake's own checks and seq gate
(:meth:`~controller.intake.Intake.admit_fields`), and the Control is published if they do. A state that call
leaves is decoded with the sum (:func:`~services.schema.decode_state_summed`), checked the same way and its
Control encoded apart. Either way an express answer is the full path's answer bit for bit (tests/test_express.py);
only the Python between the decode and the encode is gone (the decoded state, the mailbox, the responder's
grouping, the backend's cache lookup).

A state the lane cannot answer goes on to the full path unchanged: another delay (the weights are then built
there, and the lane takes the new ones), a history that reaches back across ``t = 0`` (the law's start
correction), a non-finite sum (refused there with its reason), or no compiled codec. One thread answers at a time:
the lane holds the mailbox's claim, and what other threads filed meanwhile is computed before it lets go.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

from controller.backends.base import LawSum, SummedLawBackend
from controller.config import ControllerConfig
from controller.history_gains import start_index
from controller.intake import Intake
from controller.mailbox import Mailbox
from controller.responder import Responder
from controller.runs import RunContext
from controller.work import WorkItem
from pide.delay_state import DelayStateKind
from services import schema
from services.budget import CpuBudget

__all__ = ["ExpressLane", "open_lane", "ANSWER_PART"]

#: the CPU part of a state answered in one call (services.budget): decode, checks, the law's sum, the gate, the encode
ANSWER_PART = "decode+law+encode"


def open_lane(ctx: RunContext, config: ControllerConfig, **parts) -> ExpressLane | None:
    """The express lane of run ``ctx`` (its backends built) where it applies: one run, no shadow, no replicas, no
    worker, and an applied backend that offers its law as a :class:`LawSum`; else None. ``parts``: as for
    :class:`ExpressLane`."""
    b = ctx.backends.get(config.backend)
    if (not config.single or config.shadow or config.replica or config.use_worker or b is None
            or not callable(getattr(b, "law_sum", None))):
        return None
    return ExpressLane(ctx, cast(SummedLawBackend, b), config.backend, **parts)


class ExpressLane:
    """The express answer of one run's states (see the module docstring).

    Parameters
    ----------
    ctx : RunContext
        The run, its metadata accepted and its backends built.
    backend : SummedLawBackend
        The applied backend (named ``name``).
    name : str
        Its name, as the Control carries it.
    intake, responder, mailbox :
        The controller's: the checks and the gate, the full path, the claim on computing.
    publish : callable
        ``publish(key, payload)``: the node's counted put.
    record : callable
        ``record(name, ns)``: the node's histograms (``compute/<name>``: the sum's own time).
    clock, wall_ns : callable
        Monotonic and Unix clocks [ns] (the Control's send times).
    budget : CpuBudget
        The node's CPU split (:data:`ANSWER_PART` for a state answered in one call, ``decode+law`` and ``encode``
        for one summed in the parse and encoded apart).
    """

    def __init__(self, ctx: RunContext, backend: SummedLawBackend, name: str, *, intake: Intake,
                 responder: Responder, mailbox: Mailbox, publish: Callable[[str, bytes], None],
                 record: Callable[[str, int], None], clock: Callable[[], int], wall_ns: Callable[[], int],
                 budget: CpuBudget):
        meta = ctx.meta
        assert meta is not None   # built once the run's metadata is accepted
        self.ctx, self.backend, self.name, self.meta = ctx, backend, name, meta
        self.intake, self.responder, self.mailbox = intake, responder, mailbox
        self.publish, self.record, self.clock, self.wall_ns, self.budget = publish, record, clock, wall_ns, budget
        self.spacing = (meta.history_dt, meta.history_len) if meta.delay_state is DelayStateKind.HISTORY else None
        self.compute_key = f"compute/{name}"
        self.law: LawSum | None = backend.law_sum(self.spacing)
        #: states answered here (the rest of the run's went the full path)
        self.answered = 0

    def offer(self, payload: bytes, t_recv: int, submit: Callable) -> None:
        """Answer one state received at ``t_recv`` [ns]; when another thread is computing, it is admitted and
        filed for that thread (``submit``, the full path's hand-over)."""
        mb = self.mailbox
        if not mb.claim():
            item = self.intake.admit(self.ctx.run, payload, t_recv)
            if item is not None:
                submit(item)
            return
        try:
            self._answer(payload, t_recv)
        except BaseException:
            mb.release()
            raise
        mb.drain(self.responder.compute)    # what other threads filed while this one held the claim

    def _answer(self, payload: bytes, t_recv: int) -> None:
        """One state, this thread holding the claim: summed in the parse and published here, or the full path's."""
        ctx, law, budget = self.ctx, self.law, self.budget
        if law is None:
            item = self.intake.admit(ctx.run, payload, t_recv)
            if item is not None:
                self._full(item)
            return
        ctx.received += 1
        t = budget.mark()
        got = schema.answer_state(payload, self.meta, ctx.run, law.tau, law.w1, law.at1, law.w2, law.at2, self.name,
                                  t_recv, self.clock, self.wall_ns)
        if got is not None:
            seq, attempt, t_state, send_mono, final, U, sum_ns, out = got
            if not _in_start_window(law, t_state):
                answer = self.intake.admit_fields(ctx, seq, attempt, final, send_mono, t_recv)
                t = budget.lap(ANSWER_PART, t)
                if answer:
                    self._sent(out, t, seq, attempt, t_recv, send_mono, sum_ns)
                return
        self._summed(payload, t_recv, t)

    def _summed(self, payload: bytes, t_recv: int, t: int) -> None:
        """A state the one call did not answer: decoded with the sum, checked, then answered here or the full
        path's (``t``: the budget's mark at the start)."""
        ctx, law, budget = self.ctx, self.law, self.budget
        assert law is not None
        try:
            st, U, sum_ns = schema.decode_state_summed(payload, self.meta, ctx.run, law.tau, law.w1, law.at1,
                                                       law.w2, law.at2)
        except schema.SchemaError as exc:
            self.intake.reject(ctx.run, exc.reason, f"state rejected: {exc}")
            return
        budget.lap("decode+validate" if U is None else "decode+law", t)
        if not self.intake.admit_fields(ctx, st.seq, st.attempt, st.final, st.send_mono_ns, t_recv):
            return
        item = WorkItem(ctx, st, t_recv)      # (one run, no replicas: this controller owns it)
        if U is None or not math.isfinite(U) or _in_start_window(law, st.t):
            self._full(item)
            return
        t = budget.mark()
        out = schema.encode_control(ctx.run, st.seq, U, self.name, compute_ns=sum_ns,
                                    state_send_mono_ns=st.send_mono_ns, state_recv_mono_ns=t_recv, t=st.t,
                                    send_mono_ns=self.clock(), send_wall_ns=self.wall_ns())
        t = budget.lap("encode", t)
        self._sent(out, t, st.seq, st.attempt, t_recv, st.send_mono_ns, sum_ns)

    def _sent(self, out: bytes, t: int, seq: int, attempt: int, t_recv: int, send_mono: int, sum_ns: int) -> None:
        """Publish the Control ``out`` answering state ``seq`` (``attempt``, sent at ``send_mono`` [ns], received at
        ``t_recv`` [ns]; its sum took ``sum_ns``) and count it (``t``: the budget's clock before the put)."""
        ctx, budget = self.ctx, self.budget
        self.publish(ctx.control_key, out)
        budget.lap("put", t)
        budget.count()
        gate = ctx.gate
        assert gate is not None   # the state passed its run's gate
        with self.intake.lock:
            gate.answered(seq, attempt, t_recv, send_mono)
        ctx.answered += 1
        self.answered += 1
        self.record(self.compute_key, sum_ns)

    def _full(self, item: WorkItem) -> None:
        """The full path for an admitted state, then the weights of the delay it answered."""
        self.responder.compute([item])
        self.law = self.backend.law_sum(self.spacing)


def _in_start_window(law: LawSum, t: float) -> bool:
    """Whether a history state at time ``t`` reaches back across t = 0 (the law's start correction: not a sum)."""
    return law.spacing is not None and start_index(t, law.spacing[0], law.spacing[1]) is not None
