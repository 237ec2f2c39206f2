"""Gain arrays of the exact backstepping law for one delay profile.

For fixed tau the law is linear in the measured state (docs/MATH.md):

    U = int_0^1 K(0,q) x(q) dq - int_0^{q*} c(q) u(q, q/tau(q)) dq
        + int_0^1 int_0^{min(tau(q), q)} c(q) K(p,q) u(q, p/tau(q)) dp dq        (D2; D1: q* = 1, min = q)

The sampled law replaces x by its piecewise-linear interpolant in s and u by its bilinear
interpolant in (s, r), and integrates those interpolants against the kernel with composite
Gauss quadrature (2 points per sub-interval of at most h, breakpoints at q*). The result is

    U = w_x @ x + (W_u * u).sum()

with gains built once per tau; a control step is one dot product.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controller.backstepping import Kernel
from pide.problem import paper_c
from pide.quadrature import GL2_NODES
from pide.sums import weighted_sum, weighted_sum_at


@dataclass(frozen=True)
class Gains:
    """Gains of the sampled exact law on the grid ``s_i = i/n``, ``r_j = j/n``.

    Attributes
    ----------
    w_x : ndarray, shape (n+1,)
        Weights of ``x(s_i)``.
    W_u : ndarray, shape (n+1, n+1)
        Weights of ``u(s_i, r_j)``.
    domain : str
        ``"D1"`` or ``"D2"``.
    q_star : float
        ``g^{-1}(0)`` (1.0 in D1).
    kernel : Kernel
        The kernel the gains were built from (possibly on a finer grid than n).
    """

    w_x: np.ndarray
    W_u: np.ndarray
    domain: str
    q_star: float
    kernel: Kernel
    #: ``[w_x, W_u.ravel()]``, shape (n+1 + (n+1)^2,): the weights of the state ``[x, u.ravel()]`` in one vector
    w_xu: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "w_xu", np.concatenate((self.w_x, self.W_u.ravel())))

    @property
    def n(self) -> int:
        """Number of grid cells."""
        return self.w_x.size - 1

    def control(self, x: np.ndarray, u: np.ndarray) -> float:
        """``U = w_x @ x + <W_u, u>`` for ``x`` shape (n+1,) and ``u`` shape (n+1, n+1).

        Evaluated as :meth:`control_xu` of ``[x, u.ravel()]``: one pairwise sum of the products (not a
        BLAS dot, whose order depends on the arrays' alignment), the same in every path (one state, a
        decoded state, a batch of stacked gains), so each gives the very same bits.
        """
        return self.control_xu(np.concatenate((x, u.ravel())))

    def control_xu(self, xu: np.ndarray) -> float:
        """``U`` for the state ``[x, u.ravel()]``, shape (n+1 + (n+1)^2,) float64 (a pairwise sum: pide.sums)."""
        return weighted_sum(self.w_xu, xu)

    def control_state(self, state) -> float:
        """``U`` for a decoded grid State (:class:`services.schema.StateData`): its ``[x, u.ravel()]`` read where
        it lies (:meth:`~services.schema.StateData.xu_values`), without making an array of it."""
        values, start = state.xu_values()
        return weighted_sum_at(self.w_xu, values, start)


def _composite_gauss(breaks: np.ndarray, max_width: float) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of 2-point Gauss on sub-intervals of ``breaks`` no wider than ``max_width``."""
    a, b = breaks[:-1], breaks[1:]
    keep = b > a
    a, b = a[keep], b[keep]
    ns = np.maximum(1, np.ceil((b - a) / max_width - 1e-12).astype(np.intp))
    w = (b - a) / ns
    # sub-interval k of interval i starts at a_i + w_i k (the same operations as one interval at a time)
    owner = np.repeat(np.arange(a.size), ns)
    k = np.arange(owner.size) - np.repeat(np.cumsum(ns) - ns, ns)
    left = a[owner] + w[owner] * k
    nodes = (left[:, None] + w[owner][:, None] * GL2_NODES[None, :]).ravel()
    return nodes, np.repeat(0.5 * w[owner], 2)


def hat_stencil(n: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear-interpolation stencil on the grid ``i/n``: indices (m, 2) and weights (m, 2)."""
    a = np.clip(np.asarray(s, float) * n, 0.0, n)
    i0 = np.minimum(np.floor(a).astype(np.intp), n - 1)
    t = a - i0
    return np.stack([i0, i0 + 1], axis=1), np.stack([1.0 - t, t], axis=1)


def bilinear_stencil(n: int, s: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear stencil on the ``(n+1) x (n+1)`` grid: flat indices (m, 4) and weights (m, 4)."""
    si, sw = hat_stencil(n, s)
    ri, rw = hat_stencil(n, r)
    flat = (si[:, :, None] * (n + 1) + ri[:, None, :]).reshape(-1, 4)
    wts = (sw[:, :, None] * rw[:, None, :]).reshape(-1, 4)
    return flat, wts


def x_weights(kernel: Kernel, n: int) -> np.ndarray:
    """Weights ``w_x`` (shape (n+1,)) of the term ``int_0^1 K(0,q) x(q) dq``, with ``x`` the piecewise-linear
    interpolant of its samples on ``s_i = i/n``: composite 2-point Gauss on the cells (and a break at ``q*``)."""
    q, wq = _composite_gauss(np.unique(np.concatenate([np.linspace(0.0, 1.0, n + 1), [kernel.profile.q_star]])),
                             1.0 / n)
    k0 = kernel(np.zeros_like(q), q)
    xi, xw = hat_stencil(n, q)
    return np.bincount(xi.ravel(), weights=(xw * (wq * k0)[:, None]).ravel(), minlength=n + 1)


def build_gains(kernel: Kernel, n: int, *, c: Callable | None = None) -> Gains:
    """Build the gain arrays of the exact law from a solved kernel.

    Parameters
    ----------
    kernel : Kernel
        The kernel of the delay (:func:`controller.backstepping.solve_kernel`, or a learned one), on any grid; the
        delay's profile is ``kernel.profile``. A kernel grid finer than ``n`` gives a more accurate law for the
        same sensor grid.
    n : int
        Published grid: x has shape (n+1,), u has shape (n+1, n+1).
    c : callable, optional
        ``c(s)``, the plant coefficient the kernel was solved with; default the paper's.

    Returns
    -------
    Gains
    """
    if int(n) != n or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    n = int(n)
    c = paper_c() if c is None else c
    prof = kernel.profile
    h = 1.0 / n
    q_star = prof.q_star
    breaks = np.unique(np.concatenate([np.linspace(0.0, 1.0, n + 1), [q_star]]))
    q, wq = _composite_gauss(breaks, h)
    cq = np.asarray(c(q), dtype=float)
    tq = prof.tau(q)

    w_x = x_weights(kernel, n)     # term 1: int K(0,q) x_hat(q) dq

    W = np.zeros((n + 1) * (n + 1))
    # term 2: - int_0^{q*} c(q) u_hat(q, q/tau(q)) dq
    sel = q < q_star
    if sel.any():
        flat, wts = bilinear_stencil(n, q[sel], np.minimum(q[sel] / tq[sel], 1.0))
        W -= np.bincount(flat.ravel(), weights=(wts * (wq[sel] * cq[sel])[:, None]).ravel(), minlength=W.size)

    # term 3: int_0^1 c(q) int_0^{min(tau(q), q)} K(p,q) u_hat(q, p/tau(q)) dp dq
    mq = np.minimum(tq, q)
    nsub = n
    frac = ((np.arange(nsub)[:, None] + GL2_NODES[None, :]) / nsub).ravel()  # (2 nsub,) on [0, 1]
    P = mq[:, None] * frac[None, :]  # (nq, 2 nsub)
    WP = (wq * cq * mq / nsub * 0.5)[:, None] * np.ones_like(frac)[None, :]
    Q = np.broadcast_to(q[:, None], P.shape)
    kv = kernel(P, Q).ravel()
    r_of_p = np.minimum(P.ravel() / np.broadcast_to(tq[:, None], P.shape).ravel(), 1.0)
    flat, wts = bilinear_stencil(n, Q.ravel(), r_of_p)
    W += np.bincount(flat.ravel(), weights=(wts * (WP.ravel() * kv)[:, None]).ravel(), minlength=W.size)

    return Gains(w_x=w_x, W_u=W.reshape(n + 1, n + 1), domain=prof.domain, q_star=q_star, kernel=kernel)
