"""Plant schemes: sample-and-hold semantics, refusal of bad controls, open-loop convergence and growth."""

import numpy as np
import pytest

from controller.backends import make_backend
from pide.scenario import load_scenario
from plant_sim import make_plant
from plant_sim.closed_loop import simulate

from conftest import make_scenario, observed_order

SMOOTH_X0 = "sin(pi*s)**2"  # compatible with U = 0 and with x(1, t<0) = 0


@pytest.mark.parametrize("scheme", ["upwind", "characteristics"])
def test_sample_and_hold_and_non_finite_control(scheme):
    sc = load_scenario("paper-d2", scheme=scheme, T=0.05, delay_state="grid")
    plant = make_plant(sc)
    o0 = plant.observe()
    assert (o0.k, o0.t) == (0, 0.0)
    assert o0.x[0] == pytest.approx(5 * np.cos(4 * np.arccos(-0.2)))  # U_{-1} = x0(0)
    assert o0.x.shape == (21,) and o0.u.shape == (21, 21) and o0.tau.shape == (21,)
    plant.step(1.25)
    o1 = plant.observe()
    assert o1.k == 1 and o1.t == pytest.approx(sc.control_period)
    assert o1.x[0] == 1.25  # the value held over (t_0, t_1]
    np.testing.assert_array_equal(o1.u[:, -1], o1.x[-1])  # u(s, 1, t) = x(1, t)
    for bad in (np.nan, np.inf, "abc"):
        with pytest.raises(ValueError, match="control U must be"):
            plant.step(bad)
    o2 = plant.observe()
    assert o2.k == 1
    np.testing.assert_array_equal(o2.x, o1.x)  # the refused step changed nothing


def test_U_first_acts_on_the_step_that_starts_at_t_k():
    sc = load_scenario("paper-d2", T=0.02)
    a, b = make_plant(sc), make_plant(sc)
    a.step(0.0)
    b.step(10.0)
    xa, xb = a.observe().x, b.observe().x
    # upwind: after one step only x_1 (next to the boundary) has seen U, by lambda = dt/ds
    lam = sc.plant_dt() * sc.n
    assert xb[1] - xa[1] == pytest.approx(lam * 10.0, rel=1e-12)
    np.testing.assert_array_equal(xa[2:], xb[2:])


def run_open_loop(scheme, n, x0=SMOOTH_X0, T=1.0):
    cp = 1.0 / n if scheme == "characteristics" else 0.005
    sc = make_scenario("0.5*exp(-1.6*s)", x0=x0, n=n, T=T, scheme=scheme, control_period=cp, cells=n)
    return simulate(sc, make_backend("zero", n=n)).x[-1]


def test_schemes_converge_to_the_same_open_loop_solution():
    ref = run_open_loop("characteristics", 320)
    char = [np.abs(run_open_loop("characteristics", n) - ref[:: 320 // n]).max() for n in (20, 40, 80)]
    upw = [np.abs(run_open_loop("upwind", n) - ref[:: 320 // n]).max() for n in (20, 40, 80)]
    # exact transport + Heun: second order; the paper's upwind: first order, same limit
    assert observed_order(char).min() > 1.8, char
    assert observed_order(upw).min() > 0.75, upw
    assert upw[-1] < 0.5 and char[-1] < 5e-3
    assert np.abs(ref).max() > 5  # the solution is not trivially small


@pytest.mark.parametrize("name", ["paper-d1", "paper-d2"])
@pytest.mark.parametrize("scheme", ["upwind", "characteristics"])
def test_open_loop_grows(name, scheme):
    sc = load_scenario(name, scheme=scheme, T=16.0)
    xn = simulate(sc, make_backend("zero", n=sc.n)).x_norm()
    assert xn[-1] > 5 * xn[0], xn[-1] / xn[0]
