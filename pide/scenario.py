"""Scenarios: the problem, the grids, the horizon, the plant scheme and the control period.

A scenario is a TOML file (or a shipped preset, ``pide/presets/NAME.toml``)::

    name = "paper-d2"
    [functions]            # expressions in s (and q for f); f is f(s, q)
    c = "20*(1-s)"
    f = "5*cos(2*pi*s) + 5*sin(2*pi*q)"
    tau = "0.5*exp(-1.6*s)"
    x0 = "5*cos(4*arccos(s-0.2))"
    [grid]
    n = 20                 # published (sensor) grid: n+1 points
    [time]
    T = 16.0               # horizon (time units)
    control_period = 0.005 # sample-and-hold period of U
    [plant]
    scheme = "upwind"      # or "characteristics"
    # dt = 0.005           # upwind step (default: largest divisor of control_period meeting CFL)
    cells = 200            # characteristics: fine plant grid M (multiple of n)
    sensor = "point"       # characteristics: "point" samples or cell "average"s for the controller
    # delay_state = "history"  # what the controller is given as the delay state: "grid" (the (n+1)^2 u)
                               # or "history" (the outlet history of y); default: the plant's own
                               # ("history" for characteristics, "grid" for upwind, which has no other)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from pide.delay_state import DelayStateKind
from pide.errors import InputError, quote
from pide.problem import Problem, ProblemError

SCHEMES = ("upwind", "characteristics")
SENSORS = ("point", "average")

#: defaults of the scenario fields (a file may omit any of them; spelled only here)
DEFAULT_N = 20
DEFAULT_T = 16.0
DEFAULT_CONTROL_PERIOD = 0.005
DEFAULT_SCHEME = "upwind"
DEFAULT_PLANT_CELLS = 200
DEFAULT_SENSOR = "point"
#: the delay state each plant scheme publishes unless the scenario names one
DEFAULT_DELAY_STATE = {"upwind": DelayStateKind.GRID, "characteristics": DelayStateKind.HISTORY}
#: the delay states each plant scheme can publish (upwind transports its own u grid and has no outlet history)
DELAY_STATES = {"upwind": (DelayStateKind.GRID,),
                "characteristics": (DelayStateKind.GRID, DelayStateKind.HISTORY)}

#: largest published grid accepted: the kernel solve is O(n^3) and a State carries (n+1)^2 doubles
MAX_N = 1000
#: largest characteristics plant grid accepted
MAX_PLANT_CELLS = 20000
#: most control periods in one run (10^7: 14 h at 200 Hz)
MAX_STEPS = 10_000_000


class ScenarioError(InputError):
    """A scenario file or override is invalid; the message names the field."""


def preset_names() -> list[str]:
    """Names of the shipped presets."""
    return sorted(p.name[:-5] for p in resources.files("pide.presets").iterdir() if p.name.endswith(".toml"))


@dataclass
class Scenario:
    """Everything a closed-loop run needs, besides the controller.

    Attributes
    ----------
    name : str
    problem : Problem
        c, f, tau, x0 as expressions.
    n : int
        Published grid cells: ``x``, ``tau`` have shape (n+1,), ``u`` shape (n+1, n+1).
    T : float
        Horizon (time units).
    control_period : float
        Sample-and-hold period of U (time units).
    scheme : str
        ``"upwind"`` or ``"characteristics"``.
    dt : float or None
        Upwind plant step; None = chosen from CFL (see :meth:`plant_dt`).
    plant_cells : int
        Characteristics plant grid M (its step is ``1/M`` in s and in t).
    sensor : str
        Characteristics plant: ``"point"`` samples or local ``"average"`` s on the published grid.
    delay_state : str or None
        What the plant publishes as the delay state (:class:`pide.delay_state.DelayStateKind` values):
        ``"grid"`` (u on the published grid) or ``"history"`` (the outlet history of y, characteristics
        only); None = the plant's default (:data:`DEFAULT_DELAY_STATE`), resolved by
        :attr:`delay_state_kind`.
    """

    name: str
    problem: Problem
    n: int = DEFAULT_N
    T: float = DEFAULT_T
    control_period: float = DEFAULT_CONTROL_PERIOD
    scheme: str = DEFAULT_SCHEME
    dt: float | None = None
    plant_cells: int = DEFAULT_PLANT_CELLS
    sensor: str = DEFAULT_SENSOR
    delay_state: str | None = None
    description: str = ""
    _checked: bool = field(default=False, repr=False, compare=False)

    # ------------------------------------------------------------------ derived
    @property
    def domain(self) -> str:
        """``"D1"`` or ``"D2"``."""
        return self.problem.domain

    @property
    def steps(self) -> int:
        """Number of control periods in [0, T]."""
        return int(round(self.T / self.control_period))

    @property
    def delay_state_kind(self) -> DelayStateKind:
        """The delay state the plant publishes: :attr:`delay_state`, or the scheme's default when None."""
        if self.delay_state is None:
            return DEFAULT_DELAY_STATE.get(self.scheme, DelayStateKind.GRID)
        return DelayStateKind(self.delay_state)

    def grid(self) -> np.ndarray:
        """``s_i = i/n``, shape (n+1,)."""
        return np.linspace(0.0, 1.0, self.n + 1)

    def tau_samples(self) -> np.ndarray:
        """tau on the published grid, shape (n+1,)."""
        return self.problem.tau(self.grid())

    def cfl_dt(self) -> float:
        """Largest upwind step meeting CFL on the published grid: ``ds * min(1, tau_min)``."""
        return (1.0 / self.n) * min(1.0, self.problem.profile.tau_min)

    def admissible_dt(self) -> float:
        """Largest upwind step that meets CFL and divides the control period: ``control_period / k``."""
        k = max(1, math.ceil(self.control_period / self.cfl_dt() - 1e-9))
        return self.control_period / k

    def plant_dt(self) -> float:
        """The plant's time step.

        upwind: ``dt`` if given (checked), else :meth:`admissible_dt`, the largest
        ``control_period / k`` with both Courant numbers ``dt/ds`` and ``dt/(ds tau_min)`` at most 1.
        characteristics: ``1/M``.
        """
        if self.scheme == "characteristics":
            return 1.0 / self.plant_cells
        return self.admissible_dt() if self.dt is None else float(self.dt)

    def substeps(self) -> int:
        """Plant steps per control period."""
        dt = self.plant_dt()
        k = self.control_period / dt
        return int(round(k))

    # ------------------------------------------------------------------ checks
    def validate(self) -> "Scenario":
        """Check the problem and the discretisation; raise :class:`ScenarioError` naming the field.

        Sizes are checked before anything is computed (``grid.n <= MAX_N``, at most ``MAX_STEPS``
        control periods, ``plant.cells <= MAX_PLANT_CELLS``); the upwind step's divisibility and
        CFL conditions are reported together, with the largest admissible step.
        """
        where = f"scenario {quote(self.name, 60)}"
        n = self.n
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ScenarioError(f"{where}: grid.n must be a whole number, got {n!r}")
        if not 4 <= n <= MAX_N:
            raise ScenarioError(f"{where}: grid.n must be between 4 and {MAX_N}, got {n}")
        for key in ("T", "control_period"):
            v = getattr(self, key)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ScenarioError(f"{where}: time.{key} must be a positive number, got {v!r}")
        if self.T / self.control_period > MAX_STEPS + 0.5:
            raise ScenarioError(f"{where}: time.T = {self.T:g} is {self.T / self.control_period:.3g} control periods "
                                f"of {self.control_period:g}; the limit is {MAX_STEPS:,} per run")
        if abs(self.T / self.control_period - self.steps) > 1e-6:
            raise ScenarioError(f"{where}: time.T = {self.T} is not a multiple of "
                                f"control_period = {self.control_period}")
        if self.scheme not in SCHEMES:
            raise ScenarioError(f"{where}: plant.scheme must be one of {SCHEMES}, got {self.scheme!r}")
        if self.sensor not in SENSORS:
            raise ScenarioError(f"{where}: plant.sensor must be one of {SENSORS}, got {self.sensor!r}")
        if self.sensor != "point" and self.scheme != "characteristics":
            raise ScenarioError(f"{where}: plant.sensor = {self.sensor!r} needs scheme 'characteristics' "
                                f"(the upwind plant lives on the published grid)")
        if self.delay_state is not None:
            kinds = [k.value for k in DelayStateKind]
            if not isinstance(self.delay_state, str) or self.delay_state not in kinds:
                raise ScenarioError(f"{where}: plant.delay_state must be one of {kinds}, got {self.delay_state!r}")
            if DelayStateKind(self.delay_state) not in DELAY_STATES[self.scheme]:
                raise ScenarioError(f"{where}: plant.delay_state = {self.delay_state!r} needs scheme 'characteristics' "
                                    f"(the upwind plant transports its own u grid and keeps no outlet history)")
        M = self.plant_cells
        if self.scheme == "characteristics":
            if isinstance(M, bool) or not isinstance(M, (int, np.integer)):
                raise ScenarioError(f"{where}: plant.cells must be a whole number, got {M!r}")
            if not n <= M <= MAX_PLANT_CELLS or M % n:
                raise ScenarioError(f"{where}: plant.cells = {M} must be a multiple of grid.n = {n} "
                                    f"and at most {MAX_PLANT_CELLS}")
        try:
            self.problem.validate()
        except ProblemError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
        if self.scheme == "upwind" and self.dt is not None and (
                isinstance(self.dt, bool) or not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt)
                                                  and self.dt > 0)):
            # (checked before plant_dt() reads it: a list from a RunMeta on the bus made float() raise TypeError)
            raise ScenarioError(f"{where}: plant.dt must be a positive number, got {self.dt!r}")
        dt = self.plant_dt()
        if self.scheme == "upwind":
            ds = 1.0 / n
            cx, cu = dt / ds, dt / (ds * self.problem.profile.tau_min)
            k = self.control_period / dt
            problems = []
            if abs(k - round(k)) > 1e-6 or round(k) < 1:
                problems.append(f"it must divide control_period = {self.control_period:g} a whole number of times")
            if cx > 1 + 1e-12 or cu > 1 + 1e-12:
                problems.append(f"it breaks CFL on n = {n} (Courant numbers dt/ds = {cx:.3f} and "
                                f"dt/(ds*tau_min) = {cu:.3f} must be <= 1, "
                                f"tau_min = {self.problem.profile.tau_min:.4g})")
            if problems:
                raise ScenarioError(f"{where}: upwind plant.dt = {dt:.6g}: " + "; ".join(problems)
                                    + f"; the largest admissible step is dt = {self.admissible_dt():.6g} "
                                      f"(control_period / {round(self.control_period / self.admissible_dt())})")
        else:
            k = self.control_period / dt
            if abs(k - round(k)) > 1e-6 or round(k) < 1:
                raise ScenarioError(f"{where}: control_period = {self.control_period} must be a "
                                    f"whole multiple of 1/plant.cells = {dt:.6g}")
        self._checked = True
        return self

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict:
        """JSON-able description; :meth:`from_dict` inverts it."""
        p = self.problem
        return {
            "name": self.name,
            "description": self.description,
            "functions": {"c": p.c.text, "f": p.f.text, "tau": p.tau.text, "x0": p.x0.text},
            "grid": {"n": int(self.n)},
            "time": {"T": float(self.T), "control_period": float(self.control_period)},
            "plant": {"scheme": self.scheme, "dt": self.dt, "cells": int(self.plant_cells), "sensor": self.sensor,
                      "delay_state": self.delay_state_kind.value},
            "domain": self.domain,
        }

    @classmethod
    def from_dict(cls, d: dict, name: str | None = None) -> "Scenario":
        """Build from the structure of a scenario file (see the module docstring)."""
        known = {"name", "description", "functions", "grid", "time", "plant", "domain"}
        if not isinstance(d, dict):
            raise ScenarioError(f"scenario: expected a table of sections, got a {type(d).__name__}")
        for section in ("functions", "grid", "time", "plant"):
            # (a RunMeta from the bus carries any JSON here: a string or a list must be refused, not indexed)
            if section in d and not isinstance(d[section], dict):
                raise ScenarioError(f"scenario: [{section}] must be a table, got a {type(d[section]).__name__}")
        extra = set(d) - known
        if extra:
            raise ScenarioError(f"scenario: unknown top-level key(s) {sorted(extra)}; expected {sorted(known)}")
        fn = d.get("functions", {})
        missing = [k for k in ("c", "f", "tau", "x0") if k not in fn]
        if missing:
            raise ScenarioError(f"scenario: [functions] is missing {missing}")
        plant = d.get("plant", {})
        time_ = d.get("time", {})
        label = str(name or d.get("name", "scenario"))
        try:
            problem = Problem(c=fn["c"], f=fn["f"], tau=fn["tau"], x0=fn["x0"])
        except ValueError as exc:
            raise ScenarioError(f"scenario {quote(label, 60)}: {exc}") from None
        # values are kept as written (no int()/float() truncation): validate() checks their types
        return cls(
            name=label,
            problem=problem,
            n=d.get("grid", {}).get("n", DEFAULT_N),
            T=time_.get("T", DEFAULT_T),
            control_period=time_.get("control_period", DEFAULT_CONTROL_PERIOD),
            scheme=str(plant.get("scheme", DEFAULT_SCHEME)),
            dt=plant.get("dt"),
            plant_cells=plant.get("cells", DEFAULT_PLANT_CELLS),
            sensor=str(plant.get("sensor", DEFAULT_SENSOR)),
            delay_state=plant.get("delay_state"),
            description=str(d.get("description", "")),
        )

    def with_overrides(self, **overrides) -> "Scenario":
        """A copy with some fields replaced (None values are ignored), re-validated.

        A change of ``scheme`` without a ``delay_state`` also resets the delay state to the new plant's
        default (a grid named for an upwind plant does not carry over to the characteristics plant).
        """
        kw = {k: v for k, v in overrides.items() if v is not None}
        unknown = set(kw) - {"n", "T", "control_period", "scheme", "dt", "plant_cells", "sensor", "delay_state",
                             "name"}
        if unknown:
            raise ScenarioError(f"scenario: cannot override {sorted(unknown)}")
        if isinstance(kw.get("delay_state"), DelayStateKind):
            kw["delay_state"] = kw["delay_state"].value
        if "scheme" in kw and kw["scheme"] != self.scheme and "delay_state" not in kw:
            kw["delay_state"] = None
        return replace(self, **kw, _checked=False).validate()


def load_scenario(name_or_path: str | Path, **overrides) -> Scenario:
    """Load a preset by name (``paper-d1``, ``paper-d2``, ...) or a TOML file by path, then validate.

    Parameters
    ----------
    name_or_path : str or Path
    **overrides
        ``n``, ``T``, ``control_period``, ``scheme``, ``dt``, ``plant_cells``, ``sensor``, ``delay_state``
        (None = keep).
    """
    text = None
    path = Path(str(name_or_path))
    if str(name_or_path) in preset_names():
        text = resources.files("pide.presets").joinpath(f"{name_or_path}.toml").read_text()
        label = str(name_or_path)
    elif path.is_file():
        text = path.read_text()
        label = path.stem
    else:
        raise ScenarioError(f"scenario {str(name_or_path)!r}: neither a preset ({', '.join(preset_names())}) "
                            f"nor a readable file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario {label!r}: invalid TOML: {exc}") from None
    sc = Scenario.from_dict(data, name=data.get("name", label))
    return sc.with_overrides(**overrides)
