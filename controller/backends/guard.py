"""Runtime assurance for a learned law (the simplex pattern): the learned law in charge, the exact law as
the verified fallback, monitors that switch between them. Pure NumPy.

``make_backend("deeponet", guard="exact", control_period=0.005)`` wraps the learned backend. Each
control step the guard answers with the learned ``U`` while every monitor holds:

envelope
    the delay the learned law sees lies in the envelope its checkpoint was trained on
    (:class:`controller.learned.Envelope`: class, range of the samples and of ``tau(1)``,
    roughness — so a noisy delay fed to a clean-trained model leaves it);
control
    the learned ``U`` is finite, ``|U| <= bound_factor * S`` and ``|U - U_prev| <= jump_factor * S``,
    where ``S = G_x max|x| + G_u max|u|`` bounds the exact law's ``|U|`` on the envelope
    (``G`` are the largest gain norms over the training delays, recorded in the checkpoint);
decay
    the closed loop decays as the theory says it must: under the exact law the target system
    settles in finite time ``1 + max tau``, so over every window of that length the state's RMS size
    ``m = (mean x^2 + mean u^2)^(1/2)`` must fall to ``decay_factor`` of its value at the window's
    start, unless it is already below ``settled_frac`` of the largest size since the monitor
    started; and it must never grow past ``growth_bound`` times its size at that start.

When one fails the guard switches to the exact law (one kernel solve for the delay, then cached;
a delay the exact law refuses is first made admissible by :func:`controller.delay_rules.admissible_tau`, or,
when the learned backend has the delay filter on (``tau_noise``), the fallback gets the same filter)
and queues a ``guard_switch`` event with the reason. It switches back (``guard_return``) with
hysteresis: after at least the dwell time on the exact law, and only once the envelope holds and
the learned ``U``, evaluated alongside, agrees with the exact one to ``return_tol * S`` for
``return_window`` seconds in a row; the dwell doubles after every decay failure, so a learned law
that cannot stabilise the loop is not handed it back and forth. Telemetry counts the steps
answered by each law (``steps_by_law``) and the exact law's solves.

``control`` drives loop 0; ``control_batch`` drives one independent loop per row (a fleet), each
with its own monitors.

The delay state may be the grid ``u`` or an outlet history (:class:`pide.delay_state.OutletHistory`).
With a history the exact fallback answers with the history law (its weights on ``y``), the learned
backend is given the history as it came, and the monitors (``m``, ``S``) read
``u = history_to_grid(history)``, the one rule by which a grid backend reads a history, so that their
thresholds mean the same on either state. A measured delay longer than the history (noise on a delay near
its maximum) is not refused here: lags beyond the history's span read its oldest sample, in the monitors and
in the fallback alike, so the guard keeps answering.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import cast

import numpy as np

from controller.backends.base import BackendBase, BackendCapabilities, BackendTelemetry, check_batch, check_state
from controller.backends.exact import ExactBackend
from controller.delay_rules import admissible_tau, sanitize_tau
from controller.learned import Envelope
from pide.delay_state import OutletHistory, as_grid


@dataclass(frozen=True)
class GuardConfig:
    """Thresholds of the monitors (module docstring); times in seconds.

    Defaults from the exact law's own closed loops (16 validation pairs on the three plants, measured):
    ``|U| / S <= 0.44``, ``|U_k - U_{k-1}| / S <= 0.033``; over a settling window the state size falls
    at least to 0.88 of its value while above 1 % of its peak (upwind plants; the discretised loop does
    not settle exactly); it grows to at most 5.8x its start on the upwind plants.

    Attributes
    ----------
    control_period : float
        Time between control steps.
    envelope_margin : float
        Fractional widening of the training envelope's ranges.
    bound_factor, jump_factor : float
        ``|U| <= bound_factor S``, ``|U_k - U_{k-1}| <= jump_factor S``.
    decay_factor : float
        Required fall of ``m`` over one settling window ``1 + max tau``.
    settled_frac : float
        Below this fraction of the largest ``m`` since the monitor started, the loop counts as settled.
    growth_bound : float
        ``m`` may never exceed this multiple of its value when the monitor started.
    dwell : float or None
        Least time on the exact law before a return (default: one settling window).
    return_tol : float
        Agreement ``|U_learned - U_exact| <= return_tol S`` required to return.
    return_window : float
        How long that agreement must hold, seconds.
    """

    control_period: float
    envelope_margin: float = 0.05
    bound_factor: float = 1.0
    jump_factor: float = 0.2
    decay_factor: float = 0.95
    settled_frac: float = 0.01
    growth_bound: float = 20.0
    dwell: float | None = None
    return_tol: float = 0.02
    return_window: float = 0.5

    def __post_init__(self):
        if not (isinstance(self.control_period, (int, float)) and math.isfinite(self.control_period)
                and self.control_period > 0):
            raise ValueError(f"guard: control_period must be a positive number of seconds, got {self.control_period!r}")


class _Loop:
    """Monitor state of one closed loop."""

    def __init__(self, learned_name: str):
        self.law = learned_name
        self.k = 0
        self.prev_U: float | None = None
        self.sizes: deque = deque()
        self.start_size: float | None = None
        self.peak = 0.0
        self.since_switch = 0
        self.agree = 0
        self.dwell_scale = 1.0
        self.steps: dict[str, int] = {}

    def restart_monitor(self) -> None:
        self.sizes.clear()
        self.start_size = None
        self.peak = 0.0


class GuardedBackend(BackendBase):
    """A learned backend under runtime assurance; see the module docstring.

    Parameters
    ----------
    learned : Backend
        The learned backend (its ``checkpoint`` must record an envelope).
    config : GuardConfig
    exact : ExactBackend, optional
        The fallback (default: the exact law on the same grid and plant).
    envelope : Envelope, optional
        Default: the learned checkpoint's.
    """

    capabilities = BackendCapabilities(caches_gains=False, per_run_state=True, warm_up=False, batched=True,
                                       reports_solves=True)

    def __init__(self, learned, config: GuardConfig, exact: ExactBackend | None = None,
                 envelope: Envelope | None = None):
        self.learned = learned
        self.config = config
        self.n = learned.n
        self.name = f"{learned.name}+guard"
        env = envelope if envelope is not None else getattr(getattr(learned, "checkpoint", None), "envelope", None)
        if env is None:
            raise ValueError(f"guard: backend {learned.name!r} has no training envelope (retrain it, or pass one)")
        self.envelope = env
        self.exact = exact if exact is not None else ExactBackend(n=self.n)
        self._loops: list[_Loop] = []
        self._tau_cache: dict[bytes, tuple[str | None, np.ndarray, float]] = {}

    # ------------------------------------------------------------------ helpers
    def _loop(self, i: int) -> _Loop:
        while len(self._loops) <= i:
            self._loops.append(_Loop(self.learned.name))
        return self._loops[i]

    def _delay(self, tau: np.ndarray) -> tuple[str | None, np.ndarray, float]:
        """(envelope violation or None, delay for the exact law, settling window 1 + max tau) of ``tau``."""
        key = tau.tobytes()
        hit = self._tau_cache.get(key)
        if hit is None:
            seen = getattr(self.learned, "network_tau", sanitize_tau)
            why = self.envelope.violation(seen(tau), margin=self.config.envelope_margin)
            # a fallback with the delay filter filters the measured samples itself
            exact_tau = tau if self.exact.tau_noise > 0 else admissible_tau(tau)[0]
            hit = (why, exact_tau, 1.0 + float(np.max(exact_tau)))
            if len(self._tau_cache) > 256:
                self._tau_cache.clear()
            self._tau_cache[key] = hit
        return hit

    def _scale(self, x: np.ndarray, u: np.ndarray) -> float:
        return self.envelope.gain_l1_x * float(np.abs(x).max()) + self.envelope.gain_l1_u * float(np.abs(u).max())

    def _decay_violation(self, lp: _Loop, size: float, window: float) -> str | None:
        """Update the loop's size history with ``size``; the decay monitor's reason to fail, or None."""
        cfg = self.config
        w = max(1, int(math.ceil(window / cfg.control_period)))
        if lp.start_size is None:
            lp.start_size = size
        lp.peak = max(lp.peak, size)
        lp.sizes.append(size)
        while len(lp.sizes) > w + 1:
            lp.sizes.popleft()
        if lp.start_size > 0 and size > cfg.growth_bound * lp.start_size:
            return (f"state size {size:.3g} grew past {cfg.growth_bound:g}x its value {lp.start_size:.3g} "
                    f"when the monitor started")
        if len(lp.sizes) == w + 1:
            old = lp.sizes[0]
            if size > cfg.decay_factor * old and size > cfg.settled_frac * lp.peak:
                return (f"state size fell only from {old:.3g} to {size:.3g} over one settling window "
                        f"1 + max tau = {window:.3g} s (required factor {cfg.decay_factor:g})")
        return None

    def _switch(self, lp: _Loop, to: str, reason: str, row: int, kind: str) -> None:
        t = lp.k * self.config.control_period
        where = f" (loop {row})" if len(self._loops) > 1 else ""
        self.emit(kind, f"t = {t:.4g} s{where}: {lp.law} -> {to}: {reason}", value=t)
        lp.law = to
        lp.since_switch = 0
        lp.agree = 0

    def _exact(self, exact_tau: np.ndarray, x: np.ndarray, u: np.ndarray, history: OutletHistory | None) -> float:
        """The fallback's U: the history law when the state has a history, else the grid law."""
        if history is None:
            return self.exact.gains(exact_tau).control(x, u)
        # one loop's history (y of shape (H,)): its t is a scalar
        t = cast(float | None, history.t)
        return self.exact.history_gains(exact_tau, history.dt, history.length).control(x, history.y, t)

    # ------------------------------------------------------------------ one step of one loop
    def _step(self, row: int, tau, x, u, U_learned: float | None, learned_fn,
              history: OutletHistory | None = None) -> float:
        """One control step of loop ``row``; ``u`` is the grid (read from ``history`` by the one rule if given)."""
        cfg = self.config
        lp = self._loop(row)
        why_env, exact_tau, window = self._delay(tau)
        size = float(math.sqrt(np.mean(x * x) + np.mean(u * u)))
        S = self._scale(x, u)
        decay_why = self._decay_violation(lp, size, window)
        learned = self.learned.name
        if lp.law == learned:
            reason = why_env
            if reason is None:
                Ul = U_learned if U_learned is not None else learned_fn()
                if not math.isfinite(Ul):
                    reason = f"learned U = {Ul} is not finite"
                elif abs(Ul) > cfg.bound_factor * S + 1e-300:
                    reason = f"|U| = {abs(Ul):.3g} exceeds the bound {cfg.bound_factor * S:.3g} for this state"
                elif lp.prev_U is not None and abs(Ul - lp.prev_U) > cfg.jump_factor * S + 1e-300:
                    reason = (f"U jumped by {abs(Ul - lp.prev_U):.3g} in one step "
                              f"(bound {cfg.jump_factor * S:.3g} for this state)")
                elif decay_why is not None:
                    reason = decay_why
                    lp.dwell_scale *= 2.0
            if reason is None:
                U, answered = Ul, learned
            else:
                self._switch(lp, "exact", reason, row, "guard_switch")
                lp.restart_monitor()
                U, answered = self._exact(exact_tau, x, u, history), "exact"
        else:
            U, answered = self._exact(exact_tau, x, u, history), "exact"
            lp.since_switch += 1
            dwell = (cfg.dwell if cfg.dwell is not None else window) * lp.dwell_scale
            if lp.since_switch * cfg.control_period >= dwell and why_env is None and decay_why is None:
                Ul = U_learned if U_learned is not None else learned_fn()
                ok = math.isfinite(Ul) and abs(Ul - U) <= cfg.return_tol * S
                lp.agree = lp.agree + 1 if ok else 0
                if lp.agree * cfg.control_period >= cfg.return_window:
                    self._switch(lp, learned, f"monitors held for {lp.since_switch * cfg.control_period:.3g} s and "
                                 f"learned U agreed with the exact law to {cfg.return_tol:g} S for "
                                 f"{cfg.return_window:g} s", row, "guard_return")
                    lp.restart_monitor()
        lp.prev_U = U
        lp.steps[answered] = lp.steps.get(answered, 0) + 1
        lp.k += 1
        return float(U)

    def _wants_learned(self, lp: _Loop, window_hint: float | None = None) -> bool:
        return lp.law == self.learned.name or lp.since_switch * self.config.control_period >= (
            (self.config.dwell if self.config.dwell is not None else (window_hint or 0.0)) * lp.dwell_scale)

    # ------------------------------------------------------------------ protocol
    def control(self, tau, x, u) -> float:
        """U for loop 0 (module docstring); ``u`` the grid or an outlet history of shape (H,)."""
        history = None
        if isinstance(u, OutletHistory):
            history = u
            tau, x, _ = check_state(self.n, tau, x, np.zeros((self.n + 1, self.n + 1)))
            history.validate()
            u = as_grid(history, tau, self.n)
        tau, x, u = check_state(self.n, tau, x, u)
        given = u if history is None else history
        return self._step(0, tau, x, u, None, lambda: _safe(self.learned.control, tau, x, given), history)

    def control_batch(self, tau, x, u) -> np.ndarray:
        """U for B independent loops, one per row, shape (B,); the learned law runs once for the rows that need it.

        ``u`` is the grid (B, n+1, n+1) or an outlet history with ``y`` of shape (B, H).
        """
        hist: OutletHistory | None = None
        if isinstance(u, OutletHistory):
            hist = u
            tau = np.asarray(tau, dtype=float)
            if hist.y.ndim != 2 or tau.ndim != 2 or hist.y.shape[0] != tau.shape[0]:
                raise ValueError(f"batch: expected tau (B, {self.n + 1}) and a history y (B, H), "
                                 f"got {tau.shape}, {hist.y.shape}")
            hist.validate()
            u = as_grid(hist, tau, self.n)
        tau, x, u = check_batch(self.n, tau, x, u)
        B = tau.shape[0]
        ts = None if hist is None or hist.t is None else np.broadcast_to(np.asarray(hist.t, dtype=float), (B,))

        def row_history(rows):
            """The history of some rows, as the learned backend and the fallback are given it."""
            return OutletHistory(hist.y[rows], hist.dt, t=None if ts is None else ts[rows])

        def given(b):
            return u[b] if hist is None else row_history(b)

        need = [b for b in range(B) if self._wants_learned(self._loop(b), self._delay(tau[b])[2])]
        pred: dict[int, float] = {}
        if need:
            try:
                vals = self.learned.control_batch(tau[need], x[need], u[need] if hist is None else row_history(need))
            except ValueError:
                vals = [_safe(self.learned.control, tau[b], x[b], given(b)) for b in need]
            pred = {b: float(v) for b, v in zip(need, vals, strict=True)}
        out = np.empty(B)
        for b in range(B):
            out[b] = self._step(b, tau[b], x[b], u[b], pred.get(b),
                                lambda b=b: _safe(self.learned.control, tau[b], x[b], given(b)),
                                None if hist is None else row_history(b))
        return out

    def telemetry(self) -> BackendTelemetry:
        """Steps answered by each law (summed over loops) and the exact law's solves."""
        steps: dict[str, int] = {}
        for lp in self._loops:
            for k, v in lp.steps.items():
                steps[k] = steps.get(k, 0) + v
        t = self.exact.telemetry()
        return BackendTelemetry(solves=t.solves, last_solve_s=t.last_solve_s, steps_by_law=steps)

    def law(self, row: int = 0) -> str:
        """The law in charge of loop ``row`` now."""
        return self._loop(row).law

    def reset(self) -> None:
        """Forget every loop (a new run starts on the learned law)."""
        self._loops.clear()


def _safe(fn, *args) -> float:
    """``fn(*args)``, with a failure of the learned law reported as NaN (the guard then switches)."""
    try:
        return float(fn(*args))
    except (ValueError, FloatingPointError, RuntimeError):
        return float("nan")


def guard_options(options: dict) -> tuple[dict, dict]:
    """Split ``make_backend`` options into (learned backend options, :class:`GuardConfig` fields)."""
    fields = set(GuardConfig.__dataclass_fields__)
    gopts = {k: options[k] for k in list(options) if k in fields or k.startswith("guard_")}
    rest = {k: v for k, v in options.items() if k not in gopts}
    cfg = {k.removeprefix("guard_"): v for k, v in gopts.items()}
    unknown = set(cfg) - fields
    if unknown:
        raise TypeError(f"guard: unknown option(s) {sorted(unknown)}; known: {sorted(fields)}")
    return rest, cfg


def wrap(learned, exact_options: dict, **config) -> GuardedBackend:
    """Guard ``learned`` with the exact law built from ``exact_options`` (``n``, ``c``, ``f``)."""
    if "control_period" not in config:
        raise TypeError("guard: the option control_period (seconds between control steps) is required")
    cfg = GuardConfig(**config)
    exact = ExactBackend(n=learned.n, **{k: v for k, v in exact_options.items() if k in ("c", "f", "tau_noise")})
    return GuardedBackend(learned, cfg, exact=exact)


__all__ = ["GuardConfig", "GuardedBackend", "guard_options", "wrap", "asdict"]
