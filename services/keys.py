"""Zenoh key expressions of the pide service: the only place they are spelled.

Layout (``<run>`` is a run id, ``<node>`` a node name, ``<backend>`` a backend name)::

    pide/<run>/meta               RunMeta      plant, put once at start + queryable
    pide/<run>/state              State        plant, one per control period
    pide/<run>/control            Control      controller, the applied U
    pide/<run>/shadow/<backend>   Control      controller, a shadow backend's U (never applied)
    pide/<run>/event/<node>       Event        any node: fallback, recovery, rejection, gains
    pide/<run>/end/<node>         NodeSummary  any node's last word; end/plant ends the run
    pide/<run>/alive/<node>       liveliness token of a running node (no payload)

Run ids, node and backend names are single key chunks: letters, digits, ``_``, ``-``, ``.``.
"""

from __future__ import annotations

import re

PREFIX = "pide"

#: every key of every run (what the recorder subscribes to)
ALL = f"{PREFIX}/**"

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")

#: key kind -> protobuf message type name carried on it
MESSAGE_TYPES: dict[str, str] = {
    "meta": "pide.v1.RunMeta",
    "state": "pide.v1.State",
    "control": "pide.v1.Control",
    "shadow": "pide.v1.Control",
    "event": "pide.v1.Event",
    "end": "pide.v1.NodeSummary",
}


def check_chunk(value: str, what: str) -> str:
    """Return ``value`` if it is a valid single key chunk, else raise ``ValueError`` naming ``what``.

    Parameters
    ----------
    value : str
        Candidate run id, node name or backend name.
    what : str
        Its role, used in the error message (e.g. ``"run id"``).
    """
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(
            f"invalid {what} {value!r}: use letters, digits, '_', '-' or '.' only (no '/', '*', spaces)"
        )
    return value


def run_prefix(run: str) -> str:
    """``pide/<run>``."""
    return f"{PREFIX}/{check_chunk(run, 'run id')}"


def run_all(run: str) -> str:
    """``pide/<run>/**``: every key of one run."""
    return f"{run_prefix(run)}/**"


def meta(run: str) -> str:
    """``pide/<run>/meta``."""
    return f"{run_prefix(run)}/meta"


def state(run: str) -> str:
    """``pide/<run>/state``."""
    return f"{run_prefix(run)}/state"


def control(run: str) -> str:
    """``pide/<run>/control``."""
    return f"{run_prefix(run)}/control"


def shadow(run: str, backend: str) -> str:
    """``pide/<run>/shadow/<backend>``."""
    return f"{run_prefix(run)}/shadow/{check_chunk(backend, 'backend name')}"


def event(run: str, node: str) -> str:
    """``pide/<run>/event/<node>``."""
    return f"{run_prefix(run)}/event/{check_chunk(node, 'node name')}"


def end(run: str, node: str) -> str:
    """``pide/<run>/end/<node>``."""
    return f"{run_prefix(run)}/end/{check_chunk(node, 'node name')}"


def alive(run: str, node: str) -> str:
    """``pide/<run>/alive/<node>`` (liveliness token)."""
    return f"{run_prefix(run)}/alive/{check_chunk(node, 'node name')}"


def parse(key: str) -> tuple[str, str, str | None]:
    """Split a concrete pide key into ``(run, kind, detail)``.

    ``kind`` is one of ``meta, state, control, shadow, event, end, alive``; ``detail`` is the
    backend (shadow) or node (event, end, alive) name, else ``None``.

    Raises
    ------
    ValueError
        If ``key`` is not a pide key of the layout above.
    """
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise ValueError(f"not a pide key: {key!r} (expected pide/<run>/<kind>[/<name>])")
    run, kind, rest = parts[1], parts[2], parts[3:]
    if kind in ("meta", "state", "control") and not rest:
        return run, kind, None
    if kind in ("shadow", "event", "end", "alive") and len(rest) == 1:
        return run, kind, rest[0]
    raise ValueError(f"not a pide key: {key!r} (unknown kind {kind!r} or wrong number of parts)")


def message_type(key: str) -> str:
    """Full protobuf type name carried on ``key`` (e.g. ``"pide.v1.State"``)."""
    _, kind, _ = parse(key)
    if kind not in MESSAGE_TYPES:
        raise ValueError(f"key {key!r} carries no message (liveliness tokens have no payload)")
    return MESSAGE_TYPES[kind]
