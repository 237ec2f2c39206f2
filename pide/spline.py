"""A not-a-knot cubic spline through samples on a uniform grid, in NumPy alone.

The delay profile needs tau' from samples of tau. SciPy's ``CubicSpline`` does that, but importing
``scipy.interpolate`` costs about 0.4 s of every node's start (it pulls in ``scipy.optimize``,
``scipy.special``, ``scipy.sparse``...), which is most of a node's start-up. On a uniform grid the spline's
equations have a closed-form solution, so this module solves them with a few vector operations instead.

The slopes ``m_i`` of the spline at the knots satisfy, for the interior knots ``i = 1 .. N-2``,

    m_{i-1} + 4 m_i + m_{i+1} = 3 (y_{i+1} - y_{i-1}) / h,

and the not-a-knot rule (one cubic across the first two and across the last two intervals) gives

    m_0 - m_2 = 2 (delta_0 - delta_1),   m_{N-3} - m_{N-1} = 2 (delta_{N-3} - delta_{N-2}),

with ``delta_k = (y_{k+1} - y_k) / h``. The interior recurrence is a convolution with ``(1, 4, 1)``, whose
inverse on the line is ``r^|k| / (2 sqrt 3)`` with ``r = sqrt 3 - 2`` (the root of ``r^2 + 4 r + 1 = 0`` inside the
unit circle). So a particular solution is that kernel convolved with the right-hand side, and the two boundary
rows fix the two homogeneous solutions ``r^i`` and ``r^(N-1-i)``. Truncating the kernel where ``|r|^k < 1e-18``
leaves the result within rounding of an exact solve (tests compare it with SciPy's to 1e-13).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["UniformCubicSpline"]

_R = math.sqrt(3.0) - 2.0
#: taps of the truncated inverse kernel on each side: |r|^31 < 1e-17
_TAPS = 31
_KERNEL = _R ** np.abs(np.arange(-_TAPS, _TAPS + 1)) / (2.0 * math.sqrt(3.0))


class UniformCubicSpline:
    """The not-a-knot cubic spline through ``(i h, y_i)``, ``i = 0 .. N-1``, ``h = 1 / (N - 1)``, on [0, 1].

    Parameters
    ----------
    y : ndarray, shape (N,)
        Finite samples at ``s_i = i / (N - 1)``, ``N >= 4``.

    Notes
    -----
    Outside [0, 1] the first or last cubic piece is continued (as SciPy's ``extrapolate=True`` does).
    """

    def __init__(self, y: np.ndarray) -> None:
        y = np.asarray(y, dtype=float)
        if y.ndim != 1 or y.size < 4:
            raise ValueError(f"a not-a-knot spline needs samples of shape (N,) with N >= 4, got shape {y.shape}")
        n = y.size
        self._h = 1.0 / (n - 1)
        self._y = y
        self._m = _slopes(y, self._h)

    def __call__(self, s: np.ndarray) -> np.ndarray:
        """The spline at ``s`` (ndarray, any shape), same shape."""
        t, y0, y1, hm0, hm1 = self._piece(s)
        t2 = t * t
        t3 = t2 * t
        return ((2 * t3 - 3 * t2 + 1) * y0 + (t3 - 2 * t2 + t) * hm0
                + (3 * t2 - 2 * t3) * y1 + (t3 - t2) * hm1)

    def derivative(self, s: np.ndarray) -> np.ndarray:
        """The spline's first derivative at ``s`` (ndarray, any shape), same shape (units of y per unit s)."""
        t, y0, y1, hm0, hm1 = self._piece(s)
        t2 = t * t
        return ((6 * t2 - 6 * t) * (y0 - y1) + (3 * t2 - 4 * t + 1) * hm0 + (3 * t2 - 2 * t) * hm1) / self._h

    def _piece(self, s: np.ndarray):
        """Local coordinate of ``s`` in its piece, the piece's end values and its end slopes times h."""
        u = np.asarray(s, dtype=float) / self._h
        i = np.clip(np.floor(u), 0, self._y.size - 2).astype(np.intp)
        t = u - i
        return (t, self._y[i], self._y[i + 1], self._h * self._m[i], self._h * self._m[i + 1])


def _slopes(y: np.ndarray, h: float) -> np.ndarray:
    """Slopes at the knots of the not-a-knot spline through ``y`` (shape (N,), N >= 4), spacing ``h``."""
    n = y.size
    delta = np.diff(y) / h                        # (N-1,)
    rhs = 3.0 * (delta[:-1] + delta[1:])          # interior knots 1 .. N-2
    # particular solution on the whole line, then read at knots 0 .. N-1
    full = np.convolve(rhs, _KERNEL)              # knot i sits at full[i - 1 + _TAPS]
    p = full[_TAPS - 1:_TAPS - 1 + n]
    idx = np.arange(n, dtype=float)
    u = _R ** idx                                  # homogeneous solutions of the interior rows
    v = _R ** (n - 1 - idx)
    e0 = 2.0 * (delta[0] - delta[1]) - (p[0] - p[2])
    e1 = 2.0 * (delta[-2] - delta[-1]) - (p[-3] - p[-1])
    a = np.array([[u[0] - u[2], v[0] - v[2]], [u[-3] - u[-1], v[-3] - v[-1]]])
    ca, cb = np.linalg.solve(a, np.array([e0, e1]))
    return p + ca * u + cb * v
