"""Shared helpers for the test suite."""

from __future__ import annotations

import os

from pide_cli.local import THREAD_VARS

# single-threaded BLAS / OpenMP / torch in the test process too, as in every node process the tests start
# (pide_cli.local.single_threaded_env): the suite's arrays are small, and on 2 cores shared with the nodes a
# second math thread only spins (measured: a tiny FNO training 31 s of CPU with the default, 19 s with one)
for _var in THREAD_VARS:
    os.environ.setdefault(_var, "1")

# (so the imports below come after it)
import hashlib  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from pide.problem import PAPER_C, PAPER_F, Problem  # noqa: E402
from pide.scenario import Scenario  # noqa: E402


def make_scenario(tau: str, *, x0: str = "5*cos(4*arccos(s-0.2))", n: int = 20, T: float = 1.0,
                  scheme: str = "upwind", control_period: float = 0.005, cells: int | None = None,
                  c: str = PAPER_C, f: str = PAPER_F) -> Scenario:
    """A validated scenario with the paper's c and f unless given."""
    return Scenario(name="test", problem=Problem(c=c, f=f, tau=tau, x0=x0), n=n, T=T,
                    control_period=control_period, scheme=scheme, plant_cells=cells or n).validate()


def documented_owner(members, run: str) -> str:
    """The replica that serves ``run`` by the rule docs/SERVICE.md states (written without controller/replicas.py):
    the highest first 8 bytes (big-endian) of BLAKE2b over ``member + "\\0" + run``, ties broken by name."""
    def key(m: str) -> tuple[int, str]:
        return int.from_bytes(hashlib.blake2b(f"{m}\0{run}".encode(), digest_size=8).digest()[:8], "big"), m
    return max(members, key=key)


def observed_order(errors) -> np.ndarray:
    """log2 of successive error ratios for grids refined by 2."""
    e = np.asarray(errors, dtype=float)
    return np.log2(e[:-1] / e[1:])


@pytest.fixture
def rng():
    return np.random.default_rng(12345)

