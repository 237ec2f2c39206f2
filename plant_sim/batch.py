"""Many upwind plants stepped as one array operation: the state of a fleet as ``(N, ...)`` arrays.

A fleet's plants share the coefficients ``c`` and ``f`` and the grid; they differ in their delay
``tau`` (and so in the transport speed of ``u``) and their initial state. Plants whose upwind step
``dt`` (set by the CFL condition of their ``tau_min``) and number of substeps agree form one
:class:`UpwindBatch`; one control period of all of them is then a handful of NumPy operations
on ``(G, n+1)`` and ``(G, n+1, n+1)`` arrays instead of ``G`` Python-level steps.

Each member behaves exactly as :class:`plant_sim.upwind.UpwindPlant` (``PAPER`` convention):
the same update per substep, only evaluated for the rows together (a matrix product per row
of ``X @ B.T`` instead of ``B @ x``, equal to round-off; tested to 1e-12 relative).
"""

from __future__ import annotations

import numpy as np

from plant_sim.base import Observation, integral_matrix

__all__ = ["UpwindBatch", "batch_key"]


def batch_key(scenario) -> tuple:
    """Plants with equal keys step together: the published grid, the step, the substeps and the coefficients."""
    sc = scenario if scenario._checked else scenario.validate()
    return (sc.n, float(sc.plant_dt()), sc.substeps(), sc.control_period, sc.problem.c.text, sc.problem.f.text)


class UpwindBatch:
    """G upwind plants of one :func:`batch_key`, as ``(G, ...)`` arrays.

    Parameters
    ----------
    scenarios : list of Scenario
        Validated upwind scenarios with equal :func:`batch_key`.

    Attributes
    ----------
    x : ndarray, shape (G, n+1)
        ``x(s_i, t)`` of each plant.
    u : ndarray, shape (G, n+1, n+1)
        ``u(s_i, r_j, t)`` of each plant.
    tau : ndarray, shape (G, n+1)
        Each plant's delay on the grid [time units].
    k : int
        Control periods done (the same for all members).
    """

    scheme = "upwind"

    def __init__(self, scenarios):
        if not scenarios:
            raise ValueError("an upwind batch needs at least one scenario")
        keys_ = {batch_key(sc) for sc in scenarios}
        if len(keys_) != 1:
            raise ValueError(f"scenarios of one batch must share grid, step, substeps and coefficients, got {keys_}")
        bad = [sc.name for sc in scenarios if sc.scheme != "upwind"]
        if bad:
            raise ValueError(f"an upwind batch takes upwind scenarios only, not {bad[:3]}")
        first = scenarios[0]
        self.scenarios = list(scenarios)
        self.n = first.n
        self.size = len(scenarios)
        self.s = first.grid()
        self.dt = first.plant_dt()
        self.substeps = first.substeps()
        self.control_period = first.control_period
        ds = 1.0 / self.n
        lam = self.dt / ds
        n1 = self.n + 1
        B = self.dt * integral_matrix(first.problem.f, self.s)
        B[np.arange(1, n1), np.arange(1, n1)] += 1.0 - lam
        B[np.arange(1, n1), np.arange(0, n1 - 1)] += lam
        B[0] = 0.0
        self._BT = np.ascontiguousarray(B.T)
        dtc = self.dt * np.asarray(first.problem.c(self.s), dtype=float)
        dtc[0] = 0.0
        self._dtc = dtc
        self.tau = np.stack([sc.tau_samples() for sc in scenarios])
        self._mu = (self.dt / (ds * self.tau))[:, :, None]
        self._x0 = np.stack([np.asarray(sc.problem.x0(self.s), dtype=float) for sc in scenarios])
        self.reset()

    def reset(self) -> None:
        """Every member back to ``t = 0``: ``x = x0``, ``u = 0`` (the paper's convention)."""
        self.k = 0
        self.x = self._x0.copy()
        self.u = np.zeros((self.size, self.n + 1, self.n + 1))

    @property
    def t(self) -> float:
        """Current time ``k * control_period``."""
        return self.k * self.control_period

    def step(self, U: np.ndarray) -> None:
        """Hold ``U[g]`` on plant g's boundary for one control period and advance every member.

        Parameters
        ----------
        U : ndarray, shape (G,)
            Finite boundary values (each plant's caller checked it, as :func:`plant_sim.base.check_control`).
        """
        U = np.asarray(U, dtype=float)
        if U.shape != (self.size,) or not np.isfinite(U).all():
            raise ValueError(f"batch step needs {self.size} finite controls, got shape {U.shape}")
        x, u, BT, dtc, mu = self.x, self.u, self._BT, self._dtc, self._mu
        for _ in range(self.substeps):
            x[:, 0] = U
            x = x @ BT + dtc * u[:, :, 0]
            x[:, 0] = U
            u[:, :, :-1] += mu * (u[:, :, 1:] - u[:, :, :-1])
            u[:, :, -1] = x[:, -1:]
        self.x = x
        self.k += 1

    def observe(self, g: int) -> Observation:
        """Member ``g``'s state at the current sample time (views into the batch: valid until the next step)."""
        return Observation(self.k, self.t, self.tau[g], self.x[g], self.u[g])


class BatchMember:
    """One plant of an :class:`UpwindBatch`, seen as a single plant (``observe``; stepping goes through the batch).

    Parameters
    ----------
    batch : UpwindBatch
    index : int
        Its row.
    """

    scheme = "upwind"

    def __init__(self, batch: UpwindBatch, index: int):
        self.batch, self.index = batch, index

    def observe(self) -> Observation:
        """The member's state (views into the batch)."""
        return self.batch.observe(self.index)

    def step(self, U: float) -> None:  # pragma: no cover - a fleet steps its batches, never one member
        raise TypeError("a batch member is stepped with its batch (UpwindBatch.step)")
