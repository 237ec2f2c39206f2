"""The paper's random families of initial conditions and delays (for data generation).

    x0(s)  = A1 cos(G1 arccos(s - k)),     A1 ~ U[0.5, 8], G1 ~ U[0, 8], k ~ U[0, 0.5]
    D1: tau(s) = 3 + A2 cos(G2 arccos s),  A2 ~ U[-1, 1],  G2 ~ U[0, 8]
    D2: tau(s) = A3 exp(-G3 s),            A3 ~ U[0.4, 0.8], G3 ~ U[0.8, 2.4]

(The paper prints ``exp(+G3 s)`` for D2, which is not in D2: a sign typo, fixed here.)
Each draw returns the expression text, so that it can be written into a scenario, and
its parameters. Every tau drawn is checked to be in D.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pide.delay import DelayProfile
from pide.expr import Expression
from pide.problem import Problem
from pide.scenario import Scenario, load_scenario


@dataclass(frozen=True)
class Draw:
    """One random function: its expression text and the parameters that made it."""

    text: str
    params: dict


def random_x0(rng: np.random.Generator) -> Draw:
    """``x0 = A1 cos(G1 arccos(s - k))``."""
    a1, g1, k = rng.uniform(0.5, 8.0), rng.uniform(0.0, 8.0), rng.uniform(0.0, 0.5)
    return Draw(f"{a1!r}*cos({g1!r}*arccos(s - {k!r}))", {"A1": a1, "Gamma1": g1, "kappa": k})


def random_tau_d1(rng: np.random.Generator) -> Draw:
    """``tau = 3 + A2 cos(G2 arccos s)`` (always in D1: tau >= 2)."""
    a2, g2 = rng.uniform(-1.0, 1.0), rng.uniform(0.0, 8.0)
    return Draw(f"3 + {a2!r}*cos({g2!r}*arccos(s))", {"A2": a2, "Gamma2": g2})


def random_tau_d2(rng: np.random.Generator) -> Draw:
    """``tau = A3 exp(-G3 s)`` (always in D2: tau(1) <= 0.8 exp(-0.8) < 1, tau' < 0)."""
    a3, g3 = rng.uniform(0.4, 0.8), rng.uniform(0.8, 2.4)
    return Draw(f"{a3!r}*exp(-{g3!r}*s)", {"A3": a3, "Gamma3": g3})


def random_tau(rng: np.random.Generator, domain: str) -> Draw:
    """A tau from the family of ``domain`` (``"D1"`` or ``"D2"``), checked to be in that class."""
    if domain == "D1":
        d = random_tau_d1(rng)
    elif domain == "D2":
        d = random_tau_d2(rng)
    else:
        raise ValueError(f"domain must be 'D1' or 'D2', got {domain!r}")
    prof = DelayProfile.from_callable(Expression(d.text), name=f"tau = {d.text}")
    if prof.domain != domain:  # pragma: no cover - impossible for these families, kept as a guard
        raise AssertionError(f"drew tau = {d.text} in {prof.domain}, expected {domain}")
    return d


def random_scenario(rng: np.random.Generator, domain: str, *, T: float = 15.0, n: int = 20,
                    scheme: str = "upwind") -> tuple[Scenario, dict]:
    """A scenario of the paper's preset for ``domain`` with random ``tau`` and ``x0``.

    Returns
    -------
    scenario : Scenario
        Validated; control period as in the paper (0.025 in D1, 0.005 in D2).
    params : dict
        The parameters drawn.
    """
    base = load_scenario("paper-d1" if domain == "D1" else "paper-d2")
    tau = random_tau(rng, domain)
    x0 = random_x0(rng)
    problem = Problem(c=base.problem.c, f=base.problem.f, tau=Expression(tau.text, ("s",), "tau"),
                      x0=Expression(x0.text, ("s",), "x0"))
    sc = Scenario(name=f"random-{domain.lower()}", problem=problem, n=n, T=T,
                  control_period=base.control_period, scheme=scheme, plant_cells=base.plant_cells)
    return sc.validate(), {**tau.params, **x0.params}
