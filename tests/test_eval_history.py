"""The faithful-plant leg of the evaluation: the ``characteristics-history`` variant hands the exact law the outlet
history (its history weights), as the service does, never a grid read from it."""

from __future__ import annotations

import numpy as np
import pytest

from controller.backends.exact import ExactBackend
from pide.delay_state import DelayStateKind, OutletHistory, as_grid
from pide.scenario import load_scenario
from plant_sim.closed_loop import simulate
from training.fleet import run_fleet
from training.pairs import scenario_for_pair
from training.plants import TRAINING_VARIANTS, PlantVariant, make_variant_plant, variant_scenario

HIST = PlantVariant.CHARACTERISTICS_HISTORY


def test_the_history_variant_is_the_plant_on_which_the_exact_law_settles():
    d1 = variant_scenario(load_scenario("paper-d1"), HIST)
    d2 = variant_scenario(load_scenario("paper-d2"), HIST)
    assert (d1.scheme, d1.plant_cells, d1.delay_state_kind) == ("characteristics", 200, DelayStateKind.HISTORY)
    assert (d1.sensor, d1.control_period, d1.steps) == ("point", 0.005, round(d1.T / 0.005))
    assert (d2.sensor, d2.delay_state_kind) == ("average", DelayStateKind.HISTORY)
    assert d2.control_period == load_scenario("paper-d2").control_period
    assert HIST not in TRAINING_VARIANTS          # the data sets keep the three grid-state plants


def test_run_fleet_answers_history_plants_with_the_history_law():
    """Two D1 loops with different longest delays (histories of different length, padded in the batch):
    each equals its own single closed loop under the history law, which a grid read from the history
    (the law on the grid) misses by far more than rounding."""
    scs = [scenario_for_pair(0, 1, k, T=2.0) for k in (0, 5)]
    pairs = [make_variant_plant(sc, HIST) for sc in scs]
    lengths = {p.history_length for _, p in pairs}
    assert len(lengths) == 2
    sc0 = pairs[0][0]
    taus = np.stack([p.observe().tau for _, p in pairs])
    run = run_fleet([p for _, p in pairs], ExactBackend(n=20), taus, sc0.steps, sc0.control_period)
    assert not run.diverged.any()
    for b, (sc, plant) in enumerate(pairs):
        alone = simulate(sc, ExactBackend(n=20), plant=plant)
        np.testing.assert_allclose(run.U[b], alone.U, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(run.x[b], alone.x, rtol=1e-11, atol=1e-13)
        plant.reset()
        ex, o = ExactBackend(n=20), None
        grid_law = []
        for k in range(sc.steps):
            o = plant.observe()
            grid_law.append(ex.control(o.tau, o.x, as_grid(o.history, o.tau, 20)))
            plant.step(alone.U[k])
        assert np.max(np.abs(np.array(grid_law) - alone.U)) > 1e-6 * np.max(np.abs(alone.U))


def test_validation_loops_on_the_history_plant_keep_the_sample_times_and_the_history_law(tmp_path):
    from training.operator_data import generate_operator_data, load_operator_data
    from training.train_operator import validation_loops

    out = tmp_path / "ds"
    generate_operator_data(out, d1=12, d2=12, test_d1=1, test_d2=1, loops_d1=1, loops_d2=1, T=1.0, progress=False)
    data = load_operator_data(out)
    grid = validation_loops(data, "test", per_class=1, variants=["characteristics"], T=0.8, strides=(2, 5))
    hist = validation_loops(data, "test", per_class=1, variants=[HIST.value], T=0.8, strides=(2, 5))
    assert np.array_equal(np.bincount(grid["traj"]), np.bincount(hist["traj"]))  # the same sample times
    for t in np.unique(hist["traj"]):
        rows = hist["traj"] == t
        row = int(hist["row"][rows][0])
        p = data.meta["pairs"][row]
        sc, plant = make_variant_plant(scenario_for_pair(data.meta["generation"]["seed"], p["class"], p["k"],
                                                         T=0.8), HIST)
        tr = simulate(sc, ExactBackend(n=20), plant=plant, keep_u=True)
        stride = (2 if p["class"] == 1 else 5) * (5 if p["class"] == 1 else 1)
        k = np.arange(0, tr.U.size, stride)
        np.testing.assert_array_equal(hist["U"][rows], tr.U[k])
        u = as_grid(OutletHistory(tr.history[k], tr.extra["history_dt"], t=tr.t[k]),
                    np.repeat(data.tau[row][None], k.size, axis=0), 20)
        np.testing.assert_array_equal(hist["u"][rows], u.astype(np.float32))


@pytest.mark.parametrize("variant", [PlantVariant.CHARACTERISTICS, HIST])
def test_the_exact_law_settles_only_on_the_history_plant_in_d1(variant):
    """paper-d1 to T = 12 on the exact-transport plant, the largest ||x|| over the last 2 time units: with
    the grid state 2.7 ||x0||, with the history 6e-4 (docs/MATH.md section 7; the T = 16 figures are in
    docs/results/sensitivity.md)."""
    sc, plant = make_variant_plant(load_scenario("paper-d1").with_overrides(T=12.0), variant)
    tr = simulate(sc, ExactBackend(n=20), plant=plant)
    nrm = np.sqrt(np.trapezoid(tr.x ** 2, dx=1 / 20, axis=1))
    late = nrm[tr.t >= 10.0].max() / nrm[0]
    if variant is HIST:
        assert late < 1e-2
    else:
        assert late > 0.5
