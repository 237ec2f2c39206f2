"""Norms of grid functions on [0, 1], spelled once for every report of ``||x||``."""

from __future__ import annotations

import numpy as np


def trapezoid_weights(n: int) -> np.ndarray:
    """Trapezoid quadrature weights of the uniform grid ``s_i = i/n``, shape (n+1,), summing to 1."""
    w = np.full(n + 1, 1.0 / n)
    w[[0, -1]] *= 0.5
    return w


def l2_norm(x: np.ndarray) -> np.ndarray | float:
    """L2 norm on [0, 1] of grid samples (trapezoid rule).

    Parameters
    ----------
    x : ndarray, shape (..., n+1)
        Samples ``x(s_i)`` on ``s_i = i/n`` (dimensionless state units).

    Returns
    -------
    float or ndarray, shape (...)
        ``sqrt(sum_i w_i x_i^2)``; a float for one profile.
    """
    x = np.asarray(x, dtype=float)
    # NumPy's pairwise sum of w_i x_i^2 per profile: what pide.sums.weighted_square_sum gives for one
    out = np.sqrt(_add_reduce(_multiply(x * x, trapezoid_weights(x.shape[-1] - 1)), axis=-1))
    return float(out) if out.ndim == 0 else out


_add_reduce, _multiply = np.add.reduce, np.multiply


#: a loop diverged when ||x|| grows past this multiple of max(||x0||, 1) (or is not finite)
DIVERGENCE_FACTOR = 1e3


def divergence_bound(x0_norm: float) -> float:
    """The ``||x||`` past which a run counts as diverged: ``DIVERGENCE_FACTOR * max(||x0||, 1)``.

    A stabilising law keeps ``||x||`` within a modest multiple of its start (the paper's examples
    peak below 3x); the open loop of the paper's plant grows past 1e3x within a few time units.
    """
    return DIVERGENCE_FACTOR * max(float(x0_norm), 1.0)


def is_diverged(x_norm: float, bound: float) -> bool:
    """Whether ``x_norm`` is not finite or beyond ``bound``."""
    return not (x_norm <= bound)   # also True for NaN
