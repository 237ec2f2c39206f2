"""The exact law on the outlet history (docs/MATH.md, "The law on the outlet history"): its weights against the
grid law and closed forms, the plant's published history, the scenario setting, and the closed loop on the
exact-transport plant that the grid delay state cannot stabilise in D1."""

from __future__ import annotations

import subprocess
import sys
from math import factorial

import numpy as np
import pytest
from scipy.integrate import quad

from controller.backends import make_backend
from controller.backstepping import solve_kernel
from controller.gains import build_gains
from controller.history_gains import build_history_gains
from pide.delay import DelayProfile
from pide.delay_state import DelayStateKind, OutletHistory, history_length, history_to_grid
from pide.expr import Expression
from pide.scenario import ScenarioError, load_scenario
from plant_sim import make_plant
from plant_sim.closed_loop import simulate

from conftest import observed_order

D1_TAU = "3 + 0.5*cos(5*arccos(s))"
D2_TAU = "0.5*exp(-1.6*s)"
D2_FAST = "0.03 + 0.3*(1-s)**2"  # tau(1) = 0.03 < 1/n for n <= 33


def smooth_x(n):
    s = np.linspace(0.0, 1.0, n + 1)
    return np.cos(3 * s) + s**2


def y_smooth(t):
    return np.sin(2 * t) + 0.5 + 0.2 * np.cos(5 * t)


def samples(fn, dt, H):
    """History of ``fn`` ending at t = 0: ``y[j] = fn(-(H-1-j) dt)``."""
    return fn(-(H - 1 - np.arange(H)) * dt)


# ---------------------------------------------------------------------------------------------- the weights
@pytest.mark.parametrize("tau", [D1_TAU, D2_TAU, D2_FAST])
def test_history_law_and_grid_law_agree_as_both_are_refined(tau):
    """Same smooth state, u(s, r) = y(-tau(s)(1-r)) for the grid law: the two laws converge to one value."""
    prof = DelayProfile.from_callable(Expression(tau))
    diffs = []
    for n, dt in [(10, 0.02), (20, 0.01), (40, 0.005), (80, 0.0025)]:
        s = np.linspace(0.0, 1.0, n + 1)
        H = history_length(prof.tau_max, dt)
        U_hist = build_history_gains(solve_kernel(prof, n), n, dt, H).control(smooth_x(n), samples(y_smooth, dt, H))
        u = y_smooth(-prof.tau(s)[:, None] * (1.0 - s[None, :]))
        U_grid = build_gains(solve_kernel(prof, n), n).control(smooth_x(n), u)
        diffs.append(abs(U_hist - U_grid))
    assert observed_order(diffs).min() > 1.7, (tau, diffs)
    assert diffs[-1] < 2e-3 * max(1.0, abs(U_grid)), diffs


@pytest.mark.parametrize("tau", ["3 + 0*s", D1_TAU])
def test_closed_form_in_D1_with_f_zero(tau):
    """f = 0 in D1: K = 0, so U = -int_0^1 c(q) y(-tau(q) + q) dq. A y linear in t is read exactly by the
    history's interpolation: the weights are exact up to the q quadrature (to rounding for a constant tau);
    a curved y converges with order 2 in dt."""
    a = 20.0
    c, f = Expression(f"{a}*(1-s)"), Expression("0*s*q", ("s", "q"))
    prof = DelayProfile.from_callable(Expression(tau))
    for yfun, exact in [(lambda t: 1.5 - 0.7 * t, True), (lambda t: np.cos(3 * t), False)]:
        ref = -quad(lambda q, yfun=yfun: a * (1 - q) * yfun(-float(prof.tau(np.array([q]))[0]) + q), 0, 1,
                    epsabs=1e-13, epsrel=1e-13, limit=400)[0]
        errs = []
        for dt in (0.02, 0.01, 0.005, 0.0025):
            H = history_length(prof.tau_max, dt)
            g = build_history_gains(solve_kernel(prof, 20, c=c, f=f), 20, dt, H, c=c)
            assert np.abs(g.kernel.K).max() == 0.0
            errs.append(abs(g.control(np.zeros(21), samples(yfun, dt, H)) - ref))
        if exact:
            assert max(errs) < (1e-12 if tau == "3 + 0*s" else 1e-8) * abs(ref), errs
        else:
            assert observed_order(errs).min() > 1.9, errs
            assert 1e-7 < errs[-1] < 1e-4, errs


def exact_kernel_f0(p, q, a, tau0):
    """Kernel for f = 0, c = a (1 - s), tau = tau0 < 1 (as in tests/test_kernel.py)."""
    d = q - p
    return -sum(a ** (k + 1) * max(d - (k + 1) * tau0, 0.0) ** (2 * k + 1) / factorial(2 * k + 1) for k in range(8))


@pytest.mark.parametrize("tau0, min_order", [(0.3, 1.9), (0.237, 0.9)])
def test_closed_form_kernel_in_D2(tau0, min_order):
    """f = 0, c = 20 (1 - s), constant tau0 < 1 (D2, q* = tau0): the three terms of the law with the closed-form
    kernel, integrated by adaptive quadrature, against the weights with the solved kernel as n and dt refine."""
    a = 20.0
    c, f = Expression(f"{a}*(1-s)"), Expression("0*s*q", ("s", "q"))
    xf = lambda s: np.cos(3 * s) + s**2                       # noqa: E731
    yf = lambda t: np.cos(3 * t) + 0.5                        # noqa: E731
    kinks = [k * tau0 for k in range(1, 8) if k * tau0 < 1]
    term1 = quad(lambda q: exact_kernel_f0(0.0, q, a, tau0) * xf(q), 0, 1, points=kinks, epsabs=1e-13, limit=200)[0]
    term2 = -quad(lambda q: a * (1 - q) * yf(-tau0 + q), 0, tau0, epsabs=1e-13)[0]

    def inner(q):
        m = min(tau0, q)
        pts = [q - k * tau0 for k in range(1, 8) if 0 < q - k * tau0 < m]
        return quad(lambda p: exact_kernel_f0(p, q, a, tau0) * yf(-tau0 + p), 0, m, points=pts or None,
                    epsabs=1e-13, limit=200)[0]

    term3 = quad(lambda q: a * (1 - q) * inner(q), 0, 1, points=kinks, epsabs=1e-12, limit=200)[0]
    ref = term1 + term2 + term3
    assert abs(term3) > 1.0 and abs(term1) > 0.05                  # every term matters
    prof = DelayProfile.from_callable(Expression(f"{tau0} + 0*s"))
    assert prof.q_star == pytest.approx(tau0)
    errs = []
    for n, dt in [(20, 0.01), (40, 0.005), (80, 0.0025), (160, 0.00125)]:
        H = history_length(prof.tau_max, dt)
        g = build_history_gains(solve_kernel(prof, n, c=c, f=f), n, dt, H, c=c)
        errs.append(abs(g.control(xf(np.linspace(0, 1, n + 1)), samples(yf, dt, H)) - ref))
    assert observed_order(errs).mean() > min_order, errs
    assert errs[-1] < 1e-4 * abs(ref), errs


@pytest.mark.parametrize("tau, dt", [(D1_TAU, 0.005), ("3 + 1.0*cos(8*arccos(s))", 0.01), (D2_TAU, 0.005),
                                     (D2_FAST, 0.005)])
def test_quadrature_is_finer_than_the_history(tau, dt):
    """At a fixed spacing the default quadrature is within a tenth of the change that halving dt makes:
    the history's resolution, not the quadrature, limits the accuracy (also for a steep D1 family delay,
    tau'(1) = 64, whose lags sweep many samples per q sub-interval near q = 1)."""
    prof = DelayProfile.from_callable(Expression(tau))
    kernel = solve_kernel(prof, 20)
    yfun = lambda t: np.cos(3 * t) + 0.2 * np.sin(11 * t) + 0.3  # noqa: E731
    U = {}
    for spacing in (dt, dt / 2):
        H = history_length(prof.tau_max, spacing)
        y = samples(yfun, spacing, H)
        U[spacing, "default"] = build_history_gains(kernel, 20, spacing, H).w_h @ y
        U[spacing, "fine"] = build_history_gains(kernel, 20, spacing, H, lag_step=0.05,
                                                 max_width=0.002).w_h @ y
    history_change = abs(U[dt, "fine"] - U[dt / 2, "fine"])
    for spacing in (dt, dt / 2):
        assert abs(U[spacing, "default"] - U[spacing, "fine"]) < 0.1 * history_change, (U, history_change)


def hat_weight(prof, kernel, dt, j, nq=1500, npp=121):
    """The law applied to one sample's hat function in time (lag j dt, half-width dt), by brute force: composite
    Gauss in q on nq uniform intervals, the trapezoid rule on npp points over the hat's support in p, with the
    same interpolated kernel; the single integral by the trapezoid rule on 2e5 points."""
    from pide.problem import paper_c
    from pide.quadrature import GL2_NODES

    c = paper_c()
    b = np.linspace(0.0, 1.0, nq + 1)
    q = (b[:-1, None] + np.diff(b)[:, None] * GL2_NODES[None, :]).ravel()
    wq = np.repeat(np.diff(b) / 2, 2)
    tq = prof.tau(q)
    m = np.minimum(tq, q)
    lo, hi = np.clip(tq - (j + 1) * dt, 0, m), np.clip(tq - (j - 1) * dt, 0, m)
    P = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, npp)[None, :]
    kv = kernel(P, np.broadcast_to(q[:, None], P.shape))
    hat = np.maximum(0.0, 1.0 - np.abs((tq[:, None] - P) / dt - j))
    double = np.sum(wq * c(q) * np.trapezoid(kv * hat, P, axis=1))
    qs = np.linspace(0.0, prof.q_star, 200001)
    single = -np.trapezoid(c(qs) * np.maximum(0.0, 1.0 - np.abs((prof.tau(qs) - qs) / dt - j)), qs)
    return single + double


@pytest.mark.parametrize("tau, lags", [(D2_TAU, (5, 17, 33)), (D1_TAU, (170, 300))])
def test_each_weight_is_the_law_on_one_samples_hat(tau, lags):
    """w_h[H-1-j] is U for the history that is 1 at lag j dt and 0 elsewhere, i.e. the law on that sample's hat
    function (the linear interpolation of the history): the weights against a brute-force integral.

    The quadrature splits the inner integral at the sample lags only, not at the kink lines of the piecewise-linear
    kernel interpolant, so a weight whose support meets a kink is off by up to a few 1e-3 of itself (measured
    2.7e-3 at most here, at dt = 0.01 .. 0.0025) -- below the error of that interpolant itself (second order in the
    kernel's h = 0.05)."""
    prof = DelayProfile.from_callable(Expression(tau))
    kernel = solve_kernel(prof, 20)
    dt = 0.01
    H = history_length(prof.tau_max, dt)
    g = build_history_gains(kernel, 20, dt, H)
    for j in lags:
        ref = hat_weight(prof, kernel, dt, j)
        assert abs(ref) > 0.03
        assert g.w_h[H - 1 - j] == pytest.approx(ref, rel=5e-3), j


def test_start_of_the_run_reads_zero_before_t0():
    """f = 0 in D1 (K = 0), tau = 3, an outlet that has been 1 since t = 0 and 0 before: the law is
    U = -int_{q >= tau - t} c(q) dq at t = 2.5. With the state's time given, the nodes reaching before the start read 0
    (as the plant does) instead of the ramp between the samples at -dt and 0."""
    a, dt, m = 20.0, 0.01, 250
    c, f = Expression(f"{a}*(1-s)"), Expression("0*s*q", ("s", "q"))
    prof = DelayProfile.from_callable(Expression("3 + 0*s"))
    H = history_length(prof.tau_max, dt)
    g = build_history_gains(solve_kernel(prof, 20, c=c, f=f), 20, dt, H, c=c)
    y = np.zeros(H)
    y[H - 1 - m:] = 1.0
    t = m * dt
    lo = 3.0 - t                                                  # lags tau - q <= t  <=>  q >= tau - t
    exact = -a * (0.5 - lo + 0.5 * lo**2)                          # -int_lo^1 a (1 - q) dq
    err_with_t = abs(g.control(np.zeros(21), y, t=t) - exact)
    err_without = abs(g.control(np.zeros(21), y) - exact)
    assert err_without > 0.02
    assert err_with_t < 0.25 * err_without, (err_with_t, err_without)
    assert g.control(np.zeros(21), y, t=H * dt) == g.control(np.zeros(21), y)  # start beyond the span: no change


def test_linear_zero_at_zero_and_cached_per_spacing_and_length(rng):
    b = make_backend("exact", n=20)
    sc = load_scenario("paper-d1")
    tau = sc.tau_samples()
    dt = 0.005
    H = history_length(sc.problem.profile.tau_max, dt)
    x1, x2 = rng.normal(size=(2, 21))
    y1, y2 = rng.normal(size=(2, H))
    U = b.control(tau, 2 * x1 - 3 * x2, OutletHistory(2 * y1 - 3 * y2, dt))
    U1, U2 = b.control(tau, x1, OutletHistory(y1, dt)), b.control(tau, x2, OutletHistory(y2, dt))
    assert U == pytest.approx(2 * U1 - 3 * U2, rel=1e-12, abs=1e-12)
    assert abs(U1) > 0.1
    assert b.control(tau, np.zeros(21), OutletHistory(np.zeros(H), dt)) == 0.0
    assert b.solves == 1
    b.control(tau, x1, OutletHistory(np.zeros(H + 5), dt))          # another length: another build
    b.control(tau, x1, OutletHistory(np.zeros(2 * H), dt / 2))      # another spacing: another build
    assert b.solves == 3
    b.control(tau, x1, OutletHistory(y2, dt))
    assert b.solves == 3
    # the batch answers each row as one call does
    Ub = b.control_batch(np.stack([tau, tau]), np.stack([x1, x2]), OutletHistory(np.stack([y1, y2]), dt))
    np.testing.assert_array_equal(Ub, [U1, U2])


def test_history_input_is_checked():
    b = make_backend("exact", n=20)
    sc = load_scenario("paper-d1")
    tau, x = sc.tau_samples(), np.zeros(21)
    with pytest.raises(ValueError, match="shorter than the longest delay"):
        b.control(tau, x, OutletHistory(np.zeros(100), 0.005))      # covers 0.495 < max tau = 3.5
    y = np.zeros(701)
    y[7] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        b.control(tau, x, OutletHistory(y, 0.005))
    with pytest.raises(ValueError, match="dt must be a positive number"):
        b.control(tau, x, OutletHistory(np.zeros(701), -0.005))
    with pytest.raises(ValueError, match=r"x: expected shape \(21,\)"):
        b.control(tau, np.zeros(20), OutletHistory(np.zeros(701), 0.005))
    assert b.solves == 0                                             # nothing refused was ever built


# ---------------------------------------------------------------------------------------------- the plant
@pytest.mark.parametrize("name", ["paper-d1", "paper-d2"])
def test_plant_publishes_its_own_outlet_history(name):
    """The characteristics plant's history is its own y buffer (zeros before t = 0), no grid u is computed, and
    the one rule history_to_grid reads from it exactly the u the same plant publishes with the grid delay state."""
    sc = load_scenario(name, scheme="characteristics", control_period=0.005, T=4.0)
    assert sc.delay_state is None and sc.delay_state_kind is DelayStateKind.HISTORY
    hist_plant, grid_plant = make_plant(sc), make_plant(sc.with_overrides(delay_state="grid"))
    H = history_length(sc.problem.profile.tau_max, 1.0 / sc.plant_cells)
    assert hist_plant.history_length == H
    rng = np.random.default_rng(3)
    for _ in range(sc.steps):
        oh, og = hist_plant.observe(), grid_plant.observe()
        assert oh.u.shape == (0, 0) and og.history is None
        h = oh.history
        assert h.y.shape == (H,) and h.dt == 1.0 / sc.plant_cells and h.t == pytest.approx(oh.t)
        j = hist_plant.j
        expect = np.zeros(H)
        take = min(H, j + 1)
        expect[H - take:] = hist_plant.y[j + 1 - take: j + 1]
        np.testing.assert_array_equal(h.y, expect)
        assert h.y[-1] == oh.x[-1]                                   # y(t) = x(1, t)
        np.testing.assert_array_equal(oh.x, og.x)
        np.testing.assert_array_equal(history_to_grid(h, oh.tau, sc.n), og.u)
        U = rng.normal()
        hist_plant.step(U)
        grid_plant.step(U)


def test_batched_history_reads_like_one_row_at_a_time():
    """history_to_grid and at_lags on a batch (B, H) with times (B,) equal the rows one at a time, the start rule
    (lags before t = 0 read 0) included."""
    rng = np.random.default_rng(7)
    dt, H, n = 0.01, 360, 10
    y = rng.normal(size=(3, H))
    t = np.array([0.5, 1.234, 10.0])                   # two runs still inside their first max tau
    tau = np.stack([3 + 0.5 * np.cos(5 * np.arccos(np.linspace(0, 1, n + 1)))] * 3) * np.array([[1.0], [0.9], [1.1]])
    batch = OutletHistory(y, dt, t=t)
    grids = history_to_grid(batch, tau, n)
    for b in range(3):
        row = OutletHistory(y[b], dt, t=t[b])
        np.testing.assert_array_equal(grids[b], history_to_grid(row, tau[b], n))
        assert (history_to_grid(row, tau[b], n) == 0).any() == (t[b] < tau[b].max())
    lags = np.array([0.1, 0.7, 2.0])
    np.testing.assert_array_equal(batch.at_lags(lags), np.stack([OutletHistory(y[b], dt, t=t[b]).at_lags(lags)
                                                                 for b in range(3)]))
    assert batch.at_lags(lags)[0, 1] == 0.0 and batch.at_lags(lags)[2, 1] != 0.0


def test_averaged_sensor_applies_to_x_and_the_history_is_y_itself():
    sc = load_scenario("paper-d2", scheme="characteristics", sensor="average", T=0.5)
    p_avg, p_pt = make_plant(sc), make_plant(sc.with_overrides(sensor="point"))
    for k in range(sc.steps):
        a, b = p_avg.observe(), p_pt.observe()
        np.testing.assert_array_equal(a.history.y, b.history.y)
        if k > 10:
            assert np.abs(a.x - b.x).max() > 1e-6                    # x is averaged
        p_avg.step(1.0)
        p_pt.step(1.0)


def test_closed_loop_keeps_the_history_and_passes_it():
    sc = load_scenario("paper-d2", scheme="characteristics", T=0.1)
    tr = simulate(sc, make_backend("exact", n=sc.n), keep_u=True)
    H = history_length(sc.problem.profile.tau_max, 1.0 / sc.plant_cells)
    assert tr.u is None and tr.history.shape == (sc.steps + 1, H) and tr.extra["history_dt"] == 1.0 / sc.plant_cells
    np.testing.assert_array_equal(tr.history[:, -1], tr.x[:, -1])  # newest sample = x(1, t_k)
    # the exact law was given the history: U_k is the history law at the recorded state
    b = make_backend("exact", n=sc.n)
    for k in (0, 5, sc.steps - 1):
        h = OutletHistory(tr.history[k], tr.extra["history_dt"], t=tr.t[k])
        assert tr.U[k] == b.control(sc.tau_samples(), tr.x[k], h)
    grid = simulate(sc.with_overrides(delay_state="grid"), make_backend("exact", n=sc.n), keep_u=True)
    assert grid.history is None and grid.u.shape == (sc.steps + 1, 21, 21)
    assert np.abs(grid.U - tr.U).max() > 1e-3                       # the two laws differ on this plant


# ---------------------------------------------------------------------------------------------- the scenario
def test_scenario_delay_state_defaults_overrides_and_round_trip(tmp_path):
    up = load_scenario("paper-d1")
    assert up.delay_state_kind is DelayStateKind.GRID and up.to_dict()["plant"]["delay_state"] == "grid"
    ch = load_scenario("paper-d1", scheme="characteristics")
    assert ch.delay_state_kind is DelayStateKind.HISTORY and ch.to_dict()["plant"]["delay_state"] == "history"
    g = ch.with_overrides(delay_state="grid")
    assert g.delay_state_kind is DelayStateKind.GRID
    from pide.scenario import Scenario

    back = Scenario.from_dict(g.to_dict()).validate()
    assert back.delay_state_kind is DelayStateKind.GRID and back.to_dict() == g.to_dict()
    # a change of plant takes the new plant's default, an explicit setting is kept
    assert back.with_overrides(scheme="upwind").delay_state_kind is DelayStateKind.GRID
    assert g.with_overrides(n=40).delay_state_kind is DelayStateKind.GRID
    with pytest.raises(ScenarioError, match="delay_state = 'history' needs scheme 'characteristics'"):
        load_scenario("paper-d1", delay_state="history")
    with pytest.raises(ScenarioError, match="plant.delay_state must be one of"):
        load_scenario("paper-d1", scheme="characteristics", delay_state="both")
    path = tmp_path / "s.toml"
    path.write_text('[functions]\nc = "20*(1-s)"\nf = "1"\ntau = "0.6*exp(-s)"\nx0 = "s"\n'
                    '[plant]\nscheme = "characteristics"\ndelay_state = "grid"\n')
    assert load_scenario(path).delay_state_kind is DelayStateKind.GRID
    path.write_text('[functions]\nc = "20*(1-s)"\nf = "1"\ntau = "0.6*exp(-s)"\nx0 = "s"\n'
                    '[plant]\ndelay_state = "history"\n')
    with pytest.raises(ScenarioError, match="needs scheme 'characteristics'"):
        load_scenario(path)


@pytest.mark.slow
def test_simulate_cli_takes_the_delay_state():
    cmd = [sys.executable, "-m", "pide_cli", "simulate", "--scenario", "paper-d1", "--scheme", "characteristics",
           "--T", "0.5", "--control-period", "0.005", "--json"]
    runs = {ds: subprocess.run(cmd + ["--delay-state", ds], capture_output=True, text=True, timeout=120)
            for ds in ("grid", "history")}
    for out in runs.values():
        assert out.returncode == 0, out.stderr
    assert runs["grid"].stdout != runs["history"].stdout
    bad = subprocess.run([sys.executable, "-m", "pide_cli", "simulate", "--scenario", "paper-d1",
                          "--delay-state", "history"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "needs scheme 'characteristics'" in bad.stderr and "Traceback" not in bad.stderr


# ---------------------------------------------------------------------------------------------- the closed loop
@pytest.mark.parametrize("name, T, bound", [("paper-d2", 2.5, 0.03), ("paper-d1", 5.5, 0.01)])
def test_finite_time_convergence_with_the_history(name, T, bound):
    """x = 0 for t >= 1 + max tau under the exact law, up to an error that shrinks with the grid, with the
    history law on the exact-transport plant (M = n, control period 1/n; cf. tests/test_closed_loop.py)."""
    resid = []
    for n in (20, 40, 80, 160):
        sc = load_scenario(name, scheme="characteristics", n=n, plant_cells=n, T=T, control_period=1.0 / n)
        assert sc.delay_state_kind is DelayStateKind.HISTORY
        traj = simulate(sc, make_backend("exact", n=n))
        xn = traj.x_norm()
        resid.append(xn[traj.t >= 1 + sc.problem.profile.tau_max].max() / xn[0])
    assert observed_order(resid).mean() > 0.9, resid
    assert resid[-1] < bound, resid


@pytest.mark.slow
def test_paper_d1_settles_on_the_exact_transport_plant_with_the_history():
    """Issue 17's target: paper-d1, characteristics M = 200, control period 0.005, point sensors, T = 16:
    ||x(16)|| <= 0.03 ||x0|| with the history (measured 7.8e-6, asserted 1e-4); the grid delay state on the same
    plant does not settle."""
    sc = load_scenario("paper-d1", scheme="characteristics", plant_cells=200, control_period=0.005)
    hist = simulate(sc, make_backend("exact", n=sc.n)).x_norm()
    assert hist[-1] <= 1e-4 * hist[0], hist[-1] / hist[0]
    assert hist[sc.steps // 2:].max() <= 0.05 * hist[0]              # settled, not passing through small
    grid = simulate(sc.with_overrides(delay_state="grid"), make_backend("exact", n=sc.n)).x_norm()
    assert grid[-1] > 1.0 * grid[0], grid[-1] / grid[0]


def test_paper_d2_settles_with_averaged_sensors_and_the_history():
    """Issue 17's target ||x(16)|| <= 5e-3 ||x0||; measured 4e-23 (x = 0 after 1 + max tau, to rounding)."""
    sc = load_scenario("paper-d2", scheme="characteristics", plant_cells=200, sensor="average")
    xn = simulate(sc, make_backend("exact", n=sc.n)).x_norm()
    assert xn[-1] <= 1e-12 * xn[0], xn[-1] / xn[0]
    assert xn.max() > xn[0]                                          # the loop was not trivially small


@pytest.mark.slow
def test_steep_delay_settles_once_the_plant_resolves_its_delayed_source():
    """A steep draw of the paper's D1 family (tau'(1) ~ 50): along a characteristic the delayed time sweeps ~50
    plant steps per step near s = 1. Heun's two end points (the plant before issue 17) leave the history law at
    ~10 % of ||x0||; integrating the delayed source against the history settles the same loop."""
    from plant_sim.characteristics import CharacteristicsPlant, DelayedSource

    from conftest import make_scenario

    sc = make_scenario("3 + 0.9512307627899039*cos(7.326788435*arccos(s))", x0="3.0*cos(4.14*arccos(s - 0.3))",
                       T=16.0, scheme="characteristics", control_period=0.005, cells=200)
    ratio = {}
    for rule in DelayedSource:
        xn = simulate(sc, make_backend("exact", n=sc.n), plant=CharacteristicsPlant(sc, delayed_source=rule)).x_norm()
        ratio[rule] = xn[-1] / xn[0]
    assert ratio[DelayedSource.QUADRATURE] < 1e-3 and ratio[DelayedSource.HEUN] > 2e-2, ratio


def test_grid_path_is_unchanged():
    """With a grid the exact backend answers with the grid gains, to the bit."""
    sc = load_scenario("paper-d1")
    plant = make_plant(sc)
    b = make_backend("exact", n=sc.n)
    g = build_gains(solve_kernel(DelayProfile.from_samples(sc.tau_samples()), sc.n), sc.n)
    for _ in range(20):
        o = plant.observe()
        U = b.control(o.tau, o.x, o.u)
        assert U == g.control(o.x, o.u)
        plant.step(U)


# ---------------------------------------------------------------------------------------------- known issues
def test_known_issues_name_the_settings_that_do_not_settle():
    from pide.settle import known_issues

    good_d1 = load_scenario("paper-d1", scheme="characteristics", control_period=0.005)
    good_d2 = load_scenario("paper-d2", scheme="characteristics", sensor="average")
    for sc in (good_d1, good_d1.with_overrides(control_period=0.01), good_d2, load_scenario("paper-d1"),
               load_scenario("paper-d2")):
        assert known_issues(sc, "exact") == [], sc
    assert len(known_issues(good_d1, "zero")) == 1 and "open loop" in known_issues(good_d1, "zero")[0]
    grid = known_issues(good_d1.with_overrides(delay_state="grid"), "exact")
    assert len(grid) == 1 and "--delay-state history" in grid[0]
    point = known_issues(load_scenario("paper-d2", scheme="characteristics"), "deeponet+guard")
    assert len(point) == 1 and "--sensor average" in point[0]
    period = known_issues(load_scenario("paper-d1", scheme="characteristics"), "exact")   # the preset's 0.025
    assert len(period) == 1 and "--control-period 0.005" in period[0]
    assert len(known_issues(load_scenario("paper-d1", scheme="characteristics", delay_state="grid"), "fno")) == 2
