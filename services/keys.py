"""Zenoh key expressions of the pide service: the only place they are spelled.

Layout (``<run>`` is a run id, ``<node>`` a node name, ``<backend>`` a backend name)::

    pide/<run>/meta               RunMeta      plant, put once at start + queryable
    pide/<run>/state              State        plant, one per control period
    pide/<run>/control            Control      controller, the applied U
    pide/<run>/shadow/<backend>   Control      controller, a shadow backend's U (never applied)
    pide/<run>/event/<node>       Event        any node: fallback, recovery, rejection, gains
    pide/<run>/end/<node>         NodeSummary  any node's last word; end/plant ends the run
    pide/<run>/alive/<node>/<instance>  liveliness token of a running node (no payload)
    pide/<run>/_rejected          (a recording's channel, never on the bus) samples refused, as JSON
    pide/_replica/<group>/<name>  liveliness token of a controller replica (no payload)
    pide/_replica/_serves/<run>/<instance>  a controller's claim of a run before it is ready (no payload)

The ``<instance>`` chunk of a token is the node's instance id (:func:`new_instance`), also
carried in its ``NodeSummary`` (and the plant's in ``RunMeta``): two plants of one run id are two
tokens, and a summary can be matched to the node that is alive.

Node and backend names are single key chunks: letters, digits, ``_``, ``-``, ``.``, starting
with a letter or digit. A run id is one to :data:`MAX_RUN_CHUNKS` such chunks joined by ``/``
(e.g. ``up-20261212-1`` or ``fleet/p003``), none of which is one of the kind words above, so a
key splits unambiguously at its first kind word. A run pattern (``--runs``) may use Zenoh's
``*`` (one chunk) and ``**`` (any chunks) wildcards, e.g. ``fleet/*``.
"""

from __future__ import annotations

import os
import re
import secrets

PREFIX = "pide"

#: every key of every run (what a recorder of all runs would subscribe to)
ALL = f"{PREFIX}/**"

#: most chunks in a run id
MAX_RUN_CHUNKS = 8

#: one key chunk, matched with fullmatch (a "$" anchor would let a trailing newline through)
_CHUNK = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")
CHUNK = _CHUNK

#: key kind -> protobuf message type name carried on it
MESSAGE_TYPES: dict[str, str] = {
    "meta": "pide.v1.RunMeta",
    "state": "pide.v1.State",
    "control": "pide.v1.Control",
    "shadow": "pide.v1.Control",
    "event": "pide.v1.Event",
    "end": "pide.v1.NodeSummary",
}
#: kinds with no name after them, and kinds followed by one name chunk
_PLAIN_KINDS = ("meta", "state", "control")
_NAMED_KINDS = ("shadow", "event", "end", "alive")
KIND_WORDS = frozenset(_PLAIN_KINDS + _NAMED_KINDS)
_REPLICA = "_replica"
_CLAIMS = "_serves"


def check_chunk(value: str, what: str) -> str:
    """Return ``value`` if it is a valid single key chunk, else raise ``ValueError`` naming ``what``.

    Parameters
    ----------
    value : str
        Candidate node name or backend name.
    what : str
        Its role, used in the error message (e.g. ``"node name"``).
    """
    if not isinstance(value, str) or not _CHUNK.fullmatch(value):
        shown = value[:60] if isinstance(value, str) else value
        raise ValueError(
            f"invalid {what} {shown!r}: use letters, digits, '_', '-' or '.' only, starting with a letter or digit "
            f"(no '/', '*', spaces)"
        )
    return value


def check_run(value: str, what: str = "run id") -> str:
    """``value`` if it is a valid run id (1..8 chunks joined by ``/``, no kind word), else raise ``ValueError``."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"invalid {what} {value!r}: it must not be empty")
    chunks = value.split("/")
    if len(chunks) > MAX_RUN_CHUNKS:
        raise ValueError(f"invalid {what} {value[:60]!r}: at most {MAX_RUN_CHUNKS} '/'-separated parts")
    for c in chunks:
        if not _CHUNK.fullmatch(c):
            raise ValueError(f"invalid {what} {value[:60]!r}: each '/'-separated part uses letters, digits, "
                             f"'_', '-' or '.' only, starting with a letter or digit (no '*', spaces)")
        if c in KIND_WORDS:
            raise ValueError(f"invalid {what} {value[:60]!r}: {c!r} is a key kind ({', '.join(sorted(KIND_WORDS))}) "
                             f"and cannot be part of a run id")
    return value


def check_run_pattern(value: str) -> str:
    """A run id that may contain the wildcard chunks ``*`` and ``**`` (``--runs``); raises ``ValueError``."""
    if not isinstance(value, str) or not value:
        raise ValueError("invalid run pattern '': it must not be empty")
    concrete = "/".join("x" if c in ("*", "**") else c for c in value.split("/"))
    try:
        check_run(concrete, "run pattern")
    except ValueError:
        raise ValueError(f"invalid run pattern {value[:60]!r}: use run id parts and the wildcards '*' (one part) "
                         f"or '**' (any parts), e.g. 'fleet/*'") from None
    return value


def is_pattern(run: str) -> bool:
    """True if ``run`` contains a wildcard chunk."""
    return any(c in ("*", "**") for c in run.split("/"))


def run_prefix(run: str) -> str:
    """``pide/<run>`` (``run`` may be a pattern)."""
    return f"{PREFIX}/{check_run_pattern(run) if is_pattern(run) else check_run(run)}"


def run_all(run: str) -> str:
    """``pide/<run>/**``: every key of one run (or of every run matching a pattern)."""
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


def end_all(run: str) -> str:
    """``pide/<run>/end/*``: the end-of-run summaries of every node of ``run``."""
    return f"{run_prefix(run)}/end/*"


def rejected(run: str) -> str:
    """``pide/<run>/_rejected``: the channel of a recording that keeps refused samples (not a bus key)."""
    return f"{run_prefix(run)}/_rejected"


def file_stem(run: str) -> str:
    """The file name stem of a run's recording: the run id with ``/`` as ``.`` (``fleet/p003`` -> ``fleet.p003``).

    Used by the recorder (``--out DIR/``), the report's plot names and the scripts that find a run's file; two
    run ids that differ only in ``/`` against ``.`` share a stem (the recorder then writes ``<stem>-2.mcap``).
    """
    return str(run).replace("/", ".")


def alive(run: str, node: str, instance: str = "*") -> str:
    """``pide/<run>/alive/<node>/<instance>`` (liveliness token; ``*``: any instance of the node)."""
    inst = instance if instance == "*" else check_chunk(instance, "instance id")
    return f"{run_prefix(run)}/alive/{check_chunk(node, 'node name')}/{inst}"


def alive_all(run: str) -> str:
    """``pide/<run>/alive/*/*``: the tokens of every node of ``run`` (a run id or pattern)."""
    return f"{run_prefix(run)}/alive/*/*"


def parse_alive(key: str) -> tuple[str, str, str]:
    """``(run, node, instance)`` of a liveliness token key (raises ``ValueError`` for anything else)."""
    parts = str(key).split("/")
    if len(parts) < 5 or parts[-3] != "alive":
        raise ValueError(f"not a pide liveliness token: {str(key)[:80]!r} "
                         f"(expected pide/<run>/alive/<node>/<instance>)")
    run, kind, node = parse("/".join(parts[:-1]))
    if kind != "alive" or node is None or not _CHUNK.fullmatch(parts[-1]):
        raise ValueError(f"not a pide liveliness token: {str(key)[:80]!r}")
    return run, node, parts[-1]


def new_instance() -> str:
    """The instance id of a new node: ``PIDE_INSTANCE`` if set (a launcher such as ``pide up`` names its nodes),
    else the process id and 48 random bits, one key chunk (e.g. ``4711-9f2c01ab33de``)."""
    given = os.environ.get("PIDE_INSTANCE")
    if given:
        return check_chunk(given, "instance id (PIDE_INSTANCE)")
    return f"{os.getpid()}-{secrets.token_hex(6)}"


def replica(group: str, name: str = "*") -> str:
    """``pide/_replica/<group>/<name>``: liveliness token of a controller replica (``*``: all of a group)."""
    name = name if name == "*" else check_chunk(name, "replica name")
    return f"{PREFIX}/{_REPLICA}/{check_chunk(group, 'replica group')}/{name}"


def claim(run: str, instance: str = "*") -> str:
    """``pide/_replica/_serves/<run>/<instance>``: a controller's claim of ``run`` (``*``: every instance's).

    A controller's liveliness token says "ready", so it is declared only once the run's RunMeta came; its claim
    comes first, in the replica key space its certificate may declare, so two controllers started before any
    plant see each other.
    """
    inst = instance if instance == "*" else check_chunk(instance, "instance id")
    return f"{PREFIX}/{_REPLICA}/{_CLAIMS}/{check_run(run)}/{inst}"


def parse_claim(key: str) -> tuple[str, str]:
    """``(run, instance)`` of a claim token key (:func:`claim`); raises ``ValueError`` for anything else."""
    parts = str(key).split("/")
    if len(parts) < 5 or parts[:3] != [PREFIX, _REPLICA, _CLAIMS] or not _CHUNK.fullmatch(parts[-1]):
        raise ValueError(f"not a pide claim token: {str(key)[:80]!r} "
                         f"(expected {PREFIX}/{_REPLICA}/{_CLAIMS}/<run>/<instance>)")
    return check_run("/".join(parts[3:-1])), parts[-1]


def parse_replica(key: str) -> tuple[str, str]:
    """``(group, name)`` of a replica token key (:func:`replica`); raises ``ValueError`` for anything else."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[:2] != [PREFIX, _REPLICA] or not all(_CHUNK.fullmatch(c) for c in parts[2:]):
        raise ValueError(f"not a pide replica token: {str(key)[:80]!r} (expected {PREFIX}/{_REPLICA}/<group>/<name>)")
    return parts[2], parts[3]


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
    shown = str(key)[:80]
    if len(parts) < 3 or parts[0] != PREFIX:
        raise ValueError(f"not a pide key: {shown!r} (expected pide/<run>/<kind>[/<name>])")
    i = next((j for j in range(1, len(parts)) if parts[j] in KIND_WORDS), None)
    if i is None or i == 1:
        raise ValueError(f"not a pide key: {shown!r} (no kind word after the run id)")
    run, kind, rest = "/".join(parts[1:i]), parts[i], parts[i + 1:]
    try:
        check_run(run)
    except ValueError:
        raise ValueError(f"not a pide key: {shown!r} (invalid run id)") from None
    if kind in _PLAIN_KINDS and not rest:
        return run, kind, None
    if kind in _NAMED_KINDS and len(rest) == 1 and _CHUNK.fullmatch(rest[0]):
        return run, kind, rest[0]
    raise ValueError(f"not a pide key: {shown!r} (unknown kind {kind!r} or wrong number of parts)")


def message_type(key: str) -> str:
    """Full protobuf type name carried on ``key`` (e.g. ``"pide.v1.State"``)."""
    _, kind, _ = parse(key)
    if kind not in MESSAGE_TYPES:
        raise ValueError(f"key {str(key)[:80]!r} carries no message (liveliness tokens have no payload)")
    return MESSAGE_TYPES[kind]
