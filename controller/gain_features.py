"""Fixed (NumPy) ingredients of the gain operator's row features, shared by the network and its backend.

Row ``i`` of ``W_u`` is read by the exact law at ``(q, p / tau(q))`` for ``q`` near ``s_i``; the row
features evaluate ``tau`` at nine points ``q = s_i + o h`` through the same not-a-knot cubic spline
the exact law uses (:meth:`pide.delay.DelayProfile.from_samples`), a fixed linear map of the samples.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ROW_OFFSETS", "spline_matrix"]

#: offsets (in cells) of the points around s_i where the row features read rho = q / tau(q):
#: s_i itself and the 2-point Gauss nodes of the half cells on both sides (where the exact
#: law's quadrature reads u).
_G = (0.25 - 0.25 / 3 ** 0.5, 0.25 + 0.25 / 3 ** 0.5, 0.75 - 0.25 / 3 ** 0.5, 0.75 + 0.25 / 3 ** 0.5)
ROW_OFFSETS = tuple(sorted([-g for g in _G] + [0.0] + list(_G)))


def spline_matrix(n: int, offsets=ROW_OFFSETS) -> np.ndarray:
    """Linear map from delay samples to their not-a-knot cubic spline at ``q = s_i + o h``.

    The exact law evaluates ``tau`` between the grid points through that spline
    (:meth:`pide.delay.DelayProfile.from_samples`); it is linear in the samples.

    Returns
    -------
    ndarray, shape (len(offsets), n+1, n+1)
        ``P[k, i, m]``: weight of sample ``m`` in ``tau(clip(s_i + offsets[k] / n, 0, 1))``.
    """
    from scipy.interpolate import CubicSpline

    s = np.linspace(0.0, 1.0, n + 1)
    eye = np.eye(n + 1)
    sp = CubicSpline(s, eye, axis=0)
    return np.stack([sp(np.clip(s + o / n, 0.0, 1.0)) for o in offsets])
