"""``pide controller``: answers each plant state with U(t) over Zenoh.

Subscribes to ``pide/<run>/state`` keeping only the newest state (a one-slot mailbox: a
state that arrives while the previous one is still being computed replaces it, and the
replaced one is counted as skipped), computes ``U = backend.control(tau, x, u)`` and
publishes a ``Control`` answering that seq on ``pide/<run>/control``. With ``--shadow B``
it also computes backend B on the same input, after publishing the applied U, and
publishes it on ``pide/<run>/shadow/<B>`` (never applied by the plant).

The backend is built for the grid of the run's ``RunMeta`` (received on
``pide/<run>/meta`` or fetched from the plant's queryable), with the same options as
``pide simulate``. Gains are cached per tau by the backend; the first state with a new
tau is timed as a gain solve, logged as a ``gains`` event and reported in
``Control.gain_solve_ns``.

Malformed input (not a State, other schema version or run, wrong sizes, NaN) and
out-of-domain input (tau not in D: the backend's ``ValueError``) are rejected with a
logged ``rejected_state`` event naming the reason; nothing is published for that state.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import sys
import threading
import time

import numpy as np

from controller.options import backend_options
from services import keys, runtime, schema
from services.metrics import hist_stats, new_histogram
from services.session import add_session_args, open_session, options_from_args

NODE = "controller"


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the controller's options."""
    parser.add_argument("--backend", default="exact", help="backend applied (exact, zero, deeponet, gain-operator)")
    parser.add_argument("--shadow", default=os.environ.get("PIDE_SHADOW") or None,
                        help="second backend computed on the same input, published on pide/<run>/shadow/<name> "
                             "and never applied (env PIDE_SHADOW)")
    parser.add_argument("--checkpoint", help="checkpoint for a learned --backend")
    parser.add_argument("--shadow-checkpoint", help="checkpoint for a learned --shadow backend")
    parser.add_argument("--kernel-n", type=int, help="exact backend: grid on which the kernel is solved (default n)")
    parser.add_argument("--run", default="default", help="run id (key prefix pide/<run>/)")
    parser.add_argument("--exit-on-end", action="store_true", help="exit when the plant ends the run")
    parser.add_argument("--meta-timeout", type=float, default=5.0, help="seconds to wait for the run metadata")
    add_session_args(parser)


class ControllerNode:
    """The controller loop on a :class:`services.runtime.Bus`.

    Parameters
    ----------
    bus : services.runtime.Bus
    backend : str
        Applied backend name.
    shadow : str or None
        Shadow backend name.
    checkpoint, shadow_checkpoint : str or None
        Checkpoints of learned backends.
    kernel_n : int or None
        Exact backend's kernel grid.
    meta_timeout : float
        Seconds to wait for RunMeta before rejecting states.
    """

    MAX_EVENTS_PER_KIND = 20

    def __init__(self, bus, backend: str = "exact", shadow: str | None = None, checkpoint: str | None = None,
                 shadow_checkpoint: str | None = None, kernel_n: int | None = None, meta_timeout: float = 5.0):
        from controller.backends import available

        for nm, what in ((backend, "--backend"), (shadow, "--shadow")):
            if nm is not None and nm not in available():
                raise ValueError(f"{what} {nm!r}: unknown backend; available: {', '.join(available())}")
            if nm is not None:
                keys.check_chunk(nm, "backend name")
        if shadow is not None and shadow == backend:
            raise ValueError(f"--shadow {shadow!r} is the same backend as --backend")
        self.bus = bus
        self.backend_name, self.shadow_name = backend, shadow
        self.checkpoint, self.shadow_checkpoint, self.kernel_n = checkpoint, shadow_checkpoint, kernel_n
        self.meta_timeout = meta_timeout
        self.meta: schema.MetaData | None = None
        self.backends: dict[str, object] = {}
        # newest-state-only mailbox: the loop drains it and keeps the last state (C-level queue: fast wake-up)
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._handle_lock = threading.Lock()
        self.inline = False  # set by prepare() for lockstep runs
        self.ended = threading.Event()
        self.received = 0
        self.skipped = 0
        self.answered = 0
        self.shadowed = 0
        self.rejected = 0
        self.gain_solves: list[dict] = []
        self.event_counts: dict[str, int] = {}
        self.compute = {}
        self._last_tau: dict[str, bytes] = {}
        self._subs = []

    # ------------------------------------------------------------------ wiring
    def start(self) -> None:
        """Declare the subscriptions and publishers, then the liveliness token."""
        import zenoh

        run = self.bus.run

        def on_state(smp):
            item = (smp.payload.to_bytes(), time.monotonic_ns())
            if self.inline:
                # lockstep: the plant has one state outstanding, so newest-only holds trivially and the
                # state is answered right on the Zenoh thread (no hand-off to the loop thread)
                self.received += 1
                try:
                    with self._handle_lock:
                        self.handle(*item)
                except Exception as exc:  # never let an exception escape into Zenoh
                    self.bus.log.error(f"state handling failed: {exc!r}")
                return
            self._inbox.put(item)

        def on_meta(smp):
            try:
                m = schema.decode_meta(smp.payload.to_bytes(), run_id=run)
            except schema.SchemaError as exc:
                self.bus.log.warning(f"ignored run metadata: {exc}")
                return
            if self.meta is None:
                self.meta = m

        def on_end(smp):
            self.ended.set()
            self._inbox.put(None)  # wake the loop

        s = self.bus.session
        cb = zenoh.handlers.Callback
        self._subs.append(s.declare_subscriber(keys.state(run), cb(on_state, indirect=False)))
        self._subs.append(s.declare_subscriber(keys.meta(run), cb(on_meta, indirect=False)))
        self._subs.append(s.declare_subscriber(keys.end(run, "plant"), cb(on_end, indirect=False)))
        self.bus.publisher(keys.control(run))
        if self.shadow_name:
            self.bus.publisher(keys.shadow(run, self.shadow_name))

    def prepare(self, stop=None) -> bool:
        """Get the run metadata (from the plant), build and warm the backends, then declare the liveliness
        token ``pide/<run>/alive/controller`` (a plant waits for it). Returns False if stopped first."""
        from pide.scenario import Scenario

        while self.meta is None:
            if (stop is not None and stop.is_set()) or self.ended.is_set():
                return False
            self._fetch_meta()
        self._build_backends(self.meta)
        try:
            sc = Scenario.from_dict(self.meta.scenario)
            tau = sc.tau_samples()
            for name, b in self.backends.items():
                t0 = time.perf_counter()
                b.control(tau, np.zeros(self.meta.n + 1), np.zeros((self.meta.n + 1, self.meta.n + 1)))
                self.gain_solves.append({"backend": name, "seq": -1, "solve_s": time.perf_counter() - t0})
                self._last_tau[name] = np.ascontiguousarray(tau, dtype=np.float64).tobytes()
                self.bus.log.info(f"backend {name}: gains for the scenario's tau ready in "
                                  f"{time.perf_counter() - t0:.3f} s")
        except ValueError as exc:  # tau of the scenario not in D: states will be rejected with the reason
            self._event("warning", "rejected_state", f"cannot prepare gains for the scenario's tau: {exc}")
        self.inline = self.meta.mode == "lockstep"
        self.bus.declare_alive()
        return True

    def _event(self, level: str, kind: str, text: str, seq: int = 0, value: float = 0.0) -> None:
        c = self.event_counts.get(kind, 0)
        self.event_counts[kind] = c + 1
        if c < self.MAX_EVENTS_PER_KIND:
            self.bus.event(level, kind, text, seq=seq, value=value)
        elif c == self.MAX_EVENTS_PER_KIND:
            self.bus.event(level, kind, f"more '{kind}' events suppressed (all are counted in the summary)", seq=seq)

    # ------------------------------------------------------------------ metadata and backends
    def _fetch_meta(self) -> schema.MetaData | None:
        if self.meta is not None:
            return self.meta
        deadline = time.monotonic() + self.meta_timeout
        while self.meta is None and time.monotonic() < deadline:
            for reply in self.bus.session.get(keys.meta(self.bus.run), timeout=min(0.5, self.meta_timeout)):
                if reply.ok is not None and self.meta is None:
                    try:
                        self.meta = schema.decode_meta(reply.ok.payload.to_bytes(), run_id=self.bus.run)
                    except schema.SchemaError as exc:
                        self.bus.log.warning(f"ignored run metadata reply: {exc}")
            if self.meta is None:
                time.sleep(0.05)
        return self.meta

    def _build_backends(self, meta: schema.MetaData) -> None:
        from controller.backends import make_backend
        from pide.scenario import Scenario

        sc = Scenario.from_dict(meta.scenario)
        if sc.n != meta.n:
            raise ValueError(f"run metadata: scenario grid n = {sc.n} but RunMeta.n = {meta.n}")
        for name, ckpt in ((self.backend_name, self.checkpoint), (self.shadow_name, self.shadow_checkpoint)):
            if name is None:
                continue
            opts = backend_options(name, sc, ckpt, self.kernel_n if name == self.backend_name else None)
            t0 = time.perf_counter()
            self.backends[name] = make_backend(name, **opts)
            self.bus.log.info(f"backend {name} for n = {meta.n} built in {time.perf_counter() - t0:.3f} s")
            self.compute[name] = new_histogram()

    def _control(self, name: str, st: schema.StateData) -> tuple[float, int, int]:
        """``(U, compute_ns, gain_solve_ns)``; raises ValueError with the backend's reason."""
        b = self.backends[name]
        tau_key = st.tau.tobytes()
        new_tau = self._last_tau.get(name) != tau_key
        solves_before = getattr(b, "solves", None)
        t0 = time.perf_counter_ns()
        U = float(b.control(st.tau, st.x, st.u))
        dt = time.perf_counter_ns() - t0
        solved = (getattr(b, "solves", None) != solves_before) if solves_before is not None else new_tau
        self._last_tau[name] = tau_key
        gain_ns = 0
        if solved:
            gain_ns = int(getattr(b, "last_solve_s", dt / 1e9) * 1e9) if solves_before is not None else dt
            self.gain_solves.append({"backend": name, "seq": st.seq, "solve_s": gain_ns / 1e9})
            self._event("info", "gains", f"backend {name}: gains for a new tau solved in {gain_ns / 1e6:.2f} ms "
                                         f"(seq {st.seq})", seq=st.seq, value=gain_ns / 1e9)
        else:
            self.compute[name].record_value(max(1, dt))
        return U, dt, gain_ns

    # ------------------------------------------------------------------ loop
    def handle(self, payload: bytes, t_recv: int) -> None:
        """Validate one state, compute and publish its control(s); reject with a logged reason."""
        run = self.bus.run
        try:
            st = schema.decode_state(payload, run_id=run, n=self.meta.n if self.meta is not None else None)
        except schema.SchemaError as exc:
            self.rejected += 1
            self._event("warning", "rejected_state", f"state rejected: {exc}")
            return
        if st.final:
            return
        if not self.backends:
            meta = self._fetch_meta()
            if meta is None:
                self.rejected += 1
                self._event("warning", "rejected_state",
                            f"state seq {st.seq} rejected: no run metadata on {keys.meta(run)} "
                            f"within {self.meta_timeout} s", seq=st.seq)
                return
            if st.n != meta.n:
                self.rejected += 1
                self._event("warning", "rejected_state",
                            f"state seq {st.seq} rejected: n = {st.n} but the run metadata says n = {meta.n}",
                            seq=st.seq)
                return
            self._build_backends(meta)
        try:
            U, dt, gain_ns = self._control(self.backend_name, st)
        except ValueError as exc:
            self.rejected += 1
            self._event("warning", "rejected_state",
                        f"state seq {st.seq} rejected by backend {self.backend_name}: {exc}", seq=st.seq)
            return
        if not math.isfinite(U):
            self.rejected += 1
            self._event("error", "rejected_state",
                        f"backend {self.backend_name} returned non-finite U = {U} for seq {st.seq}; not published",
                        seq=st.seq)
            return
        self.bus.put(keys.control(run), schema.encode_control(
            run, st.seq, U, self.backend_name, compute_ns=dt, state_send_mono_ns=st.send_mono_ns,
            state_recv_mono_ns=t_recv, t=st.t, gain_solve_ns=gain_ns))
        self.answered += 1
        if self.shadow_name:
            try:
                Us, dts, gns = self._control(self.shadow_name, st)
            except ValueError as exc:
                self._event("warning", "rejected_state",
                            f"state seq {st.seq} rejected by shadow backend {self.shadow_name}: {exc}", seq=st.seq)
                return
            if not math.isfinite(Us):
                self._event("warning", "rejected_state",
                            f"shadow backend {self.shadow_name} returned non-finite U for seq {st.seq}", seq=st.seq)
                return
            self.bus.put(keys.shadow(run, self.shadow_name), schema.encode_control(
                run, st.seq, Us, self.shadow_name, compute_ns=dts, state_send_mono_ns=st.send_mono_ns,
                state_recv_mono_ns=t_recv, t=st.t, shadow=True, gain_solve_ns=gns))
            self.shadowed += 1

    def _next_state(self, timeout: float):
        """The newest queued state ``(payload, recv_mono_ns)`` (older ones are skipped, counted), or None."""
        try:
            item = self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        newest = None
        while True:
            if item is not None:
                self.received += 1
                if newest is not None:
                    self.skipped += 1
                newest = item
            try:
                item = self._inbox.get_nowait()
            except queue.Empty:
                return newest

    def run(self, stop=None, exit_on_end: bool = True) -> dict:
        """Prepare, then serve states until the run ends (``exit_on_end``) or ``stop`` is set; return the summary."""
        status = "ok"
        if not self.backends and not self.prepare(stop):
            status = "stopped before the run metadata arrived"
        while status == "ok":
            item = self._next_state(timeout=0.1)
            if item is not None:
                with self._handle_lock:
                    self.handle(*item)
                continue
            if stop is not None and stop.is_set():
                status = "stopped (signal)"
                break
            if exit_on_end and self.ended.is_set():
                break
        stats = {
            "backend": self.backend_name, "shadow": self.shadow_name, "received": self.received,
            "skipped": self.skipped, "answered": self.answered, "shadowed": self.shadowed, "rejected": self.rejected,
            "gain_solves": self.gain_solves, "compute_us": {k: hist_stats(h) for k, h in self.compute.items()},
            "events": dict(self.event_counts),
        }
        self.bus.end(status, steps=self.answered, stats=stats)
        return {"status": status, "published": dict(self.bus.published), **stats}


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide controller``."""
    log = runtime.setup_logging(NODE)
    try:
        keys.check_chunk(args.run, "run id")
        opts = options_from_args(args)
        bus = runtime.Bus(open_session(opts), args.run, NODE, log)
    except ValueError as exc:
        print(f"pide controller: {exc}", file=sys.stderr)
        return 2
    stop = runtime.stop_event()
    try:
        try:
            node = ControllerNode(bus, args.backend, args.shadow, args.checkpoint, args.shadow_checkpoint,
                                  args.kernel_n, args.meta_timeout)
        except ValueError as exc:
            print(f"pide controller: {exc}", file=sys.stderr)
            return 2
        node.start()
        log.info(f"run {args.run}: backend {args.backend}" + (f", shadow {args.shadow}" if args.shadow else "")
                 + f", listening on {keys.state(args.run)}")
        try:
            summary = node.run(stop, exit_on_end=args.exit_on_end)
        except (ValueError, OSError) as exc:  # e.g. a learned backend without its checkpoint
            msg = f"cannot serve run {args.run} with backend {args.backend}" + \
                  (f" / shadow {args.shadow}" if args.shadow else "") + f": {exc}"
            try:
                node._event("error", "backend_error", msg)
                bus.end(f"error: {msg}")
            except Exception:
                pass
            print(f"pide controller: {msg}", file=sys.stderr)
            return 2
        time.sleep(0.1)
    finally:
        bus.close()
    log.info(f"run {args.run} {summary['status']}: answered {summary['answered']} states "
             f"(received {summary['received']}, skipped {summary['skipped']}, rejected {summary['rejected']})")
    print(json.dumps(summary, sort_keys=True, default=float), flush=True)
    return 0
