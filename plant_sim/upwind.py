"""The paper's scheme: explicit first-order upwind for x and for the 2-D transport of u.

On the published grid ``s_i = i/n`` (and ``r_j = j/n``), with step ``dt``:

    x_i <- x_i - (dt/ds) (x_i - x_{i-1}) + dt [ (A x)_i + c_i u_{i,0} ],   i >= 1,   x_0 <- U
    u_{i,j} <- u_{i,j} + dt / (tau_i ds) (u_{i,j+1} - u_{i,j}),           j < n,   u_{i,n} <- x_n

where A is the trapezoid integral operator. Both Courant numbers ``dt/ds`` and
``dt/(tau_min ds)`` must be at most 1 (checked by :meth:`pide.scenario.Scenario.validate`).

Two stepping conventions (:class:`UpwindConvention`) discretise the same equations:

- ``PAPER`` (default): ``u(., ., 0) = 0`` and ``x_0 <- U_k`` *before* each step, so ``U_k`` already
  feeds ``x_1`` on the first step of its period.
- ``CONSISTENT_LATE``: ``u(., 1, 0) = x0(1)`` (the last column consistent with
  ``u(s, 1, t) = x(1, t)``, the rest 0) and ``x_0 <- U_k`` *after* each step, so the first step
  of a period still transports the previous boundary value. A third-party plant of the same
  PIDE; a controller that learned one plant's state distribution rather than the operator
  behaves differently on it.
"""

from __future__ import annotations

from enum import Enum
from math import isfinite as _isfinite

import numpy as np

from pide import native
from plant_sim.base import Observation, check_control, integral_matrix


class UpwindConvention(str, Enum):
    """How the upwind plant starts the delay state and when ``U_k`` enters (module docstring)."""

    PAPER = "paper"
    CONSISTENT_LATE = "consistent-late"


class UpwindPlant:
    """The upwind plant on the published grid.

    Parameters
    ----------
    scenario : Scenario
        Validated scenario with ``scheme == "upwind"``.
    convention : UpwindConvention or str
        Stepping convention (module docstring); default ``PAPER``.

    Notes
    -----
    Sample and hold: :meth:`observe` at ``t_k`` shows ``x[0]`` = the boundary value of the
    previous period; :meth:`step` ``(U_k)`` sets ``x(0) = U_k`` and then advances
    ``substeps`` upwind steps, so ``U_k`` first acts on the step that starts at ``t_k``
    (``CONSISTENT_LATE``: on the step after it).
    """

    scheme = "upwind"

    def __init__(self, scenario, convention: UpwindConvention | str = UpwindConvention.PAPER):
        try:
            self.convention = UpwindConvention(convention)
        except ValueError:
            raise ValueError(f"upwind convention must be one of {[c.value for c in UpwindConvention]}, "
                             f"got {convention!r}") from None
        sc = scenario if scenario._checked else scenario.validate()
        self.scenario = sc
        self.n = sc.n
        self.s = sc.grid()
        self.tau = sc.tau_samples()
        self._tau_seen = self.tau.copy()
        self._tau_seen.flags.writeable = False
        self.dt = sc.plant_dt()
        self.substeps = sc.substeps()
        self.control_period = sc.control_period
        ds = 1.0 / self.n
        self._lam = self.dt / ds
        self._mu = (self.dt / (ds * self.tau))[:, None]
        # x_i <- x_i - lam (x_i - x_{i-1}) + dt (A x)_i + dt c_i u_{i,0} as one matrix for the x part
        n1 = self.n + 1
        B = self.dt * integral_matrix(sc.problem.f, self.s)
        B[np.arange(1, n1), np.arange(1, n1)] += 1.0 - self._lam
        B[np.arange(1, n1), np.arange(0, n1 - 1)] += self._lam
        B[0] = 0.0  # x_0 is the boundary value, set from U
        self._B = B
        self._dtc = self.dt * np.asarray(sc.problem.c(self.s), dtype=float)
        self._dtc[0] = 0.0
        # the transport of u as three operations on the flattened grid: entry p = i (n+1) + j moves by
        # mu_i (u[p+1] - u[p]); the last column's entries (j = n) get weight 0 and are then set from x_n
        mu_flat = np.repeat(self._mu[:, 0], n1)
        mu_flat[n1 - 1::n1] = 0.0
        self._mu_flat = mu_flat[:-1].copy()
        self._diff = np.empty(n1 * n1 - 1)
        self.x = np.empty(n1)
        self.u = np.empty((n1, n1))
        self.reset()

    def reset(self) -> None:
        """Back to ``t = 0``: ``x = x0`` on the grid, ``u = u0 = 0`` as in the paper.

        ``PAPER``: ``u[:, n] = x[n]`` holds from the first step on, not at ``t = 0`` (where the
        exact-transport plant has ``u[:, n] = x0(1)``). ``CONSISTENT_LATE``: ``u[:, n] = x0(1)``
        at ``t = 0`` too.
        """
        self.k = 0
        self.x[:] = np.asarray(self.scenario.problem.x0(self.s), dtype=float)   # in place: see compiled_step_parts
        self.u[:] = 0.0
        if self.convention is UpwindConvention.CONSISTENT_LATE:
            self.u[:, -1] = self.x[-1]

    @property
    def t(self) -> float:
        """Current time ``k * control_period``."""
        return self.k * self.control_period

    def observe(self) -> Observation:
        """The state at the current sample time (arrays are copies)."""
        return Observation(self.k, self.t, self.tau.copy(), self.x.copy(), self.u.copy())

    def observe_live(self) -> Observation:
        """The state at the current sample time as the plant's own arrays, not copies: valid until the next
        :meth:`step` or :meth:`reset`, and never to be written.

        For a caller that encodes the state at once (the plant node publishes every observation as it is made):
        it spares two copies per control period. Everything else takes :meth:`observe`.
        """
        k = self.k      # t inline (not the property): one call less per period
        return Observation(k, k * self.control_period, self._tau_seen, self.x, self.u)   # tau: read-only, never changed

    def compiled_step_parts(self) -> tuple | None:
        """What the compiled step takes, for a caller that steps this plant in compiled code exactly as
        :meth:`step` does (the plant node's lockstep lane, :mod:`plant_sim.lockstep_lane`), or None where the
        compiled step is not built.

        Returns
        -------
        (x, u, B, dtc, mu, substeps, before) or None
            x (n+1,) and u (n+1, n+1), the plant's own arrays (written in place by the step); B (n+1, n+1), dtc
            (n+1,), mu ((n+1)^2 - 1,) the step's operators; ``substeps`` per control period; ``before``: the
            ``PAPER`` convention. The arrays stay the plant's for its life (:meth:`reset` writes them in place), and a
            caller that steps them adds 1 to :attr:`k` per control period.
        """
        if _native_step is None:
            return None
        return (self.x, self.u, self._B, self._dtc, self._mu_flat, self.substeps,
                self.convention is UpwindConvention.PAPER)

    def step(self, U: float) -> None:
        """Hold ``U`` on the boundary for one control period and advance.

        Raises
        ------
        ValueError
            If ``U`` is not finite (the state is left unchanged).
        """
        if type(U) is not float or not _isfinite(U):    # (the common case, a finite float, without a call)
            U = check_control(U)
        before = self.convention is UpwindConvention.PAPER
        if _native_step is not None:    # compiled (pide.native): the same operations, in one call, in place
            _native_step(self.x, self.u, self._B, self._dtc, self._mu_flat, U, self.substeps, before)
            self.k += 1
            return
        u, B, dtc = self.u, self._B, self._dtc
        flat = u.reshape(-1)       # a view: u is C-contiguous
        head, tail, diff, mu = flat[:-1], flat[1:], self._diff, self._mu_flat
        x = self.x
        for _ in range(self.substeps):
            if before:
                x[0] = U
            # B @ x as NumPy's pairwise sum of each row's products (a BLAS product sums in an order of its own,
            # which the compiled step could not repeat)
            x = _add_reduce(_multiply(B, x), axis=1) + dtc * u[:, 0]
            x[0] = U
            # u[:, :-1] += mu * (u[:, 1:] - u[:, :-1]), the same operations on each entry (bit for bit)
            _subtract(tail, head, out=diff)
            _multiply(diff, mu, out=diff)
            _add(head, diff, out=head)
            u[:, -1] = x[-1]
        self.x = x
        self.k += 1

    def step_reference(self, U: float) -> None:
        """:meth:`step` as the plain 2-D array expressions it replaces (the reference the tests hold it to)."""
        U = check_control(U)
        u, B, dtc, mu = self.u, self._B, self._dtc, self._mu
        x = self.x
        before = self.convention is UpwindConvention.PAPER
        for _ in range(self.substeps):
            if before:
                x[0] = U
            x = (B * x).sum(axis=1) + dtc * u[:, 0]
            x[0] = U
            u[:, :-1] += mu * (u[:, 1:] - u[:, :-1])
            u[:, -1] = x[-1]
        self.x = x
        self.k += 1


_subtract, _multiply, _add, _add_reduce = np.subtract, np.multiply, np.add, np.add.reduce
_upwind_native = native.load("plant_sim._upwind_native")
_native_step = _upwind_native.step if _upwind_native is not None else None
