"""The ``deeponet`` backend: the paper's DeepONet ``(tau, x, u) -> U``.

By default the network runs through its exactly equivalent folded form
(:meth:`controller.nets.DeepONet.folded`: the input-independent trunk merged into
the first head layer) traced and frozen with TorchScript; ``optimized=False``
runs the eager model. Delay samples pass through
:func:`controller.nets.sanitize_tau` first (positive floor, class projection).
"""

from __future__ import annotations

import numpy as np
import torch

from controller.learned import build_from_checkpoint, check_compatible, load_checkpoint
from controller.nets import TAU_FLOOR, sanitize_tau


class DeepONetBackend:
    """Learned control operator; see the module docstring.

    Parameters
    ----------
    checkpoint : str or Path, optional
        A ``deeponet`` checkpoint; default the shipped ``controller/checkpoints/deeponet.pt``.
    n : int, optional
        Grid intervals of the scenario; a checkpoint for another grid is refused.
    c, f : callable, optional
        The scenario's coefficients; a checkpoint trained for others is refused.
    optimized : bool
        Folded + TorchScript (default) or eager.
    """

    name = "deeponet"

    def __init__(self, checkpoint=None, n: int | None = None, c=None, f=None, optimized: bool = True, **_):
        self.checkpoint = load_checkpoint(checkpoint, "deeponet")
        check_compatible(self.checkpoint, n=n, c=c, f=f)
        self.model = build_from_checkpoint(self.checkpoint)
        self.n = self.model.n
        n1 = self.n + 1
        self._buf = np.zeros((1, 3, n1, n1), dtype=np.float32)
        self._inp = torch.from_numpy(self._buf)       # shares memory with _buf
        if optimized:
            import warnings

            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)   # torch.jit is deprecated in 2.13, still the fastest here
                self._fn = torch.jit.freeze(torch.jit.trace(self.model.folded().eval(), self._inp))
        else:
            self._fn = self.model
        self._floor = TAU_FLOOR
        self._tau_key: bytes | None = None

    def control(self, tau, x, u) -> float:
        """Boundary control ``U`` for one state.

        Parameters
        ----------
        tau, x : ndarray, shape (n+1,)
            Delay (seconds) and state on the grid.
        u : ndarray, shape (n+1, n+1)
            Delay state ``u[i, j] = u(s_i, r_j)``.

        Returns
        -------
        float
        """
        tau = np.asarray(tau, dtype=np.float64)
        key = tau.tobytes()
        if key != self._tau_key:
            if tau.shape != (self.n + 1,):
                raise ValueError(f"tau has shape {tau.shape}; this checkpoint expects ({self.n + 1},)")
            self._buf[0, 1] = sanitize_tau(tau, self._floor)[:, None]
            self._tau_key = key
        self._buf[0, 0] = u
        self._buf[0, 2] = np.asarray(x)[:, None]
        with torch.inference_mode():
            return float(self._fn(self._inp)[0])


def make(checkpoint=None, **options) -> DeepONetBackend:
    """Registry factory: ``make_backend("deeponet", checkpoint=..., n=..., c=..., f=...)``."""
    return DeepONetBackend(checkpoint=checkpoint, **options)
