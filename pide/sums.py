"""Sums of products in NumPy's pairwise order: the exact laws' U and the plant's ||x||^2, one call each.

``np.add.reduce(np.multiply(w, v))`` sums the products pairwise (blocks of eight running sums), in
an order that does not depend on how the arrays lie in memory, unlike a BLAS dot product. Every
path that computes one of these sums (one state, a decoded state read in place, a batch) goes
through here, so each gives the same bits. Where ``pide._sums_native`` is built (pide.native) a sum
is one compiled call with no temporary array; its results are NumPy's, bit for bit
(tests/test_native.py). These functions do no I/O and hold no state.
"""

from __future__ import annotations

import numpy as np

from pide import native

__all__ = ["weighted_square_sum", "weighted_sum", "weighted_sum_at", "reference_sums"]

_add_reduce, _multiply = np.add.reduce, np.multiply
_F8 = np.dtype("<f8")
_compiled = native.load("pide._sums_native")


def weighted_sum(w: np.ndarray, v: np.ndarray) -> float:
    """``sum_k w_k v_k`` for float64 vectors of one length, shape (K,), summed pairwise."""
    return float(_add_reduce(_multiply(w, v)))


def weighted_sum_at(w: np.ndarray, values: np.ndarray | bytes, start: int) -> float:
    """``sum_k w_k v_{start+k}``, k < K = len(w), for ``values`` a float64 vector or raw float64 bytes (a decoded
    message's buffer, read in place); summed as :func:`weighted_sum` sums.

    Raises
    ------
    ValueError
        If ``values`` holds fewer than ``start + K`` values.
    """
    v = values if isinstance(values, np.ndarray) else np.frombuffer(values, dtype=_F8)
    if start < 0 or start + w.size > v.size:
        raise ValueError(f"weighted sum: {w.size} weights for values {start}.. of {v.size}")
    return float(_add_reduce(_multiply(w, v[start:start + w.size])))


def weighted_square_sum(w: np.ndarray, x: np.ndarray) -> float:
    """``sum_i w_i x_i^2`` of one profile, shape (n+1,), summed as ``np.add.reduce(x * x * w)`` sums (and so
    as :func:`pide.norms.l2_norm` sums each profile). NaN or inf when ``x`` is not finite."""
    return float(_add_reduce(_multiply(x * x, w)))


#: the three sums in NumPy, whatever is built (what the compiled ones must equal)
reference_sums = (weighted_sum, weighted_sum_at, weighted_square_sum)

if _compiled is not None:
    # the compiled functions themselves, not wrappers: a sum is then one call on the hot path (a Python frame on a
    # cold cache costs about as much as the sum)
    weighted_sum = _compiled.weighted_sum            # noqa: F811
    weighted_sum_at = _compiled.weighted_sum         # noqa: F811
    weighted_square_sum = _compiled.weighted_sum_sq  # noqa: F811
