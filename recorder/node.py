"""``pide recorder``: log every ``pide/<run>/**`` message to an MCAP file.

One channel per key, schemas registered (protobuf FileDescriptorSet), log_time = receive
time, publish_time = sender's send time, sequence = seq, zstd chunks flushed at least every
``--flush-interval`` seconds. Metadata records: ``pide.run`` (from the plant's RunMeta) and
``pide.recorder`` (messages recorded / published / lost per key, rejected per reason).

Only what the consumers accept is recorded on the run's channels: each sample is decoded and
validated by the very functions its consumer uses (:mod:`services.schema`, with the run's
accepted RunMeta for the states: grid size, form of the delay state), plus what the consumers
check around them: the run id of the key, a node name matching the key for events and
summaries, the plant instance of the RunMeta for the plant's summary, and one RunMeta per run
(a later one that describes another run is refused). Anything else is counted per reason and
kept, rate-limited, on the separate channel ``pide/<run>/_rejected`` (JSON: key, reason, size
and the first bytes, base64), so a flood of forged messages can neither enter the run's data
nor grow the file without bound. A value the file cannot hold is refused the same way, never
a crash.

The file is never replaced: ``--out FILE.mcap`` must not exist (``--overwrite`` replaces it);
``--out DIR/`` writes ``DIR/<run>.mcap``, or ``<run>-2.mcap``, ... when that exists. A recording
that got no message of its run is not kept. It is finished on SIGINT, SIGTERM or SIGHUP, or
with ``--exit-on-end`` when the run ends: the plant's valid ``end/plant`` summary plus the
summaries of the other nodes still alive, or the plant's liveliness token gone without a
summary (then within about a second, reason ``plant lost``).

Counting: each node's summary lists how many messages it published per key; the recorder
compares them with what it recorded, so ``lost`` is exact, and ``null`` (unknown) when a node
that published on the run sent no summary.
"""

from __future__ import annotations

import json
import os
import queue
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

from pide.errors import InputError, PideError, RecordingError
from pide.paths import create_exclusive, create_unique, output_dir
from recorder.accounting import loss
from recorder.intake import RefusedSamples, RunPeers, SampleQueue, check_sample
from recorder.mcapfile import McapLog, RejectedChannel
from services import keys, runtime, schema
from services.enums import LogLevel, NodeName, NodeStatus, Reason, Role
from services.node import Node, NodeResult
from services.summary_book import SummaryBook

__all__ = ["Recorder", "RecorderSettings", "RecorderOptions", "PreparedRecording", "output_path", "prepare_recording",
           "make_recorder", "ROLE"]

#: the certificate role of this command in secure mode (``--tls``) unless ``--tls-role`` says otherwise
ROLE = Role.RECORDER

STOP_GRACE_S = 1.0   # after a stop signal, wait this long at most for the live nodes' summaries
#: the defaults of ``pide recorder``: chunk size [bytes], priority lowered by, the end grace and flush interval [s]
DEFAULT_CHUNK_SIZE, DEFAULT_NICE, DEFAULT_END_GRACE_S, DEFAULT_FLUSH_INTERVAL_S = 512 * 1024, 10, 3.0, 1.0
#: the nodes whose messages the recorder counts against their summaries
_PRODUCERS = (NodeName.PLANT, NodeName.CONTROLLER)


def _run_when_idle() -> None:
    """This thread, and every thread it starts, at ``SCHED_IDLE`` (Linux; any process may lower itself to it)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError) as exc:   # not Linux, or a kernel without it
        print(f"pide recorder: could not run at SCHED_IDLE (--idle): {exc}; it runs at its niceness",
              file=sys.stderr)


def output_path(out: str, run: str) -> Path:
    """``out`` itself if it ends in .mcap, else ``out/<run>.mcap`` (``/`` in a run id becomes ``.``)."""
    p = Path(out)
    return p if p.suffix == ".mcap" else p / f"{keys.file_stem(run)}.mcap"




class RecorderSettings:
    """How a recorder ends and flushes.

    Parameters
    ----------
    exit_on_end : bool
        Finish when the run ends.
    end_grace_s : float
        After the plant's end, how long to wait for the other nodes' summaries [s].
    flush_interval_s : float
        Close the current chunk at least this often [s] (bounds the loss on SIGKILL).
    max_duration_s : float
        Stop after this long, 0: no limit [s].
    """

    def __init__(self, exit_on_end: bool = False, end_grace_s: float = DEFAULT_END_GRACE_S,
                 flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S, max_duration_s: float = 0.0):
        self.exit_on_end = exit_on_end
        self.end_grace_s = end_grace_s
        self.flush_interval_s = flush_interval_s
        self.max_duration_s = max_duration_s


class Recorder(Node):
    """Receives samples on a Zenoh callback and writes them from the serving thread.

    Parameters
    ----------
    session : zenoh.Session
    run : str
        Run id.
    path : Path
        Output MCAP file (created exclusively, or ``file`` already created for it).
    chunk_size : int
        Uncompressed bytes after which a chunk is closed.
    settings : RecorderSettings
    file : binary file object, optional
        ``path`` already created by :func:`pide.paths.create_exclusive`.
    join : bool
        Record a run that another recorder already records (default: refuse).
    live : LiveView, optional
        The Foxglove live view fed with every sample written (and whose derived channels are written here).
    """

    def __init__(self, session, run: str, path: Path, chunk_size: int = DEFAULT_CHUNK_SIZE, *, log=None, clock=None,
                 settings: RecorderSettings | None = None, file=None, overwrite: bool = False, join: bool = False,
                 live=None, bus=None):
        super().__init__(session, NodeName.RECORDER, log=log, clock=clock, bus=bus)
        self.run = keys.check_run(run)
        self.path = Path(path)
        self.settings = settings or RecorderSettings()
        self.join = join
        self.mcap = McapLog(self.path, chunk_size=chunk_size, overwrite=overwrite, file=file)
        self.refused = RefusedSamples(RejectedChannel(self.mcap, keys.rejected(run)), self.clock)
        self.queue = SampleQueue()             # filled on Zenoh's thread, written from the serving thread
        self.meta: schema.MetaData | None = None
        self.summaries = SummaryBook()           # one per (node, instance): replicas each send their own
        self.peers = RunPeers(self.clock)        # (node, instance) alive on the run, the plant's loss
        self.require_live_plant = False   # (start(): a RunMeta is the run's only if its plant holds a token)
        self.other_runs = 0   # samples of runs nested under this run id, not recorded
        self.live = live
        self.tap = live.offer if live is not None else None   # called for every sample written
        self.write_error: RecordingError | None = None
        self.first_state_seq: int | None = None   # > 0: the recorder joined a run in progress

    def start(self) -> None:
        """Declare the subscriptions (data and liveliness), then the liveliness token."""

        def on_sample(smp):
            self.queue.offer((str(smp.key_expr), smp.payload.to_bytes(), self.wall_ns()))

        self.subscribe(keys.run_all(self.run), on_sample, "recorder subscriber")
        self.watch_alive(self.run, lambda node, alive, key: self.queue.offer(
            ("@alive", (node, keys.parse_alive(key)[2]), alive)), per_instance=True)
        self.require_live_plant = True
        self.declare_alive(self.run)

    def handle(self, item) -> None:
        """Write one queued sample (validated first) or note a liveliness change."""
        key, data, t = item
        if key == "@alive":
            waiting = self.peers.update(data, t, self.has_summary(NodeName.PLANT))
            if waiting is not None and self.meta is None:
                self.handle(waiting)   # its RunMeta came before its token: taken now
            return
        try:
            run, kind, detail = keys.parse(key)
        except ValueError as exc:
            self._reject(key, data, t, Reason.NOT_A_PIDE_KEY, exc)
            return
        if run != self.run:
            # pide/<run>/** also matches runs nested under this id (a fleet "fleet/p000" under "fleet"):
            # they are other runs, recorded by their own recorders
            self.other_runs += 1
            return
        try:
            type_name = keys.message_type(key)
            msg = check_sample(self.run, self.meta, kind, detail, type_name, data)
        except schema.SchemaError as exc:
            self._reject(key, data, t, exc.reason, exc)
            return
        except ValueError as exc:      # a key outside the layout
            self._reject(key, data, t, Reason.NOT_A_PIDE_KEY, exc)
            return
        if kind == "meta" and self.meta is None and self.require_live_plant:
            refusal = self.peers.meta_refusal(msg.instance, item)   # None: the run's; "": held for its token
            if refusal:
                self._reject(key, data, t, Reason.OTHER_INSTANCE, schema.SchemaError(refusal, Reason.OTHER_INSTANCE))
            if refusal is not None:
                return
        seq, send = schema.send_times(msg)
        try:
            self.mcap.write(key, type_name, data, log_time=t, publish_time=send or t, sequence=seq)
        except RecordingError:
            raise
        except ValueError as exc:      # a value the file cannot hold (FieldRangeError): refused like a bad message
            self._reject(key, data, t, Reason.OUT_OF_RANGE, exc)
            return
        if self.tap is not None:
            self.tap(key, data, t)
        if kind == "state" and self.first_state_seq is None:
            self.first_state_seq = seq
        if kind == "meta" and self.meta is None:
            self.meta = msg
            self.mcap.metadata("pide.run", run_metadata(msg))
            self._reject_waiting_metas()
        elif kind == "end":
            assert detail is not None   # keys.parse: an end key names its node
            self.summaries.add(msg)

    def _reject(self, key: str, data: bytes, t: int, reason: Reason | str, exc: Exception) -> None:
        text = self.refused.add(key, data, t, reason, exc)
        self.note(None, LogLevel.WARNING, "rejected_sample", text, reason=str(reason))

    def drain(self) -> int:
        """Write everything queued now; return how many items were handled."""
        n = 0
        while True:
            try:
                self.handle(self.queue.take())
            except queue.Empty:
                return n
            n += 1

    def counts(self) -> dict:
        """:func:`recording_counts` of this recording: recorded / published / lost per key, rejected, dropped."""
        return recording_counts(self)

    def has_summary(self, node: str) -> bool:
        """Whether any instance of ``node`` sent its summary."""
        return self.summaries.has(node)

    @property
    def joined_late(self) -> bool:
        """The first state recorded was not the run's first (the recorder started during the run)."""
        return bool(self.first_state_seq)

    def summary(self) -> dict:
        """The recorder's statistics: the counts and the file."""
        return {"mcap": str(self.path), **self.counts()}

    def _reject_waiting_metas(self) -> None:
        """The RunMetas whose plant instance never held a live token: rejected (kept on the ``_rejected`` channel)."""
        for instance, (key, data, t) in self.peers.drop_metas():
            self._reject(key, data, t, Reason.OTHER_INSTANCE, ValueError(
                f"run metadata of plant instance {instance!r}, which held no live token when the run's was taken: "
                f"not the run's"))

    def finish(self, reason: str) -> dict:
        """Write the counts as ``pide.recorder`` metadata, finish the file, publish our summary."""
        self._reject_waiting_metas()
        c = self.counts()
        self.mcap.metadata("pide.recorder", {
            "reason": reason, "counts": json.dumps(c, sort_keys=True),
            "events": json.dumps(self.events.summary(), sort_keys=True),
            "versions": json.dumps(runtime.versions(), sort_keys=True),
        })
        self.mcap.finish()
        self.end(self.run, NodeStatus.OK, stats={"mcap": str(self.path), "reason": reason, **c})
        return c

    def loop(self, stop: threading.Event) -> str:
        """Record until a signal, the end of the run or ``max_duration``; return why it stopped."""
        st = self.settings
        t_start = last_flush = self.clock()
        end_at = stop_at = None
        while True:
            try:
                self.handle(self.queue.take(0.05))
                self.drain()
                if self.live is not None:
                    self.live.write_pending(self.mcap)
                self.mcap.sync_closed_chunks()
            except queue.Empty:
                pass
            now = self.clock()
            if now - last_flush >= st.flush_interval_s * 1e9:
                self.mcap.flush()
                last_flush = now
            if stop.is_set():
                # nodes stopped by the same signal (Ctrl-C on a terminal reaches them all) send their summaries
                # right away: take them, for at most STOP_GRACE_S, so the counts are complete
                stop_at = stop_at or now
                waiting = self.summaries.waiting(self.peers.now, skip=(NodeName.RECORDER,))
                if not waiting or now - stop_at > STOP_GRACE_S * 1e9:
                    return "signal"
            if st.max_duration_s and now - t_start > st.max_duration_s * 1e9:
                return "max-duration"
            if not st.exit_on_end:
                continue
            if self.has_summary(NodeName.PLANT):
                end_at = end_at or now
                why = _run_ended(self.summaries.waiting(self.peers.now, skip=(NodeName.RECORDER,)), now - end_at,
                                 st.end_grace_s)
                if why:
                    return why
            elif self.peers.plant.lost(now):
                return "plant lost (its liveliness token went without an end-of-run summary)" + self.expiry_cause()

    def refuse_taken_run(self) -> NodeResult | None:
        """A run that another recorder already records is refused unless ``join``."""
        if self.join:
            return None
        return self.refuse_if_taken(self.run, NodeName.RECORDER, lambda other: f"run {self.run} is already recorded "
                                    f"by recorder instance {other}; add --join to record it a second time (to "
                                    f"another file)")

    def serve(self, stop: threading.Event) -> NodeResult:
        """Record the run (:meth:`loop`), finish the file; return the counts (or why the recording failed)."""
        taken = self.check_taken()
        if taken is not None:
            self.mcap.discard_if_empty()
            return taken
        self.log.info(f"recording {keys.run_all(self.run)} to {self.path}")
        try:
            reason = self.loop(stop)
            self.drain()
            if self.live is not None:
                self.log.info(f"live view: {self.live.close(self.mcap)}")
            if not self.mcap.counts:
                if not self.mcap.discard_if_empty():
                    self.mcap.finish()
                msg = (f"nothing of run {self.run} was recorded ({reason}); no file kept"
                       if not self.path.exists() else f"nothing of run {self.run} was recorded ({reason})")
                self.log.warning(msg)
                self.end(self.run, NodeStatus.OK, msg, stats=self.counts())
                return NodeResult(NodeStatus.OK, msg, {"mcap": None, "reason": reason, **self.counts()},
                                  stopped_is_ok=True)
            c = self.finish(reason)
        except RecordingError as exc:
            self.mcap.finish()
            # what reached the disk, not what was handed to the writer (a full disk keeps the complete chunks)
            c = {**self.counts(), "messages_kept": self.mcap.kept_messages()}
            self.end(self.run, NodeStatus.ERROR, str(exc), stats=c)
            return NodeResult(NodeStatus.ERROR, str(exc), {"mcap": str(self.path), **c})
        self.log.info(_finished_line(self.path, reason, c))
        problems = []
        if c["lost_total"]:
            problems.append(f"{c['lost_total']} message(s) lost (published by the nodes, not recorded)")
        return NodeResult(NodeStatus.OK, "", {"mcap": str(self.path), "reason": reason, **c}, stopped_is_ok=True,
                          problems=problems)

    def close(self) -> None:
        try:
            if self.live is not None:
                self.live.close()
        finally:
            if not self.mcap.finished:
                try:
                    self.mcap.finish()
                except RecordingError as exc:
                    self.log.error(str(exc))
            super().close()


def run_metadata(m: schema.MetaData) -> dict[str, str]:
    """The ``pide.run`` metadata record of a recording, from the run's accepted RunMeta."""
    return {
        "run_id": m.run_id, "scenario": json.dumps(m.scenario, sort_keys=True), "n": str(m.n),
        "s": json.dumps(m.s.tolist()), "r": json.dumps(m.r.tolist()),
        "control_period": repr(m.control_period), "steps": str(m.steps), "mode": m.mode.value,
        "rate_hz": repr(m.rate_hz), "scheme": m.scheme, "domain": m.domain,
        "delay_state": m.delay_state.value, "history_len": str(m.history_len),
        "history_dt": repr(m.history_dt), "plant_instance": m.instance,
        "versions": json.dumps(m.versions, sort_keys=True),
    }


def recording_counts(rec: Recorder) -> dict:
    """Recorded / published / lost per key (published from the nodes' summaries), rejected, dropped.

    ``lost_total`` is None (unknown) when a producer (plant or controller) was alive on the run or
    published on it but sent no summary (without its count, a loss could not be seen), and when the
    recorder joined a run in progress (its first state had seq > 0: what came before is not lost, only
    not recorded here).
    """
    recorded = dict(rec.mcap.counts)
    # producer instances that were alive on the run, and producers whose data is in the file
    instances_seen = {who for who in rec.peers.seen if who[0] in _PRODUCERS}
    nodes_seen = {n for n, _ in instances_seen}
    for k in recorded:
        kind = keys.parse(k)[1]
        if kind in ("state", "meta"):
            nodes_seen.add(NodeName.PLANT)
        elif kind in ("control", "shadow"):
            nodes_seen.add(NodeName.CONTROLLER)
    summarized_nodes = rec.summaries.nodes()
    # every producer instance seen alive must say what it published, and every producing node at least once
    missing = {f"{n} (instance {i})" for n, i in instances_seen if (n, i) not in rec.summaries}
    missing |= {str(n) for n in nodes_seen
                if n not in summarized_nodes and not any(m == n for m, _ in instances_seen)}
    acc = loss((s.published for s in rec.summaries), recorded, missing, unknown=rec.joined_late)
    return {
        "recorded": recorded, "published": acc["published"], "lost": acc["lost"],
        "recorded_total": sum(recorded.values()),
        "published_total": acc["published_total"],
        "lost_total": acc["lost_total"], "lost_events": acc["lost_events"],
        "summaries_from": sorted(rec.summaries.nodes()),
        "summaries_missing": acc["summaries_missing"],
        "joined_at_seq": rec.first_state_seq if rec.joined_late else None,
        "rejected": rec.refused.count, "rejected_kept": rec.refused.channel.count,
        "dropped_queue_full": rec.queue.dropped, "other_runs_ignored": rec.other_runs,
    }


def _run_ended(waiting: set[tuple[str, str]], since_plant_end_ns: int, grace_s: float) -> str | None:
    """After the plant's summary: why the recording ends now (None: it waits), given the node instances still
    alive that have not sent theirs (a dead one sends nothing more)."""
    if not waiting:
        return "end-of-run"
    if since_plant_end_ns > grace_s * 1e9:
        who = ", ".join(f"{n} (instance {i})" for n, i in sorted(waiting))
        return f"end-of-run (no summary from {who} within {grace_s} s)"
    return None


def _finished_line(path: Path, reason: str, c: dict) -> str:
    """The recorder's last log line. The same count as pide up's "recorded": the messages of the keys the nodes
    counted; what else the file holds (the end-of-run summaries, which no sender counts in itself) is named apart."""
    counted = sum(int(c["recorded"].get(k, 0)) for k in c["published"])
    extra = {k: v for k, v in c["recorded"].items() if k not in c["published"]}
    kinds = sorted({_EXTRA.get(keys.parse(k)[1], keys.parse(k)[1]) for k in extra})
    return (f"finished {path} ({reason}): recorded {counted} of the {c['published_total']} messages the nodes "
            f"published, lost {_shown_lost(c)}, rejected {c['rejected']}"
            + (f"; the file holds {c['recorded_total']} (+{sum(extra.values())} not counted by their senders: "
               f"{', '.join(kinds)})" if extra else ""))


#: key kinds a recording holds that no sender counts in its summary, as the finish line names them
_EXTRA = {"end": "the end-of-run summaries"}


def _shown_lost(c: dict) -> str:
    if c["lost_total"] is None and c.get("joined_at_seq"):
        return f"unknown (joined the run at state seq {c['joined_at_seq']})"
    if c["lost_total"] is None:
        return f"unknown (no summary from {', '.join(c['summaries_missing'])})"
    events = f" (and {c['lost_events']} event(s) not recorded)" if c.get("lost_events") else ""
    return f"{c['lost_total']}{events}"


@dataclass
class RecorderOptions:
    """What ``pide recorder`` is told (:func:`pide_cli.recorder.options_from_args`), checked by
    :func:`prepare_recording`.

    Attributes
    ----------
    run : str
        Run id to record.
    out : str
        Output directory (``<run>.mcap``, or ``<run>-2.mcap``, ... when that exists) or a ``.mcap`` path.
    overwrite : bool
        Replace an existing ``out`` file (only for a ``.mcap`` path).
    join : bool
        Record the run even if another recorder already does.
    chunk_size : int
        Uncompressed chunk size [bytes].
    nice : int
        Lower the process's CPU priority by this much (0: off).
    idle : bool
        Run at Linux's ``SCHED_IDLE`` (no privilege needed): the recorder then takes only CPU time that the loop
        leaves; what waits is queued (bounded: :data:`recorder.intake.QUEUE_LIMIT_BYTES`), and what the bound
        drops is counted and reported as lost.
    foxglove_port : int or None
        Serve the run live to Foxglove on this port (0: any free one; None: no live view).
    foxglove_host : str
        Address the live view binds.
    foxglove_insecure_view : bool
        In secure mode, serve the live view anyway (loopback only).
    secure : bool
        The session is in secure mode (``--tls``).
    settings : RecorderSettings
        How the recorder ends and flushes.
    """

    run: str = "default"
    out: str = "runs/"
    overwrite: bool = False
    join: bool = False
    chunk_size: int = DEFAULT_CHUNK_SIZE
    nice: int = DEFAULT_NICE
    idle: bool = False
    foxglove_port: int | None = None
    foxglove_host: str = "127.0.0.1"
    foxglove_insecure_view: bool = False
    secure: bool = False
    settings: RecorderSettings = field(default_factory=RecorderSettings)


class PreparedRecording:
    """The recorder's output, created before the session opens (so a bad path costs no bus), and its settings."""

    def __init__(self, path: Path, file, settings: RecorderSettings):
        self.path, self.file, self.settings = path, file, settings

    def discard(self) -> None:
        """Remove the (still empty) output when the recorder does not start."""
        try:
            self.file.close()
            if self.path.exists() and self.path.stat().st_size == 0:
                self.path.unlink()
        except OSError:
            pass


def prepare_recording(opts: RecorderOptions) -> PreparedRecording:
    """Check the options and create the output file (before the session opens: a bad path costs no bus).

    Raises
    ------
    pide.errors.InputError
        The option that is wrong, or an output that cannot be created.
    """
    keys.check_run(opts.run)
    settings = opts.settings
    if not settings.flush_interval_s > 0 or opts.chunk_size < 1024:
        raise InputError(f"--flush-interval must be > 0 s and --chunk-size >= 1024 bytes, "
                         f"got {settings.flush_interval_s} and {opts.chunk_size}")
    if settings.end_grace_s < 0 or settings.max_duration_s < 0:
        raise InputError(f"--end-grace and --max-duration must be >= 0 s, got {settings.end_grace_s} and "
                         f"{settings.max_duration_s}")
    if opts.foxglove_port is not None:
        from recorder.foxglove.live import check_sdk  # only this option needs the Foxglove SDK

        check_sdk()
        if not 0 <= opts.foxglove_port <= 65535:
            raise InputError(f"--foxglove PORT must be in 0..65535, got {opts.foxglove_port}")
        from recorder.foxglove.live import check_secure_view

        warning = check_secure_view(opts.secure, opts.foxglove_host, opts.foxglove_insecure_view)
        if warning:
            print(f"pide recorder: {warning}", file=sys.stderr)
    elif opts.foxglove_insecure_view:
        raise InputError("--foxglove-insecure-view needs --foxglove")
    target = output_path(opts.out, opts.run)
    if Path(opts.out).suffix == ".mcap":
        return PreparedRecording(target, create_exclusive(target, overwrite=opts.overwrite, what="recording",
                                                          take_empty=True), settings)
    if opts.overwrite:
        raise InputError("--overwrite applies to an --out FILE.mcap; a directory gets a new file name instead")
    directory = output_dir(opts.out, "output directory")
    path, fh = create_unique(directory, target.stem, ".mcap", what="recording")
    return PreparedRecording(path, fh, settings)


def make_recorder(session, opts: RecorderOptions, prepared: PreparedRecording, bus=None) -> Recorder:
    """The recorder of ``opts`` writing ``prepared``'s file, after lowering its priority and starting its live view.

    Parameters
    ----------
    session : zenoh.Session
        The open session; the recorder owns it from now on.
    opts : RecorderOptions
        What the recorder is told (checked by :func:`prepare_recording`).
    prepared : PreparedRecording
        Its output, discarded (the empty file removed) when the recorder cannot be made.
    bus : SessionOptions, optional
        How the session was opened (for the hints of its waits).

    Returns
    -------
    Recorder
        The recorder, not started yet.
    """
    if opts.nice > 0:
        # before any thread starts (the live view's): on Linux a thread inherits the niceness it starts with
        try:
            os.nice(opts.nice)
        except OSError as exc:
            print(f"pide recorder: could not lower the priority (--nice {opts.nice}): {exc}", file=sys.stderr)
    if opts.idle:
        _run_when_idle()
    live = None
    try:
        if opts.foxglove_port is not None:
            from recorder.foxglove.live import LiveViewError, start_live_view

            try:
                live = start_live_view(opts.foxglove_port, opts.foxglove_host, name=f"pide {opts.run}",
                                       run=opts.run)
            except LiveViewError as exc:
                raise InputError(str(exc)) from None
        rec = Recorder(session, opts.run, prepared.path, opts.chunk_size, settings=prepared.settings,
                       file=prepared.file, join=opts.join, live=live, bus=bus)
    except (PideError, ValueError, OSError):
        prepared.discard()
        if live is not None:
            live.close()
        raise
    if live is not None:
        rec.log.info(f"live view on {live.url} (Foxglove: Open connection, Foxglove WebSocket; "
                     f"layout docs/foxglove/pide-layout.json)")
    return rec
