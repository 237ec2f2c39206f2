"""What a controller knows about one run: its metadata, gate, backends, liveness and counters."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from controller.seq_gate import SeqGate
from services import keys
from services.enums import NodeStatus
from services.peer_watch import PEER_GRACE_S, PeerWatch
from services.schema import MetaData

if TYPE_CHECKING:
    from controller.backends.base import Backend

__all__ = ["RunContext"]


@dataclass
class RunContext:
    """One run served (or seen) by a controller.

    Attributes
    ----------
    run : str
        Run id.
    control_key : str
        ``pide/<run>/control``.
    meta : MetaData or None
        The run's accepted metadata (the first valid one).
    gate : SeqGate or None
        Which of its states are answered (built with the metadata).
    backends : dict of str to Backend
        Backend name -> the instance serving this run (shared between runs when the backend allows it).
    error : str
        Why this run cannot be served ("" if it can).
    ended : bool
        The run ended (the plant's summary, or its liveliness gone for the grace period).
    end_status : NodeStatus or None
    plant : PeerWatch
        The plant's liveliness and the rule that says it is lost (grace :data:`services.peer_watch.PEER_GRACE_S`).
    meta_asked_at : int
        Monotonic time of the last metadata query [ns].
    received, answered, shadowed, skipped : int
        States received, answered, answered by the shadow, and replaced before they were computed.
    """

    run: str
    control_key: str = ""
    meta: MetaData | None = None
    gate: SeqGate | None = None
    backends: dict[str, Backend] = field(default_factory=dict)
    error: str = ""
    ended: bool = False
    end_status: NodeStatus | None = None
    plant: PeerWatch = field(default_factory=lambda: PeerWatch(PEER_GRACE_S, time.monotonic_ns))
    meta_asked_at: int = 0
    received: int = 0
    answered: int = 0
    shadowed: int = 0
    skipped: int = 0
    expired: int = 0      # states dropped past their deadline (services.deadline) before they were answered

    def __post_init__(self) -> None:
        if not self.control_key:
            self.control_key = keys.control(self.run)

    def counts(self) -> dict[str, int]:
        """The run's counters (its part of the controller's summary)."""
        return {"received": self.received, "answered": self.answered, "skipped": self.skipped, "expired": self.expired,
                "shadowed": self.shadowed, "resyncs": self.gate.resyncs if self.gate else 0}
