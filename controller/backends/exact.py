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
from typing import cast, overload

import numpy as np

from controller.backends.base import (
    BackendBase,
    BackendCapabilities,
    BackendTelemetry,
    LawSum,
    check_batch,
    check_state,
)
from controller.backstepping import Kernel, solve_kernel
from controller.delay_rules import filtered_profile
from controller.gains import Gains, build_gains
from controller.history_gains import HistoryGains, build_history_gains
from pide.delay import DelayProfile
from pide.delay_state import OutletHistory

#: the history weights' cache key: the delay samples' float64 bytes, the history's spacing dt [time units] and
#: length H (the grid gains are keyed by the bytes alone)
HistoryKey = tuple[bytes, tuple[float, int]]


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

    Notes
    -----
    Every law goes through :meth:`_law`: the cache of its form, or the one build (:meth:`profile`, :meth:`kernel`,
    then the grid gains or the history weights). The grid gains' weights ``w_xu`` are also kept as rows of one
    matrix (a row per cached delay, freed when the delay leaves the cache), so a batch gathers its rows' weights
    in one indexing.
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
        #: the grid gains (keyed by the delay's bytes) and the history weights (key (tau bytes, (dt, H))), LRU each
        self._grid: OrderedDict[bytes, Gains] = OrderedDict()
        self._histories: OrderedDict[HistoryKey, HistoryGains] = OrderedDict()
        self._no_grid = np.zeros((self.n + 1, self.n + 1))
        self.solves = 0
        self.last_solve_s = 0.0
        # the cached grid gains' w_xu as rows of one matrix (grown by doubling up to cache_size + 1 rows), with the
        # row of each cached delay and the rows freed by the delays that left the cache
        self._row: dict[bytes, int] = {}
        self._free: list[int] = []
        self._stacked = np.empty((0, self.n + 1 + (self.n + 1) ** 2))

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

    def gains(self, tau: np.ndarray) -> Gains:
        """Gains for the delay samples ``tau`` (shape (n+1,)), from the cache or freshly built.

        Raises
        ------
        ValueError
            If tau is not in D (the message names the condition and where).
        """
        return self._law(np.ascontiguousarray(tau, dtype=float), None)

    def history_gains(self, tau: np.ndarray, dt: float, length: int) -> HistoryGains:
        """History weights for the delay samples ``tau`` (shape (n+1,)) and a history of ``length`` samples
        every ``dt``, from the cache or freshly built (the kernel reused from the grid gains when cached).

        Raises
        ------
        ValueError
            If tau is not in D (the message names the condition and where).
        """
        return self._law(np.ascontiguousarray(tau, dtype=float), (float(dt), int(length)), short_ok=True)

    @overload
    def _law(self, tau: np.ndarray, spacing: None, short_ok: bool = False) -> Gains: ...

    @overload
    def _law(self, tau: np.ndarray, spacing: tuple[float, int], short_ok: bool = False) -> HistoryGains: ...

    @overload
    def _law(self, tau: np.ndarray, spacing: tuple[float, int] | None,
             short_ok: bool = False) -> Gains | HistoryGains: ...

    def _law(self, tau: np.ndarray, spacing: tuple[float, int] | None, short_ok: bool = False) -> Gains | HistoryGains:
        """The law of the delay samples ``tau`` (float64, shape (n+1,)): the grid gains (``spacing`` None) or the
        history weights for ``spacing = (dt, H)``; from its cache, or built, cached and returned.

        A history shorter than the longest delay is refused here, once per delay, unless ``short_ok`` or the delay
        filter is on (a noisy sample may reach past the span the plant publishes): lags beyond the span then read
        the oldest sample (:func:`controller.history_gains.build_history_gains`).

        Raises
        ------
        ValueError
            If tau is not in D, or (history) the history does not cover the longest delay.
        """
        tau_b = tau.tobytes()
        key: bytes | HistoryKey = tau_b if spacing is None else (tau_b, spacing)
        cache: OrderedDict = self._grid if spacing is None else self._histories
        law = cache.get(key)
        if law is not None:
            cache.move_to_end(key)
            return law
        if spacing is not None and self.tau_noise == 0 and not short_ok:
            dt, length = spacing
            if (length - 1) * dt + 1e-9 * dt < float(tau.max()):
                raise ValueError(f"outlet history: {length} samples every {dt:g} cover {(length - 1) * dt:.6g}, "
                                 f"shorter than the longest delay {float(tau.max()):.6g}")
        t0 = time.perf_counter()
        grid = self._grid.get(tau_b)
        kernel = self.kernel(self.profile(tau)) if grid is None else grid.kernel
        law = (build_history_gains(kernel, self.n, spacing[0], spacing[1], c=self.c) if spacing is not None
               else build_gains(kernel, self.n, c=self.c))
        self.last_solve_s = time.perf_counter() - t0
        self.solves += 1
        cache[key] = law
        if spacing is None:
            # a row of the stacked weights: a freed one, or the next (the matrix grown by doubling up to
            # cache_size + 1 rows: one more than the cache keeps, for the entry just added)
            i = self._free.pop() if self._free else len(self._row)
            if i >= self._stacked.shape[0]:
                grow = min(self.cache_size + 1, max(8, 2 * self._stacked.shape[0]))
                self._stacked = np.concatenate([self._stacked, np.empty((grow - self._stacked.shape[0],
                                                                         self._stacked.shape[1]))])
            self._stacked[i] = cast(Gains, law).w_xu
            self._row[tau_b] = i
        if len(cache) > self.cache_size:
            evicted, _ = cache.popitem(last=False)
            if spacing is None:
                self._free.append(self._row.pop(evicted))
        return law

    def _check_history(self, tau, x, history: OutletHistory) -> tuple[np.ndarray, np.ndarray]:
        """``tau`` and ``x`` checked as :func:`check_state` does, the history's shape, spacing and values."""
        tau, x, _ = check_state(self.n, tau, x, self._no_grid)
        history.validate()
        if history.y.ndim != 1:
            raise ValueError(f"outlet history: expected y of shape (H,) for one state, got {history.y.shape}")
        return tau, x

    def _history_control(self, tau, x, history: OutletHistory) -> float:
        """U from a history: shapes and finiteness checked on every step (all of :meth:`_check_history` when one
        fails, or when the weights are new), the span once when the weights are built."""
        tau = np.asarray(tau, dtype=float)
        x = np.asarray(x, dtype=float)
        y = history.y
        n1 = self.n + 1
        if (tau.shape != (n1,) or x.shape != (n1,) or not isinstance(y, np.ndarray) or y.ndim != 1
                or not math.isfinite(tau.sum() + x.sum() + y.sum())
                or (tau.tobytes(), (history.dt, y.shape[0])) not in self._histories):
            tau, x = self._check_history(tau, x, history)  # raises, naming what is wrong
        law = self._law(tau, (float(history.dt), y.shape[0]))
        return law.control(x, y, cast(float | None, history.t))   # one state's history: t is a scalar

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
        # the cache looked up here first, as :meth:`_law` does, for the 0.2 us its call costs a state
        form = state.history_form()
        if form is not None:
            # shapes and finiteness checked by the codec; the weights' per-delay checks run when they are built
            spacing = form[:2]
            hkey: HistoryKey = (state.tau_bytes, spacing)
            hg = self._histories.get(hkey)
            if hg is None:
                hg = self._law(state.tau, spacing)
            else:
                self._histories.move_to_end(hkey)
            return cast(HistoryGains, hg).control_state(state, form[2])
        key = state.tau_bytes
        g = self._grid.get(key)
        if g is None:
            g = self._law(state.tau, None)
        else:
            self._grid.move_to_end(key)
        return g.control_state(state)

    def law_sum(self, spacing: tuple[float, int] | None) -> LawSum | None:
        """The law of the delay answered last, for the grid state (``spacing`` None) or the history of ``spacing =
        (dt, H)``, as a :class:`~controller.backends.base.LawSum`; None before the first law of that form.

        The same weights :meth:`control_decoded` sums: the grid ``w_xu`` from ``x[0]`` on, or the history's ``w_x``
        from ``x[0]`` and ``w_h`` from ``y[0]`` (x and y follow the n+1 delay samples on the wire).
        """
        m = self.n + 1
        if spacing is None:
            if not self._grid:
                return None
            tau_b, g = next(reversed(self._grid.items()))
            return LawSum(tau_b, None, g.w_xu, m)
        for (tau_b, sp), hg in reversed(self._histories.items()):
            if sp == spacing:
                return LawSum(tau_b, sp, hg.w_x, m, hg.w_h, 2 * m)
        return None

    def control_batch(self, tau, x, u) -> np.ndarray:
        """U for B states (rows), shape (B,); gains per row's delay from the cache.

        ``u`` is the grid (B, n+1, n+1) or an :class:`~pide.delay_state.OutletHistory` with ``y`` of shape (B, H)
        (and ``t`` None, a scalar or shape (B,)).
        """
        tau, x, u = check_batch(self.n, tau, x, u)
        rows = range(tau.shape[0])
        spacing = (float(u.dt), u.length) if isinstance(u, OutletHistory) else None
        # every row's law, from the cache or built (the newest last: with no more distinct delays than the cache
        # holds, none of this batch's leaves the cache before the weights are gathered below)
        laws = [self._law(tau[b], spacing) for b in rows]
        if isinstance(u, OutletHistory):
            ts = [None] * len(rows) if u.t is None else np.broadcast_to(np.asarray(u.t, dtype=float), (len(rows),))
            return np.array([cast(HistoryGains, laws[b]).control(x[b], u.y[b], ts[b]) for b in rows])
        xu = np.concatenate((x, u.reshape(len(rows), -1)), axis=1)
        tau_keys = [row.tobytes() for row in tau]
        if len(set(tau_keys)) > self.cache_size:
            weights = np.stack([cast(Gains, law).w_xu for law in laws])    # more delays than the stack keeps
        else:
            weights = self._stacked[[self._row[k] for k in tau_keys]]
        # one row-wise sum of products for the whole batch, summed exactly as Gains.control sums one state (bit for
        # bit the same U per row)
        return (weights * xu).sum(axis=1)

    def telemetry(self) -> BackendTelemetry:
        """Gain builds so far and the wall time of the last one."""
        return BackendTelemetry(solves=self.solves, last_solve_s=self.last_solve_s)


def make(n: int = 20, c=None, f=None, kernel_n: int | None = None, cache_size: int = 64,
         tau_noise: float = 0.0) -> ExactBackend:
    """Factory for the registry."""
    return ExactBackend(n=n, c=c, f=f, kernel_n=kernel_n, cache_size=cache_size, tau_noise=tau_noise)
