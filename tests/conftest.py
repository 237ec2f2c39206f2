"""Shared helpers for the test suite."""

from __future__ import annotations

import numpy as np
import pytest

from pide.problem import PAPER_C, PAPER_F, Problem
from pide.scenario import Scenario


def make_scenario(tau: str, *, x0: str = "5*cos(4*arccos(s-0.2))", n: int = 20, T: float = 1.0,
                  scheme: str = "upwind", control_period: float = 0.005, cells: int | None = None,
                  c: str = PAPER_C, f: str = PAPER_F) -> Scenario:
    """A validated scenario with the paper's c and f unless given."""
    return Scenario(name="test", problem=Problem(c=c, f=f, tau=tau, x0=x0), n=n, T=T,
                    control_period=control_period, scheme=scheme, plant_cells=cells or n).validate()


def observed_order(errors) -> np.ndarray:
    """log2 of successive error ratios for grids refined by 2."""
    e = np.asarray(errors, dtype=float)
    return np.log2(e[:-1] / e[1:])


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
