"""The exact backstepping law, with gain arrays cached per delay profile.

The delay state is either the grid ``u`` (shape (n+1, n+1)), answered with the grid gains
``U = w_x @ x + <W_u, u>`` (:mod:`controller.gains`), or an outlet history
(:class:`pide.delay_state.OutletHistory`), answered with the history weights ``U = w_x @ x + w_h @ y``
(:mod:`controller.history_gains`), cached per (tau, dt, H).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import cast

import numpy as np

from controller.backends.base import BackendBase, BackendCapabilities, BackendTelemetry, check_batch, check_state
from controller.backstepping import Kernel, solve_kernel
from controller.delay_rules import filtered_profile
from controller.gains import Gains, build_gains
from controller.history_gains import HistoryGains, build_history_gains
from pide.delay import DelayProfile
from pide.delay_state import OutletHistory

#: the history weights' cache key: (tau's float64 bytes, spacing dt [time units], length H)
HistoryKey = tuple[bytes, float, int]


class ExactBackend(BackendBase):
    """The sampled exact law, gains built once per tau (and per history spacing and length).

    Parameters
    ----------
    n : int
        Published grid cells.
    c, f : callable, optional
        Plant coefficients (default the paper's).
    kernel_n : int, optional
        Grid on which the kernel is solved (default ``n``).
    cache_size : int
        Number of delay profiles whose gains are kept (least recently used dropped), for each of the
        two forms of the delay state.
    tau_noise : float
        Standard deviation of the noise of the measured delay samples [time units]. With ``tau_noise > 0`` the
        samples pass the delay filter (:func:`controller.delay_rules.filter_tau`: a smoothing spline whose
        residual matches the noise, then the class projection) before the kernel; 0 (default) takes them as they
        are. The filter runs once per new delay (the caches are keyed by the measured samples).

    Attributes
    ----------
    solves : int
        Number of gain builds so far (grid gains and history weights).
    last_solve_s : float
        Wall time of the last gain build (kernel + gains), seconds.
    """

    name = "exact"
    capabilities = BackendCapabilities(caches_gains=True, per_run_state=False, warm_up=True, batched=True,
                                       reports_solves=True, takes_decoded_state=True)

    def __init__(self, n: int = 20, c: Callable | None = None, f: Callable | None = None,
                 kernel_n: int | None = None, cache_size: int = 64, tau_noise: float = 0.0):
        self.n = int(n)
        self.c, self.f = c, f
        self.kernel_n = kernel_n
        if not (math.isfinite(tau_noise) and tau_noise >= 0):
            raise ValueError(f"tau_noise must be a number >= 0 [time units], got {tau_noise!r}")
        self.tau_noise = float(tau_noise)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[bytes, Gains] = OrderedDict()
        self._history_cache: OrderedDict[HistoryKey, HistoryGains] = OrderedDict()
        self._no_grid = np.zeros((self.n + 1, self.n + 1))
        self.solves = 0
        self.last_solve_s = 0.0
        # the grid gains of the delays seen in batches, stacked: row i holds one delay's w_x and W_u (flattened)
        self._slot: dict[bytes, int] = {}
        self._stacked = np.empty((0, self.n + 1 + (self.n + 1) ** 2))

    def _trim(self, cache: OrderedDict) -> None:
        """Drop the least recently used entry of ``cache`` when it holds more than ``cache_size``."""
        if len(cache) > self.cache_size:
            cache.popitem(last=False)

    def profile(self, tau: np.ndarray) -> DelayProfile:
        """The delay profile the law is built for from the measured samples ``tau`` (shape (n+1,)): the samples'
        spline, after the delay filter when ``tau_noise > 0`` (:func:`controller.delay_rules.filtered_profile`).

        The one place where the backend turns samples into a :class:`~pide.delay.DelayProfile`; everything
        below (:meth:`kernel`, the gains, the history weights) takes the profile or its kernel.

        Raises
        ------
        ValueError
            If tau is not in D (the message names the condition and where).
        """
        if self.tau_noise > 0:
            return filtered_profile(tau, sigma=self.tau_noise)
        return DelayProfile.from_samples(tau)

    def kernel(self, prof: DelayProfile) -> Kernel:
        """The kernel of ``prof`` on the kernel grid (``kernel_n``, default ``n``): solved here; a learned backend
        predicts it instead (:mod:`controller.backends.kernel_deeponet`)."""
        return solve_kernel(prof, int(self.kernel_n or self.n), c=self.c, f=self.f)

    def _kernel_of(self, tau: np.ndarray) -> Kernel:
        """The one route from measured samples ``tau`` (shape (n+1,)) to a kernel: :meth:`profile`, then
        :meth:`kernel`."""
        prof = self.profile(tau)
        return self.kernel(prof)

    def gains(self, tau: np.ndarray) -> Gains:
        """Gains for the delay samples ``tau`` (shape (n+1,)), from the cache or freshly built.

        Raises
        ------
        ValueError
            If tau is not in D (the message names the condition and where).
        """
        key = np.ascontiguousarray(tau, dtype=float).tobytes()
        g = self._cache.get(key)
        if g is not None:
            self._cache.move_to_end(key)
            return g
        t0 = time.perf_counter()
        kernel = self._kernel_of(tau)
        g = build_gains(kernel, self.n, c=self.c)
        self.last_solve_s = time.perf_counter() - t0
        self.solves += 1
        self._cache[key] = g
        self._trim(self._cache)
        return g

    def history_gains(self, tau: np.ndarray, dt: float, length: int) -> HistoryGains:
        """History weights for the delay samples ``tau`` (shape (n+1,)) and a history of ``length`` samples
        every ``dt``, from the cache or freshly built (the kernel reused from the grid gains when cached).

        Raises
        ------
        ValueError
            If tau is not in D (the message names the condition and where).
        """
        tau_key = np.ascontiguousarray(tau, dtype=float).tobytes()
        key: HistoryKey = (tau_key, float(dt), int(length))
        g = self._history_cache.get(key)
        if g is not None:
            self._history_cache.move_to_end(key)
            return g
        return self._build_history_gains(tau, tau_key, key, dt, length)

    def _build_history_gains(self, tau, tau_key: bytes, key: HistoryKey, dt: float, length: int) -> HistoryGains:
        t0 = time.perf_counter()
        grid = self._cache.get(tau_key)
        kernel = self._kernel_of(tau) if grid is None else grid.kernel
        g = build_history_gains(kernel, self.n, dt, length, c=self.c)
        self.last_solve_s = time.perf_counter() - t0
        self.solves += 1
        self._history_cache[key] = g
        self._trim(self._history_cache)
        return g

    def _check_history(self, tau, x, history: OutletHistory) -> tuple[np.ndarray, np.ndarray]:
        """``tau`` and ``x`` checked as :func:`check_state` does, the history against the longest delay.

        With the delay filter on (``tau_noise > 0``) a measured delay may reach past the history's span (noise on
        a delay near the span the plant publishes): the history is then not refused for it, and lags beyond the
        span read the oldest sample (:func:`controller.history_gains.build_history_gains`)."""
        tau, x, _ = check_state(self.n, tau, x, self._no_grid)
        history.validate()
        longest = float(tau.max())
        if self.tau_noise == 0 and history.span + 1e-9 * history.dt < longest:
            raise ValueError(f"outlet history: {history.length} samples every {history.dt:g} cover "
                             f"{history.span:.6g}, shorter than the longest delay {longest:.6g}")
        if history.y.ndim != 1:
            raise ValueError(f"outlet history: expected y of shape (H,) for one state, got {history.y.shape}")
        return tau, x

    def _history_control(self, tau, x, history: OutletHistory) -> float:
        """U from a history: the checks of :meth:`_check_history`, with the per-delay ones (spacing, span) done
        once when the weights are built and only shapes and finiteness on every step."""
        tau = np.asarray(tau, dtype=float)
        x = np.asarray(x, dtype=float)
        y = history.y
        n1 = self.n + 1
        if (tau.shape != (n1,) or x.shape != (n1,) or not isinstance(y, np.ndarray) or y.ndim != 1
                or not math.isfinite(tau.sum() + x.sum() + y.sum())):
            tau, x = self._check_history(tau, x, history)  # raises, naming what is wrong
        key: HistoryKey = (tau.tobytes(), history.dt, y.shape[0])
        g = self._history_cache.get(key)
        if g is None:
            tau, x = self._check_history(tau, x, history)
            g = self._build_history_gains(tau, key[0], key, float(history.dt), y.shape[0])
        else:
            self._history_cache.move_to_end(key)
        return g.control(x, y, cast(float | None, history.t))   # one state's history: t is a scalar

    def control(self, tau, x, u) -> float:
        """U for one sampled state; ``u`` the grid or an :class:`~pide.delay_state.OutletHistory` of shape (H,).

        See :class:`~controller.backends.base.Backend`.
        """
        if isinstance(u, OutletHistory):
            return self._history_control(tau, x, u)
        tau, x, u = check_state(self.n, tau, x, u)
        return self.gains(tau).control(x, u)

    def control_decoded(self, state) -> float:
        """U for a decoded State (:class:`services.schema.StateData`, validated by the codec): no second check.

        The grid state's ``xu`` (x and u in one view) meets the stacked weights in one sum; the same U as
        :meth:`control`, bit for bit.
        """
        history = state.history
        if history is not None:
            # shapes and finiteness checked by the codec; the weights' per-delay checks ran when they were built
            y = history.y
            hkey: HistoryKey = (state.tau.tobytes(), history.dt, y.shape[0])
            hg = self._history_cache.get(hkey)
            if hg is None:
                return self._history_control(state.tau, state.x, history)
            self._history_cache.move_to_end(hkey)
            return hg.control(state.x, y, cast(float | None, history.t))
        key = state.tau.tobytes()
        g = self._cache.get(key)
        if g is None:
            g = self.gains(state.tau)
        else:
            self._cache.move_to_end(key)
        return g.control_xu(state.xu)

    def control_batch(self, tau, x, u) -> np.ndarray:
        """U for B states (rows), shape (B,); gains per row's delay from the cache.

        ``u`` is the grid (B, n+1, n+1) or an :class:`~pide.delay_state.OutletHistory` with ``y`` of shape (B, H).
        """
        if isinstance(u, OutletHistory):
            tau = np.asarray(tau, dtype=float)
            x = np.asarray(x, dtype=float)
            y = u.y
            if tau.ndim != 2 or x.ndim != 2 or y.ndim != 2 or not tau.shape[0] == x.shape[0] == y.shape[0]:
                raise ValueError(f"batch: expected tau (B, {self.n + 1}), x (B, {self.n + 1}) and a history y (B, H), "
                                 f"got {tau.shape}, {x.shape}, {y.shape}")
            ts = [None] * tau.shape[0] if u.t is None else np.broadcast_to(np.asarray(u.t, dtype=float), tau.shape[:1])
            return np.array([self._history_control(tau[b], x[b], OutletHistory(y[b], u.dt, t=ts[b]))
                             for b in range(tau.shape[0])])
        tau, x, u = check_batch(self.n, tau, x, u)
        xu = np.concatenate((x, u.reshape(tau.shape[0], -1)), axis=1)
        # one row-wise sum of products for the whole batch, summed exactly as Gains.control sums one state (bit for
        # bit the same U per row)
        return (self._batch_weights(tau) * xu).sum(axis=1)

    def _batch_weights(self, tau: np.ndarray) -> np.ndarray:
        """The weights ``w_xu`` of the delays ``tau`` (B, n+1), shape (B, n+1 + (n+1)^2): one gather of the stacked
        gains, the gains of new delays built and stacked first.

        A batch with more distinct delays than the stack may hold (``cache_size``) takes each row's gains from
        :meth:`gains` instead, one by one.
        """
        keys_ = [row.tobytes() for row in tau]
        new = {k for k in keys_ if k not in self._slot}
        if new:
            if len(set(keys_)) > self.cache_size:
                return np.stack([self.gains(row).w_xu for row in tau])
            if len(self._slot) + len(new) > self.cache_size:
                self._slot.clear()          # start the stack afresh (never in the middle of a batch)
                new = set(keys_)
        rows = np.empty(len(keys_), dtype=np.intp)
        for b, key in enumerate(keys_):
            i = self._slot.get(key)
            if i is None:
                i = self._stack(key, self.gains(tau[b]))
            rows[b] = i
        return self._stacked[rows]

    def _stack(self, key: bytes, g: Gains) -> int:
        """Put ``g`` into the next row of the stack (grown by doubling up to ``cache_size`` rows)."""
        i = len(self._slot)
        if i >= self._stacked.shape[0]:
            grow = min(self.cache_size, max(8, 2 * self._stacked.shape[0]))
            self._stacked = np.concatenate([self._stacked, np.empty((grow - self._stacked.shape[0],
                                                                     self._stacked.shape[1]))])
        self._stacked[i] = g.w_xu
        self._slot[key] = i
        return i

    def telemetry(self) -> BackendTelemetry:
        """Gain builds so far and the wall time of the last one."""
        return BackendTelemetry(solves=self.solves, last_solve_s=self.last_solve_s)


def make(n: int = 20, c=None, f=None, kernel_n: int | None = None, cache_size: int = 64,
         tau_noise: float = 0.0) -> ExactBackend:
    """Factory for the registry."""
    return ExactBackend(n=n, c=c, f=f, kernel_n=kernel_n, cache_size=cache_size, tau_noise=tau_noise)
