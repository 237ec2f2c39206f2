"""The delay state a controller is given: the 2-D grid ``u`` or the outlet history of ``y``.

The delay state of the PIDE is ``u(s, r, t) = y(t - tau(s)(1 - r))`` with ``y(t) = x(1, t)``, the
outlet of the pipe: all of ``u`` is the recent history of one signal. A plant publishes it in one
of two forms (:class:`DelayStateKind`):

``grid``
    ``u`` sampled on the published grid, shape (n+1, n+1), ``u[i, j] = u(s_i, r_j)`` with
    ``s_i = r_i = i/n``. The upwind plant's own numerical object (it transports ``u`` itself).
``history``
    :class:`OutletHistory`: uniform samples of ``y`` back to ``t - max tau``, newest last, at the
    plant's own time resolution. O(max tau / dt) numbers instead of O(n^2), and exact where the
    grid samples the history only every ``tau(s)/n``.

:func:`history_to_grid` is the one rule by which a history becomes a grid ``u`` (for backends
that take the grid, e.g. the learned operators): linear interpolation in time of ``y`` at the
lags ``tau_i (1 - r_j)``, which is what a point-sensor exact-transport plant computes itself.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np


class DelayStateKind(str, enum.Enum):
    """The form of the delay state on the wire and in a scenario."""

    GRID = "grid"
    HISTORY = "history"


@dataclass(frozen=True)
class OutletHistory:
    """Uniform samples of the outlet ``y(t) = x(1, t)`` ending at the state's time ``t``.

    Attributes
    ----------
    y : ndarray, shape (H,) or (B, H)
        ``y[..., j] = y(t - (H - 1 - j) * dt)``: oldest first, ``y[..., -1] = y(t)``. Samples before
        the start of the run (``t - (H-1-j) dt < 0``) are 0, the plant's initial history.
        A leading batch axis B holds the histories of B states with the same ``dt`` and ``H``.
    dt : float
        Spacing of the samples [time units], > 0.
    t : float, ndarray of shape (B,), or None
        Time of the newest sample ``y[..., -1]`` (the state's time) [time units], when known. Only
        :meth:`at_lags` (and so :func:`history_to_grid`) uses it: ``y`` jumps at ``t = 0`` from 0 to
        ``x0(1)``, and with ``t`` given a lag reaching before the start reads exactly 0 (as the
        exact-transport plant reads its own history) instead of interpolating across the jump.
        The weights of the history law do not depend on it.

    Notes
    -----
    ``H`` is fixed for a run (the plant publishes ``ceil(max tau / dt) + 1`` samples or more), so
    weights on the samples computed once per delay profile stay valid for every state.
    On the wire the start ``t0 = t - (H - 1) dt`` of the samples travels with them.
    """

    y: np.ndarray
    dt: float
    t: float | np.ndarray | None = None

    @property
    def length(self) -> int:
        """Number of samples H."""
        return int(self.y.shape[-1])

    @property
    def span(self) -> float:
        """Time covered, ``(H - 1) dt`` [time units]: lags up to this are readable."""
        return (self.length - 1) * self.dt

    def validate(self) -> "OutletHistory":
        """Check shape, spacing and finiteness; raise ``ValueError`` naming what is wrong; return self.

        Whether the history covers the lags a reader needs (its :attr:`span`) is the reader's check.
        """
        y = self.y
        if not isinstance(y, np.ndarray) or y.ndim not in (1, 2) or y.shape[-1] < 2:
            raise ValueError(f"outlet history: y must have shape (H,) or (B, H) with H >= 2, "
                             f"got {getattr(y, 'shape', type(y).__name__)}")
        if not (isinstance(self.dt, (int, float, np.floating)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"outlet history: dt must be a positive number, got {self.dt!r}")
        if not math.isfinite(float(y.sum())) and not np.isfinite(y).all():
            bad = int(y.size - np.count_nonzero(np.isfinite(y)))
            raise ValueError(f"outlet history: y has {bad} non-finite value(s)")
        if self.t is not None and not np.isfinite(np.asarray(self.t, dtype=float)).all():
            raise ValueError(f"outlet history: its time t must be finite, got {self.t!r}")
        return self

    def at_lags(self, lags: np.ndarray) -> np.ndarray:
        """``y(t - lag)`` by linear interpolation between neighbouring samples.

        Parameters
        ----------
        lags : ndarray, any shape
            Lags in [0, span] [time units] (clipped to that range).

        Returns
        -------
        ndarray, shape ``lags.shape`` (or ``(B,) + lags.shape`` for a batched history)
            With :attr:`t` known, lags beyond ``t`` (before the start of the run) read 0.
        """
        lags = np.asarray(lags, dtype=float)
        idx, w = lag_stencil(lags, self.dt, self.length)
        y = self.y
        if y.ndim == 1:
            out = y[idx[..., 0]] * w[..., 0] + y[idx[..., 1]] * w[..., 1]
        else:
            b = np.arange(y.shape[0]).reshape((-1,) + (1,) * lags.ndim)
            out = y[b, idx[..., 0]] * w[..., 0] + y[b, idx[..., 1]] * w[..., 1]
        if self.t is None:
            return out
        t_samples = _samples_since_start(self.t, self.dt)
        if y.ndim == 2:
            t_samples = np.broadcast_to(t_samples, (y.shape[0],)).reshape((-1,) + (1,) * lags.ndim)
        return np.where(lags / self.dt > t_samples, 0.0, out)


def _samples_since_start(t, dt: float) -> np.ndarray:
    """``t / dt``, snapped to the whole number it rounds from (a plant's step count): the zero-before-start rule
    ``lag / dt > t / dt`` is then the exact-transport plant's own comparison, even when t was rounded on the wire."""
    v = np.asarray(t, dtype=float) / dt
    r = np.round(v)
    return np.where(np.abs(v - r) < 1e-6, r, v)


def lag_stencil(lags: np.ndarray, dt: float, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices and weights of linear interpolation of ``y(t - lag)`` on a history of ``length`` samples.

    Parameters
    ----------
    lags : ndarray, any shape
        Lags [time units]; clipped to ``[0, (length - 1) dt]``.
    dt : float
        Sample spacing [time units].
    length : int
        H, the number of samples (newest at index H - 1).

    Returns
    -------
    idx : ndarray of intp, shape ``lags.shape + (2,)``
        The two sample indices.
    w : ndarray, shape ``lags.shape + (2,)``
        Their weights (sum 1).
    """
    nu = np.clip(lags / dt, 0.0, length - 1.0)           # samples back from the newest
    m = np.minimum(np.floor(nu).astype(np.intp), length - 2)
    th = nu - m
    newest = length - 1
    idx = np.stack([newest - m, newest - m - 1], axis=-1)
    w = np.stack([1.0 - th, th], axis=-1)
    return idx, w


def history_length(max_tau: float, dt: float) -> int:
    """Samples a plant publishes so that its history covers ``max_tau``: ``ceil(max_tau / dt) + 1``."""
    return int(math.ceil(max_tau / dt - 1e-9)) + 1


def recent_samples(buffer: np.ndarray, newest: int, length: int) -> np.ndarray:
    """The last ``length`` entries of a history buffer up to index ``newest``, zeros before index 0 (a copy).

    Parameters
    ----------
    buffer : ndarray, shape (capacity,)
        ``buffer[j] = y(j dt)``, the run's outlet from ``t = 0``.
    newest : int
        Index of the newest sample (the state's time).
    length : int
        H.

    Returns
    -------
    ndarray, shape (H,)
        ``out[i] = y((newest - (H-1-i)) dt)``, 0 where that index is negative.
    """
    out = np.zeros(length)
    take = min(length, newest + 1)
    out[length - take:] = buffer[newest + 1 - take: newest + 1]
    return out


def history_to_grid(history: OutletHistory, tau: np.ndarray, n: int) -> np.ndarray:
    """The grid ``u(s_i, r_j) = y(t - tau_i (1 - r_j))`` read from an outlet history.

    This is the one documented rule by which a backend that takes the grid (the learned
    operators) is fed a history state: linear interpolation in time, the same as a
    point-sensor exact-transport plant samples its own history.

    Parameters
    ----------
    history : OutletHistory
        ``y`` of shape (H,) or (B, H).
    tau : ndarray, shape (n+1,) or (B, n+1)
        Delay samples on the published grid [time units].
    n : int
        Published grid cells.

    Returns
    -------
    ndarray, shape (n+1, n+1) or (B, n+1, n+1)
    """
    r = np.linspace(0.0, 1.0, n + 1)
    tau = np.asarray(tau, dtype=float)
    lags = tau[..., :, None] * (1.0 - r)                  # (..., n+1, n+1)
    if history.y.ndim == 1:
        return history.at_lags(lags)
    idx, w = lag_stencil(lags, history.dt, history.length)  # (B, n+1, n+1, 2)
    b = np.arange(history.y.shape[0])[:, None, None]
    y = history.y
    out = y[b, idx[..., 0]] * w[..., 0] + y[b, idx[..., 1]] * w[..., 1]
    if history.t is None:
        return out
    t_samples = np.broadcast_to(_samples_since_start(history.t, history.dt), (y.shape[0],))
    return np.where(lags / history.dt > t_samples[:, None, None], 0.0, out)


def as_grid(u, tau: np.ndarray, n: int) -> np.ndarray:
    """``u`` itself if it is a grid array, else :func:`history_to_grid` of the history."""
    if isinstance(u, OutletHistory):
        return history_to_grid(u, tau, n)
    return u
