"""Many closed loops stepped in lockstep, one ``control_batch`` call per control step.

The evaluation runs every held-out pair on three plants under several controllers; stepping the
loops of one class together lets a learned backend answer all of them in one batched call, and
lets "shadow" backends be evaluated on the very states of the loop (for the error of ``U`` along
the exact law's trajectories) without storing those states.

A plant that publishes an outlet history hands every backend the history itself, as the service does:
the exact law answers it with its history weights, a learned backend resamples it onto its grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pide.delay_state import OutletHistory
from pide.norms import l2_norm

__all__ = ["FleetRun", "run_fleet"]


@dataclass
class FleetRun:
    """Result of :func:`run_fleet`.

    Attributes
    ----------
    t : ndarray, shape (K+1,)
        Sample times, seconds.
    x : ndarray, shape (B, K+1, n+1)
        Published ``x`` of every loop at every sample (rows of diverged loops hold NaN after the blow-up).
    U : ndarray, shape (B, K)
        Applied controls (NaN after a blow-up).
    diverged : ndarray of bool, shape (B,)
        The loop blew up (non-finite ``U``, or ``||x||`` past ``blowup`` times its start).
    shadow_err2, shadow_ref2 : dict of str to ndarray, shape (B,)
        Per shadow: ``sum_k (U_shadow - U_ref)^2`` and ``sum_k U_ref^2`` along the loop, with
        ``U_ref`` the driving backend's control (or ``reference``'s when given).
    """

    t: np.ndarray
    x: np.ndarray
    U: np.ndarray
    diverged: np.ndarray
    shadow_err2: dict = field(default_factory=dict)
    shadow_ref2: dict = field(default_factory=dict)

    def x_norm(self) -> np.ndarray:
        """L2 norm of x on [0, 1], shape (B, K+1)."""
        return l2_norm(self.x)

    def ratio(self) -> np.ndarray:
        """``||x(T)|| / ||x(0)||`` of every loop (inf where it diverged), shape (B,)."""
        nrm = self.x_norm()
        r = nrm[:, -1] / nrm[:, 0]
        return np.where(self.diverged | ~np.isfinite(r), np.inf, r)

    def shadow_errors(self, name: str) -> np.ndarray:
        """Per-loop relative error ``||U_shadow - U_ref||_2 / ||U_ref||_2`` of shadow ``name``, shape (B,)."""
        return np.sqrt(self.shadow_err2[name] / np.maximum(self.shadow_ref2[name], 1e-300))


def run_fleet(plants, backend, tau_seen: np.ndarray, steps: int, period: float, shadows: dict | None = None,
              blowup: float = 1e8) -> FleetRun:
    """Run ``len(plants)`` closed loops in lockstep.

    Parameters
    ----------
    plants : list
        Plants (reset here), all with the same control period.
    backend : Backend
        Drives every loop through ``control_batch(tau_seen, x, state)``: ``state`` the grids ``u``
        (B, n+1, n+1), or, when the plants publish outlet histories, one
        :class:`~pide.delay_state.OutletHistory` of shape (B, H_max) holding each plant's history, the
        shorter ones padded with zeros at the old end (no lag of that plant's delay reaches them).
    tau_seen : ndarray, shape (B, n+1)
        The delay each loop's controller is given (e.g. noisy samples).
    steps : int
        Control steps.
    period : float
        Control period, seconds.
    shadows : dict, optional
        ``name -> (backend, tau_input (B, n+1))``: evaluated on the same states each step (never
        applied); their error against the driving backend's ``U`` is accumulated.
    blowup : float
        A loop whose ``||x||`` exceeds ``blowup`` times its initial norm is stopped as diverged.
    """
    shadows = shadows or {}
    B = len(plants)
    for p in plants:
        p.reset()
    obs = [p.observe() for p in plants]
    n1 = obs[0].x.size
    xs = np.full((B, steps + 1, n1), np.nan)
    Us = np.full((B, steps), np.nan)
    diverged = np.zeros(B, bool)
    x0n = np.array([l2_norm(o.x) for o in obs])
    err2 = {k: np.zeros(B) for k in shadows}
    ref2 = {k: np.zeros(B) for k in shadows}
    X = np.zeros((B, n1))
    hist = obs[0].history is not None
    if hist:
        H = max(o.history.y.size for o in obs)
        Y = np.zeros((B, H))
        Ts = np.zeros(B)
        dt = obs[0].history.dt
    else:
        Uu = np.zeros((B, n1, n1))
    for k in range(steps + 1):
        for b, o in enumerate(obs):
            if not diverged[b]:
                X[b] = o.x
                if hist:
                    Y[b, H - o.history.y.size:] = o.history.y
                    Ts[b] = o.history.t
                else:
                    Uu[b] = o.u
                xs[b, k] = o.x
        if k == steps:
            break
        state = OutletHistory(Y, dt, t=Ts) if hist else Uu
        U = backend.control_batch(tau_seen, X, state)
        for name, (sb, tin) in shadows.items():
            Us_ = sb.control_batch(tin, X, state)
            live = ~diverged & np.isfinite(Us_)
            err2[name][live] += (Us_[live] - U[live]) ** 2
            ref2[name][live] += U[live] ** 2
            bad = ~diverged & ~np.isfinite(Us_)
            err2[name][bad] = np.inf
        for b, p in enumerate(plants):
            if diverged[b]:
                continue
            if not np.isfinite(U[b]):
                diverged[b] = True
                continue
            p.step(float(U[b]))
            Us[b, k] = U[b]
            o = p.observe()
            nx = l2_norm(o.x)
            if not np.isfinite(nx) or nx > blowup * max(x0n[b], 1e-300):
                diverged[b] = True
                xs[b, k + 1] = o.x if np.isfinite(o.x).all() else np.nan
                continue
            obs[b] = o
    t = np.arange(steps + 1) * period
    return FleetRun(t=t, x=xs, U=Us, diverged=diverged, shadow_err2=err2, shadow_ref2=ref2)
