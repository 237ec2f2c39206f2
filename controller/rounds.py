"""The controller's rounds with a run pattern: the newest state of each run decoded, admitted and computed as one
batch.

With ``--runs PATTERN`` the states arrive on a ring channel (:class:`services.latest.LatestSubscriber`) that the
delivery thread fills without Python and that keeps the newest state of each run. Its drain thread computes each
round itself (:meth:`Rounds.drained`): no hand-off to another thread between a state's arrival and its control,
which measured one wake-up (about 100-150 µs on the project's 2-vCPU VM) per round trip. A round that is being
computed lets the next states wait in the ring, where a newer state of a run replaces the older one (counted as
skipped), so a backlog is shed, never queued. The worker thread (:meth:`Rounds.work`) computes what reaches the
mailbox instead: the states a replica takes over, and raw states offered by hand.
"""

from __future__ import annotations

from collections.abc import Callable

from controller.intake import Intake
from controller.mailbox import Mailbox, RawState
from controller.responder import Responder
from controller.work import WorkItem
from services import keys
from services.enums import LogLevel

__all__ = ["Rounds"]


class Rounds:
    """Rounds of one batch each (see the module docstring).

    Parameters
    ----------
    intake, responder, mailbox :
        The controller's: admission and the gate, the batch computation and publication, the worker's inbox.
    clock : callable
        Monotonic clock [ns] (a drained state's arrival time).
    record, note : callable
        The node's histograms (``batch_size``) and events (a round that failed).
    """

    def __init__(self, intake: Intake, responder: Responder, mailbox: Mailbox, *, clock: Callable[[], int],
                 record: Callable[[str, int], None], note: Callable[..., bool]):
        self.intake, self.responder, self.mailbox = intake, responder, mailbox
        self.clock, self.record, self.note = clock, record, note

    def drained(self, pairs) -> None:
        """The state ring's drain thread: ``(sample, replaced)`` of each run that waited (one per key: the ring's
        drain kept the newest), computed as one round."""
        now = self.clock()
        self.round({str(smp.key_expr): RawState(smp.payload.to_bytes(), now, replaced) for smp, replaced in pairs}, [])

    def work(self) -> None:
        """Worker thread: what reached the mailbox (take-overs, raw states offered by hand), until it closes."""
        while True:
            got = self.mailbox.take_all(0.5)
            if got is None:
                return
            self.round(*got)

    def round(self, raw: dict[str, RawState], queued: list[WorkItem]) -> None:
        """Decode and admit the raw states (of the runs this controller owns), then compute every run's newest state,
        with the ``queued`` ones, as one batch."""
        try:
            by_run = {it.ctx.run: it for it in queued}        # states queued by a takeover
            for key, r in raw.items():
                run = keys.parse(key)[0]
                if not self.intake.owns(run):   # a replica decodes only its own runs' states (the rest: on a
                    self.intake.raw_unowned[run] = r   # take-over)
                    continue
                item = self.intake.admit(run, r.payload, r.recv_ns, r.replaced)
                if item is not None:
                    prev = by_run.get(item.ctx.run)
                    if prev is None or item.newer_than(prev):
                        by_run[item.ctx.run] = item
            if by_run:
                self.record("batch_size", len(by_run))
                self.responder.compute(list(by_run.values()))
        except Exception as exc:  # noqa: BLE001 - keep serving the other runs
            self.note(None, LogLevel.ERROR, "callback_error", f"computing controls failed: {exc!r}",
                      reason=type(exc).__name__)
