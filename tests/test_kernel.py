"""The kernel solver against an exact solution, identities of the kernel, and grid convergence."""

from math import factorial

import numpy as np
import pytest

from controller.backstepping import kernel_residual, solve_kernel
from pide.delay import DelayProfile
from pide.expr import Expression

from conftest import observed_order

D1_TAU = "3 + 0.5*cos(5*arccos(s))"
D2_TAU = "0.5*exp(-1.6*s)"
D2_FAST = "0.03 + 0.3*(1-s)**2"  # tau(1) = 0.03 < 1/n for n <= 33


def exact_kernel_f0(s, q, a, tau0):
    """Kernel for f = 0, c = a (1 - s), tau = tau0 < 1 (D2): K depends on d = q - s only,
    K = -sum_k a^(k+1) (d - (k+1) tau0)_+^(2k+1) / (2k+1)!   (derived from the boundary condition)."""
    d = q - s
    out = np.zeros_like(d)
    for k in range(8):
        v = np.maximum(d - (k + 1) * tau0, 0.0)
        out -= a ** (k + 1) * v ** (2 * k + 1) / factorial(2 * k + 1)
    return out


@pytest.mark.parametrize("tau0, min_order, tol", [
    (0.3, 1.8, 2e-4),    # kink line q - s = tau(1) on grid diagonals: second order
    (0.237, 1.0, 1e-3),  # kink between diagonals: first order near it (docs/MATH.md)
])
def test_matches_exact_solution(tau0, min_order, tol):
    a = 20.0
    c = Expression(f"{a}*(1-s)")
    f = Expression("0*s*q", ("s", "q"))
    errs = []
    for n in (20, 40, 80, 160, 320):
        k = solve_kernel(DelayProfile.from_callable(Expression(f"{tau0} + 0*s")), n, c=c, f=f)
        S, Q = np.meshgrid(k.s, k.s, indexing="ij")
        upper = S <= Q
        ref = exact_kernel_f0(S, Q, a, tau0)
        errs.append(np.abs(k.K - ref)[upper].max())
    assert abs(exact_kernel_f0(np.array(0.0), np.array(1.0), a, tau0)) > 10  # not a trivial solution
    assert errs[-1] < tol, errs
    assert observed_order(errs).min() > min_order, errs


def test_D1_kernel_does_not_depend_on_tau():
    k1 = solve_kernel(DelayProfile.from_callable(Expression(D1_TAU)), 40)
    k2 = solve_kernel(DelayProfile.from_callable(Expression("2 + s**2")), 40)
    np.testing.assert_array_equal(k1.K, k2.K)
    assert np.abs(k1.K).max() > 0.1


def test_D2_kernel_equals_undelayed_kernel_below_tau1():
    n = 40
    kd2 = solve_kernel(DelayProfile.from_callable(Expression(D2_TAU)), n)
    kd1 = solve_kernel(DelayProfile.from_callable(Expression(D1_TAU)), n)
    tau1 = 0.5 * np.exp(-1.6)
    i, j = np.triu_indices(n + 1)
    k1_region = (j - i) / n <= tau1
    np.testing.assert_array_equal(kd2.K[i[k1_region], j[k1_region]], kd1.K[i[k1_region], j[k1_region]])
    # and they differ in the K2 region
    assert np.abs(kd2.K[0, n] - kd1.K[0, n]) > 1.0


@pytest.mark.parametrize("tau", [D1_TAU, D2_TAU, D2_FAST])
def test_K0_grid_convergence_order(tau):
    prof = DelayProfile.from_callable(Expression(tau))
    ks = {n: solve_kernel(prof, n) for n in (20, 40, 80, 160)}
    # differences of successive grids on the coarse grid's nodes
    diffs = [np.abs(ks[n].K[0] - ks[2 * n].K[0, ::2]).max() for n in (20, 40, 80)]
    orders = observed_order(diffs)
    assert orders.min() > 1.6, (tau, diffs)
    assert diffs[-1] < 0.03 * max(1.0, np.abs(ks[160].K).max())


@pytest.mark.parametrize("tau", [D1_TAU, D2_TAU, D2_FAST])
def test_pde_residual_and_boundary_condition_shrink_on_finer_grids(tau):
    prof = DelayProfile.from_callable(Expression(tau))
    r40 = kernel_residual(solve_kernel(prof, 40))
    r80 = kernel_residual(solve_kernel(prof, 80))
    # PDE residual (central differences, away from the kink line) is O(h^2)
    assert r80[0] < 0.35 * r40[0], (r40, r80)
    if prof.domain == "D2":
        assert r80[1] < 0.5 * r40[1], (r40, r80)  # the kink at d = tau(1) limits the order
        assert r80[1] < 5e-3
    else:
        assert r80[1] == 0.0  # K(s, 1) = 0 in D1


def test_tau_as_samples_matches_callable():
    n = 40
    s = np.linspace(0, 1, n + 1)
    tau = Expression(D2_TAU)
    k_call = solve_kernel(DelayProfile.from_callable(tau), n)
    k_samp = solve_kernel(DelayProfile.from_samples(tau(s)), n)
    assert np.abs(k_call.K - k_samp.K).max() < 1e-3 * np.abs(k_call.K).max()


def test_takes_the_delay_as_a_profile_only():
    """A delay is turned into its DelayProfile once, where it enters: samples or a callable here are refused."""
    for raw in (Expression(D2_TAU), np.full(21, 0.5)):
        with pytest.raises(TypeError, match="DelayProfile"):
            solve_kernel(raw, 20)


def test_rejects_bad_grid():
    with pytest.raises(ValueError, match="n must be an integer"):
        solve_kernel(DelayProfile.from_callable(Expression(D2_TAU)), 1)
