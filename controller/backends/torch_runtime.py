"""Torch runtimes of the ``deeponet`` / ``fno`` checkpoints: ``runtime="eager"`` or ``"torchscript"``.

Needs the ``train`` extra (torch). The default inference path (:mod:`controller.backends.onnx_operator`)
never imports this module; it reaches it by name only when one of these runtimes is asked for.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from controller.backends.base import BackendBase, check_batch, check_state
from controller.delay_rules import TAU_FLOOR, sanitize_tau, sanitize_tau_batch
from controller.learned import check_compatible, load_checkpoint
from controller.nets import build_model


class TorchOperatorBackend(BackendBase):
    """A ``deeponet`` / ``fno`` checkpoint run by torch (``runtime`` ``"eager"`` or ``"torchscript"``)."""

    def __init__(self, name: str, runtime: str, checkpoint=None, n=None, c=None, f=None):
        self.name = name
        self.kind = name.removesuffix("-noisy")
        self.checkpoint = load_checkpoint(checkpoint, name if checkpoint is None else self.kind)
        check_compatible(self.checkpoint, n=n, c=c, f=f)
        model = build_model(self.kind, self.checkpoint.meta["model_args"])
        want = model.state_dict()
        model.load_state_dict({k: torch.from_numpy(np.array(self.checkpoint.tensors[k])).reshape(want[k].shape)
                               for k in want})
        model.eval()
        self.model = model
        self.n = self.checkpoint.n
        self.runtime = runtime
        n1 = self.n + 1
        self._buf = np.zeros((1, 3, n1, n1), dtype=np.float32)
        self._inp = torch.from_numpy(self._buf)
        if runtime == "torchscript":
            net = model.folded().eval() if self.kind == "deeponet" else model
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._fn = torch.jit.freeze(torch.jit.trace(net, self._inp))
        else:
            self._fn = model

    def control(self, tau, x, u) -> float:
        """U of one state."""
        tau, x, u = check_state(self.n, tau, x, u)
        self._buf[0, 0] = u
        self._buf[0, 1] = sanitize_tau(tau, TAU_FLOOR)[:, None]
        self._buf[0, 2] = x[:, None]
        with torch.inference_mode():
            return float(self._fn(self._inp)[0])

    def control_batch(self, tau, x, u) -> np.ndarray:
        """U of B states, shape (B,)."""
        tau, x, u = check_batch(self.n, tau, x, u)
        inp = np.empty((tau.shape[0], 3, self.n + 1, self.n + 1), dtype=np.float32)
        inp[:, 0] = u
        inp[:, 1] = sanitize_tau_batch(tau, TAU_FLOOR)[:, :, None]
        inp[:, 2] = x[:, :, None]
        with torch.inference_mode():
            return self.model(torch.from_numpy(inp)).double().numpy()


def make_eager(name: str, checkpoint=None, n=None, c=None, f=None) -> TorchOperatorBackend:
    """``runtime="eager"``: the plain torch model."""
    return TorchOperatorBackend(name, "eager", checkpoint=checkpoint, n=n, c=c, f=f)


def make_torchscript(name: str, checkpoint=None, n=None, c=None, f=None) -> TorchOperatorBackend:
    """``runtime="torchscript"``: traced and frozen (the DeepONet folded first)."""
    return TorchOperatorBackend(name, "torchscript", checkpoint=checkpoint, n=n, c=c, f=f)
