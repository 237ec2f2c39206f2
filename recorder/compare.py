"""One comparison of two control sequences by seq: the applied U against a shadow, a replay, a recording.

``pide up`` (applied - shadow), ``pide replay`` (answers - recorded U) and ``pide report`` all use
:func:`control_difference`, so the three say the same thing about the same two sequences.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["control_difference", "scaled_rms"]


def scaled_rms(a: np.ndarray) -> float:
    """Root mean square of finite values ``a`` (shape (k,), k >= 1), scaled so that values near 1e308 do not
    overflow."""
    scale = float(np.max(np.abs(a)))
    if scale == 0.0:
        return 0.0
    return scale * float(np.sqrt(np.mean((a / scale) ** 2)))


def control_difference(a: Mapping[int, float], b: Mapping[int, float]) -> dict:
    """``a[seq] - b[seq]`` over the seqs both hold.

    Parameters
    ----------
    a, b : mapping of int to float
        U by seq (any units; both the same).

    Returns
    -------
    dict
        ``compared`` (seqs in both), ``non_finite`` (of those, differences that are not finite: left out of
        the two figures), ``max_abs_diff`` and ``rms_diff`` (None when no finite difference).
    """
    common = sorted(set(a) & set(b))
    d = np.array([a[k] - b[k] for k in common], dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        fin = d[np.isfinite(d)]
    return {"compared": len(common), "non_finite": int(d.size - fin.size),
            "max_abs_diff": float(np.abs(fin).max()) if fin.size else None,
            "rms_diff": scaled_rms(fin) if fin.size else None}
