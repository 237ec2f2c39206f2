"""Every backend implements the protocol the nodes consume: control, control_batch, telemetry, drain_events."""

from __future__ import annotations

import numpy as np
import pytest

from controller.backends import Backend, BackendEvent, BackendTelemetry, available, make_backend
from controller.learned import DEFAULT_CHECKPOINTS
from pide.delay_state import OutletHistory

S = np.linspace(0.0, 1.0, 21)
TAUS = (0.5 * np.exp(-1.6 * S), 3 + 0.5 * np.cos(5 * np.arccos(S)), 0.7 * np.exp(-2.2 * S))

# every registered backend: one whose checkpoint is missing fails here (make_backend raises), it is not skipped
NAMES = available()


def test_every_learned_backend_ships_its_checkpoint():
    missing = [name for name, path in DEFAULT_CHECKPOINTS.items() if not path.is_file()]
    assert not missing and set(DEFAULT_CHECKPOINTS) <= set(NAMES), missing


def _states(rng, B):
    tau = np.stack([TAUS[b % len(TAUS)] for b in range(B)])
    return tau, rng.normal(size=(B, 21)) * 2, rng.normal(size=(B, 21, 21))


@pytest.mark.parametrize("name", NAMES)
def test_protocol_and_batch_equals_loop(name):
    b = make_backend(name, n=20)
    assert isinstance(b, Backend) and b.n == 20
    rng = np.random.default_rng(3)
    tau, x, u = _states(rng, 5)
    batch = b.control_batch(tau, x, u)
    loop = np.array([b.control(tau[i], x[i], u[i]) for i in range(5)])
    assert batch.shape == (5,)
    np.testing.assert_allclose(batch, loop, rtol=1e-5, atol=1e-6 * (1 + np.abs(loop).max()))
    tel = b.telemetry()
    assert isinstance(tel, BackendTelemetry)
    assert isinstance(b.drain_events(), list)
    with pytest.raises(ValueError, match="shape"):
        b.control_batch(tau[:, :20], x, u)
    bad = x.copy()
    bad[2, 4] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        b.control_batch(tau, bad, u)


def _histories(rng, B, dt=0.005, H=800):
    """B outlet histories of a smooth y (the run long past its start), and the grids read from them here by
    linear interpolation at the lags tau_i (1 - r_j) (the documented rule, written without pide.delay_state)."""
    tau = np.stack([TAUS[b % len(TAUS)] for b in range(B)])
    t = 5.0 + np.arange(B) * 0.75
    times = t[:, None] - (H - 1 - np.arange(H))[None, :] * dt
    y = np.sin(0.8 * times + np.arange(B)[:, None]) + 0.5 * np.cos(0.5 * times)
    grid = np.stack([[np.interp(t[b] - tau[b, i] * (1 - S), times[b], y[b]) for i in range(21)] for b in range(B)])
    return tau, rng.normal(size=(B, 21)) * 2, OutletHistory(y, dt, t=t), grid


@pytest.mark.parametrize("name", NAMES)
def test_an_outlet_history_is_answered_like_the_grid_it_holds(name):
    b = make_backend(name, n=20)
    tau, x, hist, grid = _histories(np.random.default_rng(4), 3)
    batch = b.control_batch(tau, x, hist)
    loop = np.array([b.control(tau[i], x[i], OutletHistory(hist.y[i], hist.dt, t=float(hist.t[i])))
                     for i in range(3)])
    on_grid = b.control_batch(tau, x, grid)
    scale = 1 + np.abs(on_grid).max()
    assert batch.shape == (3,) and np.isfinite(batch).all()
    np.testing.assert_allclose(batch, loop, rtol=1e-5, atol=1e-6 * scale)
    # a backend reads the history through the grid rule, or (exact, kernel operators) weighs the samples with
    # the history law, which agrees with the grid law to discretisation error (measured: <= 6.8e-3 of the scale,
    # exact 4.9e-4; a history read oldest-last is off by O(1))
    assert np.abs(batch - on_grid).max() <= 1e-2 * scale, (batch, on_grid)
    if name == "exact":
        assert np.abs(batch - on_grid).max() <= 2e-3 * scale, (batch, on_grid)
    if name == "zero":
        assert not batch.any()


@pytest.mark.parametrize("name", NAMES)
def test_unknown_options_are_refused(name):
    with pytest.raises(TypeError):
        make_backend(name, n=20, no_such_option=1)


def test_exact_telemetry_counts_solves():
    b = make_backend("exact", n=20)
    rng = np.random.default_rng(0)
    tau, x, u = _states(rng, 6)              # three distinct delays, twice each
    b.control_batch(tau, x, u)
    t = b.telemetry()
    assert t.solves == 3 and t.last_solve_s > 0 and t.steps_by_law == {}
    b.control(tau[0], x[0], u[0])
    assert b.telemetry().solves == 3         # cached


def test_event_queue_drains_once():
    b = make_backend("zero", n=20)
    b.emit("note", "one line", 1.5)
    assert b.drain_events() == [BackendEvent("note", "one line", 1.5)]
    assert b.drain_events() == []


def test_guard_needs_a_learned_backend_and_a_period():
    with pytest.raises(ValueError, match="learned backend"):
        make_backend("exact", guard="exact", control_period=0.005)
    with pytest.raises(ValueError, match="unknown guard"):
        make_backend("gain-operator", guard="oracle", control_period=0.005)
