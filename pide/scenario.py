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
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np

from pide.problem import Problem

SCHEMES = ("upwind", "characteristics")
SENSORS = ("point", "average")


class ScenarioError(ValueError):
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
    """

    name: str
    problem: Problem
    n: int = 20
    T: float = 16.0
    control_period: float = 0.005
    scheme: str = "upwind"
    dt: float | None = None
    plant_cells: int = 200
    sensor: str = "point"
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

    def grid(self) -> np.ndarray:
        """``s_i = i/n``, shape (n+1,)."""
        return np.linspace(0.0, 1.0, self.n + 1)

    def tau_samples(self) -> np.ndarray:
        """tau on the published grid, shape (n+1,)."""
        return self.problem.tau(self.grid())

    def plant_dt(self) -> float:
        """The plant's time step.

        upwind: ``dt`` if given (checked), else the largest ``control_period / k`` with both
        Courant numbers ``dt/ds`` and ``dt/(ds tau_min)`` at most 1.
        characteristics: ``1/M``.
        """
        if self.scheme == "characteristics":
            return 1.0 / self.plant_cells
        ds = 1.0 / self.n
        dt_cfl = ds * min(1.0, self.problem.profile.tau_min)
        if self.dt is None:
            k = max(1, math.ceil(self.control_period / dt_cfl - 1e-9))
            return self.control_period / k
        return float(self.dt)

    def substeps(self) -> int:
        """Plant steps per control period."""
        dt = self.plant_dt()
        k = self.control_period / dt
        return int(round(k))

    # ------------------------------------------------------------------ checks
    def validate(self) -> "Scenario":
        """Check the problem and the discretisation; raise :class:`ScenarioError` naming the field."""
        from pide.problem import ProblemError

        try:
            self.problem.validate()
        except ProblemError as exc:
            raise ScenarioError(f"scenario {self.name!r}: {exc}") from None
        if int(self.n) != self.n or self.n < 4:
            raise ScenarioError(f"scenario {self.name!r}: grid.n must be an integer >= 4, got {self.n}")
        for key in ("T", "control_period"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ScenarioError(f"scenario {self.name!r}: time.{key} must be a positive number, got {v!r}")
        if abs(self.T / self.control_period - self.steps) > 1e-6:
            raise ScenarioError(f"scenario {self.name!r}: time.T = {self.T} is not a multiple of "
                                f"control_period = {self.control_period}")
        if self.scheme not in SCHEMES:
            raise ScenarioError(f"scenario {self.name!r}: plant.scheme must be one of {SCHEMES}, got {self.scheme!r}")
        if self.sensor not in SENSORS:
            raise ScenarioError(f"scenario {self.name!r}: plant.sensor must be one of {SENSORS}, got {self.sensor!r}")
        if self.sensor != "point" and self.scheme != "characteristics":
            raise ScenarioError(f"scenario {self.name!r}: plant.sensor = {self.sensor!r} needs scheme 'characteristics' "
                                f"(the upwind plant lives on the published grid)")
        dt = self.plant_dt()
        k = self.control_period / dt
        if abs(k - round(k)) > 1e-6 or round(k) < 1:
            what = "1/plant.cells" if self.scheme == "characteristics" else "plant.dt"
            raise ScenarioError(f"scenario {self.name!r}: control_period = {self.control_period} must be a "
                                f"whole multiple of {what} = {dt:.6g}")
        if self.scheme == "upwind":
            ds = 1.0 / self.n
            cx, cu = dt / ds, dt / (ds * self.problem.profile.tau_min)
            if cx > 1 + 1e-12 or cu > 1 + 1e-12:
                raise ScenarioError(
                    f"scenario {self.name!r}: upwind plant.dt = {dt:.6g} breaks CFL on n = {self.n}: "
                    f"Courant numbers dt/ds = {cx:.3f} and dt/(ds*tau_min) = {cu:.3f} must be <= 1 "
                    f"(tau_min = {self.problem.profile.tau_min:.4g}); use dt <= {ds * min(1, self.problem.profile.tau_min):.6g}")
        else:
            M = self.plant_cells
            if int(M) != M or M < self.n or M % self.n:
                raise ScenarioError(f"scenario {self.name!r}: plant.cells = {M} must be a multiple of grid.n = {self.n}")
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
            "plant": {"scheme": self.scheme, "dt": self.dt, "cells": int(self.plant_cells), "sensor": self.sensor},
            "domain": self.domain,
        }

    @classmethod
    def from_dict(cls, d: dict, name: str | None = None) -> "Scenario":
        """Build from the structure of a scenario file (see the module docstring)."""
        known = {"name", "description", "functions", "grid", "time", "plant", "domain"}
        extra = set(d) - known
        if extra:
            raise ScenarioError(f"scenario: unknown top-level key(s) {sorted(extra)}; expected {sorted(known)}")
        fn = d.get("functions", {})
        missing = [k for k in ("c", "f", "tau", "x0") if k not in fn]
        if missing:
            raise ScenarioError(f"scenario: [functions] is missing {missing}")
        plant = d.get("plant", {})
        time_ = d.get("time", {})
        try:
            problem = Problem(c=fn["c"], f=fn["f"], tau=fn["tau"], x0=fn["x0"])
        except ValueError as exc:
            raise ScenarioError(f"scenario: {exc}") from None
        return cls(
            name=name or d.get("name", "scenario"),
            problem=problem,
            n=int(d.get("grid", {}).get("n", 20)),
            T=float(time_.get("T", 16.0)),
            control_period=float(time_.get("control_period", 0.005)),
            scheme=str(plant.get("scheme", "upwind")),
            dt=None if plant.get("dt") is None else float(plant["dt"]),
            plant_cells=int(plant.get("cells", 200)),
            sensor=str(plant.get("sensor", "point")),
            description=str(d.get("description", "")),
        )

    def with_overrides(self, **overrides) -> "Scenario":
        """A copy with some fields replaced (None values are ignored), re-validated."""
        kw = {k: v for k, v in overrides.items() if v is not None}
        unknown = set(kw) - {"n", "T", "control_period", "scheme", "dt", "plant_cells", "sensor", "name"}
        if unknown:
            raise ScenarioError(f"scenario: cannot override {sorted(unknown)}")
        return replace(self, **kw, _checked=False).validate()


def load_scenario(name_or_path: str | Path, **overrides) -> Scenario:
    """Load a preset by name (``paper-d1``, ``paper-d2``, ...) or a TOML file by path, then validate.

    Parameters
    ----------
    name_or_path : str or Path
    **overrides
        ``n``, ``T``, ``control_period``, ``scheme``, ``dt``, ``plant_cells``, ``sensor`` (None = keep).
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
