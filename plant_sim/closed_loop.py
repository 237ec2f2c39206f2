"""The closed loop in one process: plant, sampled state, controller, sample and hold.

The controller is given the plant's delay state (``Observation.delay_state``): the grid ``u``, or the
outlet history when the plant publishes one (``scenario.delay_state_kind == "history"``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from pide.norms import is_diverged, l2_norm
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
        The published u at each sample, when asked for and the plant publishes the grid.
    history : ndarray, shape (K+1, H) or None
        The published outlet history ``y`` at each sample (oldest first), when asked for and the plant
        publishes one; its spacing is ``extra["history_dt"]``.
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
    history: np.ndarray | None = None

    def x_norm(self) -> np.ndarray:
        """L2 norm of x on [0, 1] at each sample (trapezoid), shape (K+1,)."""
        return cast(np.ndarray, l2_norm(self.x))  # x is 2-D: one norm per sample


def simulate(scenario, backend, *, plant=None, keep_u: bool = False, progress: bool = False,
             tau_observed=None, stop_bound: float | None = None) -> Trajectory:
    """Run the closed loop of ``scenario`` under ``backend`` from t = 0 to T.

    Parameters
    ----------
    scenario : Scenario
    backend : Backend
        Anything with ``control(tau, x, u) -> float``.
    plant : optional
        A plant to use instead of ``make_plant(scenario)`` (it is reset first).
    keep_u : bool
        Also keep the delay state at every sample: u (memory ``(K+1) (n+1)^2`` floats) with the grid
        delay state, the history y (``(K+1) H`` floats) with the history one.
    progress : bool
        Show a tqdm progress bar.
    tau_observed : ndarray, shape (n+1,), optional
        The delay the controller is given instead of the true one (e.g. noisy samples).
    stop_bound : float, optional
        Stop when ``||x||`` (L2 on [0, 1]) exceeds it or is not finite: the loop diverged. The trajectory then
        ends at that sample and ``extra["diverged_at"]`` is its time (a node's bound:
        :func:`pide.norms.divergence_bound`).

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
    H = int(getattr(plant, "history_length", 0))
    us = np.empty((K + 1, n + 1, n + 1)) if keep_u and not H else None
    hs = np.empty((K + 1, H)) if keep_u and H else None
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
        if us is not None:
            us[k] = obs.u
        if hs is not None:
            hs[k] = obs.history.y
        tau = obs.tau if tau_observed is None else tau_observed
        t0 = clock()
        Uk = backend.control(tau, obs.x, obs.u if obs.history is None else obs.history)
        ctl[k] = clock() - t0
        if not math.isfinite(Uk):
            raise ValueError(f"backend {getattr(backend, 'name', backend)!r} returned non-finite U = {Uk} "
                             f"at t = {obs.t:.6g} (step {k}); it was not applied")
        plant.step(Uk)
        U[k] = Uk
        if stop_bound is not None and is_diverged(float(l2_norm(plant.observe().x)), stop_bound):
            K = k + 1
            break
        if bar is not None and (k % 50 == 0 or k == K - 1):
            bar.n = k + 1
            bar.refresh()
    obs = plant.observe()
    xs[K] = obs.x
    if us is not None:
        us[K] = obs.u
    if hs is not None:
        hs[K] = obs.history.y
    wall = clock() - t_start
    if bar is not None:
        bar.close()
    t = np.arange(K + 1) * sc.control_period
    extra = {"history_dt": plant.dt} if hs is not None else {}
    if K < sc.steps:
        extra["diverged_at"] = float(t[K])
        xs, U, ctl = xs[:K + 1], U[:K], ctl[:K]
        us = us[:K + 1] if us is not None else None
        hs = hs[:K + 1] if hs is not None else None
    return Trajectory(t=t, x=xs, U=U, domain=sc.domain, scheme=sc.scheme, control_s=ctl, wall_s=wall, u=us,
                      history=hs, extra=extra)

