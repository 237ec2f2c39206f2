"""What a controller does with measured delay samples that are not an admissible delay.

Measurement noise can make samples non-positive or break the class condition
``tau' < 1 where tau(s) < s``. :func:`sanitize_tau` maps any samples to an admissible
delay without NaN (what the learned backends are fed); :func:`admissible_tau` finds samples
that the exact law's cubic-spline check accepts (what the exact law is fed); :func:`filtered_profile` is the
profile of a noisy measurement after :func:`filter_tau` (what the exact law is fed with its delay filter on).
Pure NumPy.
"""

from __future__ import annotations

import numpy as np

from pide.delay import DelayDomainError, DelayProfile

#: Default positive floor for noisy delay samples, seconds.  Half the smallest
#: value of tau(1) in the paper's D2 family (0.4 e^{-2.4} = 0.036).
TAU_FLOOR = 0.018
#: most smoothing passes of :func:`admissible_tau`
ADMISSIBLE_PASSES = 50


def sanitize_tau(tau, floor: float = TAU_FLOOR, min_slope: float = 0.5) -> np.ndarray:
    """Map measured delay samples to an admissible delay, never NaN.

    Rule, in order:

    1. non-finite samples are replaced by the floor;
    2. every sample is clipped to ``tau_i >= floor`` (delays are positive);
    3. projection onto the class condition "tau' < 1 where tau(s) < s": with
       ``g = s - tau``, build ``g_p`` from ``s = 0`` upwards as
       ``g_p[i] = max(g[i], g_p[i-1])``, and, once ``g_p`` is positive,
       ``g_p[i] = max(g[i], g_p[i-1] + min_slope * h)`` (so ``tau' <= 1 - min_slope``
       between samples there, which the cubic spline of the exact law then
       keeps below 1); where ``g_p > 0`` the delay becomes ``s - g_p``
       (``>= floor``, since it is a previous admissible sample plus a shift).
       Where ``g_p <= 0`` (every D1 delay, and D2 below ``q*``) the samples are kept.

    A delay of the paper's D2 family has ``g' > 1`` where ``g > 0``, so clean
    samples pass unchanged.

    Parameters
    ----------
    tau : array_like, shape (n+1,)
        Measured delay on the grid ``s_i = i/n``, seconds.
    floor : float
        Smallest admissible delay, seconds.
    min_slope : float
        Smallest slope of ``g`` imposed where ``g > 0`` (dimensionless, in [0, 1)).

    Returns
    -------
    ndarray, shape (n+1,), float64
        The sanitized delay; equal to ``tau`` when ``tau`` is already admissible
        with margin.
    """
    tau = np.array(tau, dtype=np.float64, copy=True)
    tau[~np.isfinite(tau)] = floor
    tau = np.maximum(tau, floor)
    n = tau.size - 1
    s = np.linspace(0.0, 1.0, tau.size)
    g = s - tau
    if g.max() <= 0:
        return tau
    # gp[i] = max(g[i], gp[i-1]) until gp first turns positive (at i0, where gp[i0] = g[i0]), then
    # gp[i] = max(g[i], gp[i-1] + step), i.e. gp[i] = step*i + max_{i0 <= k <= i} (g[k] - step*k)
    gp = np.maximum.accumulate(g)
    step = min_slope / n
    i0 = int(np.argmax(gp > 0))
    k = np.arange(i0, gp.size)
    gp[i0:] = step * k + np.maximum.accumulate(g[i0:] - step * k)
    pos = (gp > 0) & (gp != g)
    tau[pos] = np.maximum(s[pos] - gp[pos], floor)
    return tau


def sanitize_tau_batch(tau, floor: float = TAU_FLOOR, min_slope: float = 0.5) -> np.ndarray:
    """:func:`sanitize_tau` of every row of ``tau`` (shape (B, n+1)), vectorised; the same values row by row."""
    tau = np.array(tau, dtype=np.float64, copy=True)
    if tau.ndim != 2:
        raise ValueError(f"tau: expected shape (B, n+1), got {tau.shape}")
    tau[~np.isfinite(tau)] = floor
    tau = np.maximum(tau, floor)
    n = tau.shape[1] - 1
    s = np.linspace(0.0, 1.0, n + 1)
    g = s - tau
    any_pos = g.max(axis=1) > 0
    if not any_pos.any():
        return tau
    gp = np.maximum.accumulate(g, axis=1)
    step = min_slope / n
    i0 = np.argmax(gp > 0, axis=1)[:, None]
    k = np.arange(n + 1)[None, :]
    after = k >= i0
    acc = np.maximum.accumulate(np.where(after, g - step * k, -np.inf), axis=1)
    gp = np.where(after, step * k + acc, gp)
    pos = (gp > 0) & (gp != g) & any_pos[:, None]
    return np.where(pos, np.maximum(s - gp, floor), tau)


def admissible_tau(tau, max_passes: int = ADMISSIBLE_PASSES) -> tuple[np.ndarray, str]:
    """Delay samples that the exact law accepts, for a (noisy) measurement.

    The exact law checks the not-a-knot cubic spline through the samples
    (:class:`pide.delay.DelayProfile`). Rule: the raw samples if they pass; else
    :func:`sanitize_tau`; else that followed by passes of the
    ``[1, 2, 1] / 4`` smoothing (end samples kept), each pass re-sanitized, until
    the spline passes.

    Parameters
    ----------
    tau : array_like, shape (n+1,)
        Measured delay samples, seconds.
    max_passes : int
        Most smoothing passes.

    Returns
    -------
    tau : ndarray, shape (n+1,)
    how : str
        ``"raw"``, ``"sanitized"`` or ``"smoothed-K"`` (K passes).

    Raises
    ------
    ValueError
        If no admissible samples were found within ``max_passes``.
    """
    samples, _, how = _first_admissible(tau, max_passes)
    return samples, how


def _first_admissible(tau, max_passes: int) -> tuple[np.ndarray, DelayProfile, str]:
    """The rule of :func:`admissible_tau`: the samples (shape (n+1,)), the profile the check built of them, and
    how they were found."""
    t = np.asarray(tau, dtype=float)

    def profile_or_none(v: np.ndarray) -> DelayProfile | None:
        try:
            return DelayProfile.from_samples(v)
        except DelayDomainError:
            return None

    prof = profile_or_none(t) if np.isfinite(t).all() else None
    if prof is not None:
        return t.copy(), prof, "raw"
    t = sanitize_tau(t)
    prof = profile_or_none(t)
    if prof is not None:
        return t, prof, "sanitized"
    for k in range(1, max_passes + 1):
        t = t.copy()
        t[1:-1] = 0.25 * t[:-2] + 0.5 * t[1:-1] + 0.25 * t[2:]
        t = sanitize_tau(t)
        prof = profile_or_none(t)
        if prof is not None:
            return t, prof, f"smoothed-{k}"
    raise ValueError("no admissible delay found for the measured samples")


#: noise level the delay filter assumes by default [time units]: the paper's robustness test (Gaussian, sigma = 0.05)
FILTER_SIGMA = 0.05
#: bisection steps of the filter's smoothing parameter (log10 lambda over [-12, 3]; 16 steps: 2.3e-4 decades)
_FILTER_STEPS = 16


def filter_tau(tau, sigma: float = FILTER_SIGMA, floor: float = TAU_FLOOR, min_slope: float = 0.5) -> np.ndarray:
    """A noisy delay measurement made smooth and admissible: the delay filter of ``--tau-filter smooth``.

    Rule:

    1. non-finite samples are replaced by the median of the finite ones (the floor if none is finite);
    2. a cubic smoothing spline (:func:`scipy.interpolate.make_smoothing_spline`) through the samples, its
       smoothing parameter chosen by the discrepancy principle: the largest ``lambda`` whose mean squared
       residual is at most ``sigma**2`` (the spline explains the samples no better than the noise allows);
       with ``sigma = 0`` the samples are kept;
    3. :func:`sanitize_tau` of the spline's values on the grid: ``tau >= floor`` and, where ``tau < s``, a
       slope ``tau' <= 1 - min_slope``, which bounds the factor ``1 / g'(p) = 1 / (1 - tau'(p))`` of the kernel's
       boundary term by ``1 / min_slope``.

    Parameters
    ----------
    tau : array_like, shape (n+1,)
        Measured delay on the grid ``s_i = i/n`` [time units].
    sigma : float
        Standard deviation of the measurement noise [time units], >= 0.
    floor, min_slope : float
        As :func:`sanitize_tau`.

    Returns
    -------
    ndarray, shape (n+1,), float64
    """
    t = np.array(tau, dtype=np.float64, copy=True)
    finite = np.isfinite(t)
    t[~finite] = np.median(t[finite]) if finite.any() else floor
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"delay filter: sigma must be a number >= 0, got {sigma!r}")
    if sigma > 0 and t.size >= 5:
        # imported here: scipy.interpolate costs ~0.4 s of a node's start, and only a noisy delay needs it
        from scipy.interpolate import make_smoothing_spline

        s = np.linspace(0.0, 1.0, t.size)
        lo, hi = -12.0, 3.0
        for _ in range(_FILTER_STEPS):
            mid = 0.5 * (lo + hi)
            resid = make_smoothing_spline(s, t, lam=10.0 ** mid)(s) - t
            if float(np.mean(resid * resid)) > sigma * sigma:
                hi = mid
            else:
                lo = mid
        t = make_smoothing_spline(s, t, lam=10.0 ** lo)(s)
    return sanitize_tau(t, floor, min_slope)


def filtered_profile(tau, sigma: float = FILTER_SIGMA) -> DelayProfile:
    """The delay profile of a noisy measurement: :func:`admissible_tau` of :func:`filter_tau`, one spline built.

    Parameters
    ----------
    tau : array_like, shape (n+1,)
        Measured delay on the grid ``s_i = i/n`` [time units].
    sigma : float
        Standard deviation of the measurement noise [time units], >= 0.

    Returns
    -------
    DelayProfile
        The profile of ``admissible_tau(filter_tau(tau, sigma=sigma))[0]``.

    Raises
    ------
    ValueError
        If no admissible samples were found (:func:`admissible_tau`).
    """
    return _first_admissible(filter_tau(tau, sigma=sigma), ADMISSIBLE_PASSES)[1]
