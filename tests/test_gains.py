"""The exact law's gains: convergence of U under refinement, linearity, caching."""

import numpy as np
import pytest

from controller.backends import make_backend
from controller.backstepping import solve_kernel
from controller.gains import build_gains
from pide.delay import DelayProfile
from pide.expr import Expression

from conftest import observed_order


def smooth_state(n, tau):
    """x and u from smooth functions: u(s, r) = y(-tau(s)(1-r)) for y(t) = sin(2t) + 0.5."""
    s = np.linspace(0, 1, n + 1)
    x = np.cos(3 * s) + s**2
    u = np.sin(-2 * tau(s)[:, None] * (1 - s[None, :])) + 0.5
    return x, u


@pytest.mark.parametrize("tau", ["3 + 0.5*cos(5*arccos(s))", "0.5*exp(-1.6*s)", "0.03 + 0.3*(1-s)**2"])
def test_U_converges_with_second_order(tau):
    t = Expression(tau)
    prof = DelayProfile.from_callable(t)
    Us = []
    for n in (10, 20, 40, 80):
        g = build_gains(solve_kernel(prof, n), n)
        Us.append(g.control(*smooth_state(n, t)))
    diffs = np.abs(np.diff(Us))
    assert observed_order(diffs).min() > 1.7, (tau, Us)
    assert diffs[-1] < 5e-3 * abs(Us[-1])


def test_gain_terms_by_hand_for_D1():
    """With u = 1 the u-terms reduce to -int c(q) dq + int c(q) int_0^q K(p,q) dp dq."""
    t = DelayProfile.from_callable(Expression("3 + 0*s"))
    n = 80
    g = build_gains(solve_kernel(t, n), n)
    s = np.linspace(0, 1, n + 1)
    # x-term with x = 1: int K(0, q) dq
    assert g.w_x.sum() == pytest.approx(np.trapezoid(g.kernel.K[0], s), rel=1e-12)
    inner = np.array([np.trapezoid(g.kernel.K[: j + 1, j], s[: j + 1]) if j else 0.0 for j in range(n + 1)])
    expected = -np.trapezoid(20 * (1 - s), s) + np.trapezoid(20 * (1 - s) * inner, s)
    assert g.W_u.sum() == pytest.approx(expected, rel=2e-3)


def test_control_is_linear_and_gains_are_cached():
    b = make_backend("exact", n=20)
    s = np.linspace(0, 1, 21)
    tau = 0.5 * np.exp(-1.6 * s)
    rng = np.random.default_rng(1)
    x1, x2 = rng.normal(size=(2, 21))
    u1, u2 = rng.normal(size=(2, 21, 21))
    U = b.control(tau, 2 * x1 - 3 * x2, 2 * u1 - 3 * u2)
    assert U == pytest.approx(2 * b.control(tau, x1, u1) - 3 * b.control(tau, x2, u2), rel=1e-12, abs=1e-12)
    assert b.solves == 1
    b.control(tau * 1.01, x1, u1)
    assert b.solves == 2
    assert b.last_solve_s > 0
