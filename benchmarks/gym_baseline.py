"""Baseline table of ``pide/DelayPIDE-v0``: exact backstepping law, zero control and PPO.

Each policy runs the same held-out episodes (seeds ``--eval-seed0 ... + --episodes - 1``,
disjoint from the PPO training seeds ``0 ... --n-envs - 1``); per episode we record the
return (the environment's reward, docs/GYM.md) and ``sum ||x|| dt`` over the horizon, where a
diverged episode counts ``B`` (the divergence bound) for the rest of the horizon, as its
reward does. The table gives mean and standard deviation over the episodes and the share that
diverged.

PPO (stable-baselines3, ``pip install 'pide[rl]'``) is trained on one CPU thread for a wall-clock
budget (``--budget-s``), on the flattened observation normalised by ``VecNormalize`` and the
action rescaled to [-1, 1]; it is evaluated deterministically with the normalisation frozen.

Command (from a venv with the ``rl`` extra)::

    PYTHONPATH=. python benchmarks/gym_baseline.py --budget-s 900 --json docs/results/gym_baseline.json \
        --md docs/results/gym_baseline.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

from plant_sim.gym_env import DIVERGENCE_BOUND, DelayPIDEEnv  # noqa: E402

ENV_KW = {"family": "D2", "T": 5.0}


def run_episode(env: DelayPIDEEnv, seed: int, policy) -> dict:
    """One episode of ``policy(obs) -> U``; return, ``sum ||x|| dt`` and whether it diverged."""
    obs, info = env.reset(seed=seed)
    dt = env.scenario.control_period
    ret, x_int, diverged = 0.0, 0.0, False
    while True:
        obs, r, terminated, truncated, info = env.step(np.array([policy(obs)], dtype=np.float64))
        ret += r
        if terminated:
            diverged = True
            x_int += env.divergence_bound * (env.T - (info["t"] - dt))
            break
        x_int += info["x_norm"] * dt
        if truncated:
            break
    return {"seed": seed, "return": ret, "x_int": x_int, "diverged": diverged, "t_end": info["t"]}


def exact_policy(n: int):
    """The exact backstepping law (controller.backends.exact; gains solved once per tau)."""
    from controller.backends import make_backend

    law = make_backend("exact", n=n)
    return lambda obs: law.control(obs["tau"], obs["x"], obs["u"])


def summarize(rows: list[dict]) -> dict:
    """Mean and std of the return and of ``sum ||x|| dt``; share diverged."""
    ret = np.array([r["return"] for r in rows])
    xi = np.array([r["x_int"] for r in rows])
    return {"episodes": len(rows), "return_mean": float(ret.mean()), "return_std": float(ret.std()),
            "x_int_mean": float(xi.mean()), "x_int_std": float(xi.std()),
            "diverged_share": float(np.mean([r["diverged"] for r in rows]))}


def make_training_env(seed: int):
    """The training env: flattened observation, action rescaled to [-1, 1]."""
    from gymnasium.wrappers import FlattenObservation, RescaleAction

    def _f():
        env = RescaleAction(FlattenObservation(DelayPIDEEnv(**ENV_KW)), -1.0, 1.0)
        env.reset(seed=seed)
        return env

    return _f


def train_ppo(args) -> tuple[object, object, dict]:
    """PPO for ``args.budget_s`` wall seconds on one thread; returns (model, vec_normalize, info)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)

    class WallBudget(BaseCallback):
        def __init__(self, budget_s: float):
            super().__init__()
            self.budget_s = budget_s
            self.t0 = time.monotonic()

        def _on_step(self) -> bool:
            return time.monotonic() - self.t0 < self.budget_s

    venv = VecNormalize(DummyVecEnv([make_training_env(k) for k in range(args.n_envs)]), norm_obs=True,
                        norm_reward=True, clip_obs=10.0, gamma=args.gamma)
    hyper = {"n_steps": 1024, "batch_size": 256, "gamma": args.gamma, "gae_lambda": 0.95, "learning_rate": 3e-4,
             "ent_coef": 0.0, "clip_range": 0.2, "n_epochs": 10,
             "policy_kwargs": {"net_arch": [64, 64], "log_std_init": -3.0}}
    model = PPO("MlpPolicy", venv, seed=args.train_seed, device="cpu", verbose=0, **hyper)
    t0 = time.monotonic()
    model.learn(total_timesteps=10**9, callback=WallBudget(args.budget_s))
    wall = time.monotonic() - t0
    venv.training = False
    venv.norm_reward = False
    info = {"wall_s": wall, "timesteps": int(model.num_timesteps), "n_envs": args.n_envs,
            "training_seeds": list(range(args.n_envs)), "torch_threads": torch.get_num_threads(),
            "hyperparameters": {k: v for k, v in hyper.items()}}
    return model, venv, info


def ppo_policy(model, venv, env: DelayPIDEEnv):
    """Deterministic PPO action in physical units for a raw observation of ``env``."""
    from gymnasium.spaces.utils import flatten

    lo, hi = float(env.action_space.low[0]), float(env.action_space.high[0])

    def _p(obs):
        flat = flatten(env.observation_space, obs)[None, :]
        a, _ = model.predict(venv.normalize_obs(flat), deterministic=True)
        a = float(np.clip(a[0, 0], -1.0, 1.0))
        return lo + (a + 1.0) * 0.5 * (hi - lo)

    return _p


def markdown(result: dict) -> str:
    """The baseline table as Markdown."""
    lines = ["| policy | return mean ± std | Σ‖x‖ dt mean ± std | diverged |", "| --- | ---: | ---: | ---: |"]
    for name, s in result["policies"].items():
        lines.append(f"| {name} | {s['return_mean']:.4g} ± {s['return_std']:.3g} | "
                     f"{s['x_int_mean']:.4g} ± {s['x_int_std']:.3g} | {100 * s['diverged_share']:.0f} % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="held-out evaluation episodes per policy (default 100)")
    p.add_argument("--eval-seed0", type=int, default=10_000, help="first held-out seed (default 10000)")
    p.add_argument("--budget-s", type=float, default=900.0, help="PPO training wall-clock budget [s] (default 900)")
    p.add_argument("--n-envs", type=int, default=4, help="PPO parallel envs in one process (default 4)")
    p.add_argument("--gamma", type=float, default=0.995, help="PPO discount (default 0.995)")
    p.add_argument("--train-seed", type=int, default=0, help="PPO seed (default 0)")
    p.add_argument("--no-ppo", action="store_true", help="only the exact law and zero control")
    p.add_argument("--json", type=Path, help="write the result here")
    p.add_argument("--md", type=Path, help="write the Markdown table here")
    args = p.parse_args(argv)
    if args.eval_seed0 < args.n_envs:
        print("gym_baseline: --eval-seed0 must be >= --n-envs (held-out seeds differ from training seeds)",
              file=sys.stderr)
        return 2
    seeds = list(range(args.eval_seed0, args.eval_seed0 + args.episodes))
    env = DelayPIDEEnv(**ENV_KW)
    result = {"env": {"id": "pide/DelayPIDE-v0", **ENV_KW, "n": env.n, "scheme": env.scheme,
                      "control_weight": env.control_weight, "action_bound": env.action_bound,
                      "divergence_bound": DIVERGENCE_BOUND},
              "eval_seeds": [seeds[0], seeds[-1]], "policies": {}, "episodes": {},
              "machine": {"python": platform.python_version(), "platform": platform.platform(),
                          "cpus": os.cpu_count()}}
    policies = {"exact law": exact_policy(env.n), "zero control": lambda obs: 0.0}
    if not args.no_ppo:
        model, venv, info = train_ppo(args)
        import stable_baselines3
        import torch

        info.update({"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__})
        result["ppo_training"] = info
        print(f"PPO: {info['timesteps']} timesteps in {info['wall_s']:.0f} s", file=sys.stderr)
        policies[f"PPO ({info['wall_s'] / 60:.0f} min, 1 CPU thread)"] = ppo_policy(model, venv, env)
    for name, pol in policies.items():
        t0 = time.monotonic()
        rows = [run_episode(env, s, pol) for s in seeds]
        result["policies"][name] = {**summarize(rows), "eval_wall_s": time.monotonic() - t0}
        result["episodes"][name] = rows
        print(f"{name}: {result['policies'][name]}", file=sys.stderr)
    table = markdown(result)
    print(table)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1, sort_keys=True))
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
