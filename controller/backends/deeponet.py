"""The ``deeponet-state`` backend (and ``deeponet-state-noisy``, the paper's DN_d): the paper's DeepONet
``(tau, x, u) -> U`` on the grid state, through ONNX Runtime (:mod:`controller.backends.onnx_operator`), no torch.

(``deeponet`` is the kernel DeepONet, :mod:`controller.backends.kernel_deeponet`.)"""

from __future__ import annotations

from controller.backends.onnx_operator import make_factory

__all__ = ["make", "make_noisy"]

#: ``make_backend("deeponet-state", checkpoint=None, n=None, c=None, f=None, runtime="onnx", threads=1)``
make = make_factory("deeponet-state")
#: the same with the shipped noisy-delay checkpoint as default
make_noisy = make_factory("deeponet-state-noisy")
