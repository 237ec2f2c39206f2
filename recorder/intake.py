"""What a recorder takes in: a bounded queue of raw samples, and the check of one sample against its run.

:class:`SampleQueue` is filled on Zenoh's thread and emptied by the recording thread; it is bounded in items
and in payload bytes (beyond either a sample is dropped and counted: a flood or a stalled disk bounds the
memory, and the loss is visible). :func:`check_sample` decodes a sample as its consumer does, with what the
consumers check around the decoder (run id, node name, one RunMeta per run, the run's last seq, the plant
instance of the RunMeta), and raises :class:`~services.schema.SchemaError` with the reason for what they refuse.
"""

from __future__ import annotations

import base64
import queue
import threading
from collections.abc import Callable

from recorder.mcapfile import RejectedChannel
from services import schema
from services.enums import NodeName, Reason
from services.events import EventBook
from services.peer_watch import PEER_GRACE_S, PeerWatch

__all__ = ["MAX_WAITING_METAS", "QUEUE_LIMIT", "QUEUE_LIMIT_BYTES", "RefusedSamples", "RunPeers", "SampleQueue",
           "check_sample"]

#: samples waiting to be written, and their payload bytes; beyond either they are dropped and counted (a flood,
#: a stalled disk). The byte bound is what bounds memory: freed payloads stay in the process's heap, so the
#: largest backlog of a run sets the recorder's RSS (64 MiB: 16 s of states at 1 kHz with n = 20)
QUEUE_LIMIT = 200_000
QUEUE_LIMIT_BYTES = 64 * 2**20


class SampleQueue:
    """Samples ``(key, payload or data, time)`` waiting to be written, bounded in items and in payload bytes.

    Attributes
    ----------
    queued_bytes : int
        Payload bytes waiting.
    dropped : int
        Samples dropped because a bound was reached.
    limit_bytes : int
        The byte bound (:data:`QUEUE_LIMIT_BYTES`).
    """

    def __init__(self, limit: int = QUEUE_LIMIT, limit_bytes: int = QUEUE_LIMIT_BYTES):
        self._q: queue.Queue = queue.Queue(maxsize=limit)
        self.limit_bytes = int(limit_bytes)
        self.queued_bytes = 0
        self.dropped = 0
        self._lock = threading.Lock()

    def offer(self, item: tuple) -> None:
        """Queue ``item``, or drop and count it when a bound is reached."""
        size = len(item[1]) if isinstance(item[1], bytes) else 0
        with self._lock:
            if self.queued_bytes + size > self.limit_bytes:
                self.dropped += 1  # counted, reported as lost / dropped in the summary and the metadata
                return
            self.queued_bytes += size
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self._left(item)
            self.dropped += 1

    def take(self, timeout: float | None = None) -> tuple:
        """The oldest item (waiting at most ``timeout`` s, 0 or None: not at all); raises ``queue.Empty``."""
        item = self._q.get(timeout=timeout) if timeout else self._q.get_nowait()
        return self._left(item)

    def qsize(self) -> int:
        """Items waiting."""
        return self._q.qsize()

    def _left(self, item: tuple) -> tuple:
        """``item`` left the queue: its bytes no longer count against the byte bound."""
        if isinstance(item[1], bytes):
            with self._lock:
                self.queued_bytes -= len(item[1])
        return item


def check_sample(run: str, meta: schema.MetaData | None, kind: str, detail: str | None, type_name: str,
                 data: bytes):
    """Decode ``data`` (of ``type_name``, on a key of ``kind`` / ``detail`` of ``run``) as its consumer does.

    ``meta`` is the run's accepted RunMeta (None before it came). Returns the decoded message; raises
    :class:`~services.schema.SchemaError` with the reason for what the consumers refuse.
    """
    msg = schema.decode_any(type_name, data, meta=meta)
    if msg.run_id != run:
        raise schema.SchemaError(f"{type_name}: run_id {msg.run_id[:60]!r} on a key of run {run!r}", Reason.OTHER_RUN)
    if kind in ("event", "end") and msg.node != detail:
        raise schema.SchemaError(f"{type_name}: node {msg.node[:60]!r} on the key of node {detail!r}",
                                 Reason.WRONG_NODE)
    if kind == "meta" and meta is not None:
        diff = meta.differences(msg)
        if diff:
            raise schema.SchemaError(f"run metadata that differs from the run's in {', '.join(diff)}",
                                     Reason.CONFLICTING)
    if kind in ("control", "shadow", "state") and meta is not None and msg.seq > meta.steps:
        # past the run's last seq: no plant of this run publishes or applies it (a comparison with the newest
        # recorded state would refuse genuine answers: states and controls arrive on different links)
        raise schema.SchemaError(f"{kind} for seq {msg.seq}, beyond the run's last seq {meta.steps}",
                                 Reason.FUTURE_SEQ)
    if kind == "end" and detail == NodeName.PLANT and meta is not None and meta.instance \
            and msg.instance != meta.instance:
        raise schema.SchemaError(f"plant summary from instance {msg.instance!r}, but the run's plant is "
                                 f"{meta.instance!r}", Reason.OTHER_INSTANCE)
    return msg


#: refused samples kept in the file: a burst, then per second (all are counted)
REJECTED_BURST, REJECTED_PER_S = 200, 20.0
REJECTED_BYTES_KEPT = 256


class RefusedSamples:
    """The samples a recorder refuses: every one counted, a rate-limited share kept on the ``_rejected`` channel.

    Parameters
    ----------
    channel : RejectedChannel
        The recording's ``pide/<run>/_rejected`` channel (JSON: key, reason, error, size, the first bytes).
    clock : callable
        Monotonic clock [ns] (the rate limit).
    """

    def __init__(self, channel: RejectedChannel, clock: Callable[[], int]):
        self.channel = channel
        self.count = 0
        self._keep = EventBook(burst=REJECTED_BURST, rate_per_s=REJECTED_PER_S, clock=clock)

    def add(self, key: str, data: bytes, t: int, reason, exc: Exception) -> str:
        """Count a refused sample (received at ``t`` [ns]) and keep it if the rate allows; return the event text."""
        self.count += 1
        reason = str(reason)
        text = f"not recorded on its channel: sample on {key[:80]!r} ({len(data)} bytes): {exc}"
        if self._keep.admit("rejected", reason, text):
            try:
                self.channel.write(t, {"key": key[:200], "reason": reason, "error": str(exc)[:300], "bytes": len(data),
                                       "head_b64": base64.b64encode(data[:REJECTED_BYTES_KEPT]).decode()})
            except ValueError:   # a time the file cannot hold: counted, not kept
                pass
        return text


#: RunMetas kept while their plant instance holds no live token (the oldest goes first)
MAX_WAITING_METAS = 8


class RunPeers:
    """The nodes of the recorded run: who is and was alive, the plant's loss, and RunMetas waiting for their token.

    Parameters
    ----------
    clock : callable
        Monotonic clock [ns] (the plant's :class:`~services.peer_watch.PeerWatch`, grace
        :data:`~services.peer_watch.PEER_GRACE_S`: a plant gone without its summary, the recording waits that long
        for one in flight).

    Attributes
    ----------
    seen, now : set of (node, instance)
        Node instances ever alive on the run, and alive now.
    plant : PeerWatch
    metas : dict
        Plant instance -> the queued RunMeta item of an instance that held no live token when it came.
    """

    def __init__(self, clock: Callable[[], int]):
        self.seen: set[tuple[str, str]] = set()
        self.now: set[tuple[str, str]] = set()
        self.plant = PeerWatch(PEER_GRACE_S, clock)
        self.metas: dict[str, tuple] = {}

    def update(self, who: tuple[str, str], alive: bool, plant_summary: bool) -> tuple | None:
        """A node instance appeared or went (``plant_summary``: the plant's summary came already); returns the
        RunMeta item that waited for this plant instance's token, if any."""
        if alive:
            self.seen.add(who)
            self.now.add(who)
            if who[0] == NodeName.PLANT:
                self.plant.back()
                return self.metas.pop(who[1], None)
            return None
        self.now.discard(who)
        if who[0] == NodeName.PLANT and not plant_summary and not any(n == NodeName.PLANT for n, _ in self.now):
            self.plant.gone()
        return None

    def meta_refusal(self, instance: str, item: tuple) -> str | None:
        """Whether a RunMeta is the run's: None if it is; ``""`` if it is held until its plant instance's token
        appears (:meth:`hold_meta`); else why not (one without an instance, a version-2 plant's, cannot be the
        run's while a plant instance of the run holds its token)."""
        if instance:
            if (NodeName.PLANT, instance) in self.now:
                return None
            self.hold_meta(instance, item)   # (counted as rejected only if it is never taken)
            return ""
        live = sorted(i for node, i in self.now if node == NodeName.PLANT)
        return (f"run metadata without a plant instance, while plant instance {live[0]!r} of the run holds a live "
                f"token: not the run's") if live else None

    def hold_meta(self, instance: str, item: tuple) -> None:
        """Keep the RunMeta ``item`` of a plant ``instance`` without a live token (the oldest goes beyond
        :data:`MAX_WAITING_METAS`)."""
        if instance not in self.metas and len(self.metas) >= MAX_WAITING_METAS:
            self.metas.pop(next(iter(self.metas)))
        self.metas[instance] = item

    def drop_metas(self) -> list[tuple[str, tuple]]:
        """The waiting RunMetas, ``(instance, item)``, taken out (their instance never held a live token)."""
        out = list(self.metas.items())
        self.metas.clear()
        return out
