"""When a peer counts as lost: one rule for every node (plant, controller, recorder) and the router.

A peer (the controller of a plant's run, the plant of a controller's or a recorder's run) is
followed through its liveliness token: :meth:`PeerWatch.back` when it appears, :meth:`PeerWatch.gone`
when its last token goes. It is *lost* once it has stayed away for longer than the grace period
(a token that comes back in time, e.g. after a router restart, or an end summary still in flight,
wins). A peer never seen cannot be lost: waiting for one that never came is a timeout, not a loss.
Pure: no session, the clock is injected (monotonic ns), so the rule is tested without a bus.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["PEER_GRACE_S", "PeerWatch"]

#: how long a vanished peer may stay away before its run counts as lost [s] (an end summary in flight wins)
PEER_GRACE_S = 0.5


class PeerWatch:
    """The liveliness of one peer and the rule that says it is lost.

    Parameters
    ----------
    grace_s : float
        How long the peer may stay away before it is lost [s] (>= 0).
    clock : callable
        Monotonic clock [ns]; asked when a method is not given ``now``.

    Attributes
    ----------
    seen : bool
        The peer was alive at least once.
    gone_at : int or None
        When it went (and has not come back since) [ns]; None while it is alive or was never seen.
    """

    def __init__(self, grace_s: float, clock: Callable[[], int]):
        if not grace_s >= 0:
            raise ValueError(f"a peer's grace period must be >= 0 s, got {grace_s}")
        self.grace_s = float(grace_s)
        self.grace_ns = int(round(grace_s * 1e9))
        self.clock = clock
        self.seen = False
        self.gone_at: int | None = None

    def back(self) -> None:
        """The peer is alive (again): whatever absence it had is over."""
        self.seen, self.gone_at = True, None

    def gone(self, now: int | None = None) -> None:
        """The peer's last token went (at ``now``); ignored for a peer never seen, or already gone."""
        if self.seen and self.gone_at is None:
            self.gone_at = self.clock() if now is None else now

    def forget(self) -> None:
        """Its absence no longer matters (e.g. its end summary came): it is not lost, whatever follows."""
        self.gone_at = None

    @property
    def away(self) -> bool:
        """Seen, and gone since (lost or still within the grace period)."""
        return self.gone_at is not None

    def away_s(self, now: int | None = None) -> float:
        """How long it has been away [s] (0 while it is not)."""
        if self.gone_at is None:
            return 0.0
        return ((self.clock() if now is None else now) - self.gone_at) / 1e9

    def lost(self, now: int | None = None) -> bool:
        """Gone for longer than the grace period."""
        if self.gone_at is None:
            return False
        return (self.clock() if now is None else now) - self.gone_at > self.grace_ns

    def deadline(self) -> int | None:
        """When it will count as lost [ns] unless it comes back (None while it is not away)."""
        return None if self.gone_at is None else self.gone_at + self.grace_ns
