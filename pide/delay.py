"""The delay profile tau(s) and the quantities the kernel and the control law derive from it.

With ``g(s) = s - tau(s)``, the classes are D1 (``tau(1) >= 1``, so ``g <= 0``) and
D2 (``tau(1) < 1``: ``gbar = g(1) > 0``, ``g`` increasing where positive, and
``q* = g^{-1}(0)`` is where ``tau(q*) = q*``). See docs/MATH.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pide.errors import InputError
from pide.spline import UniformCubicSpline

#: points of the fine grid on which a profile is checked and inverted.
CHECK_POINTS = 2049


class DelayDomainError(InputError):
    """tau is not in the admissible set D; the message names the condition and where it fails."""


@dataclass(frozen=True)
class DelayProfile:
    """A delay profile tau on [0, 1] with derivative, class and inverse of g.

    Build it with :meth:`from_callable` or :meth:`from_samples`; both validate.

    Attributes
    ----------
    tau : callable
        ``tau(s)`` for ``s`` array-like in [0, 1]; returns ndarray of the same shape (time units).
    dtau : callable
        ``tau'(s)``, same shape (dimensionless).
    domain : str
        ``"D1"`` or ``"D2"``.
    gbar : float
        ``sup g = 1 - tau(1)`` in D2; ``max g`` (<= 0) in D1.
    q_star : float
        ``g^{-1}(0)`` in D2; 1.0 in D1 (so the D1 law is the D2 law with ``q* = 1``).
    tau_min, tau_max : float
        Extremes of tau on [0, 1].
    """

    tau: Callable[[np.ndarray], np.ndarray]
    dtau: Callable[[np.ndarray], np.ndarray]
    domain: str
    gbar: float
    q_star: float
    tau_min: float
    tau_max: float
    _g_fine: np.ndarray  # g on the increasing branch [q*, 1], shape (m,)
    _s_fine: np.ndarray  # matching s, shape (m,)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_callable(cls, tau: Callable[[np.ndarray], np.ndarray], name: str = "tau") -> "DelayProfile":
        """Profile from a vectorised callable; tau' comes from a cubic spline on a fine grid.

        Parameters
        ----------
        tau : callable
            ``tau(s) -> ndarray`` for ``s`` an ndarray in [0, 1].
        name : str
            Used in error messages.
        """
        s = np.linspace(0.0, 1.0, CHECK_POINTS)
        vals = np.asarray(tau(s), dtype=float)
        if vals.shape != s.shape:
            raise DelayDomainError(f"{name}: callable returned shape {vals.shape} for input shape {s.shape}")
        bad = ~np.isfinite(vals)
        if bad.any():
            i = int(np.argmax(bad))
            raise DelayDomainError(f"{name}: tau is not finite at s = {s[i]:.4g} ({vals[i]})")
        d = UniformCubicSpline(vals).derivative

        def tau_fn(x, _t=tau):
            return np.asarray(_t(np.asarray(x, dtype=float)), dtype=float)

        return cls._build(tau_fn, d, s, vals, name)

    @classmethod
    def from_samples(cls, samples: np.ndarray, name: str = "tau") -> "DelayProfile":
        """Profile from samples on the uniform grid ``s_i = i/n``, through a not-a-knot cubic spline.

        Parameters
        ----------
        samples : ndarray, shape (n+1,)
            tau(s_i), n >= 3 (time units).
        name : str
            Used in error messages.
        """
        samples = np.asarray(samples, dtype=float)
        if samples.ndim != 1 or samples.size < 4:
            raise DelayDomainError(f"{name}: expected samples of shape (n+1,) with n >= 3, got shape {samples.shape}")
        bad = ~np.isfinite(samples)
        if bad.any():
            i = int(np.argmax(bad))
            raise DelayDomainError(f"{name}: sample {i} (s = {i / (samples.size - 1):.4g}) is not finite "
                                   f"({samples[i]})")
        grid = np.linspace(0.0, 1.0, samples.size)
        spline = UniformCubicSpline(samples)
        s = np.linspace(0.0, 1.0, CHECK_POINTS)
        # the grid values themselves must be checked too (the spline passes through them)
        if samples.min() <= 0:
            i = int(np.argmin(samples))
            raise DelayDomainError(f"{name}: tau(s) > 0 fails at s = {grid[i]:.4g} (sample {i} = {samples[i]:.6g})")
        return cls._build(spline, spline.derivative, s, spline(s), name)

    @classmethod
    def _build(cls, tau_fn, dtau_fn, s, vals, name) -> "DelayProfile":
        bad = ~np.isfinite(vals)
        if bad.any():
            i = int(np.argmax(bad))
            raise DelayDomainError(f"{name}: tau is not finite at s = {s[i]:.4g} ({vals[i]})")
        if vals.min() <= 0:
            i = int(np.argmin(vals))
            raise DelayDomainError(f"{name}: tau(s) > 0 fails at s = {s[i]:.4g} (tau = {vals[i]:.6g})")
        dv = dtau_fn(s)
        g = s - vals
        viol = (g > 0) & (dv >= 1.0)
        if viol.any():
            i = int(np.argmax(viol))
            raise DelayDomainError(
                f"{name}: tau'(s) < 1 where tau(s) < s fails at s = {s[i]:.4g} "
                f"(tau = {vals[i]:.6g}, tau' = {dv[i]:.6g})")
        tau1 = float(tau_fn(np.array([1.0]))[0])
        if tau1 >= 1.0:
            domain, gbar, q_star = "D1", float(g.max()), 1.0
            s_fine = g_fine = np.empty(0)
        else:
            domain, gbar = "D2", 1.0 - tau1
            # g < 0 at s = 0 and increases once positive, so the last sign change is q*
            k = int(np.nonzero(g <= 0)[0][-1])
            a, b = s[k], s[k + 1]
            ga, gb = g[k], g[k + 1]
            q_star = float(a - ga * (b - a) / (gb - ga))
            for _ in range(3):  # Newton on g(q) = q - tau(q)
                gq = q_star - float(tau_fn(np.array([q_star]))[0])
                q_star = float(np.clip(q_star - gq / (1.0 - float(dtau_fn(np.array([q_star]))[0])), a, b))
            s_fine = np.concatenate([[q_star], s[k + 1:]])
            g_fine = np.concatenate([[0.0], g[k + 1:]])
            g_fine[-1] = gbar
        return cls(tau=tau_fn, dtau=dtau_fn, domain=domain, gbar=gbar, q_star=q_star,
                   tau_min=float(vals.min()), tau_max=float(vals.max()), _g_fine=g_fine, _s_fine=s_fine)

    # ------------------------------------------------------------------ derived functions
    def g(self, s: np.ndarray) -> np.ndarray:
        """``g(s) = s - tau(s)``, same shape as ``s``."""
        s = np.asarray(s, dtype=float)
        return s - self.tau(s)

    def g_inverse(self, sigma: np.ndarray) -> np.ndarray:
        """Inverse of g on its increasing branch ``[q*, 1]``, for ``sigma`` in ``[0, gbar]`` (D2 only).

        Parameters
        ----------
        sigma : ndarray
            Values of g; clipped to ``[0, gbar]``.

        Returns
        -------
        ndarray, same shape as ``sigma``
            ``p`` in ``[q*, 1]`` with ``g(p) = sigma`` (to ~1e-13 after Newton refinement).
        """
        if self.domain != "D2":
            raise ValueError("g^{-1} is only used in D2 (in D1, g <= 0 and the boundary term vanishes)")
        sig = np.clip(np.asarray(sigma, dtype=float), 0.0, self.gbar)
        p = np.interp(sig, self._g_fine, self._s_fine)
        for _ in range(2):
            p = np.clip(p - (p - self.tau(p) - sig) / (1.0 - self.dtau(p)), self.q_star, 1.0)
        return p
