"""The zero controller, U = 0: shows that the open loop is unstable."""

from __future__ import annotations

import numpy as np

from controller.backends.base import BackendBase, BackendCapabilities, check_batch, check_state
from pide.delay_state import OutletHistory


class ZeroBackend(BackendBase):
    """``U = 0`` for every (validated) state."""

    name = "zero"
    capabilities = BackendCapabilities(batched=True, reports_solves=True)

    def __init__(self, n: int = 20):
        self.n = int(n)

    def control(self, tau, x, u) -> float:
        """Return 0.0 after checking shapes and finiteness (of the grid or the history)."""
        if isinstance(u, OutletHistory):
            check_state(self.n, tau, x, np.zeros((self.n + 1, self.n + 1)))
            u.validate()
        else:
            check_state(self.n, tau, x, u)
        return 0.0

    def control_batch(self, tau, x, u) -> np.ndarray:
        """Zeros of shape (B,) after checking shapes and finiteness."""
        if isinstance(u, OutletHistory):
            u.validate()
            u = np.zeros((np.shape(tau)[0], self.n + 1, self.n + 1))
        tau, _, _ = check_batch(self.n, tau, x, u)
        return np.zeros(tau.shape[0])


def make(n: int = 20, c=None, f=None) -> ZeroBackend:
    """Factory for the registry; ``c`` and ``f`` are accepted for a uniform interface and unused."""
    return ZeroBackend(n)
