"""The ``deeponet`` backend: a DeepONet that learns the delay -> kernel operator; the law is assembled exactly.

For a fixed delay the law is linear in the state, ``U = w_x @ x + <W_u, u>`` on the grid or
``U = w_x @ x + w_h @ y`` on the outlet history, and every weight is an integral of the backstepping kernel
``K`` against exact geometry (the quadrature, the lags ``tau(q) - p``, the interpolation of the state). So the
network learns only what depends on the delay non-trivially, the kernel: ``K = K1 + dK`` with ``K1`` the
undelayed kernel (solved once per plant; it is the whole kernel in D1) and
``dK(s, q) = relu(q - s - tau(1)) * G(tau)(s, q)``, ``G`` a DeepONet (branch on the delay samples, trunk on the
point ``(s, q)``; :class:`controller.nets.KernelDeepONet`). The weights are then built from the predicted kernel
by the very code of the exact law (:func:`controller.gains.build_gains`,
:func:`controller.history_gains.build_history_gains`), for any grid ``n``, history spacing and length, and
cached per delay like the exact law's. A control step is one dot product, linear in the state by construction.

The network runs in NumPy (float64) from the safetensors checkpoint: no torch, no ONNX. The branch reads the
delay at the ``n_tau`` points of its training grid (the spline of the measured samples there, so another
published grid is served too); the trunk is evaluated once per kernel grid.
"""

from __future__ import annotations

import numpy as np

from controller.backends.base import BackendCapabilities
from controller.backends.exact import ExactBackend
from controller.backends.learned_base import gelu_tanh, open_checkpoint
from controller.backstepping import Kernel, undelayed_kernel
from controller.delay_rules import FILTER_SIGMA, filter_tau
from pide.delay import DelayProfile

__all__ = ["KernelDeepONetBackend", "make", "make_noisy"]


def _layers(sd: dict, prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ``(W.T, b)`` of the linear layers ``prefix.<i>`` of a state dict, in order (float64)."""
    idx = sorted({int(k.split(".")[1]) for k in sd if k.startswith(prefix + ".") and k.endswith(".weight")})
    return [(np.ascontiguousarray(sd[f"{prefix}.{i}.weight"].T), sd[f"{prefix}.{i}.bias"]) for i in idx]


def _mlp(layers, z: np.ndarray) -> np.ndarray:
    last = len(layers) - 1
    for i, (W, b) in enumerate(layers):
        z = z @ W + b
        if i < last:
            z = gelu_tanh(z)
    return z


class KernelDeepONetBackend(ExactBackend):
    """The exact law's weights built from a learned kernel; see the module docstring.

    Parameters
    ----------
    checkpoint : str or Path, optional
        A ``kernel-deeponet`` checkpoint; default the shipped one of ``name``.
    n : int
        Published grid cells (any; the kernel is predicted on the kernel grid ``kernel_n``, default ``n``).
    c, f : callable, optional
        The scenario's coefficients; a checkpoint trained for others is refused.
    kernel_n : int, optional
        Grid of the predicted kernel (default ``n``, as the exact law's solve).
    cache_size : int
        Delays whose weights are kept, per form of the delay state.
    tau_noise : float
        Noise of the delay samples the delay filter assumes [time units] (0: no filter), as
        :class:`~controller.backends.exact.ExactBackend`.
    name : str
        ``"deeponet"`` or ``"deeponet-noisy"`` (the shipped checkpoint trained on filtered noisy delays).

    Notes
    -----
    Capabilities are the exact law's (weights cached per delay, warm-up, batches, decoded states);
    ``telemetry().solves`` counts weight builds, each from one network pass.
    """

    capabilities = BackendCapabilities(caches_gains=True, per_run_state=False, warm_up=True, batched=True,
                                       reports_solves=True, takes_decoded_state=True)

    def __init__(self, checkpoint=None, n: int = 20, c=None, f=None, kernel_n: int | None = None,
                 cache_size: int = 64, tau_noise: float = 0.0, name: str = "deeponet"):
        self.name = name
        self.checkpoint = open_checkpoint(name, checkpoint, c=c, f=f)
        super().__init__(n=n, c=c, f=f, kernel_n=kernel_n, cache_size=cache_size, tau_noise=tau_noise)
        sd = {k: np.asarray(v, dtype=np.float64) for k, v in self.checkpoint.tensors.items()}
        args = self.checkpoint.meta["model_args"]
        self._s_tau = np.linspace(0.0, 1.0, int(args["n_tau"]))
        self._feat_mean, self._feat_std = sd["feat_mean"], sd["feat_std"]
        self._scale = float(np.ravel(sd["scale"])[0])
        self._b0 = float(np.ravel(sd["b0"])[0])
        self._branch = _layers(sd, "branch")
        N = int(self.kernel_n or self.n)
        i, j = np.triu_indices(N + 1)
        points = np.stack([i / N, j / N, (j - i) / N], axis=1)
        basis = self._branch[-1][1].size
        self._trunk_T = _mlp(_layers(sd, "trunk"), points).T / np.sqrt(basis)    # (basis, P)
        self._tri = (i, j)
        self._d = points[:, 2]
        self._K1 = undelayed_kernel(N, c=c, f=f).K
        self._s_kernel = np.linspace(0.0, 1.0, N + 1)

    def network_tau(self, tau) -> np.ndarray:
        """The delay samples (shape (n+1,)) the network is given for the measured ``tau``: after the delay filter
        when ``tau_noise > 0`` (what the runtime guard checks against the training envelope)."""
        return filter_tau(tau, sigma=self.tau_noise) if self.tau_noise > 0 else np.asarray(tau, dtype=float)

    def predict_dK(self, tau_points: np.ndarray) -> np.ndarray:
        """The delay-dependent part of the kernel on the triangle of the kernel grid, shape (P,).

        Parameters
        ----------
        tau_points : ndarray, shape (n_tau,)
            The delay at the branch's points ``s = k / (n_tau - 1)`` [time units], positive.
        """
        z = (np.concatenate([np.log(tau_points), tau_points]) - self._feat_mean) / self._feat_std
        g = _mlp(self._branch, z) @ self._trunk_T + self._b0
        return np.maximum(self._d - tau_points[-1], 0.0) * self._scale * g

    def kernel(self, prof: DelayProfile) -> Kernel:
        """The predicted kernel ``K1 + dK`` of ``prof`` on the kernel grid (one network pass)."""
        tau_points = np.maximum(np.asarray(prof.tau(self._s_tau), dtype=float), 1e-6)
        K = self._K1.copy()
        K[self._tri] += self.predict_dK(tau_points)
        return Kernel(s=self._s_kernel, K=K, profile=prof)


def make(checkpoint=None, n: int = 20, c=None, f=None, kernel_n: int | None = None, cache_size: int = 64,
         tau_noise: float = 0.0) -> KernelDeepONetBackend:
    """Registry factory: ``make_backend("deeponet", checkpoint=..., n=..., c=..., f=..., tau_noise=...)``."""
    return KernelDeepONetBackend(checkpoint=checkpoint, n=n, c=c, f=f, kernel_n=kernel_n, cache_size=cache_size,
                                 tau_noise=tau_noise)


def make_noisy(checkpoint=None, n: int = 20, c=None, f=None, kernel_n: int | None = None, cache_size: int = 64,
               tau_noise: float = FILTER_SIGMA) -> KernelDeepONetBackend:
    """``deeponet-noisy``: the checkpoint trained on filtered noisy delays, the delay filter on by default."""
    return KernelDeepONetBackend(checkpoint=checkpoint, n=n, c=c, f=f, kernel_n=kernel_n, cache_size=cache_size,
                                 tau_noise=tau_noise, name="deeponet-noisy")
