"""High-fidelity plant: exact transport along characteristics, with the history of y(t) = x(1, t).

The plant has its own fine grid ``s_m = m/M`` and step ``dt = 1/M``, so the transport
``x_t + x_s`` moves exactly one cell per step. The sources are integrated along each characteristic
``(s_{m-1} + theta, t_k + theta)``, ``0 <= theta <= dt``:

    x_m^{k+1} = x_{m-1}^k + dt/2 [ (A x^k)_{m-1} + (A x~)_m ] + D_m(t_k),
    D_m(t_k) = int_0^dt c(s_{m-1} + theta) y(t_k + theta - tau(s_{m-1} + theta)) dtheta,

the integral term ``A x`` by Heun's method (second order, ``x~`` the Euler predictor) and the delayed
term ``D_m`` by quadrature against the history (:class:`DelayedSource`, the default
``QUADRATURE``): composite 2-point Gauss in ``theta`` on sub-intervals over which the delayed time moves
by at most half a step. Along a characteristic the delayed time ``t - tau(s)`` moves at the rate
``1 - tau'(s)``, 65 steps per step near ``s = 1`` for the steepest delays of the paper's D1 family;
Heun's two end points (``HEUN``, the plant before issue 17) miss that, and the sampled exact law then
drifts to 10 % of ``||x0||`` on such a delay where the quadrature leaves ``1e-6`` (docs/results/sensitivity.md).
The delay state is the history of
``y(t) = x(1, t)`` (``y = 0`` for ``t < 0``), read by linear interpolation in time; the
2-D ``u(s, r, t) = y(t - tau(s) (1 - r))`` is *sampled* from it onto the published grid, and
``x`` is sampled by striding, for the controller.

Sensors (``scenario.sensor``):

- ``"point"``: point samples, as above.
- ``"average"``: each published value is a hat-weighted local average of width one
  published cell (x over ``[s_i - ds, s_i + ds]``; u over the lags
  ``tau_i (1 - r_j) +- tau_i / n``), the analogue of a sensor with a finite aperture.
  Point samples alias the plant's short waves onto the sensor grid, where the sampled
  law's quadrature sees them at full weight: with ``|K(0, 1)| ~ 15`` in D2 that feedback
  path has gain above one and the loop diverges on a fine plant. Averaging removes it
  (README, "Sensitivity of the sampled law").

Delay state (``scenario.delay_state_kind``):

- ``"history"`` (the default for this plant): the observation carries the outlet history itself,
  the last ``H = history_length(max tau, 1/M)`` samples of ``y`` at the plant's own step
  (:class:`pide.delay_state.OutletHistory`, zeros before ``t = 0``), and ``u`` is an empty (0, 0)
  array: the (n+1)^2 grid is not computed. The sensor setting applies to ``x`` only; the history
  is ``y`` itself (a point value at the outlet, already at the plant's resolution).
- ``"grid"``: ``u`` on the published grid as above, ``history`` None.
"""

from __future__ import annotations

import enum

import numpy as np

from pide import native
from pide.delay_state import DelayStateKind, OutletHistory, history_length
from pide.quadrature import GL2_NODES
from plant_sim import kernels
from plant_sim.base import Observation, check_control, integral_matrix

#: ``Observation.u`` when the plant publishes the outlet history instead of the grid
_NO_GRID = np.zeros((0, 0))
_NO_GRID.flags.writeable = False


class DelayedSource(str, enum.Enum):
    """How the plant integrates the delayed term ``c(s) y(t - tau(s))`` over one step along a characteristic."""

    QUADRATURE = "quadrature"   #: composite Gauss against the history, the delayed time resolved to half a step
    HEUN = "heun"               #: the trapezoid of the two end points (the plant before issue 17, bit for bit)


class _Lag:
    """Fixed lags ``y(t_k - lag)`` as linear interpolation between two history entries.

    For lags ``nu = lag / dt``: ``y(t_k - lag) = (1-th) y[k - m] + th y[k - m - 1]`` with
    ``m = floor(nu)``, ``th = nu - m``; entries before ``t = 0`` are 0.
    """

    def __init__(self, lag: np.ndarray, dt: float):
        nu = np.asarray(lag, dtype=float) / dt
        self.m = np.floor(nu).astype(np.intp)
        self.th = nu - self.m
        self.nu = nu

    def __call__(self, y: np.ndarray, k: int) -> np.ndarray:
        i0 = k - self.m
        i1 = i0 - 1
        v0 = np.where(i0 >= 0, y[np.maximum(i0, 0)], 0.0)
        v1 = np.where(i1 >= 0, y[np.maximum(i1, 0)], 0.0)
        out = (1.0 - self.th) * v0 + self.th * v1
        # y jumps at t = 0 (from 0 to x0(1)): times before 0 read exactly 0
        return np.where(k - self.nu < 0.0, 0.0, out)

    def bind(self, pad: int) -> None:
        """Prepare :meth:`padded` for a history stored after ``pad`` zeros (``pad`` > the largest ``m``)."""
        assert pad > int(self.m.max(initial=0)), "the zeros before t = 0 must cover the longest lag"
        size = self.m.size
        # both reads of every lag in one gather (y[k - m] then y[k - m - 1]) and both weights in one product
        self._size = size
        self._idx = np.concatenate((pad - self.m, pad - self.m - 1))
        self._w01 = np.concatenate((1.0 - self.th, self.th))
        self._buf = np.empty(2 * size)
        # the same, apart, for the compiled substep (plant_sim.kernels)
        self.i0, self.i1 = self._idx[:size], self._idx[size:]
        self.w0, self.w1 = self._w01[:size], self._w01[size:]
        # the one case the zeros do not give: m == k with th > 0 reads y[0] at weight 1 - th, where the time
        # t_k - lag < 0 must read 0 (the jump at t = 0); those entries, for each such k
        self.zero_by_step = {int(k): np.flatnonzero((self.m == k) & (self.th > 0.0))
                             for k in np.unique(self.m[self.th > 0.0])}

    def zero_at(self, k: int) -> np.ndarray:
        """The entries that read exactly 0 at step ``k`` though the zeros do not give it (mostly none)."""
        return self.zero_by_step.get(k, _NO_ENTRIES)

    def padded(self, ypad: np.ndarray, k: int) -> np.ndarray:
        """``self(y, k)`` bit for bit, read from ``ypad`` (``y`` after the ``pad`` zeros of :meth:`bind`).

        The zeros stand for the times before 0, so neither the clamping nor the masks of ``__call__`` are
        needed: one gather of both reads, one product with both weights, one sum of the halves (and, on the few
        steps where some lag reaches exactly the jump at t = 0, the entries that read 0 there).
        """
        buf, size = self._buf, self._size
        _take(ypad[k:], self._idx, out=buf)
        _multiply(buf, self._w01, out=buf)
        out = buf[:size] + buf[size:]
        zero = self.zero_by_step.get(k)
        if zero is not None:
            out[zero] = 0.0
        return out


_take, _multiply = np.take, np.multiply
_char_native = native.load("plant_sim._characteristics_native")
_native_step = _char_native.step if _char_native is not None else None
_NO_ENTRIES = np.zeros(0, dtype=np.intp)


def _hat_average_matrix(n: int, M: int) -> np.ndarray:
    """Rows of hat weights (half-width M/n plant cells, renormalised at the ends), shape (n+1, M+1)."""
    r = M // n
    m = np.arange(M + 1)[None, :]
    centre = (np.arange(n + 1) * r)[:, None]
    A = np.maximum(0.0, 1.0 - np.abs(m - centre) / r)
    return A / A.sum(axis=1, keepdims=True)


def _lag_average_matrix(tau: np.ndarray, r: np.ndarray, n: int, dt: float) -> tuple[np.ndarray, int]:
    """Hat-weighted averages of the history over the lags ``tau_i (1 - r_j) +- tau_i / n``.

    Returns ``H`` of shape ((n+1)^2, W) acting on ``y(t - c dt)``, ``c = 0..W-1``, and W.
    Lags below 0 are folded onto 0 (the newest value), so rows at r = 1 are one-sided.
    """
    lag = (tau[:, None] * (1.0 - r[None, :])).ravel()
    half = np.repeat(tau / n, r.size)
    q = max(2, int(np.ceil(half.max() / dt)))  # offsets no further apart than dt
    off = np.linspace(-1.0, 1.0, 2 * q + 1)
    hat = 1.0 - np.abs(off)
    nu = np.maximum(lag[:, None] + off[None, :] * half[:, None], 0.0) / dt  # (rows, 2q+1)
    wts = np.broadcast_to(hat / hat.sum(), nu.shape)
    m = np.floor(nu).astype(np.intp)
    th = nu - m
    W = int(m.max()) + 2
    H = np.zeros((lag.size, W))
    rows = np.broadcast_to(np.arange(lag.size)[:, None], nu.shape)
    np.add.at(H, (rows, m), wts * (1.0 - th))
    np.add.at(H, (rows, m + 1), wts * th)
    return H, W


class CharacteristicsPlant:
    """The exact-transport plant.

    Parameters
    ----------
    scenario : Scenario
        Validated scenario with ``scheme == "characteristics"``; ``plant_cells`` = M, a
        multiple of the published ``n``.
    delayed_source : DelayedSource or str
        How the delayed term is integrated over a step (module docstring); default ``QUADRATURE``.
    history_span : float, optional
        With the history delay state: publish at least this span of ``y`` [time units] (default: the
        longest delay of the plant). A controller told of a longer delay than the plant's own (noisy
        delay samples in ``pide evaluate``) reads the older samples it needs.

    Notes
    -----
    Sample and hold as in :class:`plant_sim.upwind.UpwindPlant`: ``step(U_k)`` holds
    ``x(0) = U_k`` over ``(t_k, t_{k+1}]``.
    """

    scheme = "characteristics"

    def __init__(self, scenario, delayed_source: DelayedSource | str = DelayedSource.QUADRATURE,
                 history_span: float | None = None):
        try:
            self.delayed_source = DelayedSource(delayed_source)
        except ValueError:
            raise ValueError(f"delayed_source must be one of {[d.value for d in DelayedSource]}, "
                             f"got {delayed_source!r}") from None
        sc = scenario if scenario._checked else scenario.validate()
        self.scenario = sc
        self.n = sc.n
        self.M = int(sc.plant_cells)
        self.stride = self.M // self.n
        self.dt = 1.0 / self.M
        self.substeps = sc.substeps()
        self.control_period = sc.control_period
        self.s_plant = np.linspace(0.0, 1.0, self.M + 1)
        self.s = sc.grid()
        self.tau = sc.tau_samples()
        self._tau_seen = self.tau.copy()        # (observe_live's: read-only, never changed)
        self._tau_seen.flags.writeable = False
        self._A = integral_matrix(sc.problem.f, self.s_plant)
        self._c = np.asarray(sc.problem.c(self.s_plant), dtype=float)
        tau_plant = np.asarray(sc.problem.tau(self.s_plant), dtype=float)
        self._delay = _Lag(tau_plant, self.dt)
        if self.delayed_source is DelayedSource.QUADRATURE:
            self._source_nodes(sc)
        r = self.s
        self._u_lag = _Lag((self.tau[:, None] * (1.0 - r[None, :])).ravel(), self.dt)
        self._capacity = sc.steps * self.substeps + 2
        self.sensor = sc.sensor
        self.delay_state = sc.delay_state_kind
        #: history samples published with each state (H), 0 with the grid delay state
        span = sc.problem.profile.tau_max if history_span is None else max(sc.problem.profile.tau_max,
                                                                                 float(history_span))
        self.history_length = history_length(span, self.dt) if self.delay_state is DelayStateKind.HISTORY else 0
        if self.sensor == "average":
            self._Ax = _hat_average_matrix(self.n, self.M)
            if self.delay_state is DelayStateKind.GRID:
                self._Hu, self._window = _lag_average_matrix(self.tau, r, self.n, self.dt)
        # y is kept after this many zeros (the times before 0), so that every lag reads it without clamping
        lags = [self._delay, self._u_lag] + ([self._d_lag] if self.delayed_source is DelayedSource.QUADRATURE else [])
        self._pad = max([int(lag.m.max(initial=0)) + 2 for lag in lags] + [self.history_length])
        for lag in lags:
            lag.bind(self._pad)
        quadrature = self.delayed_source is DelayedSource.QUADRATURE
        #: the quadrature substep runs compiled: in C (plant_sim/_characteristics_native.c, pide.native) where
        #: built, else in the loops of plant_sim.kernels (numba installed and not off); the same bits either way
        self._kernels = kernels.load() if quadrature and _native_step is None else None
        self.compiled = quadrature and (_native_step is not None or self._kernels is not None)
        self.reset()

    def reset(self) -> None:
        """Back to ``t = 0``: ``x = x0``, ``y(t) = 0`` for ``t < 0``."""
        self.k = 0
        self.j = 0  # plant step index
        self.xs = np.asarray(self.scenario.problem.x0(self.s_plant), dtype=float).copy()
        self._pred: np.ndarray | None = None       # the compiled step's scratch predictor
        self._ybuf = np.zeros(self._pad + self._capacity)
        self.y = self._ybuf[self._pad:]     # y[j] = y(j dt); a view after the zeros of the times before 0
        self.y[0] = self.xs[-1]

    @property
    def t(self) -> float:
        """Current time ``k * control_period``."""
        return self.k * self.control_period

    def observe_live(self) -> Observation:
        """:meth:`observe` for a caller that encodes the state at once (the plant node): with the history delay
        state, the history is a view of the plant's own buffer (valid until the next :meth:`step`, never to be
        written) and ``tau`` a read-only array, not copies. ``x`` is made as :meth:`observe` makes it."""
        if self.delay_state is not DelayStateKind.HISTORY:
            return self.observe()
        x = self._Ax @ self.xs if self.sensor == "average" else self.xs[:: self.stride].copy()
        H = self.history_length
        end = self._pad + self.j + 1
        hist = OutletHistory(self._ybuf[end - H: end], self.dt, t=self.j * self.dt)
        return Observation(self.k, self.t, self._tau_seen, x, _NO_GRID, history=hist)

    def observe(self) -> Observation:
        """The state on the published grid, point-sampled or averaged per ``sensor`` (copies).

        With the ``history`` delay state the observation carries the outlet history (module docstring)
        and an empty ``u``.
        """
        x = self._Ax @ self.xs if self.sensor == "average" else self.xs[:: self.stride].copy()
        if self.delay_state is DelayStateKind.HISTORY:
            H = self.history_length
            end = self._pad + self.j + 1     # recent_samples(self.y, self.j, H): the zeros before 0 are there
            hist = OutletHistory(self._ybuf[end - H: end].copy(), self.dt, t=self.j * self.dt)
            return Observation(self.k, self.t, self.tau.copy(), x, _NO_GRID, history=hist)
        if self.sensor == "average":
            j, W = self.j, self._window
            recent = self.y[max(0, j - W + 1): j + 1][::-1]  # y(t_j - c dt), c = 0, 1, ...
            u = (self._Hu[:, : recent.size] @ recent).reshape(self.n + 1, self.n + 1)
        else:
            u = self._u_lag.padded(self._ybuf, self.j).reshape(self.n + 1, self.n + 1)
        return Observation(self.k, self.t, self.tau.copy(), x, u)

    def _source_nodes(self, sc) -> None:
        """Nodes of ``D_m`` for m = 1..M: owner cell, weight (Gauss weight x c) and lag ``tau(s) - theta`` from t_k."""
        dt, s = self.dt, self.s_plant
        sweep = np.abs(np.diff(np.asarray(sc.problem.tau(s), dtype=float)) - dt)  # delayed-time move over a step
        parts = np.maximum(1, np.ceil(2.0 * sweep / dt - 1e-9).astype(np.intp))   # at most dt/2 per part
        cell = np.repeat(np.arange(1, self.M + 1), parts)
        first = np.concatenate([[0], np.cumsum(parts)[:-1]])
        local = np.arange(cell.size) - first[cell - 1]
        width = dt / parts[cell - 1]
        theta = ((local[:, None] + GL2_NODES[None, :]) * width[:, None]).ravel()
        cell = np.repeat(cell, 2)
        sq = s[cell - 1] + theta
        self._d_cell = cell
        self._d_weight = np.repeat(0.5 * width, 2) * np.asarray(sc.problem.c(sq), dtype=float)
        self._d_lag = _Lag(np.asarray(sc.problem.tau(sq), dtype=float) - theta, dt)

    def _source(self, x: np.ndarray, j: int) -> np.ndarray:
        return self._A @ x + self._c * self._delay.padded(self._ybuf, j)

    def _delayed_integral(self, j: int) -> np.ndarray:
        """``D_m(t_j)`` for m = 0..M (0 at the inlet), shape (M+1,); needs ``y[j + 1]`` (its provisional value)."""
        return np.bincount(self._d_cell, weights=self._d_weight * self._d_lag.padded(self._ybuf, j),
                           minlength=self.M + 1)

    def _grow(self) -> None:
        """Double the room for y (keeping the zeros before it)."""
        size = self.y.size
        buf = np.zeros(self._pad + 2 * size)
        buf[self._pad: self._pad + size] = self.y
        self._ybuf, self.y = buf, buf[self._pad:]

    def step(self, U: float) -> None:
        """Hold ``U`` on the boundary for one control period and advance along the characteristics.

        The same operations as :meth:`step_reference` (bit for bit, tested), with the history read through the
        padded lags and the arrays of each substep written in place.

        Raises
        ------
        ValueError
            If ``U`` is not finite (the state is left unchanged).
        """
        U = check_control(U)
        dt, half_dt, A, c, heun = self.dt, 0.5 * self.dt, self._A, self._c, self.delayed_source is DelayedSource.HEUN
        if self.compiled and not heun:
            if self._kernels is None and _native_step is not None:
                self._step_native(U)
            else:
                self._step_compiled(U)
            return
        delay = self._delay.padded
        for _ in range(self.substeps):
            j = self.j
            if j + 1 >= self.y.size:
                self._grow()
            x = self.xs
            x[0] = U
            Ax0 = A @ x
            S0 = Ax0 + c * delay(self._ybuf, j)
            pred = np.empty_like(x)
            pred[0] = U
            pred[1:] = x[:-1] + dt * S0[:-1]
            self.y[j + 1] = pred[-1]  # provisional, for lags shorter than dt
            new = np.empty_like(x)
            new[0] = U
            if heun:
                S1 = self._source(pred, j + 1)
                new[1:] = x[:-1] + half_dt * (S0[:-1] + S1[1:])
            else:
                new[1:] = x[:-1] + half_dt * (Ax0[:-1] + (A @ pred)[1:]) + self._delayed_integral(j)[1:]
            self.xs = new
            self.y[j + 1] = new[-1]
            self.j = j + 1
        self.k += 1

    def _step_compiled(self, U: float) -> None:
        """:meth:`step` (quadrature) with the work around the two products in the compiled loops of
        :mod:`plant_sim.kernels`: the same operations in the same order, bit for bit (tested)."""
        dt, half_dt, A, c = self.dt, 0.5 * self.dt, self._A, self._c
        dl, ql = self._delay, self._d_lag
        assert self._kernels is not None
        predictor, corrector = self._kernels
        for _ in range(self.substeps):
            j = self.j
            if j + 1 >= self.y.size:
                self._grow()
            ypad = self._ybuf
            x = self.xs
            x[0] = U
            Ax0 = A @ x
            pred = np.empty_like(x)
            predictor(x, U, Ax0, c, ypad, j, dl.i0, dl.i1, dl.w0, dl.w1, dl.zero_at(j), dt, pred)
            self.y[j + 1] = pred[-1]  # provisional, for lags shorter than dt
            new = np.empty_like(x)
            corrector(x, U, Ax0, A @ pred, ypad, j, ql.i0, ql.i1, ql.w0, ql.w1, ql.zero_at(j), self._d_weight,
                      self._d_cell, half_dt, new)
            self.xs = new
            self.y[j + 1] = new[-1]
            self.j = j + 1
        self.k += 1

    def _step_native(self, U: float) -> None:
        """:meth:`step` (quadrature) as one compiled call for the whole control period (the two products of each
        substep still NumPy's ``A.dot``): the same operations in the same order, bit for bit (tested)."""
        while self.j + self.substeps >= self.y.size:
            self._grow()
        dl, ql = self._delay, self._d_lag
        assert _native_step is not None
        if self._pred is None:
            self._pred = np.empty_like(self.xs)
        self.j = _native_step(self.xs, self._pred, U, self._A.dot, self._c, self._ybuf, self.j, self._pad,
                              self.substeps, self.dt, 0.5 * self.dt, dl.i0, dl.i1, dl.w0, dl.w1, dl.zero_by_step,
                              ql.i0, ql.i1, ql.w0, ql.w1, ql.zero_by_step, self._d_weight, self._d_cell)
        self.k += 1

    def step_reference(self, U: float) -> None:
        """:meth:`step` as first written, with the clamped and masked lag reads (the tests' reference)."""
        U = check_control(U)
        dt = self.dt
        for _ in range(self.substeps):
            j = self.j
            if j + 1 >= self.y.size:
                self._grow()
            x = self.xs
            x[0] = U
            Ax0 = self._A @ x
            S0 = Ax0 + self._c * self._delay(self.y, j)
            pred = np.empty_like(x)
            pred[0] = U
            pred[1:] = x[:-1] + dt * S0[:-1]
            self.y[j + 1] = pred[-1]
            new = np.empty_like(x)
            new[0] = U
            if self.delayed_source is DelayedSource.HEUN:
                S1 = self._A @ pred + self._c * self._delay(self.y, j + 1)
                new[1:] = x[:-1] + 0.5 * dt * (S0[:-1] + S1[1:])
            else:
                D = np.bincount(self._d_cell, weights=self._d_weight * self._d_lag(self.y, j), minlength=self.M + 1)
                new[1:] = x[:-1] + 0.5 * dt * (Ax0[:-1] + (self._A @ pred)[1:]) + D[1:]
            self.xs = new
            self.y[j + 1] = new[-1]
            self.j = j + 1
        self.k += 1
