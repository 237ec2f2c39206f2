"""What every backend shares: the protocol the nodes consume, a base class with its defaults, input checks."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from pide.delay_state import OutletHistory


@dataclass
class BackendTelemetry:
    """Counters a backend reports.

    Attributes
    ----------
    solves : int
        Gain / kernel builds so far.
    last_solve_s : float
        Wall time of the last build, seconds.
    steps_by_law : dict of str to int
        Guard: control steps answered by each law (backend name -> steps).
    """

    solves: int = 0
    last_solve_s: float = 0.0
    steps_by_law: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class BackendCapabilities:
    """What a backend declares about itself, so that a node asks instead of guessing.

    Attributes
    ----------
    caches_gains : bool
        It keeps per-delay gains in a cache (its factory takes ``cache_size``).
    per_run_state : bool
        It follows one closed loop (e.g. the guard's decay monitor): one instance per run, never shared.
    warm_up : bool
        It may be called once with a made-up zero state before the run (to build its gains early).
    batched : bool
        ``control_batch`` evaluates the rows together (one call is cheaper than a loop of ``control``).
    reports_solves : bool
        ``telemetry().solves`` counts every gain solve: a step solved gains exactly when it grew.
    takes_decoded_state : bool
        It has ``control_decoded(state)`` for a :class:`services.schema.StateData`, which the codec has
        validated already (shapes, finiteness, the run's grid): the same U as ``control`` without the checks.
    """

    caches_gains: bool = False
    per_run_state: bool = False
    warm_up: bool = True
    batched: bool = False
    reports_solves: bool = False
    takes_decoded_state: bool = False


@dataclass(frozen=True)
class BackendEvent:
    """Something a backend wants logged (on the bus and in MCAP).

    Attributes
    ----------
    kind : str
        E.g. ``"guard_switch"``, ``"guard_return"``.
    text : str
        One line with the reason.
    value : float
        A number that goes with it (the guard: the time of the switch, seconds).
    """

    kind: str
    text: str
    value: float = 0.0


@runtime_checkable
class Backend(Protocol):
    """A controller: ``U = control(tau, x, u)``.

    ``tau`` and ``x`` have shape (n+1,) on the grid ``s_i = i/n``; ``u`` is the delay state: the
    grid of shape (n+1, n+1) with ``u[i, j] = u(s_i, r_j)``, ``r_j = j/n``, or a
    :class:`pide.delay_state.OutletHistory` (every backend takes either). Returns U as a float.
    Raises ValueError (with the reason) for malformed or out-of-domain input.
    ``control_batch`` does the same for B independent states (tau (B, n+1), x (B, n+1),
    u (B, n+1, n+1)) and returns U of shape (B,).
    """

    name: str
    n: int
    capabilities: BackendCapabilities

    def control(self, tau, x, u) -> float:  # pragma: no cover
        ...

    def control_batch(self, tau, x, u) -> np.ndarray:  # pragma: no cover
        ...

    def telemetry(self) -> BackendTelemetry:  # pragma: no cover
        ...

    def drain_events(self) -> list[BackendEvent]:  # pragma: no cover
        ...


class DecodedStateBackend(Backend, Protocol):
    """A backend that declares ``capabilities.takes_decoded_state``: it also answers a decoded State."""

    def control_decoded(self, state) -> float:  # pragma: no cover
        ...


@dataclass(frozen=True)
class LawSum:
    """A law that is a weighted sum of a decoded State's values, in the form the compiled parser sums in place
    (:func:`services.schema.decode_state_summed`): ``U = w1 . v[at1 : at1 + len(w1)] (+ w2 . v[at2 : ...])`` with
    ``v`` the state's float64 values ``tau, x``, then the delay state, in wire order.

    Attributes
    ----------
    tau : bytes
        The delay samples the weights are for (float64 LE, 8 (n+1) bytes).
    spacing : (float, int) or None
        The history's ``(dt [time units], H)`` the weights are for; None: weights of the grid state.
    w1, w2 : ndarray, shape (k,)
        The weights (``w2`` None: one sum).
    at1, at2 : int
        Index in ``v`` of the value each weight vector starts at.

    Notes
    -----
    A history law also corrects the states whose history reaches back across t = 0
    (:func:`controller.history_gains.start_index`); those are the law's to answer, not the sum's.
    """

    tau: bytes
    spacing: tuple[float, int] | None
    w1: np.ndarray
    at1: int
    w2: np.ndarray | None = None
    at2: int = 0


class SummedLawBackend(DecodedStateBackend, Protocol):
    """A backend whose U for the delay it answered last is a :class:`LawSum` (the exact law)."""

    def law_sum(self, spacing: tuple[float, int] | None) -> LawSum | None:  # pragma: no cover
        ...


class BackendBase:
    """Defaults of the protocol: empty telemetry, an event queue, ``control_batch`` as a loop.

    Subclasses set ``name``, ``n`` and ``capabilities`` and implement ``control``; they call
    :meth:`emit` for events and override :meth:`telemetry` when they have counters.
    """

    name: str = "backend"
    n: int = 20
    capabilities: BackendCapabilities = BackendCapabilities()

    def _events_list(self) -> list[BackendEvent]:
        ev = self.__dict__.get("_pending_events")
        if ev is None:
            ev = self.__dict__["_pending_events"] = []
        return ev

    def emit(self, kind: str, text: str, value: float = 0.0) -> None:
        """Queue an event for the next :meth:`drain_events`."""
        self._events_list().append(BackendEvent(kind=kind, text=text, value=float(value)))

    def drain_events(self) -> list[BackendEvent]:
        """Events since the last call (oldest first)."""
        ev = self._events_list()
        out = list(ev)
        ev.clear()
        return out

    def telemetry(self) -> BackendTelemetry:
        """Counters (none by default)."""
        return BackendTelemetry()

    def control(self, tau, x, u) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def control_batch(self, tau, x, u) -> np.ndarray:
        """``control`` of every row; see :class:`Backend`."""
        tau, x, u = check_batch(self.n, tau, x, u)
        rows = range(tau.shape[0])
        if isinstance(u, OutletHistory):
            ts = [None] * len(rows) if u.t is None else np.broadcast_to(np.asarray(u.t, dtype=float), (len(rows),))
            return np.array([self.control(tau[b], x[b], OutletHistory(u.y[b], u.dt, t=ts[b])) for b in rows],
                            dtype=float)
        return np.array([self.control(tau[b], x[b], u[b]) for b in rows], dtype=float)


_add = np.add.reduce


def check_state(n: int, tau, x, u) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate shapes and finiteness; return float64 arrays ``tau (n+1,)``, ``x (n+1,)``, ``u (n+1, n+1)``.

    Raises
    ------
    ValueError
        Naming the array and what is wrong (shape, or the first non-finite entry).
    """
    tau = np.asarray(tau, dtype=float)
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if tau.shape != (n + 1,) or x.shape != (n + 1,) or u.shape != (n + 1, n + 1) or not math.isfinite(
            _add(tau) + _add(x) + _add(u.ravel())):
        # slow path, only to name what is wrong (a sum of finite values overflows only near 1e308)
        for name, arr, shape in (("tau", tau, (n + 1,)), ("x", x, (n + 1,)), ("u", u, (n + 1, n + 1))):
            if arr.shape != shape:
                raise ValueError(f"{name}: expected shape {shape} for n = {n}, got {arr.shape}")
            if not np.isfinite(arr).all():
                idx = tuple(int(v) for v in np.argwhere(~np.isfinite(arr))[0])
                raise ValueError(f"{name}: non-finite value {arr[idx]} at index {idx}")
    return tau, x, u


def check_batch(n: int, tau, x, u) -> tuple[np.ndarray, np.ndarray, np.ndarray | OutletHistory]:
    """:func:`check_state` for a batch: ``tau (B, n+1)``, ``x (B, n+1)``, float64, and the delay state: the grid
    ``u (B, n+1, n+1)`` (float64) or an :class:`~pide.delay_state.OutletHistory` with ``y`` of shape (B, H) (its
    spacing and values checked by :meth:`~pide.delay_state.OutletHistory.validate`).

    Raises
    ------
    ValueError
        Naming the array and what is wrong (shape, batch sizes, or the first non-finite entry).
    """
    tau = np.asarray(tau, dtype=float)
    x = np.asarray(x, dtype=float)
    history = u if isinstance(u, OutletHistory) else None
    tails: tuple[tuple[int, ...], ...]
    if history is not None:
        history.validate()
        grid = history.y
        tails = ((n + 1,), (n + 1,), (history.length,))
    else:
        grid = u = np.asarray(u, dtype=float)
        tails = ((n + 1,), (n + 1,), (n + 1, n + 1))
    named = (("tau", tau), ("x", x), ("history y" if history is not None else "u", grid))
    for (name, arr), tail in zip(named, tails, strict=True):
        if arr.ndim != len(tail) + 1 or arr.shape[1:] != tail:
            raise ValueError(f"{name}: expected shape (B, {', '.join(map(str, tail))}) for n = {n}, got {arr.shape}")
    if not tau.shape[0] == x.shape[0] == grid.shape[0]:
        raise ValueError(f"batch sizes differ: tau {tau.shape[0]}, x {x.shape[0]}, {named[2][0]} {grid.shape[0]}")
    if not math.isfinite(tau.sum() + x.sum() + grid.sum()):
        for name, arr in named:
            if not np.isfinite(arr).all():
                idx = tuple(int(v) for v in np.argwhere(~np.isfinite(arr))[0])
                raise ValueError(f"{name}: non-finite value {arr[idx]} at index {idx}")
    return tau, x, u
