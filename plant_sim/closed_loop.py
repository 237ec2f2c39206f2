"""The closed loop in one process: plant, sampled state, controller, sample and hold."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from pide.norms import l2_norm
from plant_sim import make_plant


@dataclass
class Trajectory:
    """A closed-loop run.

    Attributes
    ----------
    t : ndarray, shape (K+1,)
        Sample times ``k * control_period`` (time units).
    x : ndarray, shape (K+1, n+1)
        Published x at each sample.
    U : ndarray, shape (K,)
        ``U_k`` applied over ``(t_k, t_{k+1}]``.
    domain : str
    scheme : str
    control_s : ndarray, shape (K,)
        Wall time of each ``backend.control`` call (seconds, monotonic clock).
    wall_s : float
        Wall time of the whole loop.
    u : ndarray, shape (K+1, n+1, n+1) or None
        The published u at each sample, when asked for.
    """

    t: np.ndarray
    x: np.ndarray
    U: np.ndarray
    domain: str
    scheme: str
    control_s: np.ndarray
    wall_s: float
    u: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    def x_norm(self) -> np.ndarray:
        """L2 norm of x on [0, 1] at each sample (trapezoid), shape (K+1,)."""
        return l2_norm(self.x)


def simulate(scenario, backend, *, plant=None, keep_u: bool = False, progress: bool = False,
             tau_observed=None) -> Trajectory:
    """Run the closed loop of ``scenario`` under ``backend`` from t = 0 to T.

    Parameters
    ----------
    scenario : Scenario
    backend : Backend
        Anything with ``control(tau, x, u) -> float``.
    plant : optional
        A plant to use instead of ``make_plant(scenario)`` (it is reset first).
    keep_u : bool
        Also keep u at every sample (memory ``(K+1) (n+1)^2`` floats).
    progress : bool
        Show a tqdm progress bar.
    tau_observed : ndarray, shape (n+1,), optional
        The delay the controller is given instead of the true one (e.g. noisy samples).

    Returns
    -------
    Trajectory

    Raises
    ------
    ValueError
        If the backend returns a non-finite U (it is never applied).
    """
    sc = scenario if scenario._checked else scenario.validate()
    plant = make_plant(sc) if plant is None else plant
    plant.reset()
    K = sc.steps
    n = sc.n
    xs = np.empty((K + 1, n + 1))
    us = np.empty((K + 1, n + 1, n + 1)) if keep_u else None
    U = np.empty(K)
    ctl = np.empty(K)
    it = range(K)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=K, unit="step", desc=f"{sc.name} {sc.scheme}", leave=False)
    clock = time.perf_counter
    t_start = clock()
    for k in it:
        obs = plant.observe()
        xs[k] = obs.x
        if keep_u:
            us[k] = obs.u
        tau = obs.tau if tau_observed is None else tau_observed
        t0 = clock()
        Uk = backend.control(tau, obs.x, obs.u)
        ctl[k] = clock() - t0
        if not math.isfinite(Uk):
            raise ValueError(f"backend {getattr(backend, 'name', backend)!r} returned non-finite U = {Uk} "
                             f"at t = {obs.t:.6g} (step {k}); it was not applied")
        plant.step(Uk)
        U[k] = Uk
        if bar is not None and (k % 50 == 0 or k == K - 1):
            bar.n = k + 1
            bar.refresh()
    obs = plant.observe()
    xs[K] = obs.x
    if keep_u:
        us[K] = obs.u
    wall = clock() - t_start
    if bar is not None:
        bar.close()
    t = np.arange(K + 1) * sc.control_period
    return Trajectory(t=t, x=xs, U=U, domain=sc.domain, scheme=sc.scheme, control_s=ctl, wall_s=wall, u=us)
