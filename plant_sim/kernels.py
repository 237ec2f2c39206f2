"""Compiled loops of the characteristics plant's substep, when numba is installed (optional: ``pip install numba``).

:meth:`plant_sim.characteristics.CharacteristicsPlant.step` spends most of a substep outside its two
matrix-vector products, in a dozen NumPy calls on vectors of 201 values and a gather, a product and a
``bincount`` over the 2278 quadrature nodes of the delayed term. The two functions here do the same
arithmetic as those calls, element by element in the same order (no fused multiply-add, no reordered
sums: numba without ``fastmath``), so the plant gives the very same bits with or without them (tested
against the NumPy step); the two products stay with BLAS, as in the NumPy step.

Without numba, or with ``PIDE_NUMBA=0`` in the environment, :func:`load` gives None and the plant
steps with NumPy alone. numba is imported only by :func:`load`, when the first such plant is made (about
0.6 s, and as long again to load the compiled code from ``__pycache__``; the first time ever it compiles).
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["load", "NUMBA_ENV"]

#: set to "0" to step with NumPy even where numba is installed
NUMBA_ENV = "PIDE_NUMBA"


def _predictor(x, U, Ax0, c, ypad, k, i0, i1, w0, th, zero, dt, pred):  # pragma: no cover - compiled
    """``S0 = Ax0 + c * y(t_k - tau)`` (the lag read of ``_Lag.padded``) and the Euler predictor into ``pred``.

    Returns ``S0`` (shape (M+1,)). ``zero``: the lags that read exactly 0 at this ``k`` (the jump at t = 0).
    """
    m = x.size
    lag = np.empty(m)
    for i in range(m):
        lag[i] = w0[i] * ypad[i0[i] + k] + th[i] * ypad[i1[i] + k]
    for z in zero:
        lag[z] = 0.0
    S0 = np.empty(m)
    for i in range(m):
        S0[i] = Ax0[i] + c[i] * lag[i]
    pred[0] = U
    for i in range(1, m):
        pred[i] = x[i - 1] + dt * S0[i - 1]
    return S0


def _corrector(x, U, Ax0, Apred, ypad, k, i0, i1, w0, th, zero, weight, cell, half_dt, new):  # pragma: no cover
    """The delayed integral ``D`` (the quadrature's lag reads, weighted, summed per cell in node order as
    ``np.bincount`` sums) and the corrector ``new[1:] = x[:-1] + dt/2 (Ax0[:-1] + Apred[1:]) + D[1:]``."""
    nodes = i0.size
    lag = np.empty(nodes)
    for i in range(nodes):
        lag[i] = w0[i] * ypad[i0[i] + k] + th[i] * ypad[i1[i] + k]
    for z in zero:
        lag[z] = 0.0
    m = x.size
    D = np.zeros(m)
    for i in range(nodes):
        D[cell[i]] += weight[i] * lag[i]
    new[0] = U
    for i in range(1, m):
        new[i] = x[i - 1] + half_dt * (Ax0[i - 1] + Apred[i]) + D[i]


_loaded: tuple | None = None
_tried = False


def load() -> tuple | None:
    """``(predictor, corrector)`` compiled (numba imported, and the compiled code loaded or built, on the first
    call, then ready: a plant calls it when it is made, not on its first step), or None without numba or with
    ``PIDE_NUMBA=0``."""
    global _loaded, _tried
    if _tried:
        return _loaded
    _tried = True
    if os.environ.get(NUMBA_ENV, "1") == "0":
        return None
    try:
        from numba import njit
    except ImportError:
        return None
    predictor = njit(cache=True, nogil=True)(_predictor)
    corrector = njit(cache=True, nogil=True)(_corrector)
    # one call on small arrays of the plant's types: compiled (or loaded from the cache) now
    f, i, none = np.zeros(3), np.zeros(3, dtype=np.intp), np.zeros(0, dtype=np.intp)
    predictor(f, 0.0, f, f, f, 0, i, i, f, f, none, 0.1, np.zeros(3))
    corrector(f, 0.0, f, f, f, 0, i, i, f, f, none, f, i, 0.05, np.zeros(3))
    _loaded = (predictor, corrector)
    return _loaded
