"""What every backend shares: the interface and the input checks."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class BackendTelemetry:
    """What a backend reports about its work.

    Attributes
    ----------
    solves : int
        Gain / kernel builds so far.
    last_solve_s : float
        Wall time of the last build [s].
    steps_by_law : dict of str -> int
        Guarded backends: control steps answered by each law.
    """

    solves: int = 0
    last_solve_s: float = 0.0
    steps_by_law: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class BackendEvent:
    """Something a backend wants on the bus (e.g. a guard switching laws): kind, one-line text, a number."""

    kind: str
    text: str
    value: float = 0.0


@runtime_checkable
class Backend(Protocol):
    """A controller: ``U = control(tau, x, u)``.

    ``tau`` and ``x`` have shape (n+1,) on the grid ``s_i = i/n``; ``u`` has shape
    (n+1, n+1) with ``u[i, j] = u(s_i, r_j)``, ``r_j = j/n``. Returns U as a float.
    Raises ValueError (with the reason) for malformed or out-of-domain input.
    """

    name: str
    n: int

    def control(self, tau: np.ndarray, x: np.ndarray, u: np.ndarray) -> float:  # pragma: no cover
        ...

    def control_batch(self, tau: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:  # pragma: no cover
        ...

    def telemetry(self) -> BackendTelemetry:  # pragma: no cover
        ...

    def drain_events(self) -> list[BackendEvent]:  # pragma: no cover
        ...


class BackendBase:
    """Defaults of the :class:`Backend` protocol: no telemetry, no events, a batch as a loop."""

    name = "base"
    n = 0

    def control(self, tau, x, u) -> float:  # pragma: no cover - every backend defines it
        raise NotImplementedError

    def control_batch(self, tau, x, u) -> np.ndarray:
        """``U`` for B states: ``tau, x`` of shape (B, n+1), ``u`` of shape (B, n+1, n+1); returns (B,)."""
        return np.array([self.control(t, xx, uu) for t, xx, uu in zip(tau, x, u)], dtype=float)

    def telemetry(self) -> BackendTelemetry:
        """Nothing to report by default."""
        return BackendTelemetry()

    def drain_events(self) -> list[BackendEvent]:
        """No events by default."""
        return []


def check_state(n: int, tau, x, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate shapes and finiteness; return float64 arrays ``tau (n+1,)``, ``x (n+1,)``, ``u (n+1, n+1)``.

    Raises
    ------
    ValueError
        Naming the array and what is wrong (shape, or the first non-finite entry).
    """
    tau = np.asarray(tau, dtype=float)
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if tau.shape != (n + 1,) or x.shape != (n + 1,) or u.shape != (n + 1, n + 1) or not math.isfinite(
            tau.sum() + x.sum() + u.sum()):
        # slow path, only to name what is wrong (a sum of finite values overflows only near 1e308)
        for name, arr, shape in (("tau", tau, (n + 1,)), ("x", x, (n + 1,)), ("u", u, (n + 1, n + 1))):
            if arr.shape != shape:
                raise ValueError(f"{name}: expected shape {shape} for n = {n}, got {arr.shape}")
            if not np.isfinite(arr).all():
                idx = tuple(int(v) for v in np.argwhere(~np.isfinite(arr))[0])
                raise ValueError(f"{name}: non-finite value {arr[idx]} at index {idx}")
    return tau, x, u
