"""What both plant schemes share: the observation and the integral operator."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pide.delay_state import OutletHistory


@dataclass(frozen=True, init=False)
class Observation:
    """One published sample of the plant state.

    Attributes
    ----------
    k : int
        Sample index (``t = k * control_period``).
    t : float
        Sample time (time units).
    tau : ndarray, shape (n+1,)
        Delay on the published grid.
    x : ndarray, shape (n+1,)
        ``x(s_i, t)``; ``x[0]`` is the boundary value held during the previous period.
    u : ndarray, shape (n+1, n+1), or shape (0, 0)
        ``u(s_i, r_j, t) = x(1, t - tau(s_i) (1 - r_j))`` with the ``grid`` delay state; an empty
        (0, 0) array when the plant publishes the outlet history instead (``history`` set).
    history : OutletHistory or None
        With the ``history`` delay state: the last H samples of ``y(t) = x(1, t)`` at the plant's own
        step (oldest first, ``y[-1] = y(t)``, zeros before ``t = 0``, ``history.t = t``); None with
        ``grid``.
    """

    k: int
    t: float
    tau: np.ndarray
    x: np.ndarray
    u: np.ndarray
    history: OutletHistory | None = None

    def __init__(self, k: int, t: float, tau: np.ndarray, x: np.ndarray, u: np.ndarray,
                 history: OutletHistory | None = None):
        # one update of the instance dict instead of a frozen dataclass's six object.__setattr__ calls (a plant
        # makes one observation per control period); assigning to a field afterwards still raises
        self.__dict__.update(k=k, t=t, tau=tau, x=x, u=u, history=history)

    @property
    def delay_state(self):
        """What a controller is given as the delay state: the :attr:`history` if there is one, else :attr:`u`."""
        return self.u if self.history is None else self.history


def integral_matrix(f, s: np.ndarray) -> np.ndarray:
    """Trapezoid matrix A with ``(A @ x)[i] = int_{s_i}^1 f(s_i, q) x(q) dq``.

    Parameters
    ----------
    f : callable
        ``f(s, q)``.
    s : ndarray, shape (m+1,)
        Uniform grid on [0, 1].

    Returns
    -------
    ndarray, shape (m+1, m+1)
        Upper triangular.
    """
    m = s.size - 1
    h = 1.0 / m
    F = np.broadcast_to(np.asarray(f(s[:, None], s[None, :]), dtype=float), (m + 1, m + 1))
    W = np.triu(np.full((m + 1, m + 1), h))
    W[np.arange(m + 1), np.arange(m + 1)] = 0.5 * h
    W[:, m] = 0.5 * h
    W[m, m] = 0.0
    return F * W


def check_control(U: float) -> float:
    """Return ``U`` as float; raise ValueError if it is not a finite number (never applied)."""
    try:
        v = float(U)
    except (TypeError, ValueError):
        raise ValueError(f"control U must be a real number, got {U!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"control U must be finite, got {v}; the plant never applies a non-finite control")
    return v
