"""``pide train --model kernel-deeponet``: the kernel DeepONet on a kernel data set (``pide dataset --kernels``).

Loss: the relative L2 error of the delay-dependent part of the kernel, ``||dK_hat - dK|| / ||dK||`` over the
kernel grid, averaged over a batch of delays (the D2 kernels span an order of magnitude in size, 4 to 32 at
``n = 20``, and each delay counts alike). Adam, the one loop and schedule of :mod:`training.loop`; the model
with the lowest validation error is written. The validation record also gives the error of the whole kernel
``K = K1 + dK`` relative to ``||K||``, which is what the law sees.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np

__all__ = ["CONFIG", "kernel_envelope", "train_kernel"]

#: the configuration of the shipped checkpoint (command-line options override single fields)
CONFIG = {"steps": 40000, "batch_size": 128, "lr": 1e-3, "warmup": 500, "min_frac": 0.01, "weight_decay": 0.0,
          "threads": 1, "eval_every": 1000, "model_args": {"width": 256, "trunk_width": 128, "basis": 96, "depth": 3}}


class _KernelObjective:
    """Batches, loss and validation of the kernel DeepONet (a :class:`training.loop.Objective`)."""

    score_key = "val_dK_rel_mean"

    def __init__(self, model, data: dict, points, batch_size: int, seed: int):
        import torch

        self.torch = torch
        self.model, self.points, self.bs, self.seed = model, points, int(batch_size), int(seed)
        iu = np.triu_indices(data["K1"].shape[0])
        split = data["split"]
        self.tr = np.flatnonzero(split == 0)
        self.va = np.flatnonzero(split == 1)
        self.tau = torch.from_numpy(data["tau_in"].astype(np.float32))
        self.dK = torch.from_numpy(data["dK"][:, iu[0], iu[1]].astype(np.float32))
        self.K1 = torch.from_numpy(data["K1"][iu].astype(np.float32))

    def batch(self, step: int):
        rng = np.random.default_rng([self.seed, step])
        return rng.choice(self.tr, size=self.bs, replace=self.tr.size < self.bs)

    def loss(self, idx):
        pred = self.model(self.tau[idx], self.points)
        ref = self.dK[idx]
        rel = ((pred - ref) ** 2).sum(dim=1) / (ref ** 2).sum(dim=1).clamp_min(1e-12)
        loss = rel.mean()
        return loss, {"train_rel2": float(loss.detach())}, 1.0

    def val_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """Per validation delay: ``||dK_hat - dK|| / ||dK||`` and ``||K_hat - K|| / ||K||``."""
        torch = self.torch
        with torch.no_grad():
            pred = self.model(self.tau[self.va], self.points).double()
        ref = self.dK[self.va].double()
        err = (pred - ref).norm(dim=1)
        rel_dk = (err / ref.norm(dim=1).clamp_min(1e-12)).numpy()
        rel_k = (err / (ref + self.K1.double()).norm(dim=1)).numpy()
        return rel_dk, rel_k

    def record(self, step: int, means: dict, lr: float, seconds: float) -> dict:
        self.model.eval()
        rel_dk, rel_k = self.val_errors()
        return {"step": step, "lr": lr, "seconds": seconds, **means, "val_dK_rel_mean": float(rel_dk.mean()),
                "val_dK_rel_median": float(np.median(rel_dk)), "val_dK_rel_p95": float(np.percentile(rel_dk, 95)),
                "val_K_rel_median": float(np.median(rel_k)), "val_K_rel_p95": float(np.percentile(rel_k, 95))}

    def describe(self, rec: dict) -> dict:
        return {"val_dK": f"{rec['val_dK_rel_median']:.2%}", "val_K": f"{rec['val_K_rel_median']:.2%}"}


def kernel_envelope(data: dict, n: int, noise_sigma: float = 0.0, d2_rows: int = 1500, d1_draws: int = 400,
                    seed: int = 0) -> dict:
    """The training envelope (:class:`controller.learned.Envelope`) of a kernel DeepONet, as a dict.

    D2: the delays of the training split the branch read (at most ``d2_rows`` of them for the gain bounds). D1: the
    paper's D1 family (``d1_draws`` draws), where the predicted kernel is ``K1`` by construction. The gain bounds
    are those of the exact gains of these delays.
    """
    from controller.backstepping import solve_kernel
    from controller.delay_rules import admissible_tau
    from controller.gains import build_gains
    from controller.learned import Envelope
    from pide.delay import DelayProfile
    from pide.expr import Expression
    from pide.families import random_tau_d1

    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, n + 1)
    tr = np.flatnonzero(data["split"] == 0)
    taus = [data["tau_in"][i] for i in rng.choice(tr, size=min(d2_rows, tr.size), replace=False)]
    taus += [np.asarray(Expression(random_tau_d1(rng).text)(s), dtype=float) for _ in range(d1_draws)]
    taus_all = np.stack(taus)
    # a filtered noisy measurement may fail the exact law's spline check: its gains are those of what the law uses
    gains = [build_gains(solve_kernel(DelayProfile.from_samples(admissible_tau(t)[0]), n), n) for t in taus_all]
    env = Envelope.of_delays(np.concatenate([data["tau_in"][tr], taus_all[len(taus) - d1_draws:]]),
                             np.stack([g.w_x for g in gains]), np.stack([g.W_u for g in gains]),
                             noise_sigma=noise_sigma)
    return env.to_dict()


def train_kernel(data_dir, out, overrides: dict | None = None, resume: bool = False, max_minutes: float | None = None,
                 seed: int = 0, progress: bool = True) -> dict:
    """Train the kernel DeepONet on ``data_dir`` and write its checkpoint to ``out``; returns ``{"path", "meta"}``."""
    import torch

    from controller.nets import KernelDeepONet, count_parameters, kernel_trunk_points
    from training.kernel_data import load_kernel_data
    from training.loop import LoopConfig, lr, run_loop
    from training.provenance import code_version
    from training.state_io import write_model_checkpoint

    cfg = copy.deepcopy(CONFIG)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    cfg["seed"] = seed
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    data_dir, out = Path(data_dir), Path(out)
    meta, data = load_kernel_data(data_dir)
    n = int(meta["n"])
    model_args = {"n_tau": n + 1, **cfg["model_args"]}
    torch.manual_seed(seed)
    model = KernelDeepONet(**model_args)
    train_rows = data["split"] == 0
    feats = np.concatenate([np.log(data["tau_in"][train_rows]), data["tau_in"][train_rows]], axis=1)
    model.feat_mean.copy_(torch.from_numpy(feats.mean(axis=0).astype(np.float32)))
    model.feat_std.copy_(torch.from_numpy(np.maximum(feats.std(axis=0), 1e-6).astype(np.float32)))
    iu = np.triu_indices(n + 1)
    dk = data["dK"][train_rows][:, iu[0], iu[1]]
    d = kernel_trunk_points(n)[:, 2][None, :] - data["tau_in"][train_rows][:, -1:]
    ratio = np.abs(dk)[d > 0.05] / d[d > 0.05]
    model.scale.fill_(float(np.median(ratio)) if ratio.size else 1.0)
    points = torch.from_numpy(kernel_trunk_points(n).astype(np.float32))
    objective = _KernelObjective(model, data, points, cfg["batch_size"], seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    out.parent.mkdir(parents=True, exist_ok=True)
    # (a short run is still evaluated four times, so its curve says whether it learned)
    loop = LoopConfig(total=int(cfg["steps"]), eval_every=min(int(cfg["eval_every"]), max(1, int(cfg["steps"]) // 4)),
                      schedule=lambda step, planned: lr(step, cfg["lr"], planned, cfg["warmup"], cfg["min_frac"]),
                      state_path=out.with_name(out.name + ".state.safetensors"),
                      identity={"config": cfg, "dataset_hash": meta["hash"]}, resume=resume,
                      max_minutes=max_minutes, desc="train kernel-deeponet", progress=progress)
    t0 = time.perf_counter()
    result = run_loop(model, opt, objective, loop)
    rel_dk, rel_k = objective.val_errors()
    metrics = {"best_val_dK_rel_mean": result.best, "val_dK_rel_median": float(np.median(rel_dk)),
               "val_dK_rel_p95": float(np.percentile(rel_dk, 95)), "val_K_rel_median": float(np.median(rel_k)),
               "val_K_rel_p95": float(np.percentile(rel_k, 95)), "steps_run": result.step,
               "stopped_early": result.stopped_early, "train_seconds": round(time.perf_counter() - t0, 1),
               "parameters": count_parameters(model), "train_delays": int(train_rows.sum()),
               "val_delays": int(objective.va.size)}
    ck_meta = {"model": "kernel-deeponet", "model_args": model_args, "grid": meta["grid"], "plant": meta["plant"],
               "envelope": kernel_envelope(data, n, float(meta["noise_sigma"]) if meta["noisy_frac"] else 0.0),
               "training": cfg,
               "dataset": {"path": str(data_dir), "hash": meta["hash"], "counts": meta["counts"],
                           "count": meta["count"], "wide_frac": meta["wide_frac"], "noisy_frac": meta["noisy_frac"],
                           "noise_sigma": meta["noise_sigma"], "seed": meta["seed"]},
               "code": {**code_version(), "torch": torch.__version__}, "metrics": metrics, "history": result.history}
    write_model_checkpoint(out, model, ck_meta)
    return {"path": str(out), "meta": ck_meta}
