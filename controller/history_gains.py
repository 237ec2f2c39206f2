"""Weights of the exact backstepping law on the outlet history: ``U = w_x @ x + w_h @ y``.

With ``y(t) = x(1, t)`` the delay state is ``u(q, r, t) = y(t - tau(q) (1 - r))``, so at ``r = p / tau(q)``
every delay term of the law reads the history of ``y`` at a fixed lag (docs/MATH.md, "The law on the outlet
history")::

    U(t) = int_0^1 K(0,q) x(q,t) dq
           - int_0^{q*} c(q) y(t - tau(q) + q) dq
           + int_0^1 c(q) int_0^{min(tau(q), q)} K(p,q) y(t - tau(q) + p) dp dq        (D1: q* = 1, min = q)

For a fixed delay each lag ``tau(q) - q`` or ``tau(q) - p`` is a fixed offset into the past. With ``y``
sampled every ``dt`` (``y[j] = y(t - (H-1-j) dt)``, :class:`pide.delay_state.OutletHistory`) and read by
linear interpolation in time, both delay terms are a dot product ``w_h @ y`` whose weights are the
quadrature weights of the integrals, each distributed onto its node's two neighbouring samples by
:func:`pide.delay_state.lag_stencil`.

Quadrature (chosen so that the history's resolution, not the quadrature, limits the accuracy):

- the x term is :func:`controller.gains.x_weights` (the grid law's ``w_x``), from the same kernel;
- the single delay integral: composite 2-point Gauss in ``q`` on sub-intervals over which the lag
  ``tau(q) - q`` moves by at most ``lag_step * dt`` (and no wider than ``h / 4``);
- the double integral: composite 2-point Gauss in ``q`` on ``outer_cells`` sub-intervals per cell of the finer
  grid (breaks at the kernel grid and ``q*``); for each ``q`` node the inner integral over the lag
  ``tau(q) - p`` is split at every sample lag ``j dt``, so that on each piece the interpolated history is linear,
  and integrated by 2-point Gauss. The kink lines of the piecewise-linear kernel interpolant are not breaks: a
  single weight whose support meets one is off by up to ~3e-3 of itself, below that interpolant's own error, and
  the sums the law forms converge at second order in ``dt`` (tests/test_history_law.py). (The inner integral
  smooths the dependence on ``q``: refining the outer sub-intervals where ``tau(q)`` sweeps many samples, near
  ``q = 1`` for a steep D1 delay, changed nothing measurable, since ``c(1) = 0`` weights that end down.)

Building the weights costs ``O(N_q min(tau, q) / dt)`` kernel look-ups, all vectorised (no sort); the figures are
in benchmarks/bench_kernel_deeponet.py; a control step is one dot product of length ``n + 1 + H``.

The start of a run: ``y`` is 0 before ``t = 0`` and jumps to ``x0(1)`` there, and the plant reads exactly 0
for a lag reaching before the start, where linear interpolation between the samples at ``-dt`` and ``0``
would read a ramp. When the state's time is known (``t = m dt``, within the span), :meth:`HistoryGains.control`
removes that ramp: the nodes with a lag strictly inside ``(m dt, (m+1) dt)`` put ``w_start[m]`` on the
sample at ``t = 0``, which is subtracted. One multiply-add, only during the first ``max tau``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from controller.backstepping import Kernel
from controller.gains import x_weights
from pide.delay_state import lag_stencil  # noqa: F401  (the stencil spread() writes out)
from pide.problem import paper_c
from pide.quadrature import GL2_NODES
from pide.sums import weighted_sum, weighted_sum_at

#: default largest move of the single integral's lag over one q sub-interval, in samples
LAG_STEP = 0.1
#: 2-point Gauss sub-intervals of the double integral's outer variable q, per cell of the finer grid
OUTER_CELLS = 3
#: points on which the lag's slope is sampled to place the q sub-intervals
_DENSITY_POINTS = 4097


@dataclass(frozen=True)
class HistoryGains:
    """Weights of the exact law on ``x`` (published grid) and on the outlet history ``y``.

    Attributes
    ----------
    w_x : ndarray, shape (n+1,)
        Weights of ``x(s_i)``, ``s_i = i/n`` (identical to :class:`controller.gains.Gains` ``.w_x``).
    w_h : ndarray, shape (H,)
        Weights of ``y[j] = y(t - (H-1-j) dt)``, oldest first.
    dt : float
        Spacing of the history samples [time units].
    domain : str
        ``"D1"`` or ``"D2"``.
    q_star : float
        ``g^{-1}(0)`` (1.0 in D1).
    kernel : Kernel
        The kernel the weights were built from.
    nodes : int
        Quadrature nodes used for the two delay integrals (a measure of the build cost).
    w_start : ndarray, shape (H,)
        ``w_start[m]``: the part of ``w_h[H-1-m]`` that comes from nodes whose lag lies strictly between
        ``m dt`` and ``(m+1) dt``. At ``t = m dt`` those nodes read the history across the jump of ``y`` at
        the start (0 before, ``x0(1)`` at ``t = 0``), where the plant reads 0: :meth:`control` with ``t``
        removes it (docs/MATH.md, "The start of a run").
    """

    w_x: np.ndarray
    w_h: np.ndarray
    dt: float
    domain: str
    q_star: float
    kernel: Kernel
    nodes: int
    w_start: np.ndarray

    @property
    def n(self) -> int:
        """Published grid cells."""
        return self.w_x.size - 1

    @property
    def length(self) -> int:
        """History length H the weights are for."""
        return self.w_h.size

    def control(self, x: np.ndarray, y: np.ndarray, t: float | None = None) -> float:
        """``U = w_x @ x + w_h @ y`` for ``x`` shape (n+1,) and ``y`` shape (H,).

        With the state's time ``t`` [time units] known and within the history's span, the nodes that reach
        across the start of the run read 0 there (``- w_start[m] y[H-1-m]`` for ``t = m dt``).
        """
        U = weighted_sum(self.w_x, x) + weighted_sum(self.w_h, y)     # pairwise sums (pide.sums)
        if t is None:
            return U
        m = start_index(t, self.dt, self.w_h.size)
        return U if m is None else U - float(self.w_start[m] * y[-1 - m])

    def control_state(self, state, t: float | None) -> float:
        """:meth:`control` of a decoded history State (:class:`services.schema.StateData`) whose history ends at
        time ``t`` (or None): ``x`` and ``y`` read where they lie (:meth:`~services.schema.StateData.history_values`),
        the same bits as :meth:`control` of them."""
        xv, x_at, yv, y_at = state.history_values()
        U = weighted_sum_at(self.w_x, xv, x_at) + weighted_sum_at(self.w_h, yv, y_at)
        if t is None:
            return U
        m = start_index(t, self.dt, self.w_h.size)
        return U if m is None else U - float(self.w_start[m] * state.history.y[-1 - m])

    def control_batch(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """U for B states: ``x`` shape (B, n+1), ``y`` shape (B, H); returns shape (B,), each row summed as
        :meth:`control` sums one state."""
        return _add_reduce(_multiply(x, self.w_x), axis=1) + _add_reduce(_multiply(y, self.w_h), axis=1)


_add_reduce, _multiply = np.add.reduce, np.multiply


def start_index(t: float, dt: float, length: int) -> int | None:
    """``m`` with ``t = m dt`` when the start of the run is inside a history of ``length`` samples, else None."""
    v = float(t) / dt
    m = round(v)
    if abs(v - m) > 1e-6 or not 0 <= m < length - 1:
        return None
    return int(m)


def _partition(a: float, b: float, slope: Callable[[np.ndarray], np.ndarray], max_move: float,
               max_width: float, fixed: np.ndarray) -> np.ndarray:
    """Breaks of ``[a, b]`` with sub-intervals no wider than ``max_width`` over which a function of slope
    ``slope(q)`` moves by at most about ``max_move``, plus the ``fixed`` breaks inside ``(a, b)``.

    The breaks equidistribute the density ``max(1 / max_width, |slope| / max_move)`` (sampled on a fine grid).
    """
    if b <= a:
        return np.array([a, b])
    qf = np.linspace(a, b, _DENSITY_POINTS)
    rho = np.maximum(1.0 / max_width, np.abs(slope(qf)) / max_move)
    A = np.concatenate([[0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(qf))])
    count = max(1, int(np.ceil(A[-1] * (1.0 + 1e-12))))
    breaks = np.interp(np.linspace(0.0, A[-1], count + 1), A, qf)
    inner = fixed[(fixed > a) & (fixed < b)]
    breaks = np.unique(np.concatenate([breaks, inner, [a, b]]))
    return breaks


def _gauss(breaks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of 2-point Gauss on every interval of ``breaks``."""
    w = np.diff(breaks)
    nodes = (breaks[:-1, None] + w[:, None] * GL2_NODES[None, :]).ravel()
    return nodes, np.repeat(0.5 * w, 2)


def _inner_pieces(tq: np.ndarray, mq: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pieces of every outer node's inner integral over the lag ``l = tau(q) - p``, split at the sample lags.

    The inner integral of outer node ``k`` runs over ``l`` in ``[tau_k - m_k, tau_k]``; it is cut at every sample
    lag ``j dt`` strictly inside, so that on each piece the interpolated history is linear (2-point Gauss is then
    exact but for the kink lines of the piecewise-linear kernel, whose error is second order in ``dt``).

    Parameters
    ----------
    tq, mq : ndarray, shape (Nq,)
        ``tau(q)`` and ``min(tau(q), q)`` at the outer nodes [time units].
    dt : float
        History spacing [time units].

    Returns
    -------
    owner : ndarray of intp, shape (P,)
        Outer node of each piece (outer nodes with an empty range have none).
    left, width : ndarray, shape (P,)
        The pieces in lag [time units], width > 0.
    """
    lo, hi = tq - mq, tq
    j_lo = np.floor(lo / dt).astype(np.intp) + 1
    j_hi = np.ceil(hi / dt).astype(np.intp) - 1
    count = np.where(hi > lo, np.maximum(0, j_hi - j_lo + 1) + 2, 0)      # breaks: both ends and the samples
    owner = np.repeat(np.arange(tq.size), count)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    pos = np.arange(owner.size) - first[owner]
    lag = np.where(pos == 0, lo[owner], np.where(pos == count[owner] - 1, hi[owner], (j_lo[owner] + pos - 1) * dt))
    keep = owner[1:] == owner[:-1]
    width = np.diff(lag)[keep]
    left = lag[:-1][keep]
    own = owner[:-1][keep]
    pos_w = width > 0.0
    return own[pos_w], left[pos_w], width[pos_w]


def build_history_gains(kernel: Kernel, n: int, dt: float, length: int, *, c: Callable | None = None,
                        lag_step: float = LAG_STEP, max_width: float | None = None,
                        outer_cells: int = OUTER_CELLS) -> HistoryGains:
    """Build the weights of the exact law on ``x`` and on an outlet history of ``length`` samples every ``dt``.

    No grid gains are built: ``w_x`` is :func:`controller.gains.x_weights` alone, the delay terms go straight
    onto the samples.

    Parameters
    ----------
    kernel : Kernel
        The kernel of the delay (:func:`controller.backstepping.solve_kernel`, or a learned one), on any grid; the
        delay's profile is ``kernel.profile``.
    n : int
        Published grid cells: ``x`` has shape (n+1,).
    dt : float
        History spacing [time units], > 0.
    length : int
        H, the number of history samples; lags beyond ``(H-1) dt`` read the oldest sample (so H should be
        at least ``ceil(max tau / dt) + 1``, :func:`pide.delay_state.history_length`).
    c : callable, optional
        ``c(s)``, the plant coefficient the kernel was solved with; default the paper's.
    lag_step : float
        Largest move of the single integral's lag over one q sub-interval, in samples (smaller is finer).
    outer_cells : int
        2-point Gauss sub-intervals in ``q`` of the double integral per cell of the finer grid.
    max_width : float, optional
        Widest q sub-interval of the single integral (default a quarter cell of the finer of the published and
        the kernel grid); the double integral's are half as wide.

    Returns
    -------
    HistoryGains

    Raises
    ------
    ValueError
        Bad ``n``, ``dt`` or ``length``.
    """
    if int(n) != n or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"history spacing dt must be a positive number, got {dt!r}")
    if int(length) != length or length < 2:
        raise ValueError(f"history length must be an integer >= 2, got {length!r}")
    n, length, dt = int(n), int(length), float(dt)
    c = paper_c() if c is None else c
    prof = kernel.profile
    N = kernel.n
    h_max = 0.25 / max(n, N) if max_width is None else float(max_width)
    q_star = prof.q_star
    grid_breaks = np.concatenate([np.arange(1, N) / N, [q_star]])
    w_h = np.zeros(length)
    w_start = np.zeros(length)

    def spread(lags: np.ndarray, weights: np.ndarray) -> None:
        """Add the nodes' weights to w_h on their two neighbouring samples (and the newer one's to w_start).

        The stencil of :func:`pide.delay_state.lag_stencil` (m samples back, the newer sample ``H-1-m`` with
        weight ``1 - th``, the older one ``th``), written out so that no (P, 2) arrays are built."""
        nu = np.clip(lags / dt, 0.0, length - 1.0)
        m = np.minimum(nu.astype(np.intp), length - 2)
        th = nu - m
        newer = (length - 1) - m
        w_new = (1.0 - th) * weights
        w_h[:] += np.bincount(newer, weights=w_new, minlength=length)
        w_h[:] += np.bincount(newer - 1, weights=th * weights, minlength=length)
        inside = (th > 0.0) & (th < 1.0)
        w_start[:] += np.bincount(m[inside], weights=w_new[inside], minlength=length)

    # - int_0^{q*} c(q) y(t - (tau(q) - q)) dq
    breaks = _partition(0.0, q_star, lambda s: prof.dtau(s) - 1.0, lag_step * dt, h_max, grid_breaks)
    q2, wq2 = _gauss(breaks)
    spread(prof.tau(q2) - q2, -wq2 * np.asarray(c(q2), dtype=float))

    # int_0^1 c(q) int_0^{min(tau(q), q)} K(p,q) y(t - (tau(q) - p)) dp dq: the inner integral over the lag on
    # the sample grid (_inner_nodes), the outer one by 2-point Gauss
    breaks = np.unique(np.concatenate([np.linspace(0.0, 1.0, int(outer_cells) * max(n, N) + 1),
                                       grid_breaks]))
    q3, wq3 = _gauss(breaks)
    tq = prof.tau(q3)
    mq = np.minimum(tq, q3)
    owner, left, width = _inner_pieces(tq, mq, dt)
    lag = (left[:, None] + width[:, None] * GL2_NODES[None, :]).ravel()
    own = np.repeat(owner, 2)
    Q = q3[own]
    P = np.clip(tq[own] - lag, 0.0, Q)
    wt = np.repeat(0.5 * width, 2) * (wq3 * np.asarray(c(q3), dtype=float))[own] * kernel(P, Q)
    spread(lag, wt)

    # the x term: the grid law's w_x alone (no grid gains are built)
    return HistoryGains(w_x=x_weights(kernel, n), w_h=w_h, dt=dt, domain=prof.domain, q_star=q_star, kernel=kernel,
                        nodes=int(q2.size + P.size), w_start=w_start)
