"""The Gymnasium environment ``pide/DelayPIDE-v0`` on the real plants."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from controller.backends import make_backend  # noqa: E402
from pide.norms import l2_norm  # noqa: E402
from pide.scenario import load_scenario  # noqa: E402
from plant_sim import gym_env  # noqa: E402
from plant_sim.closed_loop import simulate  # noqa: E402

MAKE_ID = "plant_sim.gym_env:pide/DelayPIDE-v0"


def _run_law(env, backend, seed=0):
    """One episode under ``backend``; the published x at every sample, the U applied and the rewards."""
    obs, info = env.reset(seed=seed)
    xs, Us, rewards = [obs["x"]], [], []
    done = False
    while not done:
        U = backend.control(obs["tau"], obs["x"], env.delay_state(obs, info["t"]))
        obs, r, terminated, truncated, info = env.step(np.array([U]))
        xs.append(obs["x"])
        Us.append(U)
        rewards.append(r)
        done = terminated or truncated
    return np.array(xs), np.array(Us), np.array(rewards), terminated, truncated


@pytest.mark.slow
def test_registered_and_check_env_passes():
    env = gymnasium.make(MAKE_ID, scenario="paper-d2", T=0.2)
    assert env.spec.id == gym_env.ENV_ID == "pide/DelayPIDE-v0"
    with warnings.catch_warnings():
        # gymnasium's advice (normalised action box, finite observation bounds) is a warning, not a failure:
        # U and x are in physical units and unbounded by nature
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)
        check_env(gym_env.DelayPIDEEnv(family="both", T=0.2, render_mode="rgb_array"))
    assert env.observation_space["u"].shape == (21, 21) and env.action_space.shape == (1,)


@pytest.mark.parametrize("scenario, overrides", [("paper-d2", {"T": 0.5}),
                                                 ("paper-d1", {"T": 0.5, "scheme": "characteristics"}),
                                                 ("paper-d1", {"T": 0.5, "scheme": "characteristics",
                                                               "delay_state": "grid"})])
def test_exact_law_episode_equals_simulate_bit_for_bit(scenario, overrides):
    sc = load_scenario(scenario, **overrides)
    law = make_backend("exact", n=sc.n)
    traj = simulate(sc, law)
    env = gym_env.DelayPIDEEnv(scenario, **overrides)
    xs, Us, rewards, terminated, truncated = _run_law(env, law)
    assert truncated and not terminated and Us.size == sc.steps
    assert np.array_equal(xs, traj.x) and np.array_equal(Us, traj.U)
    # the reward is the documented quadratic cost of each period
    expect = -(l2_norm(traj.x[1:]) ** 2 + gym_env.CONTROL_WEIGHT * traj.U ** 2) * sc.control_period
    np.testing.assert_allclose(rewards, expect, rtol=1e-12, atol=0)


def test_reset_draws_the_papers_families_reproducibly():
    env = gym_env.DelayPIDEEnv(family="D2", T=0.1)
    s = np.linspace(0.0, 1.0, 21)
    obs, info = env.reset(seed=7)
    p = info["params"]
    assert info["domain"] == "D2" and 0.4 <= p["A3"] <= 0.8 and 0.8 <= p["Gamma3"] <= 2.4
    np.testing.assert_allclose(obs["tau"], p["A3"] * np.exp(-p["Gamma3"] * s), rtol=1e-14)
    np.testing.assert_allclose(obs["x"], p["A1"] * np.cos(p["Gamma1"] * np.arccos(s - p["kappa"])), rtol=1e-12,
                               atol=1e-12)
    assert np.array_equal(env.reset(seed=7)[0]["x"], obs["x"])
    assert not np.array_equal(env.reset(seed=8)[0]["tau"], obs["tau"])
    d1 = gym_env.DelayPIDEEnv(family="D1", T=0.1)
    o1, i1 = d1.reset(seed=7)
    assert i1["domain"] == "D1" and o1["tau"][-1] >= 1.0 and i1["scenario"]["time"]["control_period"] == 0.025
    both = gym_env.DelayPIDEEnv(family="both", T=0.1)
    domains = {both.reset(seed=k)[1]["domain"] for k in range(12)}
    assert domains == {"D1", "D2"}


def test_fixed_scenario_from_a_toml_file(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('name = "mine"\n[functions]\nc = "20*(1-s)"\nf = "0"\ntau = "0.6*exp(-1.2*s)"\n'
                    'x0 = "sin(pi*s)"\n[grid]\nn = 10\n[time]\nT = 0.05\ncontrol_period = 0.005\n')
    env = gym_env.DelayPIDEEnv(str(path))
    obs, info = env.reset(seed=123)
    s = np.linspace(0.0, 1.0, 11)
    assert info["scenario"]["name"] == "mine" and obs["u"].shape == (11, 11)
    np.testing.assert_allclose(obs["tau"], 0.6 * np.exp(-1.2 * s), rtol=1e-15)
    assert np.array_equal(env.reset(seed=0)[0]["x"], obs["x"])  # a fixed scenario ignores the seed
    with pytest.raises(ValueError, match="family"):
        gym_env.DelayPIDEEnv(family="D3")


def test_zero_control_diverges_and_terminates_with_the_horizon_penalty():
    env = gym_env.DelayPIDEEnv("paper-d2")  # T = 16
    env.reset(seed=0)
    B, T = gym_env.DIVERGENCE_BOUND, 16.0
    total, k = 0.0, 0
    while True:
        t_k = env.k * env.scenario.control_period
        _, r, terminated, truncated, info = env.step(np.zeros(1))
        total += r
        k += 1
        if terminated or truncated:
            break
    assert terminated and not truncated and info["diverged"] and info["x_norm"] > B
    assert info["t"] < T and r == -(B * B * (T - t_k))
    assert total < -B * B * (T - info["t"])  # worse than sitting at the bound for the rest of the horizon
    with pytest.raises(RuntimeError):
        env.step(np.zeros(1))


def test_actions_are_clipped_and_a_non_finite_action_is_never_applied():
    env = gym_env.DelayPIDEEnv("paper-d2", T=0.05, action_bound=3.0)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([math.nan]))
    with pytest.raises(ValueError, match="one value"):
        env.step(np.zeros(2))
    assert env.k == 0 and np.array_equal(env.plant.observe().x, obs["x"])
    obs, *_, info = env.step(np.array([1e6]))
    assert info["U"] == 3.0 and obs["x"][0] == 3.0  # x(0) holds the applied U
    steps = 1
    while not (_ := env.step(np.array([-1e6])))[3]:
        steps += 1
    assert steps + 1 == env.scenario.steps == 10


@pytest.mark.slow
def test_render_gives_a_fig4_frame():
    env = gym_env.DelayPIDEEnv("paper-d2", T=0.3, render_mode="rgb_array")
    law = make_backend("exact", n=20)
    obs, _ = env.reset(seed=0)
    first = env.render()
    for _ in range(30):
        obs, *_ = env.step(np.array([law.control(obs["tau"], obs["x"], obs["u"])]))
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50  # a heat map, not a blank canvas
    assert not np.array_equal(first, frame)
    with pytest.warns(UserWarning, match="render_mode"):
        assert gym_env.DelayPIDEEnv("paper-d2", T=0.1).render() is None


def test_the_exact_transport_plant_is_observed_through_its_outlet_history():
    from gymnasium.utils.env_checker import check_env

    env = gym_env.DelayPIDEEnv(family="D1", scheme="characteristics", T=0.2)
    assert set(env.observation_space.spaces) == {"tau", "x", "history"}
    H = env.observation_space["history"].shape[0]
    assert H == 801 and env.history_dt == 1 / 200            # covers the family's longest delay, 4, at dt = 1/M
    lengths = {env.reset(seed=k)[0]["history"].shape[0] for k in range(4)}
    assert lengths == {H}                                    # one space whatever the draw's own delay
    check_env(env, skip_render_check=True)
