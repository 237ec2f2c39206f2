"""``pide recorder``: log every ``pide/<run>/**`` message to an MCAP file.

One channel per key, schemas registered (protobuf FileDescriptorSet), log_time = receive
time, publish_time = sender's send time, sequence = seq, zstd chunks flushed at least every
``--flush-interval`` seconds. Metadata records: ``pide.run`` (from the plant's RunMeta) and
``pide.recorder`` (messages recorded / published / lost per key). The file is finished on
SIGINT or SIGTERM, or with ``--exit-on-end`` when every node alive at the end of the run has
sent its end-of-run summary (``pide/<run>/end/<node>``).

Counting: each node's summary lists how many messages it published per key; the recorder
compares them with what it recorded, so ``lost`` is exact.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import sys
import time
from pathlib import Path

from recorder.mcapfile import McapLog
from services import keys, runtime, schema
from services.session import add_session_args, open_session, options_from_args

NODE = "recorder"
STOP_GRACE = 1.0  # s: after SIGINT/SIGTERM, wait this long at most for the live nodes' summaries


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the recorder's options."""
    parser.add_argument("--out", default="runs/", help="output directory (file <run>.mcap) or a .mcap path")
    parser.add_argument("--run", default="default", help="run id to record (default: default)")
    parser.add_argument("--exit-on-end", action="store_true",
                        help="finish the file when the run ends (plant's end plus the other nodes' summaries)")
    parser.add_argument("--end-grace", type=float, default=3.0,
                        help="seconds to wait after the plant's end for the other nodes' summaries")
    parser.add_argument("--flush-interval", type=float, default=1.0,
                        help="close the current chunk at least this often [s] (bounds loss on SIGKILL)")
    parser.add_argument("--chunk-size", type=int, default=512 * 1024, help="uncompressed chunk size [bytes]")
    parser.add_argument("--max-duration", type=float, default=0.0, help="stop after this many seconds (0: no limit)")
    parser.add_argument("--nice", type=int, default=10,
                        help="lower the recorder's CPU priority by this much (os.nice), so that on a small machine "
                             "the plant-controller loop gets the CPU first; it queues and loses nothing (0: off)")
    parser.add_argument("--foxglove", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                        help="serve the run live to Foxglove over WebSocket on PORT (default when given: 8765; "
                             "0: any free port), with derived channels, also written to the MCAP (docs/FOXGLOVE.md)")
    parser.add_argument("--foxglove-host", default="127.0.0.1", help="address the live view binds (default: 127.0.0.1)")
    add_session_args(parser)


def output_path(out: str, run: str) -> Path:
    """``out`` itself if it ends in .mcap, else ``out/<run>.mcap``."""
    p = Path(out)
    return p if p.suffix == ".mcap" else p / f"{run}.mcap"


class Recorder:
    """Receives samples on a Zenoh callback and writes them from the calling thread.

    Parameters
    ----------
    bus : services.runtime.Bus
    path : Path
        Output MCAP file.
    chunk_size : int
    """

    def __init__(self, bus: runtime.Bus, path: Path, chunk_size: int):
        self.bus = bus
        self.path = path
        self.mcap = McapLog(path, chunk_size=chunk_size)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.summaries: dict[str, schema.SummaryData] = {}
        self.alive_seen: set[str] = set()
        self.alive_now: set[str] = set()
        self.rejected = 0
        self.meta_written = False
        self.tap = None  # called with (key, payload, log_time) of every message written (the live view)
        self._subs = []

    def start(self) -> None:
        """Declare the subscriptions (data and liveliness)."""
        import zenoh

        s = self.bus.session
        self._subs.append(s.declare_subscriber(
            keys.run_all(self.bus.run),
            zenoh.handlers.Callback(lambda smp: self.q.put((str(smp.key_expr), smp.payload.to_bytes(), time.time_ns())),
                                    indirect=False)))
        self._subs.append(s.liveliness().declare_subscriber(
            f"{keys.run_prefix(self.bus.run)}/alive/*",
            zenoh.handlers.Callback(lambda smp: self.q.put(("@alive", str(smp.key_expr), smp.kind)), indirect=False),
            history=True))

    def handle(self, item) -> None:
        """Write one queued sample (or note a liveliness change)."""
        key, data, t = item
        if key == "@alive":
            import zenoh

            node = keys.parse(data)[2]
            if t == zenoh.SampleKind.PUT:
                self.alive_seen.add(node)
                self.alive_now.add(node)
            else:
                self.alive_now.discard(node)
            return
        try:
            type_name = keys.message_type(key)
            seq, send_wall = schema.header_fields(type_name, data)
        except ValueError as exc:
            self.rejected += 1
            self.bus.log.warning(f"not recorded: sample on {key!r}: {exc}")
            return
        self.mcap.write(key, type_name, data, log_time=t, publish_time=send_wall or t, sequence=seq)
        if self.tap is not None:
            self.tap(key, data, t)
        kind = keys.parse(key)[1]
        if kind == "meta" and not self.meta_written:
            m = schema.decode_meta(data)
            self.mcap.metadata("pide.run", {
                "run_id": m.run_id, "scenario": json.dumps(m.scenario, sort_keys=True), "n": str(m.n),
                "s": json.dumps(m.s.tolist()), "r": json.dumps(m.r.tolist()),
                "control_period": repr(m.control_period), "steps": str(m.steps), "mode": m.mode,
                "rate_hz": repr(m.rate_hz), "scheme": m.scheme, "domain": m.domain,
                "versions": json.dumps(m.versions, sort_keys=True),
            })
            self.meta_written = True
        elif kind == "end":
            self.summaries[keys.parse(key)[2]] = schema.decode_summary(data)

    def counts(self) -> dict:
        """Recorded / published / lost per key (published from the nodes' summaries)."""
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
            "rejected": self.rejected,
        }

    def finish(self, reason: str) -> dict:
        """Write the counts as ``pide.recorder`` metadata, finish the file, publish our summary."""
        c = self.counts()
        self.mcap.metadata("pide.recorder", {
            "reason": reason, "counts": json.dumps(c, sort_keys=True),
            "versions": json.dumps(runtime.versions(), sort_keys=True),
        })
        self.mcap.finish()
        try:
            self.bus.end("ok", stats={"mcap": str(self.path), **c})
        except Exception as exc:  # the session may already be gone on shutdown
            self.bus.log.warning(f"could not publish the recorder summary: {exc}")
        return c


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide recorder``."""
    log = runtime.setup_logging(NODE)
    try:
        keys.check_chunk(args.run, "run id")
        opts = options_from_args(args)
        if args.flush_interval <= 0 or args.chunk_size < 1024:
            raise ValueError(f"--flush-interval must be > 0 s and --chunk-size >= 1024 bytes, "
                             f"got {args.flush_interval} and {args.chunk_size}")
        path = output_path(args.out, args.run)
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = open(path, "wb")  # fail now, with the path, rather than after the session is up
        probe.close()
        live = None
        if args.foxglove is not None:
            from recorder.foxglove.live import start_live_view

            live = start_live_view(args.foxglove, args.foxglove_host, name=f"pide {args.run}")
    except OSError as exc:
        print(f"pide recorder: cannot write {output_path(args.out, args.run)}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"pide recorder: {exc}", file=sys.stderr)
        return 2
    stop = runtime.stop_event()
    if args.nice > 0:
        try:
            os.nice(args.nice)
        except OSError as exc:
            log.warning(f"could not lower the priority (--nice {args.nice}): {exc}")
    bus = runtime.Bus(open_session(opts), args.run, NODE, log)
    rec = Recorder(bus, path, args.chunk_size)
    if live is not None:
        rec.tap = live.offer
        log.info(f"live view on {live.url} (Foxglove: Open connection, Foxglove WebSocket; layout docs/foxglove/)")
    rec.start()
    bus.declare_alive()
    log.info(f"recording {keys.run_all(args.run)} to {path}")
    t_start = time.monotonic()
    last_flush = time.monotonic()
    end_at: float | None = None
    stop_at: float | None = None
    reason = "signal"
    try:
        while True:
            try:
                item = rec.q.get(timeout=0.05)
                rec.handle(item)
                # drain what is there without blocking, then push closed chunks out
                while True:
                    try:
                        rec.handle(rec.q.get_nowait())
                    except queue.Empty:
                        break
                if live is not None:
                    live.write_pending(rec.mcap)
                rec.mcap.sync_closed_chunks()
            except queue.Empty:
                pass
            now = time.monotonic()
            if now - last_flush >= args.flush_interval:
                rec.mcap.flush()
                last_flush = now
            if stop.is_set():
                # nodes stopped by the same signal (Ctrl-C on a terminal reaches them all) send their summaries
                # right away: take them, for at most STOP_GRACE seconds, so the counts are complete
                if stop_at is None:
                    stop_at = now
                waiting = {n for n in rec.alive_now - {NODE} - set(rec.summaries)}
                if not waiting or now - stop_at > STOP_GRACE:
                    reason = "signal"
                    break
            if args.max_duration and now - t_start > args.max_duration:
                reason = "max-duration"
                break
            if args.exit_on_end and "plant" in rec.summaries:
                if end_at is None:
                    end_at = now
                # nodes still alive that have not sent their summary (a dead one sends nothing more)
                waiting = {n for n in rec.alive_seen - {NODE} - set(rec.summaries) if n in rec.alive_now}
                if not waiting:
                    reason = "end-of-run"
                    break
                if now - end_at > args.end_grace:
                    reason = f"end-of-run (no summary from {sorted(waiting)} within {args.end_grace} s)"
                    break
        # take what already arrived
        while True:
            try:
                rec.handle(rec.q.get_nowait())
            except queue.Empty:
                break
        if live is not None:
            log.info(f"live view: {live.close(rec.mcap)}")
        c = rec.finish(reason)
        log.info(f"finished {path} ({reason}): recorded {c['recorded_total']} messages, "
                 f"published {c['published_total']}, lost {c['lost_total']}")
        print(json.dumps({"mcap": str(path), "reason": reason, **c}, sort_keys=True), file=sys.stdout, flush=True)
    finally:
        if live is not None:
            live.close()
        if not rec.mcap.finished:
            rec.mcap.finish()
        bus.close()
    return 0
