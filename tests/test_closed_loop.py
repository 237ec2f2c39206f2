"""The exact law in closed loop: the paper's examples and finite-time convergence (docs/MATH.md, the target system)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from controller.backends import make_backend
from pide.scenario import load_scenario
from plant_sim.closed_loop import simulate

from conftest import observed_order


@pytest.mark.parametrize("name, bound", [("paper-d2", 1e-6), ("paper-d1", 1e-2)])
def test_paper_examples_on_upwind(name, bound):
    sc = load_scenario(name)
    assert (sc.scheme, sc.n, sc.T) == ("upwind", 20, 16.0)
    traj = simulate(sc, make_backend("exact", n=20))
    xn = traj.x_norm()
    assert xn[-1] / xn[0] <= bound, xn[-1] / xn[0]
    assert np.abs(traj.U).max() > 1  # the controller acted


@pytest.mark.parametrize("name, T", [("paper-d2", 2.5), ("paper-d1", 5.5)])
def test_finite_time_convergence_on_characteristics(name, T):
    """x = 0 for t >= 1 + max tau under the exact law, up to an error that shrinks with the grid."""
    resid = []
    for n in (20, 40, 80, 160):
        sc = load_scenario(name, scheme="characteristics", n=n, plant_cells=n, T=T, control_period=1.0 / n)
        traj = simulate(sc, make_backend("exact", n=n))
        after = traj.t >= 1 + sc.problem.profile.tau_max
        xn = traj.x_norm()
        resid.append(xn[after].max() / xn[0])
        if n == 160:
            # before 1 + max tau the state is large: the residual is not a trivial zero
            assert xn[traj.t < 1].max() > xn[0]
    orders = observed_order(resid)
    # the incompatible x0 (x0(0) != U, x0(1) != x(1, 0-)) limits the order to about one
    assert orders.min() > 0.9, resid
    assert resid[-1] < 0.03, resid


def test_cli_json_summary():
    out = subprocess.run([sys.executable, "-m", "pide_cli", "simulate", "--scenario", "paper-d2", "--T", "4", "--json"],
                         capture_output=True, text=True, timeout=120, check=True)
    d = json.loads(out.stdout)
    assert d["domain"] == "D2" and d["steps"] == 800
    for key in ("t", "x_norm", "U_max_abs", "kernel_solve_s", "control_step_us", "wall_s"):
        assert key in d
    t = np.array(d["t"])
    for integer in range(5):
        assert np.isclose(t, integer).any()
    assert d["x_norm"][0] == pytest.approx(3.847, abs=1e-3)
    assert d["x_norm"][-1] < 0.05


def test_cli_reports_bad_input():
    out = subprocess.run([sys.executable, "-m", "pide_cli", "simulate", "--scenario", "paper-d2", "--n", "40",
                          "--dt", "0.005"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "breaks CFL" in out.stderr


def test_sampled_law_on_a_fine_plant_needs_anti_aliased_sensors():
    """docs/MATH.md: the sampled exact law diverges in D2 on an accurate plant with point samples.

    The published grid (n = 20) aliases the plant's short waves (M = 200); the law's
    quadrature weights them fully, with |K(0,1)| ~ 15. Local averages remove that path."""
    ratios = {}
    for sensor in ("point", "average"):
        sc = load_scenario("paper-d2", scheme="characteristics", plant_cells=200, sensor=sensor)
        xn = simulate(sc, make_backend("exact", n=20)).x_norm()
        ratios[sensor] = xn[-1] / xn[0]
    assert ratios["point"] > 1e3, ratios
    assert ratios["average"] < 5e-3, ratios
