"""One loss count: what the nodes say they published against what a recording holds, per key.

The recorder counts it live when it finishes (``pide.recorder`` metadata, its summary); ``pide up``
counts it again from the file with only its own nodes' summaries. Both call :func:`loss`, so a loss is
the same number, or unknown, in both.

The run's data (meta, states, controls, shadows, summaries) must all arrive: ``lost_total`` counts them.
Events are diagnostics a node publishes from the moment it starts, also before any recorder of the run
exists (a replica's hand-over when it joins its group), and rate-limited anyway: their losses are counted
apart, in ``lost_events``, and said, but do not make a recording incomplete.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

from services import keys

__all__ = ["loss"]


def loss(published_by_node: Iterable[Mapping[str, int]], recorded: Mapping[str, int],
         summaries_missing: Iterable[str] = (), unknown: bool = False) -> dict:
    """Published, recorded and lost messages per key, with totals.

    Parameters
    ----------
    published_by_node : iterable of mapping of str to int
        Each producing node's ``NodeSummary.published`` (full key -> messages it put).
    recorded : mapping of str to int
        Messages of each key in the recording.
    summaries_missing : iterable of str
        Producers (plant, controller) that were on the run but sent no summary: without their count a
        loss cannot be seen, so ``lost_total`` is None.
    unknown : bool
        Also make ``lost_total`` None (e.g. the recording began in the middle of the run).

    Returns
    -------
    dict
        ``published`` and ``lost`` per key (lost >= 0: a key recorded more often than published, e.g. one
        republished in lockstep, loses nothing), ``published_total``, ``recorded_total`` (the keys
        published), ``lost_total`` (the run's data, events aside; None when unknown) and ``lost_events``.
    """
    published: dict[str, int] = {}
    for p in published_by_node:
        for k, v in p.items():
            published[k] = published.get(k, 0) + int(v)
    lost = {k: max(0, v - int(recorded.get(k, 0))) for k, v in published.items()}
    missing = sorted(str(m) for m in summaries_missing)
    events = sum(v for k, v in lost.items() if _is_event(k))
    data = sum(v for k, v in lost.items() if not _is_event(k))
    return {"published": published, "lost": lost, "published_total": sum(published.values()),
            "recorded_total": sum(int(recorded.get(k, 0)) for k in published),
            "lost_total": None if missing or unknown else data, "lost_events": events, "summaries_missing": missing}


def _is_event(key: str) -> bool:
    try:
        return keys.parse(key)[1] == "event"
    except ValueError:
        return False
