"""The exact backstepping law, with gain arrays cached per delay profile."""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from controller.backends.base import BackendBase, BackendTelemetry, check_batch, check_state
from controller.gains import Gains, build_gains
from pide.delay import DelayProfile


class ExactBackend(BackendBase):
    """The sampled exact law ``U = w_x @ x + <W_u, u>``, gains built once per tau.

    Parameters
    ----------
    n : int
        Published grid cells.
    c, f : callable, optional
        Plant coefficients (default the paper's).
    kernel_n : int, optional
        Grid on which the kernel is solved (default ``n``).
    cache_size : int
        Number of delay profiles whose gains are kept (least recently used dropped).

    Attributes
    ----------
    solves : int
        Number of gain builds so far.
    last_solve_s : float
        Wall time of the last gain build (kernel + gains), seconds.
    """

    name = "exact"

    def __init__(self, n: int = 20, c: Callable | None = None, f: Callable | None = None,
                 kernel_n: int | None = None, cache_size: int = 64):
        self.n = int(n)
        self.c, self.f = c, f
        self.kernel_n = kernel_n
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[bytes, Gains] = OrderedDict()
        self.solves = 0
        self.last_solve_s = 0.0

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
        prof = DelayProfile.from_samples(tau)
        g = build_gains(prof, self.n, c=self.c, f=self.f, kernel_n=self.kernel_n)
        self.last_solve_s = time.perf_counter() - t0
        self.solves += 1
        self._cache[key] = g
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return g

    def control(self, tau, x, u) -> float:
        """U for one sampled state; see :class:`~controller.backends.base.Backend`."""
        tau, x, u = check_state(self.n, tau, x, u)
        return self.gains(tau).control(x, u)

    def control_batch(self, tau, x, u) -> np.ndarray:
        """U for B states (rows), shape (B,); gains per row's delay from the cache."""
        tau, x, u = check_batch(self.n, tau, x, u)
        return np.array([self.gains(tau[b]).control(x[b], u[b]) for b in range(tau.shape[0])])

    def telemetry(self) -> BackendTelemetry:
        """Gain builds so far and the wall time of the last one."""
        return BackendTelemetry(solves=self.solves, last_solve_s=self.last_solve_s)


def make(n: int = 20, c=None, f=None, kernel_n: int | None = None, cache_size: int = 64) -> ExactBackend:
    """Factory for the registry."""
    return ExactBackend(n=n, c=c, f=f, kernel_n=kernel_n, cache_size=cache_size)
