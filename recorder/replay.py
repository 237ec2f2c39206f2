"""``pide replay RUN.mcap``: feed recorded states to a controller again.

Two ways:

``--offline --backend X``
    No middleware: evaluate backend X on every recorded state and compare with the
    recorded applied U (and with each recorded shadow): count, max and RMS difference.
on the bus (default)
    Act as the plant of a new run (``--run``, default ``<original>-replay``): publish the
    recorded RunMeta (also served by a queryable) and then every recorded state (re-encoded
    with the new run id, same seq, t, tau, x, u; one per seq) with the original timing
    (``--rate original``, from the recorded publish times), as fast as possible (``--rate max``)
    or at a fixed rate in Hz; count the live controller's answers to *its own* states (a control
    whose echoed send time is not the one of the state the replay sent is not counted) and
    compare them with the recorded U. The last state is flagged final and the replay ends with
    ``pide/<run>/end/plant``, so a controller started with ``--exit-on-end`` exits. A run id
    whose plant is alive (a live run) is refused: the replay never takes over a run.

Recordings of schema version 2 replay unchanged (their states parse with version 3; they carry
the grid delay state); an outlet-history recording replays its histories.

A truncated or damaged file is replayed as far as it could be read (the output says so);
nothing readable is an error (exit status 2).
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time

from controller.backends import make_backend
from controller.options import backend_options
from pide.errors import InputError, PideError
from pide.jsonable import dumps as json_dumps
from recorder.compare import control_difference
from recorder.mcapfile import RunLog, read_run
from services import keys, runtime, schema
from services.enums import LogLevel, NodeName, NodeStatus, Role, RunMode
from services.node import Node, NodeResult

__all__ = ["ReplayNode", "offline", "prepare_replay", "replay_offline", "ROLE", "DEFAULT_WAIT_TIMEOUT_S",
           "DEFAULT_ANSWER_TIMEOUT_S"]

#: the certificate role of this command in secure mode (``--tls``) unless ``--tls-role`` says otherwise
ROLE = Role.PLANT

DEFAULT_WAIT_TIMEOUT_S = 30.0
DEFAULT_ANSWER_TIMEOUT_S = 2.0


def _readable(log) -> tuple[list, schema.MetaData]:
    """The recorded states (one per seq, the last publication) and metadata, or InputError saying what is missing."""
    states = {s.seq: s for s in log.states()}
    meta = log.meta()
    missing = []
    if meta is None:
        missing.append("no run metadata (pide/<run>/meta)")
    if not states:
        missing.append("no states")
    if missing:
        where = "" if log.complete else f" (read up to where {log.error})"
        raise InputError(f"{log.path}: nothing to replay: {' and '.join(missing)}{where}")
    return [states[k] for k in sorted(states)], meta


def offline(log, backend: str, checkpoint: str | None) -> dict:
    """Evaluate ``backend`` on every recorded state; compare with the recorded U and shadows."""
    states, meta = _readable(log)
    states = [s for s in states if not s.final]
    b = make_backend(backend, **backend_options(backend, meta.spec, checkpoint))
    ours: dict[int, float] = {}
    rejected: list[str] = []
    t0 = time.perf_counter()
    for s in states:
        try:
            ours[s.seq] = float(b.control(s.tau, s.x, s.delay))
        except ValueError as exc:
            rejected.append(f"seq {s.seq}: {exc}")
    wall = time.perf_counter() - t0
    controls = log.controls()
    recorded = {c.seq: c.u for c in controls}
    out = {"mcap": log.path, "mode": "offline", "backend": backend, "states": len(states), "evaluated": len(ours),
           "rejected": len(rejected), "rejections": rejected[:10], "eval_wall_s": wall,
           "vs_recorded": control_difference(ours, recorded),
           "recorded_backend": controls[0].backend if controls else None,
           "file_complete": log.complete, "file_error": log.error, "bad_samples": log.bad}
    out["vs_shadow"] = {sb: control_difference(ours, {c.seq: c.u for c in log.controls(sb)})
                        for sb in log.shadow_backends()}
    return out


class ReplayNode(Node):
    """The plant side of a bus replay: recorded states onto a new run, the live controller's answers counted.

    Parameters
    ----------
    session : zenoh.Session
    log : RunLog
        The recording.
    run : str
        Run id of the replay.
    rate : str
        ``"original"``, ``"max"`` or a rate in Hz.
    wait : list of str
        Nodes to wait for before publishing.
    wait_timeout_s, answer_timeout_s : float
        How long to wait for them, and for the last answers after the last state [s].
    """

    def __init__(self, session, log, run: str, rate: str, wait: list[str], wait_timeout_s: float,
                 answer_timeout_s: float, *, clock=None, bus=None, human: bool = True):
        super().__init__(session, NodeName.PLANT, log=runtime.setup_logging("replay"), clock=clock, bus=bus)
        self.rec = log
        self.states, self.meta = _readable(log)
        self.run = keys.check_run(run)
        self.rate = rate
        self.wait = wait
        self.wait_timeout_s = wait_timeout_s
        self.answer_timeout_s = answer_timeout_s
        self.human = human
        m = self.meta
        self.meta_payload = schema.encode_meta(
            self.run, m.scenario, n=m.n, control_period=m.control_period, steps=m.steps, mode=RunMode.REPLAY,
            rate_hz=m.rate_hz, versions=runtime.versions(), scheme=m.scheme, domain=m.domain,
            start_wall_ns=self.wall_ns(), delay_state=m.delay_state, history_len=m.history_len,
            history_dt=m.history_dt, instance=self.instance)
        self.answers: queue.SimpleQueue = queue.SimpleQueue()

    def start(self) -> None:
        """The control subscriber, the meta queryable and the plant's liveliness token of the replay's run."""
        run = self.run
        self.subscribe(keys.control(run), lambda smp: self.answers.put(smp.payload.to_bytes()), "control subscriber")
        self.queryable(keys.meta(run), lambda q: q.reply(keys.meta(run), self.meta_payload), "meta queryable")

    def serve(self, stop: threading.Event) -> NodeResult:
        """Refuse a live run id, wait for the controller, publish the states, collect the answers."""
        run = self.run
        taken = self.refuse_if_taken(run, NodeName.PLANT, lambda other: f"run {run} has a live plant (instance "
                                     f"{other}): a replay never takes over a live run; pick another --run")
        if taken is not None:
            return taken
        self.declare_alive(run)
        states = self.states
        if self.wait:
            where = self.bus.describe() if self.bus is not None else "its session"
            print(f"pide replay: {len(states)} states of {self.rec.path} as run {run}; waiting up to "
                  f"{self.wait_timeout_s} s for {', '.join(self.wait)}. Attach one with: pide controller --run {run} "
                  f"--exit-on-end" + (self.bus.join_hint() if self.bus is not None else "")
                  + f" (this replay: {where})", file=sys.stderr, flush=True)
            missing = self.wait_for(run, self.wait, self.wait_timeout_s, stop)
            if missing:
                return NodeResult(NodeStatus.TIMEOUT, f"node(s) {sorted(missing)} not alive on "
                                  f"{keys.alive_all(run)} after {self.wait_timeout_s} s")
        self.put(keys.meta(run), self.meta_payload)
        rec_pub = {r.sequence: r.publish_time for r in self.rec.of_kind("state")}
        sent: dict[int, int] = {}      # seq -> our send time (monotonic ns), which an answer to it echoes
        t_start = self.clock()
        first_pub = states[0].send_wall_ns or rec_pub.get(states[0].seq, 0)
        for i, st in enumerate(states):
            if stop.is_set():
                break
            if self.rate == "original":
                target = t_start + ((st.send_wall_ns or rec_pub.get(st.seq, first_pub)) - first_pub)
            elif self.rate == "max":
                target = 0
            else:
                target = t_start + int(i / float(self.rate) * 1e9)
            now = self.clock()
            if target > now:
                self.clocks.sleep((target - now) / 1e9)
            t_send = self.clock()
            sent[st.seq] = t_send
            self.put(keys.state(run), schema.encode_state(
                run, st.seq, st.t, st.tau, st.x, st.delay, u_applied=st.u_applied, last_rtt_ns=st.last_rtt_ns,
                final=(i == len(states) - 1), send_mono_ns=t_send, send_wall_ns=self.wall_ns()))
        wall = (self.clock() - t_start) / 1e9
        expected = len(states) - 1  # the last one is flagged final and not answered
        got: dict[int, float] = {}
        bad = foreign = 0
        deadline = self.clock() + int(self.answer_timeout_s * 1e9)
        while self.clock() < deadline and len(got) < expected and not stop.is_set():
            try:
                payload = self.answers.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                c = schema.decode_control(payload, run_id=run)
            except schema.SchemaError as exc:
                bad += 1
                self.note(run, LogLevel.WARNING, "rejected_control", f"answer ignored: {exc}", reason=exc.reason)
                continue
            if sent.get(c.seq) != c.state_send_mono_ns:
                foreign += 1        # not an answer to a state this replay sent
                continue
            got[c.seq] = c.u
        self.end(run, NodeStatus.OK, steps=len(states) - 1, stats={"replay_of": self.rec.path, "rate": self.rate},
                 final_x_norm=0.0)
        time.sleep(0.1)
        recorded = {c.seq: c.u for c in self.rec.controls()}
        out = {"mcap": self.rec.path, "mode": "bus", "run": run, "rate": self.rate, "states_sent": len(sent),
               "answers_expected": expected, "answered": len(got), "bad_answers": bad,
               "answers_to_other_states": foreign, "send_wall_s": wall,
               "vs_recorded": control_difference(got, recorded),
               "file_complete": self.rec.complete, "file_error": self.rec.error}
        if self.human:
            _print_human(out, self.rec, offline_mode=False)
        return NodeResult(NodeStatus.STOPPED if stop.is_set() else NodeStatus.OK, "", out)


def _num(v, fmt: str = "{:.4g}") -> str:
    return "-" if v is None else fmt.format(v)


def _print_human(out: dict, log, offline_mode: bool) -> None:
    if not out["file_complete"]:
        print(f"pide replay: {log.path}: {out['file_error']}; replayed what was readable", file=sys.stderr)
    v = out["vs_recorded"]
    head = (f"offline {out['backend']} on {out['states']} states" if offline_mode
            else f"bus replay as run {out['run']} ({out['rate']}): {out['answered']}/{out['answers_expected']} "
                 f"answered")
    if v["compared"]:
        print(f"{head}; vs recorded U: {v['compared']} compared, max |dU| = {_num(v['max_abs_diff'])}, "
              f"rms = {_num(v['rms_diff'])}")
    else:
        print(f"{head}; no recorded U to compare with")
    for sb, d in out.get("vs_shadow", {}).items():
        print(f"  vs recorded shadow {sb}: max |dU| = {_num(d['max_abs_diff'])}, rms = {_num(d['rms_diff'])}")


def prepare_replay(mcap: str, *, run: str | None = None, rate: str = "original", wait_for: str = "controller",
                   wait_timeout_s: float = DEFAULT_WAIT_TIMEOUT_S,
                   answer_timeout_s: float = DEFAULT_ANSWER_TIMEOUT_S) -> tuple[RunLog, str, list[str]]:
    """Check a bus replay's options and read its recording (before any session opens).

    Parameters
    ----------
    mcap : str
        The recorded run.
    run : str, optional
        Run id of the replay (default: ``<original>-replay``).
    rate : str
        ``"original"`` timing, ``"max"``, or a rate in Hz.
    wait_for : str
        Comma-separated nodes to wait for before publishing, ``""`` for none.
    wait_timeout_s, answer_timeout_s : float
        How long to wait for the ``wait_for`` nodes, and for the last answers after the last state [s].

    Returns
    -------
    tuple
        The recording, the replay's run id and the nodes to wait for.

    Raises
    ------
    pide.errors.InputError
        The option that is wrong, or a recording without what a replay needs.
    """
    for flag, v in (("--wait-timeout", wait_timeout_s), ("--answer-timeout", answer_timeout_s)):
        if not (v >= 0 and math.isfinite(v)):     # NaN would wait for ever (every comparison with it is false)
            raise InputError(f"{flag} must be a finite number of seconds >= 0, got {v}")
    log = read_run(mcap)
    _, meta = _readable(log)
    replay_run = keys.check_run(run or f"{meta.run_id}-replay")
    if rate not in ("original", "max"):
        try:
            hz = float(rate)
        except ValueError:
            raise InputError(f"--rate must be 'original', 'max' or a number of Hz, got {rate!r}") from None
        if not hz > 0:
            raise InputError(f"--rate must be > 0 Hz, got {hz}")
    wait = [keys.check_chunk(w.strip(), "node name") for w in wait_for.split(",") if w.strip()]
    return log, replay_run, wait


def replay_offline(mcap: str, backend: str, checkpoint: str | None = None, *, as_json: bool = False) -> int:
    """``pide replay --offline``: evaluate ``backend`` on the recorded states and print the comparison.

    Returns
    -------
    int
        The exit status: 0, or 2 with one line on stderr when the file or the backend is unusable.
    """
    try:
        log = read_run(mcap)
        out = offline(log, backend, checkpoint)
    except (PideError, ValueError, OSError) as exc:
        print(f"pide replay: {exc}", file=sys.stderr)
        return 2
    if as_json:
        print(json_dumps(out, sort_keys=True))
    else:
        _print_human(out, log, offline_mode=True)
    return 0
