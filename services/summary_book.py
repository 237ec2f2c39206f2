"""The end-of-run summaries a node collects, keyed by who sent them: ``(node, instance)``.

Every node instance sends its own summary (replicas of a controller are instances of one node, a
restarted node is a new instance), so the book keeps one per instance: the recorder compares each
producer instance's counts with what it recorded, the fleet sums the controls each controller
instance of a run published, ``pide up`` keeps the instances it started. Pure: no session.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from services.schema import SummaryData

__all__ = ["SummaryBook"]


class SummaryBook:
    """The latest summary of each ``(node, instance)``; a later one of the same instance replaces it."""

    def __init__(self, summaries: Iterable[SummaryData] = ()):
        self._by: dict[tuple[str, str], SummaryData] = {}
        for s in summaries:
            self.add(s)

    def add(self, summary: SummaryData) -> None:
        """File ``summary`` under its ``(node, instance)`` (the newest filed last)."""
        who = (str(summary.node), str(summary.instance))
        self._by.pop(who, None)
        self._by[who] = summary

    def __contains__(self, who: object) -> bool:
        return who in self._by

    def __len__(self) -> int:
        return len(self._by)

    def __iter__(self) -> Iterator[SummaryData]:
        return iter(list(self._by.values()))

    def senders(self) -> set[tuple[str, str]]:
        """Every ``(node, instance)`` that sent a summary."""
        return set(self._by)

    def nodes(self) -> set[str]:
        """The node names with at least one summary."""
        return {n for n, _ in self._by}

    def has(self, node: str) -> bool:
        """Whether any instance of ``node`` sent its summary."""
        return any(n == node for n, _ in self._by)

    def get(self, node: str, instance: str | None = None) -> SummaryData | None:
        """The summary of ``node``'s ``instance`` (None: the one filed last of any of its instances), or None."""
        if instance is not None:
            return self._by.get((str(node), str(instance)))
        mine = [s for (n, _), s in self._by.items() if n == node]
        return mine[-1] if mine else None

    def latest(self) -> dict[str, SummaryData]:
        """node -> the summary filed last of any of its instances."""
        return {n: s for (n, _), s in self._by.items()}

    def waiting(self, alive: Iterable[tuple[str, str]], skip: Iterable[str] = ()) -> set[tuple[str, str]]:
        """The ``(node, instance)`` of ``alive`` that sent no summary yet (nodes named in ``skip`` left out)."""
        left_out = {str(n) for n in skip}
        return {who for who in alive if who[0] not in left_out and who not in self._by}

    def published(self, key: str) -> int:
        """Messages on ``key`` that the senders say they published, summed over every instance."""
        return sum(int(s.published.get(key, 0)) for s in self._by.values())
