"""What travels through the controller: one state to answer, and a backend's answer to it."""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

from services.enums import Reason
from services.schema import StateData

if TYPE_CHECKING:
    from controller.runs import RunContext

__all__ = ["WorkItem", "Answer"]


class WorkItem(NamedTuple):
    """A decoded, admitted state waiting for its control.

    Attributes
    ----------
    ctx : RunContext
        The run it belongs to.
    state : StateData
        The state (arrays are views of the received payload).
    recv_ns : int
        The controller's monotonic clock when the state arrived [ns].
    """

    ctx: RunContext
    state: StateData
    recv_ns: int

    def newer_than(self, other: "WorkItem") -> bool:
        """Whether this state supersedes ``other`` of the same run (a higher seq, or a republication of it)."""
        return (self.state.seq, self.state.attempt) > (other.state.seq, other.state.attempt)


class Answer(NamedTuple):
    """One backend's answer to one state.

    Attributes
    ----------
    u : float
        U_k (NaN when refused).
    compute_ns : int
        Time spent in the backend for this state [ns] (a batch's time divided by its size).
    gain_solve_ns : int
        > 0 when this step solved gains for a new delay (the backend reports it), [ns].
    refused : Reason or None
        Why no control is published for this state (the backend refused it, or returned a non-finite U).
    why : str
        The backend's words when it refused.
    """

    u: float
    compute_ns: int = 0
    gain_solve_ns: int = 0
    refused: Reason | None = None
    why: str = ""
