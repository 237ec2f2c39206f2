"""The upwind plant's second stepping convention (u(., 1, 0) = x0(1), U_k entering after the step)."""

from __future__ import annotations

import numpy as np
import pytest

from pide.scenario import load_scenario
from plant_sim import make_plant
from plant_sim.upwind import UpwindConvention, UpwindPlant


@pytest.fixture(scope="module")
def sc():
    return load_scenario("paper-d2", T=1.0)


def test_default_is_the_paper_convention(sc):
    a, b = make_plant(sc), UpwindPlant(sc, convention=UpwindConvention.PAPER)
    assert a.convention is UpwindConvention.PAPER
    for U in (0.3, -1.2, 2.0):
        a.step(U)
        b.step(U)
    np.testing.assert_array_equal(a.observe().x, b.observe().x)
    np.testing.assert_array_equal(a.observe().u, b.observe().u)


def test_consistent_late_start_and_boundary_timing(sc):
    p = UpwindPlant(sc, convention="consistent-late")
    o = p.observe()
    x0 = sc.problem.x0(sc.grid())
    np.testing.assert_allclose(o.u[:, -1], x0[-1])                    # u(s, 1, 0) = x(1, 0)
    assert np.all(o.u[:, :-1] == 0.0)
    paper = UpwindPlant(sc)
    assert np.all(paper.observe().u == 0.0)
    # one substep per period here would hide the timing; compare the first interior point after one step:
    # PAPER transports U into x_1 at once, CONSISTENT_LATE transports the old boundary value x0(0) first
    p1 = UpwindPlant(sc.with_overrides(dt=sc.control_period), convention="consistent-late")
    q1 = UpwindPlant(sc.with_overrides(dt=sc.control_period))
    U = 7.0
    p1.step(U)
    q1.step(U)
    lam = p1.dt * sc.n
    x = np.asarray(x0, float)
    assert p1.observe().x[0] == U and q1.observe().x[0] == U
    # x_1 <- x_1 - lam (x_1 - x_0) + sources, with x_0 = x0(0) (late) or U (paper): the difference is lam (U - x0(0))
    assert q1.observe().x[1] - p1.observe().x[1] == pytest.approx(lam * (U - x[0]), rel=1e-12)


def test_unknown_convention_is_refused(sc):
    with pytest.raises(ValueError, match="convention"):
        UpwindPlant(sc, convention="sideways")


def test_exact_law_settles_on_both_conventions():
    """The exact law stabilises paper-d2 on either convention (it does not depend on the plant's stepping)."""
    from controller.backends import make_backend
    from plant_sim.closed_loop import simulate

    sc = load_scenario("paper-d2", T=10.0)
    for conv in UpwindConvention:
        tr = simulate(sc, make_backend("exact", n=sc.n), plant=UpwindPlant(sc, convention=conv))
        nrm = tr.x_norm()
        assert nrm[-1] < 1e-5 * nrm[0], (conv, nrm[-1] / nrm[0])   # measured 1.7e-8 and 2.6e-7
