"""The backstepping kernel K(s, q) on 0 <= s <= q <= 1, marched diagonal by diagonal.

Integrating the kernel PDE ``K_s + K_q = f(s,q) - int_s^q K(s,r) f(r,q) dr`` along its
characteristic from ``(sigma, 1)``, ``sigma = s + 1 - q``, gives (docs/MATH.md)

    K(s,q) = B(sigma) - int_q^1 f(theta - d, theta) dtheta
             + int_s^sigma int_theta^{theta+d} K(theta, r) f(r, theta + d) dr dtheta,   d = q - s,

    B(sigma) = 0                                                      if sigma >= gbar,
    B(sigma) = int_{g^-1(sigma)}^1 c(p) K(sigma + tau(p), p) dp - c(g^-1 sigma) / g'(g^-1 sigma)   otherwise.

Every term uses K on diagonals ``d' <= d`` only, so the diagonals are marched in order
``d = 0, h, 2h, ...``. On a diagonal the trapezoid rule couples each point to the points
nearer ``q = 1`` through the inner integral's ``r = q`` end; that coupling is a first-order
linear recurrence, solved in closed form with cumulative products (no per-point Python loop).
The boundary term reads K off-grid through piecewise-linear interpolation on the triangulated
grid; when ``tau(1) < h`` it touches the current diagonal's ``q = 1`` end, the unknown
``B`` itself, and that linear dependence is solved exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pide.delay import DelayProfile
from pide.problem import paper_c, paper_f
from pide.quadrature import GL2_NODES


@dataclass(frozen=True)
class Kernel:
    """A solved kernel.

    Attributes
    ----------
    s : ndarray, shape (n+1,)
        Grid ``s_i = i/n``.
    K : ndarray, shape (n+1, n+1)
        ``K[i, j] = K(s_i, s_j)`` for ``j >= i``; zero below the diagonal.
    profile : DelayProfile
        The delay profile it was solved for.
    """

    s: np.ndarray
    K: np.ndarray
    profile: DelayProfile

    @property
    def n(self) -> int:
        """Number of grid cells."""
        return self.s.size - 1

    def __call__(self, s: np.ndarray, q: np.ndarray) -> np.ndarray:
        """K at arbitrary points ``s <= q`` by piecewise-linear interpolation; shape of the broadcast."""
        s, q = np.broadcast_arrays(np.asarray(s, float), np.asarray(q, float))
        return interpolate_triangle(self.K, s.ravel(), q.ravel()).reshape(s.shape)


def undelayed_kernel(n: int, *, c: Callable | None = None, f: Callable | None = None) -> Kernel:
    """The kernel of the undelayed problem on the grid ``s_i = i/n``: ``K1``, the kernel wherever ``q - s <= tau(1)``.

    For every delay of class D1 (``tau(1) >= 1``) the whole kernel is ``K1`` (docs/MATH.md), so it is solved
    here for the constant delay 2; its ``profile`` is that delay. Shape of ``K``: (n+1, n+1).
    """
    return solve_kernel(DelayProfile.from_callable(lambda s: np.full_like(np.asarray(s, dtype=float), 2.0),
                                                   name="tau = 2 (undelayed kernel)"), n, c=c, f=f)


def triangle_stencil(N: int, sp: np.ndarray, qp: np.ndarray):
    """Vertices and weights of piecewise-linear interpolation on the triangle ``s <= q``.

    Each grid square is split along its ``(i, j) - (i+1, j+1)`` diagonal, so every
    point with ``s <= q`` lies in a triangle whose three vertices are all in the domain.

    Parameters
    ----------
    N : int
        Grid cells per side (grid ``i/N``).
    sp, qp : ndarray, shape (m,)
        Points, ``0 <= sp <= qp <= 1``.

    Returns
    -------
    flat : ndarray of int, shape (m, 3)
        Flat indices ``i * (N+1) + j`` of the three vertices.
    weights : ndarray, shape (m, 3)
        Barycentric weights (non-negative, rows sum to 1).
    diag : ndarray of int, shape (m, 3)
        ``j - i`` of each vertex.
    """
    a = np.clip(np.asarray(sp, float) * N, 0.0, N)
    b = np.clip(np.asarray(qp, float) * N, 0.0, N)
    i0 = np.minimum(np.floor(a).astype(np.intp), N - 1)
    j0 = np.minimum(np.floor(b).astype(np.intp), N - 1)
    fa = a - i0
    fb = b - j0
    # a point in a square on the diagonal can only use its upper-left triangle
    fa = np.where(i0 >= j0, np.minimum(fa, fb), fa)
    upper = fb >= fa
    # upper-left: (i0,j0), (i0,j0+1), (i0+1,j0+1); lower-right: (i0,j0), (i0+1,j0), (i0+1,j0+1)
    i_mid = np.where(upper, i0, i0 + 1)
    j_mid = np.where(upper, j0 + 1, j0)
    M = N + 1
    flat = np.stack([i0 * M + j0, i_mid * M + j_mid, (i0 + 1) * M + j0 + 1], axis=1)
    weights = np.stack([np.where(upper, 1.0 - fb, 1.0 - fa), np.where(upper, fb - fa, fa - fb),
                        np.where(upper, fa, fb)], axis=1)
    diag = np.stack([j0 - i0, j_mid - i_mid, j0 - i0], axis=1)
    return flat, weights, diag


def interpolate_triangle(K: np.ndarray, sp: np.ndarray, qp: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation of ``K`` (shape (N+1, N+1), used for ``j >= i``) at points
    ``(sp, qp)`` of shape (m,), ``sp <= qp``; returns shape (m,).

    The stencil of :func:`triangle_stencil`, evaluated without building its (m, 3) arrays (the weight assembly of
    the history law calls this on ~10^4-10^5 points per new delay); the same three products summed in the same
    order, so the same bits.
    """
    N = K.shape[0] - 1
    a = np.clip(np.asarray(sp, float) * N, 0.0, N)
    b = np.clip(np.asarray(qp, float) * N, 0.0, N)
    i0 = np.minimum(a.astype(np.intp), N - 1)       # a >= 0: truncation is floor
    j0 = np.minimum(b.astype(np.intp), N - 1)
    fa = a - i0
    fb = b - j0
    fa = np.where(i0 >= j0, np.minimum(fa, fb), fa)
    upper = fb >= fa
    M = N + 1
    Kf = K.reshape(-1)
    base = i0 * M + j0
    # vertices (i0, j0); the middle one (i0, j0+1) above the diagonal, (i0+1, j0) below; (i0+1, j0+1)
    mid = np.where(upper, base + 1, base + M)
    w0 = np.where(upper, 1.0 - fb, 1.0 - fa)
    w1 = np.where(upper, fb - fa, fa - fb)
    w2 = np.where(upper, fa, fb)
    return Kf[base] * w0 + Kf[mid] * w1 + Kf[base + M + 1] * w2


def _boundary_quadrature(prof: DelayProfile, N: int, c: Callable) -> dict:
    """Quadrature of the boundary integral for every diagonal with ``sigma < gbar``.

    Composite 2-point Gauss on sub-intervals of ``[g^-1(sigma), 1]`` no longer than ``h/2``.

    Returns
    -------
    dict
        ``k -> (flat, weights, gamma, xi2)``: flat indices into K (shape (3m,)) and weights
        (quadrature x c(p) x interpolation) such that the integral is ``weights @ K.flat[flat]``
        at the points ``(sigma + tau(p), p)``; ``gamma``, the part of the weight that falls on
        diagonal k itself (non-zero only when tau(1) < h); ``Xi2 = c(g^-1 sigma) / g'(g^-1 sigma)``.
    """
    if prof.domain != "D2":
        return {}
    h = 1.0 / N
    ks = np.arange(N + 1)
    sigma = 1.0 - ks * h
    ks = ks[sigma < prof.gbar - 1e-14]
    if ks.size == 0:
        return {}
    sigma = 1.0 - ks * h
    pa = prof.g_inverse(sigma)
    # sub-intervals no wider than h/2 on each [g^-1(sigma), 1], built without a Python loop
    nsub = np.maximum(2, np.ceil(2.0 * (1.0 - pa) / h).astype(np.intp))
    npts = 2 * nsub
    bounds = np.concatenate([[0], np.cumsum(npts)])
    owner = np.repeat(np.arange(ks.size), npts)
    local = np.arange(bounds[-1]) - bounds[owner]
    width = ((1.0 - pa) / nsub)[owner]
    p = pa[owner] + width * (local // 2 + GL2_NODES[local % 2])
    sp = np.minimum(sigma[owner] + prof.tau(p), p)
    cw = 0.5 * width * np.asarray(c(p), dtype=float)
    xi2 = np.asarray(c(pa), dtype=float) / (1.0 - prof.dtau(pa))
    flat, wts, diag = triangle_stencil(N, sp, p)
    wts = wts * cw[:, None]
    gamma = np.bincount(owner, weights=(wts * (diag == ks[owner][:, None])).sum(axis=1), minlength=ks.size)
    out = {}
    for j, k in enumerate(ks):
        sl = slice(bounds[j], bounds[j + 1])
        out[int(k)] = (flat[sl].ravel(), wts[sl].ravel(), float(gamma[j]), float(xi2[j]))
    return out


def solve_kernel(prof: DelayProfile, n: int, *, c: Callable | None = None, f: Callable | None = None) -> Kernel:
    """Solve the backstepping kernel on the grid ``s_i = i/n``.

    Parameters
    ----------
    prof : DelayProfile
        The delay's profile: tau, tau' and g^-1 (:meth:`DelayProfile.from_samples` of samples on a uniform grid
        of any size >= 4, or :meth:`DelayProfile.from_callable`).
    n : int
        Number of cells (n+1 points); the step is ``h = 1/n``.
    c : callable, optional
        ``c(s)``; default the paper's ``20 (1 - s)``.
    f : callable, optional
        ``f(s, q)``; default the paper's ``5 cos(2 pi s) + 5 sin(2 pi q)``.

    Returns
    -------
    Kernel
        With ``K`` of shape (n+1, n+1). Second order in ``h`` where K is smooth, first
        order near the line ``q - s = tau(1)`` where its derivative jumps.
    """
    if int(n) != n or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    n = int(n)
    if not isinstance(prof, DelayProfile):   # a delay is turned into its profile once, where it enters
        raise TypeError(f"solve_kernel takes the delay as a DelayProfile (DelayProfile.from_samples or "
                        f"DelayProfile.from_callable), got {type(prof).__name__}")
    c = paper_c() if c is None else c
    f = paper_f() if f is None else f
    N = n
    h = 1.0 / N
    s = np.linspace(0.0, 1.0, N + 1)
    F = np.asarray(f(s[:, None], s[None, :]), dtype=float)  # F[j, l] = f(s_j, s_l)
    if F.shape != (N + 1, N + 1):
        F = np.broadcast_to(F, (N + 1, N + 1)).copy()
    # Fd[e, l] = f(s_{l-e}, s_l): f along diagonals, so that the values a diagonal needs are slices
    rows = np.arange(N + 1)[None, :] - np.arange(N + 1)[:, None]
    Fd = np.where(rows >= 0, F[np.maximum(rows, 0), np.arange(N + 1)[None, :]], 0.0)
    Fdiag = np.diagonal(F).copy()
    K = np.zeros((N + 1, N + 1))
    Kflat = K.reshape(-1)  # a view: entries written into K are seen here
    Kd = np.zeros((N + 1, N + 1))  # Kd[k, m] = K(s_m, s_{m+k})
    idx = np.arange(N + 1)
    boundary = _boundary_quadrature(prof, N, c)
    for k in range(N + 1):
        L = N + 1 - k
        m = idx[:L]
        # ---- boundary value B(sigma) = K(s_{N-k}, 1), sigma = 1 - k h
        B = 0.0
        if k in boundary:
            flat, wts, gamma, xi2 = boundary[k]
            B = (float(wts @ Kflat[flat]) - xi2) / (1.0 - gamma)
        # ---- Xi1 along the diagonal: int_{q}^{1} f(theta - d, theta) dtheta (reverse cumulative trapezoid)
        phi = Fd[k, k:]  # f(s_m, s_{m+k})
        X = np.zeros(L)
        if L > 1:
            seg = 0.5 * h * (phi[:-1] + phi[1:])
            X[:-1] = np.cumsum(seg[::-1])[::-1]
        if k == 0:
            row = B - X
        else:
            # known part of the inner integral I(m) = int_{s_m}^{s_m + d} K(s_m, r) f(r, s_m + d) dr
            band = Kd[:k, :L]  # (k, L): K(s_m, s_{m+k'}), k' < k
            fb = Fd[k:0:-1, k:]  # (k, L): f(s_{m+k'}, s_{m+k}) = Fd[k - k', m + k]
            prod = band * fb
            A = h * (prod.sum(axis=0) - 0.5 * prod[0])
            alpha = 0.5 * h * Fdiag[k:]  # weight of the unknown K(s_m, s_{m+k}) in I(m)
            # P_i = trapezoid of A over [s_i, s_{L-1}]
            P = np.zeros(L)
            if L > 1:
                segA = 0.5 * h * (A[:-1] + A[1:])
                P[:-1] = np.cumsum(segA[::-1])[::-1]
            row = np.empty(L)
            row[L - 1] = B
            if L > 1:
                # K_i (1 - h alpha_i / 2) = e_i + h R_i,  R_i = sum_{m=i+1}^{L-2} alpha_m K_m
                beta_i = 1.0 - 0.5 * h * alpha[: L - 1]
                e = B - X[: L - 1] + P[: L - 1] + 0.5 * h * alpha[L - 1] * B
                a = 1.0 + h * alpha[: L - 1] / beta_i
                b = alpha[: L - 1] * e / beta_i
                # R_{i-1} = a_i R_i + b_i, R_{L-2} = 0  ->  R_j = sum_{i=j+1}^{L-2} b_i prod_{l=j+1}^{i-1} a_l
                cp = np.cumprod(a)
                t = np.zeros(L - 1)
                t[1:] = b[1:] * cp[:-1]
                rc = np.cumsum(t[::-1])[::-1]
                R = np.zeros(L - 1)
                R[:-1] = rc[1:] / cp[:-1]
                row[: L - 1] = (e + h * R) / beta_i
        Kd[k, :L] = row
        K[m, m + k] = row
    return Kernel(s=s, K=K, profile=prof)


def kernel_residual(kernel: Kernel, *, c: Callable | None = None, f: Callable | None = None):
    """Residuals of the kernel PDE and of its ``q = 1`` boundary condition, on the kernel's own grid.

    The PDE residual ``K_s + K_q - f + int_s^q K(s,r) f(r,q) dr`` is formed with central
    differences along the characteristic direction at interior points away from the line
    ``q - s = tau(1)`` (where K has a derivative jump), and the trapezoid rule for the integral.

    Returns
    -------
    pde : float
        Max |residual| over interior points more than 2h from the kink line.
    boundary : float
        Max over the grid's ``sigma`` of ``|K(sigma, 1) - B(sigma)|`` with B evaluated by an
        independent, finer quadrature (3-point Gauss on sub-intervals of h/16) of the
        piecewise-linear interpolant of K.
    """
    c = paper_c() if c is None else c
    f = paper_f() if f is None else f
    K, s, prof = kernel.K, kernel.s, kernel.profile
    N = kernel.n
    h = 1.0 / N
    tau1 = float(prof.tau(np.array([1.0]))[0])
    worst = 0.0
    for i in range(1, N):
        for j in range(i + 1, N):
            d = (j - i) * h
            if abs(d - tau1) < 2.5 * h:
                continue
            deriv = (K[i + 1, j + 1] - K[i - 1, j - 1]) / (2 * h)
            r = s[i:j + 1]
            integrand = K[i, i:j + 1] * np.asarray(f(r, np.full_like(r, s[j])))
            integral = np.trapezoid(integrand, r) if r.size > 1 else 0.0
            res = deriv - float(f(np.array([s[i]]), np.array([s[j]]))[0]) + integral
            worst = max(worst, abs(res))
    bworst = 0.0
    # independent quadrature: composite 3-point Gauss on sub-intervals of h/16
    xg, wg = np.polynomial.legendre.leggauss(3)
    for i in range(N + 1):
        sigma = s[i]
        if prof.domain == "D2" and sigma < prof.gbar:
            pa = float(prof.g_inverse(np.array([sigma]))[0])
            nsub = max(1, int(np.ceil(16 * (1 - pa) / h)))
            edges = np.linspace(pa, 1.0, nsub + 1)
            half = 0.5 * (edges[1] - edges[0])
            p = ((edges[:-1] + half)[:, None] + half * xg[None, :]).ravel()
            w = np.tile(half * wg, nsub)
            kv = kernel(np.minimum(sigma + prof.tau(p), p), p)
            B = float(np.sum(w * c(p) * kv)) - float(c(np.array([pa]))[0]) / (1 - float(prof.dtau(np.array([pa]))[0]))
        else:
            B = 0.0
        bworst = max(bworst, abs(K[i, N] - B))
    return worst, bworst
