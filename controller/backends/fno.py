"""The ``fno`` backend (and ``fno-noisy``, the paper's FN_d): a Fourier neural operator
``(tau, x, u) -> U`` (:class:`controller.nets.FNO`) through ONNX Runtime
(:mod:`controller.backends.onnx_operator`), no torch."""

from __future__ import annotations

from controller.backends.onnx_operator import make_factory

__all__ = ["make", "make_noisy"]

#: ``make_backend("fno", checkpoint=None, n=None, c=None, f=None, runtime="onnx", threads=1)``
make = make_factory("fno")
#: the same with the shipped noisy-delay checkpoint as default
make_noisy = make_factory("fno-noisy")
