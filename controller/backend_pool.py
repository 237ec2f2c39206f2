"""The controller's backends: built per run from its RunMeta, shared where they allow it, warmed before use.

Backends without per-run state are shared between the runs of the same plant coefficients and
options (gains are then cached per tau across a fleet); a guard follows one closed loop and is
built per run. A backend that cannot be built for a run (a checkpoint for another grid) makes
that run unservable, with the reason.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

from controller.backends import make_backend
from controller.backends.base import Backend
from controller.config import ControllerConfig
from controller.options import backend_options
from controller.runs import RunContext
from pide.delay_state import DelayStateKind, OutletHistory
from services import schema
from services.enums import LogLevel, Reason

__all__ = ["BackendPool"]


class BackendPool:
    """Builds, shares and warms the backends of the runs a controller serves.

    Parameters
    ----------
    config : ControllerConfig
        The applied backend, the shadow and their options.
    clock : callable
        Monotonic clock [ns] (build times).
    log : logging.Logger
    note : callable
        ``note(run, level, kind, text, reason=..., always=...)``: an event (a backend error, a warm-up refused).
    solved : callable
        ``solved(backend, seq, seconds, run)``: a gain build of the warm-up.
    compute_lock : lock
        Held while building and warming (backends are not thread-safe; the responder holds it to compute).
    """

    def __init__(self, config: ControllerConfig, clock: Callable[[], int], log: logging.Logger, *,
                 note: Callable[..., bool], solved: Callable[[str, int, float, str], None], compute_lock=None):
        self.config = config
        self.clock = clock
        self.log = log
        self.note = note
        self.solved = solved
        self.compute_lock = compute_lock or threading.Lock()
        self._shared: dict[tuple, Backend] = {}

    def backend(self, name: str, meta: schema.MetaData, applied: bool) -> Backend:
        """Backend ``name`` for the run of ``meta`` (applied, or the shadow): a shared one when it allows it."""
        cfg, sc = self.config, meta.spec
        ckpt = cfg.checkpoint if applied else cfg.shadow_checkpoint
        kernel_n = cfg.kernel_n if applied else None
        guard = cfg.guard if applied else None
        tau_noise = cfg.tau_noise if applied else None
        opts = backend_options(name, sc, ckpt, kernel_n, guard, cache_size=cfg.cache_size, tau_noise=tau_noise)
        key = (name, sc.n, sc.problem.c.text, sc.problem.f.text, ckpt, kernel_n, guard, tau_noise)
        b = self._shared.get(key)
        if b is None:
            t0 = self.clock()
            b = make_backend(name, **opts)
            self.log.info(f"backend {name} for n = {sc.n} built in {(self.clock() - t0) / 1e9:.3f} s")
            if not b.capabilities.per_run_state:   # a guard follows one closed loop: one per run
                self._shared[key] = b
        return b

    def build(self, ctx: RunContext, meta: schema.MetaData) -> None:
        """Build (or share) and warm the run's backends (``meta``: the run's, accepted); a failure makes the run
        unservable, with the reason (``ctx.error``)."""
        cfg = self.config
        try:
            with self.compute_lock:
                for name, applied in ((cfg.backend, True), (cfg.shadow, False)):
                    if name is not None:
                        ctx.backends[name] = self.backend(name, meta, applied)
        except (ValueError, OSError) as exc:  # e.g. a checkpoint for another grid
            ctx.error = (f"cannot serve run {ctx.run} with backend {cfg.backend}"
                         + (f" / shadow {cfg.shadow}" if cfg.shadow else "") + f": {exc}")
            self.note(ctx.run, LogLevel.ERROR, "backend_error", ctx.error, always=True)
            return
        self.warm(ctx, meta)

    def warm(self, ctx: RunContext, meta: schema.MetaData) -> None:
        """Solve the gains of the scenario's tau before the first state (with a zero state of the run's form)."""
        tau = meta.spec.tau_samples()
        n1 = meta.n + 1
        zero = (OutletHistory(np.zeros(meta.history_len), meta.history_dt)
                if meta.delay_state is DelayStateKind.HISTORY else np.zeros((n1, n1)))
        for name, b in ctx.backends.items():
            if not b.capabilities.warm_up:
                continue            # e.g. a guard: not warmed with a made-up state, it keeps the loop's history
            solves = b.telemetry().solves
            t0 = self.clock()
            try:
                with self.compute_lock:
                    b.control(tau, np.zeros(n1), zero)
            except ValueError as exc:  # tau of the scenario not in D: its states will be rejected with the reason
                self.note(ctx.run, LogLevel.WARNING, "rejected_state", f"cannot prepare gains for the scenario's "
                          f"tau: {exc}", reason=Reason.BACKEND_REFUSED)
                continue
            tel = b.telemetry()
            if b.capabilities.reports_solves and tel.solves != solves:
                self.solved(name, -1, tel.last_solve_s or (self.clock() - t0) / 1e9, ctx.run)
