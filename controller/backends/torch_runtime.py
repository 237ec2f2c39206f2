"""Torch runtimes of the ``deeponet`` / ``fno`` checkpoints: ``runtime="eager"`` or ``"torchscript"``.

Needs the ``train`` extra (torch). The default inference path (:mod:`controller.backends.onnx_operator`)
never imports this module; it reaches it by name only when one of these runtimes is asked for. The
state's entry, the delay rule and the network input are those of every learned operator
(:class:`controller.backends.learned_base.OperatorBackend`); this module only runs the network.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from controller.backends.learned_base import OperatorBackend
from controller.nets import build_model

__all__ = ["TorchOperatorBackend", "make_eager", "make_torchscript"]


class TorchOperatorBackend(OperatorBackend):
    """A ``deeponet`` / ``fno`` checkpoint run by torch.

    Parameters
    ----------
    name : str
        Backend name (``"deeponet"``, ``"fno"``, ``"deeponet-noisy"``, ``"fno-noisy"``).
    runtime : {"eager", "torchscript"}
        ``"eager"``: the torch model as it is. ``"torchscript"``: single states through the model
        traced and frozen (the DeepONet folded first, as in its ONNX export); batches through the
        eager model.
    checkpoint, n, c, f
        As :class:`controller.backends.onnx_operator.OnnxOperatorBackend`.
    """

    def __init__(self, name: str, runtime: str, checkpoint=None, n=None, c=None, f=None):
        super().__init__(name, runtime, checkpoint=checkpoint, n=n, c=c, f=f)
        model = build_model(self.kind, self.checkpoint.meta["model_args"])
        want = model.state_dict()
        model.load_state_dict({k: torch.from_numpy(np.array(self.checkpoint.tensors[k])).reshape(want[k].shape)
                               for k in want})
        model.eval()
        self.model = model
        self._inp = torch.from_numpy(self._one.array)       # shares the single-state buffer
        if runtime == "torchscript":
            net = model.folded().eval() if self.kind == "deeponet" else model
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._fn = torch.jit.freeze(torch.jit.trace(net, self._inp))
        else:
            self._fn = model

    def _run_one(self, inp: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self._fn(self._inp).numpy()              # self._inp is ``inp``, the reused buffer, as a tensor

    def _run_batch(self, inp: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return self.model(torch.from_numpy(inp)).double().numpy()


def make_eager(name: str, checkpoint=None, n=None, c=None, f=None) -> TorchOperatorBackend:
    """``runtime="eager"``: the plain torch model."""
    return TorchOperatorBackend(name, "eager", checkpoint=checkpoint, n=n, c=c, f=f)


def make_torchscript(name: str, checkpoint=None, n=None, c=None, f=None) -> TorchOperatorBackend:
    """``runtime="torchscript"``: traced and frozen (the DeepONet folded first)."""
    return TorchOperatorBackend(name, "torchscript", checkpoint=checkpoint, n=n, c=c, f=f)
