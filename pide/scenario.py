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

import difflib
import math
import os
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from pide.delay_state import DelayStateKind, history_length
from pide.errors import InputError, quote
from pide.paths import read_input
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

#: the keys of each section (a key outside them is refused with the nearest one suggested)
SECTION_KEYS: dict[str, tuple[str, ...]] = {
    "functions": ("c", "f", "tau", "x0"),
    "grid": ("n",),
    "time": ("T", "control_period"),
    "plant": ("scheme", "dt", "cells", "sensor", "delay_state"),
}
#: the top-level keys (``domain`` is written by :meth:`Scenario.to_dict` and ignored when read)
TOP_KEYS: tuple[str, ...] = ("name", "description", *SECTION_KEYS, "domain")

# ---- limits: every quantity that sets a node's memory or time, checked in validate() before anything is built
#: largest published grid accepted: the kernel solve is O(n^3) and a State carries (n+1)^2 doubles (8 MB at 1000)
MAX_N = 1000
#: largest characteristics plant grid M: the plant's integral matrix holds (M+1)^2 doubles (32 MB at 2000)
MAX_PLANT_CELLS = 2000
#: most control periods in one run (10^7: 14 h at 200 Hz)
MAX_STEPS = 10_000_000
#: most upwind plant steps per control period (``control_period / dt``; each costs O(n^2))
MAX_SUBSTEPS = 1000
#: most outlet samples a characteristics plant keeps for its run, ``T * M`` (the whole run's y: 160 MB)
MAX_OUTLET_SAMPLES = 20_000_000
#: longest outlet history H of a State, ``ceil(tau_max * M) + 1`` (800 kB of doubles per State)
MAX_HISTORY_LEN = 100_000
#: most weights of the averaged-sensor lag matrix, ``(n+1)^2 x (tau_max * M)`` (160 MB)
MAX_LAG_WEIGHTS = 20_000_000
#: most quadrature nodes of the characteristics plant's delayed source (grows with M and the variation of tau)
MAX_SOURCE_NODES = 1_000_000
#: largest scenario file read [bytes]
MAX_SCENARIO_BYTES = 1024 * 1024
#: deepest nesting of tables and arrays in a scenario (a file, or the JSON of a RunMeta)
MAX_NESTING = 8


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
        control periods, ``plant.cells <= MAX_PLANT_CELLS``; for the characteristics plant the outlet
        samples ``T * M <= MAX_OUTLET_SAMPLES``, the history ``ceil(tau_max M) + 1 <= MAX_HISTORY_LEN``,
        the averaged-sensor lag weights ``<= MAX_LAG_WEIGHTS`` and the delayed source's quadrature nodes
        ``<= MAX_SOURCE_NODES``; for the upwind plant at most ``MAX_SUBSTEPS`` steps per control period),
        each refusal naming its limit; the upwind step's divisibility and CFL conditions are reported
        together, with the largest admissible step.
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
                                    f"and at most {MAX_PLANT_CELLS} (MAX_PLANT_CELLS: the plant's integral "
                                    f"matrix holds (M+1)^2 doubles)")
        try:
            self.problem.validate()
        except ProblemError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
        if self.scheme == "characteristics":
            self._check_characteristics_size(where)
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
            if round(k) > MAX_SUBSTEPS:
                raise ScenarioError(f"{where}: upwind plant.dt = {dt:.6g} is {round(k)} plant steps per control "
                                    f"period (tau_min = {self.problem.profile.tau_min:.4g}); the limit is "
                                    f"{MAX_SUBSTEPS} (MAX_SUBSTEPS)")
        else:
            k = self.control_period / dt
            if abs(k - round(k)) > 1e-6 or round(k) < 1:
                raise ScenarioError(f"{where}: control_period = {self.control_period} must be a "
                                    f"whole multiple of 1/plant.cells = {dt:.6g}")
        self._checked = True
        return self

    def history_length(self) -> int:
        """H, the outlet samples of each State with the history delay state: ``ceil(tau_max * M) + 1`` (0 else).

        What a plant of this scenario publishes and what a RunMeta of it must announce (at spacing
        ``1/M`` [time units]).
        """
        if self.scheme != "characteristics" or self.delay_state_kind is not DelayStateKind.HISTORY:
            return 0
        return history_length(self.problem.profile.tau_max, 1.0 / self.plant_cells)

    def _check_characteristics_size(self, where: str) -> None:
        """Refuse a characteristics plant whose arrays would exceed the limits (before any is built)."""
        M, n = int(self.plant_cells), int(self.n)
        tau_max = float(self.problem.profile.tau_max)
        outlet = self.T * M
        if outlet > MAX_OUTLET_SAMPLES:
            raise ScenarioError(f"{where}: time.T * plant.cells = {self.T:g} * {M} = {outlet:.3g} outlet samples "
                                f"kept for the run; the limit is {MAX_OUTLET_SAMPLES:,} (MAX_OUTLET_SAMPLES)")
        lag_cells = tau_max * M
        if not math.isfinite(lag_cells) or lag_cells + 1 > MAX_HISTORY_LEN:
            raise ScenarioError(f"{where}: the longest delay tau_max = {tau_max:.4g} spans {lag_cells:.3g} plant "
                                f"steps of 1/plant.cells = 1/{M}; the limit is {MAX_HISTORY_LEN:,} "
                                f"(MAX_HISTORY_LEN: the outlet history of a State)")
        if self.sensor == "average" and self.delay_state_kind is DelayStateKind.GRID:
            weights = (n + 1) ** 2 * (lag_cells + 2)
            if weights > MAX_LAG_WEIGHTS:
                raise ScenarioError(f"{where}: averaged sensors with the grid delay state need (n+1)^2 * "
                                    f"tau_max * M = {weights:.3g} weights; the limit is {MAX_LAG_WEIGHTS:,} "
                                    f"(MAX_LAG_WEIGHTS; use delay_state = 'history' or a smaller grid)")
        s = np.linspace(0.0, 1.0, M + 1)
        tau = np.asarray(self.problem.tau(s), dtype=float) * np.ones(M + 1)
        dt = 1.0 / M
        parts = np.maximum(1.0, np.ceil(2.0 * np.abs(np.diff(tau) - dt) / dt - 1e-9))
        nodes = 2.0 * float(parts.sum())
        if not math.isfinite(nodes) or nodes > MAX_SOURCE_NODES:
            raise ScenarioError(f"{where}: tau varies by {float(np.abs(np.diff(tau)).sum()):.3g} over [0, 1], "
                                f"which is {nodes:.3g} quadrature nodes of the delayed source on plant.cells = {M}; "
                                f"the limit is {MAX_SOURCE_NODES:,} (MAX_SOURCE_NODES)")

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
        if not isinstance(d, dict):
            raise ScenarioError(f"scenario: expected a table of sections, got a {type(d).__name__}")
        depth = nesting_depth(d, MAX_NESTING + 1)
        if depth > MAX_NESTING:
            raise ScenarioError(f"scenario {quote(str(name or 'scenario'), 60)}: tables and arrays nested more than "
                                f"{MAX_NESTING} deep; the limit is "
                                f"{MAX_NESTING} (MAX_NESTING)")
        for section in SECTION_KEYS:
            # (a RunMeta from the bus carries any JSON here: a string or a list must be refused, not indexed)
            if section in d and not isinstance(d[section], dict):
                raise ScenarioError(f"scenario: [{section}] must be a table, got a {type(d[section]).__name__}")
        where = f"scenario {quote(str(name or d.get('name', 'scenario')), 60)}"
        _refuse_unknown(d, TOP_KEYS, "top-level key", where)
        for section, names in SECTION_KEYS.items():
            _refuse_unknown(d.get(section, {}), names, f"key in [{section}]", where)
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


def nesting_depth(value, stop: int) -> int:
    """Depth of nested dicts and lists in ``value`` (a scalar is 0), counted without recursion up to ``stop``."""
    deepest, todo = 0, [(value, 1)]
    while todo:
        v, d = todo.pop()
        if isinstance(v, dict):
            items = list(v.values())
        elif isinstance(v, list):
            items = v
        else:
            continue
        deepest = max(deepest, d)
        if deepest >= stop:
            return deepest
        todo.extend((x, d + 1) for x in items)
    return deepest


def _refuse_unknown(table: dict, names: tuple[str, ...], what: str, where: str) -> None:
    """Raise :class:`ScenarioError` for a key of ``table`` not in ``names``, suggesting the nearest one."""
    for key in table:
        if key in names:
            continue
        near = difflib.get_close_matches(str(key), names, n=1, cutoff=0.5)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise ScenarioError(f"{where}: unknown {what} {quote(str(key), 40)}{hint} (known: {', '.join(names)})")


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
        label = where = str(name_or_path)
    elif os.path.lexists(path):
        # one check of every input file: a regular file (no FIFO, device or directory), at most the size limit
        try:
            raw = read_input(path, "scenario file", MAX_SCENARIO_BYTES, limit_name="MAX_SCENARIO_BYTES")
        except InputError as exc:   # (the message names the path)
            raise ScenarioError(f"scenario {exc}") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ScenarioError(f"--scenario {path}: not UTF-8 text ({exc.encoding} cannot decode byte "
                                f"0x{raw[exc.start]:02x} at position {exc.start}: {exc.reason})") from None
        label, where = path.stem, str(path)     # the scenario's name; the file the messages name
    else:
        raise ScenarioError(f"scenario {str(name_or_path)!r}: neither a preset ({', '.join(preset_names())}) "
                            f"nor a readable file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario {where!r}: invalid TOML: {exc}") from None
    except RecursionError:   # tables or arrays nested thousands deep: refused before anything is built
        raise ScenarioError(f"scenario {where!r}: tables and arrays nested more than {MAX_NESTING} deep; "
                            f"the limit is {MAX_NESTING} (MAX_NESTING)") from None
    if nesting_depth(data, MAX_NESTING + 1) > MAX_NESTING:   # (from_dict checks it too; here the file is named)
        raise ScenarioError(f"scenario {where!r}: tables and arrays nested more than {MAX_NESTING} deep; "
                            f"the limit is {MAX_NESTING} (MAX_NESTING)")
    sc = Scenario.from_dict(data, name=data.get("name", label))
    return sc.with_overrides(**overrides)
