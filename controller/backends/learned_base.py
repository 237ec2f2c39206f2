"""What every learned backend shares: its checkpoint, the delay states it accepts, and (for the
operators ``(tau, x, u) -> U``) the network input, whatever runtime evaluates the network. No torch.

:class:`LearnedBackend` is the one entry of every learned backend's ``control`` and
``control_batch``. The delay state ``u`` may come in either form of :mod:`pide.delay_state`: the
grid array ``u(s_i, r_j)`` (shape (n+1, n+1), or (B, n+1, n+1) for a batch), or an
:class:`pide.delay_state.OutletHistory` of ``y(t) = x(1, t)`` (``y`` of shape (H,), or (B, H)). A
history becomes the grid by :func:`pide.delay_state.as_grid`, the one rule (linear interpolation
of ``y`` at the lags ``tau_i (1 - r_j)``, with the measured delay samples) used wherever a history
meets a backend that takes the grid; then the state is checked (shapes, finiteness) and handed to
the subclass's ``_control`` / ``_control_batch``.

:class:`OperatorBackend` adds what the DeepONet and FNO runtimes share: the delay through
:func:`controller.delay_rules.sanitize_tau`, then the network input of
:mod:`controller.input_layout`; a subclass only runs the network
(:class:`controller.backends.onnx_operator.OnnxOperatorBackend`,
:class:`controller.backends.torch_runtime.TorchOperatorBackend`).
"""

from __future__ import annotations

import numpy as np

from controller.backends.base import BackendBase, BackendCapabilities, check_batch, check_state
from controller.delay_rules import TAU_FLOOR, sanitize_tau, sanitize_tau_batch
from controller.input_layout import InputBuffer, pack
from controller.learned import Checkpoint, check_compatible, load_checkpoint, model_kind
from pide.delay_state import as_grid

__all__ = ["LearnedBackend", "OperatorBackend", "open_checkpoint", "gelu_tanh"]

_GELU_C = float(np.sqrt(2.0 / np.pi))


def gelu_tanh(z: np.ndarray) -> np.ndarray:
    """tanh-approximated GELU, as ``torch.nn.GELU(approximate="tanh")``, elementwise (any shape)."""
    return 0.5 * z * (1.0 + np.tanh(_GELU_C * (z + 0.044715 * z * z * z)))


def open_checkpoint(name: str, checkpoint=None, n: int | None = None, c=None, f=None) -> Checkpoint:
    """The verified checkpoint of learned backend ``name``, refused for another grid or plant.

    Parameters
    ----------
    name : str
        Backend name (``"deeponet"``, ``"fno-noisy"``, ``"gain-operator"``, ...): the model kind,
        and the shipped default when ``checkpoint`` is None.
    checkpoint : str or Path, optional
        A checkpoint of that model kind.
    n : int, optional
        Grid intervals of the scenario.
    c, f : callable, optional
        The scenario's coefficients.

    Raises
    ------
    controller.learned.CheckpointError
        One line naming the file and what is wrong.
    """
    kind = model_kind(name)
    ck = load_checkpoint(checkpoint, name if checkpoint is None else kind)
    check_compatible(ck, n=n, c=c, f=f)
    return ck


class LearnedBackend(BackendBase):
    """A backend built from a checkpoint, taking the delay state as a grid or an outlet history.

    Subclasses set ``name``, ``n`` and ``checkpoint`` and implement ``_control`` (one checked
    state: ``tau``, ``x`` of shape (n+1,), ``u`` of shape (n+1, n+1), float64) and
    ``_control_batch`` (B checked states, leading axis B; returns U of shape (B,)).
    """

    checkpoint: Checkpoint
    #: the delay state may be an outlet history (converted here by the one rule)
    accepts_history = True

    def control(self, tau, x, u) -> float:
        """Boundary control ``U`` of one state.

        Parameters
        ----------
        tau : array_like, shape (n+1,)
            Measured delay samples [s].
        x : array_like, shape (n+1,)
            State ``x(s_i)``.
        u : array_like, shape (n+1, n+1), or OutletHistory with ``y`` of shape (H,)
            Delay state on the grid, or the outlet history it is read from (module docstring).

        Returns
        -------
        float

        Raises
        ------
        ValueError
            A shape or a non-finite value, named.
        """
        tau, x, u = check_state(self.n, tau, x, as_grid(u, tau, self.n))
        return self._control(tau, x, u)

    def control_batch(self, tau, x, u) -> np.ndarray:
        """``U`` of B independent states, shape (B,).

        Parameters
        ----------
        tau, x : array_like, shape (B, n+1)
        u : array_like, shape (B, n+1, n+1), or OutletHistory with ``y`` of shape (B, H)
        """
        tau, x, u = check_batch(self.n, tau, x, as_grid(u, tau, self.n))
        return self._control_batch(tau, x, u)

    def _control(self, tau: np.ndarray, x: np.ndarray, u: np.ndarray) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def _control_batch(self, tau: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([self._control(tau[b], x[b], u[b]) for b in range(tau.shape[0])], dtype=float)


class OperatorBackend(LearnedBackend):
    """A learned operator ``(tau, x, u) -> U`` (``deeponet``, ``fno`` and their noisy versions), runtime-neutral.

    Parameters
    ----------
    name : str
        Backend name; picks the model kind and the shipped default checkpoint.
    runtime : str
        ``"onnx"``, ``"eager"`` or ``"torchscript"`` (recorded as :attr:`runtime`).
    checkpoint, n, c, f
        As :func:`open_checkpoint`.

    Subclasses implement ``_run_one(inp)`` (inp: (1, 3, n+1, n+1) float32, the reused buffer) and
    ``_run_batch(inp)`` (inp: (B, 3, n+1, n+1) float32), each returning the network's ``U``, shape (B,).

    Capabilities: no gain cache (no ``cache_size``) and no gain solve at all (``telemetry().solves``
    stays 0, which is exact), no per-run state (one instance serves every run), may be warmed up with a
    zero state, and ``control_batch`` is one network call for the whole batch.
    """

    capabilities = BackendCapabilities(caches_gains=False, per_run_state=False, warm_up=True, batched=True,
                                       reports_solves=True)

    def __init__(self, name: str, runtime: str, checkpoint=None, n: int | None = None, c=None, f=None):
        self.name = name
        self.kind = model_kind(name)
        self.runtime = runtime
        self.checkpoint = open_checkpoint(name, checkpoint, n=n, c=c, f=f)
        self.n = self.checkpoint.n
        self._one = InputBuffer(self.n, lambda tau: sanitize_tau(tau, TAU_FLOOR))

    def _control(self, tau, x, u) -> float:
        return float(self._run_one(self._one.fill(tau, x, u))[0])

    def _control_batch(self, tau, x, u) -> np.ndarray:
        return np.asarray(self._run_batch(pack(sanitize_tau_batch(tau, TAU_FLOOR), x, u)), dtype=float)

    def _run_one(self, inp: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _run_batch(self, inp: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError
