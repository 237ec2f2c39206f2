"""The input of the learned operators ``(tau, x, u) -> U`` (DeepONet, FNO): one layout, written once.

Training (:mod:`training.train_operator`), the ONNX export (:mod:`controller.onnx_export`), the
ONNX Runtime and torch runtimes (:mod:`controller.backends.learned_base`) and the networks
(:mod:`controller.nets`) all build and read the network input through this module, so a
train / serve mismatch of the layout cannot arise. NumPy only.

The layout: a float32 array of shape (..., 3, n+1, n+1) on the published grid
``s_i = r_i = i/n``, channels in :class:`Channel` order ``[u, tau tiled, x tiled]``:

- channel ``U``: the delay state, ``inp[..., U, i, j] = u(s_i, r_j)``;
- channel ``TAU``: the delay, ``inp[..., TAU, i, j] = tau(s_i)`` for every ``j`` (tiled along ``r``) [s];
- channel ``X``: the state, ``inp[..., X, i, j] = x(s_i)`` for every ``j``.

All three share the ``(s, r)`` layout, so a convolution or a Fourier layer sees them aligned.

The scaling convention that goes with it (the shipped models' ``state_scaling="rms"``): the
*state channels* (:data:`STATE_CHANNELS`: ``U`` and ``X``; not ``TAU``) are divided by the state's
size :func:`state_size`, ``m = (mean_ij u^2 + mean_i x^2)^(1/2)``, before the network, and its
output is multiplied by ``m``. The delay a runtime writes into channel ``TAU`` is
:func:`controller.delay_rules.sanitize_tau` of the measured samples (training feeds admissible or
already sanitized delays, which that rule leaves unchanged).

The ONNX graphs take this array as input :data:`INPUT_NAME` (dynamic batch axis) and return ``U``
of shape (B,) as :data:`OUTPUT_NAME`.
"""

from __future__ import annotations

import enum

import numpy as np

__all__ = ["Channel", "N_CHANNELS", "STATE_CHANNELS", "INPUT_NAME", "OUTPUT_NAME", "DTYPE",
           "input_shape", "pack", "unpack", "state_size", "InputBuffer"]


class Channel(enum.IntEnum):
    """Index of each channel of the network input (axis -3)."""

    U = 0
    TAU = 1
    X = 2


#: number of channels of the network input
N_CHANNELS = len(Channel)
#: the channels that hold the state (scaled by the state size); the delay channel is not scaled
STATE_CHANNELS = (Channel.U, Channel.X)
#: names of the ONNX graph's input and output
INPUT_NAME = "inp"
OUTPUT_NAME = "U"
#: element type of the network input
DTYPE = np.float32


def input_shape(n: int, batch: int | None = None) -> tuple[int, ...]:
    """Shape of the network input for grid ``n``: ``(3, n+1, n+1)``, or ``(batch, 3, n+1, n+1)``."""
    shape = (N_CHANNELS, int(n) + 1, int(n) + 1)
    return shape if batch is None else (int(batch),) + shape


def pack(tau, x, u, out: np.ndarray | None = None) -> np.ndarray:
    """The network input ``[u, tau tiled, x tiled]`` of one state or a batch.

    Parameters
    ----------
    tau : array_like, shape (..., n+1)
        Delay samples [s], as the network is to see them (a runtime passes them through
        :func:`controller.delay_rules.sanitize_tau` first).
    x : array_like, shape (..., n+1)
        State ``x(s_i)``.
    u : array_like, shape (..., n+1, n+1)
        Delay state ``u(s_i, r_j)``.
    out : ndarray, shape (..., 3, n+1, n+1), float32, optional
        Written in place and returned (no allocation).

    Returns
    -------
    ndarray, shape (..., 3, n+1, n+1), float32
    """
    u = np.asarray(u)
    tau = np.asarray(tau)
    x = np.asarray(x)
    if out is None:
        out = np.empty(u.shape[:-2] + (N_CHANNELS,) + u.shape[-2:], dtype=DTYPE)
    out[..., Channel.U, :, :] = u
    out[..., Channel.TAU, :, :] = tau[..., :, None]
    out[..., Channel.X, :, :] = x[..., :, None]
    return out


def unpack(inp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(tau, x, u)`` of a network input (the inverse of :func:`pack`; ``tau``, ``x`` read at ``r = 0``).

    Parameters
    ----------
    inp : ndarray, shape (..., 3, n+1, n+1)

    Returns
    -------
    tau : ndarray, shape (..., n+1)
    x : ndarray, shape (..., n+1)
    u : ndarray, shape (..., n+1, n+1)
    """
    return inp[..., Channel.TAU, :, 0], inp[..., Channel.X, :, 0], inp[..., Channel.U, :, :]


def state_size(inp: np.ndarray) -> np.ndarray:
    """The state's size ``m = (mean_ij u^2 + mean_i x^2)^(1/2)`` of a network input (the ``rms`` scaling).

    NumPy form of what :meth:`controller.nets.DeepONet.state_scale` computes in torch.

    Parameters
    ----------
    inp : ndarray, shape (B, 3, n+1, n+1)

    Returns
    -------
    ndarray, shape (B,)
        In the units of ``x`` and ``u``.
    """
    inp = np.asarray(inp)
    return np.sqrt(np.square(inp[:, Channel.U]).mean(axis=(1, 2)) + np.square(inp[:, Channel.X, :, 0]).mean(axis=1))


class InputBuffer:
    """A reusable network input of one state, shape (1, 3, n+1, n+1): the latency path of a runtime.

    The delay channel is rewritten only when the delay samples change (compared by their bytes),
    since a run's delay rarely does.

    Parameters
    ----------
    n : int
        Grid intervals.
    tau_rule : callable
        Maps the measured delay samples (shape (n+1,)) to the ones written into channel ``TAU``
        (a runtime: :func:`controller.delay_rules.sanitize_tau`).
    """

    def __init__(self, n: int, tau_rule):
        self.array = np.zeros(input_shape(n, 1), dtype=DTYPE)
        self._tau_rule = tau_rule
        self._tau_key: bytes | None = None

    def fill(self, tau: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Write one checked state into the buffer and return it.

        Parameters
        ----------
        tau, x : ndarray, shape (n+1,), float64
        u : ndarray, shape (n+1, n+1), float64

        Returns
        -------
        ndarray, shape (1, 3, n+1, n+1), float32
            The buffer itself (valid until the next call).
        """
        buf = self.array[0]
        key = tau.tobytes()
        if key != self._tau_key:
            buf[Channel.TAU] = self._tau_rule(tau)[:, None]
            self._tau_key = key
        buf[Channel.U] = u
        buf[Channel.X] = x[:, None]
        return self.array
