"""``pide recorder``: log every ``pide/<run>/**`` message to an MCAP file.

One channel per key, schemas registered (protobuf FileDescriptorSet), log_time = receive
time, publish_time = sender's send time, sequence = seq, zstd chunks flushed at least every
``--flush-interval`` seconds. Metadata records: ``pide.run`` (from the plant's RunMeta) and
``pide.recorder`` (messages recorded / published / lost per key, rejected per reason).

Only what the consumers would accept is recorded on the run's channels: each sample is decoded
and validated like its consumer does (the type its key carries, the run id of the key, a valid
node name matching the key for events and summaries). Anything else is counted per reason and
kept, rate-limited, on the separate channel ``pide/<run>/_rejected`` (JSON: key, reason, size and
the first bytes, base64), so a flood of forged messages can neither enter the run's data nor
grow the file without bound.

The file is finished on SIGINT or SIGTERM, or with ``--exit-on-end`` when the run ends: the
plant's valid ``end/plant`` summary plus the summaries of the other nodes still alive, or the
plant's liveliness token gone without a summary (then within about a second, reason
``plant lost``).

Counting: each node's summary lists how many messages it published per key; the recorder
compares them with what it recorded, so ``lost`` is exact.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import queue
import sys
import threading
import time
from pathlib import Path

from pide.scenario import Scenario
from recorder.mcapfile import McapLog, RejectedChannel
from services import keys, runtime, schema
from services.enums import LogLevel, NodeStatus
from services.events import EventBook
from services.node import Node, NodeResult, run_node
from services.rt_knobs import add_rt_args
from services.session import add_session_args

NODE = "recorder"
STOP_GRACE_S = 1.0   # after SIGINT/SIGTERM, wait this long at most for the live nodes' summaries
PEER_GRACE_S = 0.5   # a plant gone without its summary: wait this long for one in flight
#: samples waiting to be written, and their payload bytes; beyond either they are dropped and counted (a flood,
#: a stalled disk). The byte bound is what bounds memory: freed payloads stay in the process's heap, so the
#: largest backlog of a run sets the recorder's RSS (64 MiB: 16 s of states at 1 kHz with n = 20)
QUEUE_LIMIT = 200_000
QUEUE_LIMIT_BYTES = 64 * 2**20
#: rejected samples kept in the file: a burst, then per second (all are counted)
REJECTED_BURST, REJECTED_PER_S = 200, 20.0
REJECTED_BYTES_KEPT = 256


def output_path(out: str, run: str) -> Path:
    """``out`` itself if it ends in .mcap, else ``out/<run>.mcap`` (``/`` in a run id becomes ``.``)."""
    p = Path(out)
    return p if p.suffix == ".mcap" else p / f"{run.replace('/', '.')}.mcap"


class Recorder(Node):
    """Receives samples on a Zenoh callback and writes them from the calling thread.

    Parameters
    ----------
    session : zenoh.Session
    run : str
        Run id.
    path : Path
        Output MCAP file.
    chunk_size : int
        Uncompressed bytes after which a chunk is closed.
    """

    def __init__(self, session, run: str, path: Path, chunk_size: int = 512 * 1024, *, log=None,
                 clock=time.monotonic_ns):
        super().__init__(session, NODE, log=log, clock=clock)
        self.run = keys.check_run(run)
        self.path = path
        self.mcap = McapLog(path, chunk_size=chunk_size)
        self.rejected_channel = RejectedChannel(self.mcap, f"{keys.run_prefix(run)}/_rejected")
        self._keep_rejected = EventBook(burst=REJECTED_BURST, rate_per_s=REJECTED_PER_S, clock=clock)
        self.q: queue.Queue = queue.Queue(maxsize=QUEUE_LIMIT)
        self.queued_bytes = 0                  # payload bytes in self.q (under _queue_lock)
        self._queue_lock = threading.Lock()
        self.summaries: dict[str, schema.SummaryData] = {}
        self.alive_seen: set[str] = set()
        self.alive_now: set[str] = set()
        self.plant_lost_at: int | None = None
        self.rejected = 0
        self.dropped = 0
        self.other_runs = 0   # samples of runs nested under this run id, not recorded
        self.meta_written = False
        self.tap = None    # the live view's ``offer(key, payload, log_time_ns)``, called for every sample written

    def start(self) -> None:
        """Declare the subscriptions (data and liveliness), then the liveliness token."""

        def on_sample(smp):
            self._enqueue((str(smp.key_expr), smp.payload.to_bytes(), time.time_ns()))

        self.subscribe(keys.run_all(self.run), on_sample, "recorder subscriber")
        self.watch_alive(self.run, lambda node, alive, _key: self._enqueue(("@alive", node, alive)))
        self.declare_alive(self.run)

    def _enqueue(self, item) -> None:
        size = len(item[1]) if isinstance(item[1], bytes) else 0
        with self._queue_lock:
            if self.queued_bytes + size > QUEUE_LIMIT_BYTES:
                self.dropped += 1  # counted, reported as lost / dropped in the summary and the metadata
                return
            self.queued_bytes += size
        try:
            self.q.put_nowait(item)
        except queue.Full:
            self._taken(item)
            self.dropped += 1

    def _taken(self, item):
        """``item`` left the queue: its bytes no longer count against :data:`QUEUE_LIMIT_BYTES`."""
        if isinstance(item[1], bytes):
            with self._queue_lock:
                self.queued_bytes -= len(item[1])
        return item

    # ------------------------------------------------------------------ one sample
    def handle(self, item) -> None:
        """Write one queued sample (validated first) or note a liveliness change."""
        key, data, t = item
        if key == "@alive":
            node, alive = data, t
            if alive:
                self.alive_seen.add(node)
                self.alive_now.add(node)
                if node == "plant":
                    self.plant_lost_at = None
            else:
                self.alive_now.discard(node)
                if node == "plant" and "plant" not in self.summaries:
                    self.plant_lost_at = self.clock()
            return
        try:
            run, kind, detail = keys.parse(key)
            if run != self.run:
                # pide/<run>/** also matches runs nested under this id (a fleet "fleet/p000" under "fleet"):
                # they are other runs, recorded by their own recorders
                self.other_runs += 1
                return
            type_name = keys.message_type(key)
            msg = schema.decode_any(type_name, data)
            if getattr(msg, "run_id", run) != run:
                raise schema.SchemaError(f"{type_name}: run_id {msg.run_id[:60]!r} on a key of run {run!r}")
            if kind in ("event", "end") and msg.node != detail:
                raise schema.SchemaError(f"{type_name}: node {msg.node[:60]!r} on the key of node {detail!r}")
            if kind == "meta":
                try:   # what the controller checks before it uses a RunMeta
                    Scenario.from_dict(msg.scenario).validate()
                except ValueError as exc:
                    raise schema.SchemaError(f"run metadata: invalid scenario: {str(exc)[:200]}") from None
        except ValueError as exc:   # SchemaError, or a key outside the layout
            self._reject(key, data, t, exc)
            return
        seq = int(getattr(msg, "seq", 0))
        send = int(getattr(msg, "send_wall_ns", 0) or getattr(msg, "start_wall_ns", 0))
        self.mcap.write(key, type_name, data, log_time=t, publish_time=send or t, sequence=seq)
        if self.tap is not None:
            self.tap(key, data, t)
        if kind == "meta" and not self.meta_written:
            self._write_run_metadata(msg)
        elif kind == "end":
            self.summaries[detail] = msg

    def _reject(self, key: str, data: bytes, t: int, exc: Exception) -> None:
        self.rejected += 1
        reason = exc.reason if isinstance(exc, schema.SchemaError) else "not a pide key"
        text = f"not recorded on its channel: sample on {key[:80]!r} ({len(data)} bytes): {exc}"
        self.note(None, LogLevel.WARNING, "rejected_sample", text, reason=reason)
        if self._keep_rejected.admit("rejected", reason, text):
            self.rejected_channel.write(t, {"key": key[:200], "reason": reason, "error": str(exc)[:300],
                                            "bytes": len(data),
                                            "head_b64": base64.b64encode(data[:REJECTED_BYTES_KEPT]).decode()})

    def _write_run_metadata(self, m: schema.MetaData) -> None:
        self.mcap.metadata("pide.run", {
            "run_id": m.run_id, "scenario": json.dumps(m.scenario, sort_keys=True), "n": str(m.n),
            "s": json.dumps(m.s.tolist()), "r": json.dumps(m.r.tolist()),
            "control_period": repr(m.control_period), "steps": str(m.steps), "mode": m.mode.value,
            "rate_hz": repr(m.rate_hz), "scheme": m.scheme, "domain": m.domain,
            "versions": json.dumps(m.versions, sort_keys=True),
        })
        self.meta_written = True

    def drain(self) -> int:
        """Write everything queued now; return how many items were handled."""
        n = 0
        while True:
            try:
                self.handle(self._taken(self.q.get_nowait()))
            except queue.Empty:
                return n
            n += 1

    # ------------------------------------------------------------------ end
    def counts(self) -> dict:
        """Recorded / published / lost per key (published from the nodes' summaries), rejected, dropped."""
        recorded = dict(self.mcap.counts)
        published: dict[str, int] = {}
        for s in self.summaries.values():
            for k, v in s.published.items():
                published[k] = published.get(k, 0) + v
        lost = {k: max(0, v - recorded.get(k, 0)) for k, v in published.items()}
        return {
            "recorded": recorded, "published": published, "lost": lost,
            "recorded_total": sum(recorded.values()),
            "published_total": sum(published.values()),
            "lost_total": sum(lost.values()),
            "summaries_from": sorted(self.summaries),
            "rejected": self.rejected, "rejected_kept": self.rejected_channel.count,
            "dropped_queue_full": self.dropped, "other_runs_ignored": self.other_runs,
        }

    def finish(self, reason: str) -> dict:
        """Write the counts as ``pide.recorder`` metadata, finish the file, publish our summary."""
        c = self.counts()
        self.mcap.metadata("pide.recorder", {
            "reason": reason, "counts": json.dumps(c, sort_keys=True),
            "events": json.dumps(self.events.summary(), sort_keys=True),
            "versions": json.dumps(runtime.versions(), sort_keys=True),
        })
        self.mcap.finish()
        self.end(self.run, NodeStatus.OK, stats={"mcap": str(self.path), "reason": reason, **c})
        return c

    def loop(self, stop, exit_on_end: bool, end_grace: float, flush_interval: float, max_duration: float,
             live=None) -> str:
        """Record until a signal, the end of the run or ``max_duration``; return why it stopped.

        ``live``: a :class:`recorder.foxglove.live.LiveView` whose derived messages are written here too.
        """
        t_start = last_flush = time.monotonic()
        end_at = stop_at = None
        while True:
            try:
                self.handle(self._taken(self.q.get(timeout=0.05)))
                self.drain()
                if live is not None:
                    live.write_pending(self.mcap)
                self.mcap.sync_closed_chunks()
            except queue.Empty:
                pass
            now = time.monotonic()
            if now - last_flush >= flush_interval:
                self.mcap.flush()
                last_flush = now
            if stop.is_set():
                # nodes stopped by the same signal (Ctrl-C on a terminal reaches them all) send their summaries
                # right away: take them, for at most STOP_GRACE_S, so the counts are complete
                stop_at = stop_at or now
                waiting = self.alive_now - {NODE} - set(self.summaries)
                if not waiting or now - stop_at > STOP_GRACE_S:
                    return "signal"
            if max_duration and now - t_start > max_duration:
                return "max-duration"
            if not exit_on_end:
                continue
            if "plant" in self.summaries:
                end_at = end_at or now
                # nodes still alive that have not sent their summary (a dead one sends nothing more)
                waiting = {n for n in self.alive_seen - {NODE} - set(self.summaries) if n in self.alive_now}
                if not waiting:
                    return "end-of-run"
                if now - end_at > end_grace:
                    return f"end-of-run (no summary from {sorted(waiting)} within {end_grace} s)"
            elif self.plant_lost_at is not None and self.clock() - self.plant_lost_at > PEER_GRACE_S * 1e9:
                return "plant lost (its liveliness token went without an end-of-run summary)"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the recorder's options."""
    parser.add_argument("--out", default="runs/",
                        help="output directory (file <run>.mcap) or a .mcap path (default: %(default)s)")
    parser.add_argument("--run", default="default", help="run id to record (default: %(default)s)")
    parser.add_argument("--exit-on-end", action="store_true",
                        help="finish the file when the run ends (the plant's end plus the other nodes' summaries, "
                             "or the plant gone)")
    parser.add_argument("--end-grace", type=float, default=3.0,
                        help="seconds to wait after the plant's end for the other nodes' summaries (default: %(default)s)")
    parser.add_argument("--flush-interval", type=float, default=1.0,
                        help="close the current chunk at least this often [s]: bounds the loss on SIGKILL "
                             "(default: %(default)s)")
    parser.add_argument("--chunk-size", type=int, default=512 * 1024,
                        help="uncompressed chunk size [bytes] (default: %(default)s)")
    parser.add_argument("--max-duration", type=float, default=0.0,
                        help="stop after this many seconds, 0: no limit (default: %(default)s)")
    parser.add_argument("--nice", type=int, default=10,
                        help="lower the recorder's CPU priority by this much (os.nice), so that on a small machine "
                             "the plant-controller loop gets the CPU first; it queues and loses nothing, 0: off "
                             "(default: %(default)s)")
    parser.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                        help="serve the run live to Foxglove over WebSocket on PORT (8765 when given without a port; "
                             "0: any free port), with derived channels, also written to the MCAP (docs/FOXGLOVE.md; "
                             "default: off)")
    parser.add_argument("--foxglove-host", default="127.0.0.1",
                        help="address the live view binds (default: %(default)s)")
    add_session_args(parser)
    add_rt_args(parser)


def _prepare(args):
    keys.check_run(args.run)
    if not args.flush_interval > 0 or args.chunk_size < 1024:
        raise ValueError(f"--flush-interval must be > 0 s and --chunk-size >= 1024 bytes, "
                         f"got {args.flush_interval} and {args.chunk_size}")
    if args.end_grace < 0 or args.max_duration < 0:
        raise ValueError(f"--end-grace and --max-duration must be >= 0 s, got {args.end_grace} and {args.max_duration}")
    path = output_path(args.out, args.run)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb"):   # fail now, with the path, rather than after the session is up
            pass
    except OSError as exc:
        raise ValueError(f"cannot write {path}: {exc.strerror or exc}") from None
    if args.foxglove is not None:
        from recorder.foxglove.live import check_sdk   # only this option needs the Foxglove SDK

        check_sdk()
    return path


def _serve(session, args, path, stop) -> NodeResult:
    if args.nice > 0:
        # before any thread starts (the live view's): on Linux a thread inherits the niceness it starts with
        try:
            os.nice(args.nice)
        except OSError as exc:
            print(f"pide recorder: could not lower the priority (--nice {args.nice}): {exc}", file=sys.stderr)
    live = None
    if args.foxglove is not None:
        from recorder.foxglove.live import LiveViewError, start_live_view

        try:
            live = start_live_view(args.foxglove, args.foxglove_host, name=f"pide {args.run}", run=args.run)
        except LiveViewError as exc:
            print(f"pide recorder: {exc}", file=sys.stderr)
            session.close()
            return NodeResult(NodeStatus.ERROR, str(exc))
    rec = Recorder(session, args.run, path, args.chunk_size)
    try:
        if live is not None:
            rec.tap = live.offer
            rec.log.info(f"live view on {live.url} (Foxglove: Open connection, Foxglove WebSocket; "
                         f"layout docs/foxglove/pide-layout.json)")
        rec.start()
        rec.log.info(f"recording {keys.run_all(args.run)} to {path}")
        reason = rec.loop(stop, args.exit_on_end, args.end_grace, args.flush_interval, args.max_duration, live)
        rec.drain()
        if live is not None:
            rec.log.info(f"live view: {live.close(rec.mcap)}")
        c = rec.finish(reason)
        rec.log.info(f"finished {path} ({reason}): recorded {c['recorded_total']} messages, "
                     f"published {c['published_total']}, lost {c['lost_total']}, rejected {c['rejected']}")
        return NodeResult(NodeStatus.OK, "", {"mcap": str(path), "reason": reason, **c})
    finally:
        if live is not None:
            live.close()
        if not rec.mcap.finished:
            rec.mcap.finish()
        rec.close()


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide recorder``."""
    return run_node(NODE, args, _prepare, _serve)

