"""The runtime-assurance guard: clean runs never switch; a failing learned law is caught and the loop ends
near the exact law's residual; switches are events with their reason; telemetry counts steps per law."""

from __future__ import annotations

import numpy as np
import pytest

from controller.backends import make_backend
from controller.learned import DEFAULT_CHECKPOINTS, load_checkpoint, save_checkpoint
from pide.scenario import load_scenario
from plant_sim.closed_loop import simulate

pytestmark = pytest.mark.skipif(not (DEFAULT_CHECKPOINTS["gain-operator"].is_file()
                                     and DEFAULT_CHECKPOINTS["deeponet-state"].with_suffix(".onnx").is_file()),
                                reason="shipped checkpoints missing")


def _norm_ratio(tr):
    n = tr.x_norm()
    return n[-1] / n[0]


@pytest.fixture(scope="module")
def weakened_gain_operator(tmp_path_factory):
    """The shipped gain operator with every predicted gain scaled by 1.6: a real checkpoint, deliberately wrong."""
    ck = load_checkpoint(None, "gain-operator")
    tensors = dict(ck.tensors)
    tensors["out_std"] = (tensors["out_std"] * 1.6).astype(tensors["out_std"].dtype)
    tensors["out_mean"] = (tensors["out_mean"] * 1.6).astype(tensors["out_mean"].dtype)
    path = tmp_path_factory.mktemp("weak") / "weak_gain_operator.safetensors"
    meta = {k: v for k, v in ck.meta.items() if k not in ("format", "weights_sha256")}
    save_checkpoint(path, tensors, {**meta, "note": "test: gains scaled by 1.6"})
    return path


@pytest.mark.parametrize("name,learned", [("paper-d1", "deeponet-state"), ("paper-d2", "deeponet-state"),
                                          ("paper-d2", "gain-operator")])
@pytest.mark.slow
def test_clean_run_never_switches(name, learned):
    sc = load_scenario(name, T=15.0)
    g = make_backend(learned, guard="exact", n=sc.n, control_period=sc.control_period)
    tr = simulate(sc, g)
    tel = g.telemetry()
    assert g.drain_events() == []
    assert tel.steps_by_law == {learned: sc.steps}
    assert tel.solves == 0                              # the exact law was never needed
    unguarded = simulate(sc, make_backend(learned, n=sc.n))
    np.testing.assert_array_equal(tr.U, unguarded.U)    # the guard is transparent while the monitors hold


def test_failing_learned_law_is_caught_within_2x_of_exact(weakened_gain_operator):
    sc = load_scenario("paper-d2", T=15.0)
    weak = make_backend("gain-operator", checkpoint=weakened_gain_operator, n=sc.n)
    bad = _norm_ratio(simulate(sc, weak))
    exact = _norm_ratio(simulate(sc, make_backend("exact", n=sc.n)))
    assert bad > 0.05, f"the weakened law should fail this loop (ratio {bad:.3g})"
    g = make_backend("gain-operator", guard="exact", checkpoint=weakened_gain_operator, n=sc.n,
                     control_period=sc.control_period)
    guarded = _norm_ratio(simulate(sc, g))
    assert guarded <= max(2 * exact, 1e-9), (guarded, exact)
    events = g.drain_events()
    assert events and events[0].kind == "guard_switch" and "-> exact" in events[0].text
    tel = g.telemetry()
    assert sum(tel.steps_by_law.values()) == sc.steps and tel.steps_by_law.get("exact", 0) > 0
    assert tel.solves == 1                              # one kernel solve at the switch, then cached


def test_noisy_delay_leaves_the_clean_envelope():
    sc = load_scenario("paper-d2", T=2.0)
    rng = np.random.default_rng(4)
    noisy = sc.tau_samples() + rng.normal(0, 0.05, sc.n + 1)
    g = make_backend("deeponet-state", guard="exact", n=sc.n, control_period=sc.control_period)
    simulate(sc, g, tau_observed=noisy)
    ev = g.drain_events()
    assert ev[0].kind == "guard_switch" and "roughness" in ev[0].text and ev[0].value == 0.0
    assert g.telemetry().steps_by_law == {"exact": sc.steps}


def test_switch_back_after_dwell_with_hysteresis():
    """A delay outside the envelope for t in [0.5, 1) s: the guard leaves the learned law, then returns to it."""
    from plant_sim import make_plant

    sc = load_scenario("paper-d2", T=6.0)
    g = make_backend("deeponet-state", guard="exact", n=sc.n, control_period=sc.control_period, dwell=1.0)
    plant = make_plant(sc)
    rng = np.random.default_rng(0)
    noisy = sc.tau_samples() + rng.normal(0, 0.05, sc.n + 1)
    laws = []
    for _ in range(sc.steps):
        o = plant.observe()
        tau = noisy if 0.5 <= o.t < 1.0 else o.tau
        plant.step(g.control(tau, o.x, o.u))
        laws.append(g.law())
    kinds = [e.kind for e in g.drain_events()]
    assert kinds == ["guard_switch", "guard_return"]
    first_exact = laws.index("exact")
    assert first_exact == int(round(0.5 / sc.control_period))
    back = len(laws) - laws[::-1].index("exact")
    assert back * sc.control_period >= 0.5 + 1.0        # not before the dwell time
    assert laws[-1] == "deeponet-state"


def test_non_finite_learned_output_switches():
    from controller.backends.base import BackendBase
    from controller.backends.guard import GuardConfig, GuardedBackend

    real = make_backend("gain-operator", n=20)

    class Broken(BackendBase):
        """The real gain operator, whose output turns NaN after 10 steps (a failing runtime)."""

        name, n, checkpoint = "gain-operator", 20, real.checkpoint

        def __init__(self):
            self.k = 0

        def control(self, tau, x, u):
            self.k += 1
            return float("nan") if self.k > 10 else real.control(tau, x, u)

    sc = load_scenario("paper-d2", T=1.0)
    g = GuardedBackend(Broken(), GuardConfig(control_period=sc.control_period))
    tr = simulate(sc, g)
    assert np.isfinite(tr.U).all()
    ev = g.drain_events()
    assert "not finite" in ev[0].text and ev[0].value == pytest.approx(10 * sc.control_period)


def test_batch_drives_independent_loops():
    sc = load_scenario("paper-d2", T=0.5)
    s = sc.grid()
    taus = np.stack([sc.tau_samples(), sc.tau_samples() + np.random.default_rng(1).normal(0, 0.05, 21)])
    g = make_backend("deeponet-state", guard="exact", n=20, control_period=sc.control_period)
    x = np.stack([np.cos(3 * s), np.sin(2 * s)])
    u = np.zeros((2, 21, 21))
    U = g.control_batch(taus, x, u)
    assert g.law(0) == "deeponet-state" and g.law(1) == "exact"
    assert U[0] == pytest.approx(make_backend("deeponet-state", n=20).control(taus[0], x[0], u[0]), rel=1e-6)
    assert g.telemetry().steps_by_law == {"deeponet-state": 1, "exact": 1}


@pytest.mark.slow
def test_guard_rescues_the_shipped_deeponet_where_it_fails():
    """paper-d1 on the accurate plant (exact transport, M = 200, averaged sensor): the shipped DeepONet ends
    beyond 2x the exact law's residual on its own; guarded, within 2x."""
    # the grid delay state the DeepONet was trained on (with the outlet history the exact law itself ends at 0.071)
    sc = load_scenario("paper-d1", T=15.0, scheme="characteristics", plant_cells=200, sensor="average",
                       delay_state="grid")
    final = lambda tr: tr.x_norm()[-1]                                          # noqa: E731
    exact = final(simulate(sc, make_backend("exact", n=sc.n)))
    alone = final(simulate(sc, make_backend("deeponet-state", n=sc.n)))
    assert alone > 2 * exact, (alone, exact)
    g = make_backend("deeponet-state", guard="exact", n=sc.n, control_period=sc.control_period)
    guarded = final(simulate(sc, g))
    assert guarded <= 2 * exact, (guarded, exact)
    tel = g.telemetry()
    assert tel.steps_by_law.get("exact", 0) > 0 and sum(tel.steps_by_law.values()) == sc.steps
    assert all(e.kind == "guard_switch" for e in g.drain_events())


def test_fallback_uses_the_history_law_and_the_learned_law_gets_the_history():
    """On the exact-transport plant with the outlet history as the delay state: once the learned law fails, the
    guard answers with the exact law on the history (not the grid law on history_to_grid of it)."""
    from controller.backends.base import BackendBase
    from controller.backends.guard import GuardConfig, GuardedBackend
    from pide.delay_state import OutletHistory, history_to_grid

    real = make_backend("gain-operator", n=20)
    given = []

    class Broken(BackendBase):
        """The real gain operator, whose output turns NaN after 10 steps (a failing runtime)."""

        name, n, checkpoint = "gain-operator", 20, real.checkpoint

        def __init__(self):
            self.k = 0

        def control(self, tau, x, u):
            given.append(type(u).__name__)
            self.k += 1
            return float("nan") if self.k > 10 else real.control(tau, x, u)

    sc = load_scenario("paper-d2", T=0.5, scheme="characteristics", sensor="average")
    g = GuardedBackend(Broken(), GuardConfig(control_period=sc.control_period))
    tr = simulate(sc, g, keep_u=True)
    assert set(given) == {"OutletHistory"}
    assert g.drain_events()[0].value == pytest.approx(10 * sc.control_period)
    exact = make_backend("exact", n=20)
    tau = sc.tau_samples()
    dt = tr.extra["history_dt"]
    for k in range(11, sc.steps):
        h = OutletHistory(tr.history[k], dt, t=tr.t[k])
        assert tr.U[k] == exact.control(tau, tr.x[k], h)
        assert tr.U[k] != exact.control(tau, tr.x[k], history_to_grid(h, tau, 20))


def test_monitors_read_a_history_as_its_grid():
    """The guard given the history and the guard given history_to_grid of it take the same decisions step by step
    (the monitors read the same numbers); only the fallback's U differs (history law vs grid law)."""
    from pide.delay_state import history_to_grid
    from plant_sim import make_plant

    sc = load_scenario("paper-d1", T=6.5, scheme="characteristics", plant_cells=200, sensor="average")
    by_history = make_backend("deeponet-state", guard="exact", n=sc.n, control_period=sc.control_period)
    by_grid = make_backend("deeponet-state", guard="exact", n=sc.n, control_period=sc.control_period)
    plant = make_plant(sc)
    laws = []
    for _ in range(sc.steps):
        o = plant.observe()
        U = by_history.control(o.tau, o.x, o.history)
        by_grid.control(o.tau, o.x, history_to_grid(o.history, o.tau, sc.n))
        laws.append((by_history.law(), by_grid.law()))
        plant.step(U)
    assert all(a == b for a, b in laws)
    assert ("exact", "exact") in laws and laws[0] == ("deeponet-state", "deeponet-state")   # it did switch
    assert [e.kind for e in by_history.drain_events()] == [e.kind for e in by_grid.drain_events()]


def test_batch_of_histories_drives_independent_loops():
    """control_batch on a batch of histories answers each row as control does on its own guard (here one row is
    in the envelope, one not: one learned answer, one exact answer on the history). The noisy delay reaches past
    the plant's history (max 0.517 > 0.5): the guard still answers."""
    from pide.delay_state import OutletHistory
    from plant_sim import make_plant

    sc = load_scenario("paper-d2", T=0.5, scheme="characteristics", sensor="average")
    plant = make_plant(sc)
    for _ in range(60):
        plant.step(0.3)
    o = plant.observe()
    taus = np.stack([o.tau, o.tau + np.random.default_rng(1).normal(0, 0.05, 21)])
    y = np.stack([o.history.y, 0.5 * o.history.y])
    x = np.stack([o.x, 0.5 * o.x])
    batch = make_backend("deeponet-state", guard="exact", n=20, control_period=sc.control_period)
    U = batch.control_batch(taus, x, OutletHistory(y, o.history.dt, t=np.array([o.t, o.t])))
    for b in range(2):
        one = make_backend("deeponet-state", guard="exact", n=20, control_period=sc.control_period)
        assert U[b] == pytest.approx(one.control(taus[b], x[b], OutletHistory(y[b], o.history.dt, t=o.t)), rel=1e-9)
    assert batch.law(0) == "deeponet-state" and batch.law(1) == "exact"
