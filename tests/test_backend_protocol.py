"""Every backend implements the protocol the nodes consume: control, control_batch, telemetry, drain_events."""

from __future__ import annotations

import numpy as np
import pytest

from controller.backends import Backend, BackendEvent, BackendTelemetry, available, make_backend
from controller.learned import DEFAULT_CHECKPOINTS

S = np.linspace(0.0, 1.0, 21)
TAUS = (0.5 * np.exp(-1.6 * S), 3 + 0.5 * np.cos(5 * np.arccos(S)), 0.7 * np.exp(-2.2 * S))


def _shipped(name):
    path = DEFAULT_CHECKPOINTS.get(name)
    return path is not None and path.is_file() and (name == "gain-operator" or path.with_suffix(".onnx").is_file())


NAMES = [n for n in available() if n in ("exact", "zero") or _shipped(n)]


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
