"""``pide train``: fit a learned backend and write a self-describing safetensors checkpoint.

``pide train --model deeponet --data DIR --out X.safetensors [--steps N]``
    The kernel DeepONet (the ``deeponet`` backend) on a kernel data set (``pide dataset --kernels``):
    :mod:`training.train_kernel`. A data set made with ``--noisy-frac`` gives the ``deeponet-noisy`` model.
``pide train --model deeponet-state|fno --data DIR --out X.safetensors [--noisy] [--minutes M]``
    The paper's state-to-U DeepONet or the FNO on an operator data set (``pide dataset --operator``):
    batches made on the fly with exact labels and gradients (:mod:`training.train_operator`).
    ``--noisy`` trains with noisy delay inputs (the paper's DN_d / FN_d).
``pide train --model gain-operator --data DIR --out X.safetensors``
    The gain operator on a gains data set (``pide dataset --gains``): mean squared
    error of the gains in physical units (scaled by one global constant), which
    is the error of ``U`` on a state of unit size, Adam, cosine schedule.

Both trainers run the one training loop, :func:`training.loop.run_loop`, with its one schedule
:func:`training.loop.lr`; what differs (batches, loss, evaluation, epochs or a wall-time budget)
is a :class:`training.loop.Objective` and a :class:`training.loop.LoopConfig`.

Every run shows a progress bar, stops on ``--max-minutes``, keeps ``OUT.state.safetensors``
(tensors + JSON, no pickle; ``--resume`` continues it) and writes OUT with the model's
arguments, weights and their sha256, normalisation, grid, plant, training envelope,
configuration, data set hash, code version, metrics and learning curve
(:mod:`controller.learned`). The best model by validation metric is the one written.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np

from controller.learned import model_kind

__all__ = ["CONFIGS", "train", "train_gain_operator"]

#: named configurations of the gain operator; command-line options override single fields.
CONFIGS = {
    "gain-operator": {
        # the shipped checkpoint: 40 min on 1 CPU thread beside other training, for 40000 (tau, gains) pairs
        # (pide dataset --gains --d1 10000 --d2 30000)
        "cpu": {"epochs": 60, "batch_size": 128, "lr": 2e-3, "weight_decay": 0.0, "threads": 2,
                "schedule": "cosine", "model_args": {}},
        "paper": {"epochs": 1000, "batch_size": 128, "lr": 2e-3, "weight_decay": 0.0, "threads": 0,
                  "schedule": "cosine", "model_args": {"hidden": 512, "row_hidden": 256}},
    },
}


# --------------------------------------------------------------------------- data
class _Gains:
    """Training tensors of one split of a gains data set: inputs ``tau``, targets ``[w_x, W_u.ravel()]``."""

    def __init__(self, data: dict):
        import torch

        self.tau = torch.from_numpy(np.ascontiguousarray(data["tau"], np.float32))
        n1 = self.tau.shape[1]
        self.y = torch.from_numpy(np.concatenate(
            [data["w_x"].reshape(-1, n1), data["W_u"].reshape(-1, n1 * n1)], axis=1).astype(np.float32))
        self.size = int(self.y.shape[0])


def _normalization(tr: _Gains, model) -> dict:
    """Feature standardisation and output scales from the training split."""
    from controller.nets import row_features, tau_features

    feats = tau_features(tr.tau.double())
    rows = row_features(tr.tau.double(), model.spline.double()).reshape(-1, model.n_row)
    y = tr.y.double()
    n1 = model.n + 1
    s_w, s_W = float(y[:, :n1].std()), float(y[:, n1:].std())
    return {"feat_mean": feats.mean(0).tolist(), "feat_std": feats.std(0).tolist(),
            "row_mean": rows.mean(0).tolist(), "row_std": rows.std(0).tolist(),
            "out_mean": y.mean(0).tolist(), "out_std": [s_w] * n1 + [s_W] * (n1 * n1)}


class _GainsObjective:
    """The gain operator's part of the loop: epochs of shuffled delays, MSE of the scaled gains, validation loss.

    Step ``k`` is batch ``k mod E`` of epoch ``k div E`` (``E`` steps per epoch); the permutation of an epoch
    is a function of ``(seed, epoch)``, so a resumed run draws the same batches.
    """

    score_key = "val_loss"

    def __init__(self, model, tr: _Gains, va: _Gains, batch_size: int, steps_per_epoch: int, seed: int, device: str):
        self.model, self.tr, self.va = model, tr, va
        self.batch_size, self.steps_per_epoch, self.seed, self.device = int(batch_size), steps_per_epoch, seed, device
        self._perm: tuple[int, object] | None = None

    def batch(self, step: int):
        import torch

        epoch, b = divmod(step, self.steps_per_epoch)
        if self._perm is None or self._perm[0] != epoch:
            gen = torch.Generator().manual_seed(self.seed * 100003 + epoch)
            self._perm = (epoch, torch.randperm(self.tr.size, generator=gen))
        return self._perm[1][b * self.batch_size:(b + 1) * self.batch_size]

    def _loss(self, tau, y):
        """MSE of the normalised prediction against the normalised target gains."""
        import torch

        m = self.model
        return torch.mean((m.forward_normalized(tau) - (y - m.out_mean) / m.out_std) ** 2)

    def loss(self, idx):
        loss = self._loss(self.tr.tau[idx].to(self.device), self.tr.y[idx].to(self.device))
        return loss, {"train_loss": float(loss.detach()) * idx.numel()}, idx.numel()

    def validate(self) -> float:
        """Mean loss over the validation split (chunks of 4096)."""
        import torch

        self.model.eval()
        arr, tot, cnt = self.va, 0.0, 0
        with torch.no_grad():
            for i0 in range(0, arr.size, 4096):
                idx = torch.arange(i0, min(i0 + 4096, arr.size))
                tot += float(self._loss(arr.tau[idx].to(self.device), arr.y[idx].to(self.device))) * idx.numel()
                cnt += idx.numel()
        return tot / cnt

    def record(self, step: int, means: dict, lr: float, seconds: float) -> dict:
        return {"epoch": step // self.steps_per_epoch, "train_loss": means["train_loss"], "val_loss": self.validate(),
                "lr": float(lr), "seconds": seconds}

    def describe(self, rec: dict) -> dict:
        return {"train": f"{rec['train_loss']:.3e}", "val": f"{rec['val_loss']:.3e}"}


# --------------------------------------------------------------------------- training
def train(kind: str, data_dir, out, config: str = "cpu", overrides: dict | None = None,
          resume: bool = False, max_minutes: float | None = None, seed: int = 0,
          device: str = "cpu", progress: bool = True, noisy: bool = False) -> dict:
    """Train one model and write its checkpoint.

    Parameters
    ----------
    kind : {"deeponet", "deeponet-state", "fno", "gain-operator"}
    data_dir : str or Path
        A kernel data set (deeponet), an operator data set (deeponet-state, fno) or a gains data set
        (gain-operator).
    out : str or Path
        Checkpoint to write (``.safetensors``); ``OUT.state.safetensors`` holds the resume state.
    config : str
        Named configuration.
    overrides : dict, optional
        Fields of the configuration to replace.
    resume : bool
        Continue from the resume state.
    max_minutes : float, optional
        Stop after the epoch (step) during which this wall time is exceeded.
    seed : int
        Seed of initialisation and shuffling.
    device : str
        Torch device (gain-operator).
    noisy : bool
        deeponet / fno: train with noisy delay inputs.

    Returns
    -------
    dict
        ``{"path", "meta"}`` of the checkpoint written.
    """
    if kind == "deeponet":
        from training.train_kernel import train_kernel

        if noisy:
            raise ValueError("--noisy: a kernel data set made with --noisy-frac gives the noise-trained deeponet")
        return train_kernel(data_dir, out, overrides={k: overrides.get(k) for k in ("steps", "batch_size", "lr",
                                                                                     "threads")} if overrides else None,
                            resume=resume, max_minutes=max_minutes, seed=seed, progress=progress)
    if kind in ("deeponet-state", "fno"):
        from training.train_operator import train_operator

        return train_operator(model_kind(kind), data_dir, out, config=config, overrides=overrides, noisy=noisy,
                              resume=resume, max_minutes=max_minutes, seed=seed, progress=progress)
    if kind not in CONFIGS:
        raise ValueError(f"unknown model {kind!r}; choose one of deeponet, fno, {', '.join(sorted(CONFIGS))}")
    if noisy:
        raise ValueError("--noisy applies to deeponet and fno (the gain operator's data set holds noisy delays)")
    return train_gain_operator(data_dir, out, config=config, overrides=overrides, resume=resume,
                               max_minutes=max_minutes, seed=seed, device=device, progress=progress)


def train_gain_operator(data_dir, out, config: str = "cpu", overrides: dict | None = None, resume: bool = False,
                        max_minutes: float | None = None, seed: int = 0, device: str = "cpu",
                        progress: bool = True) -> dict:
    """Train the gain operator on a gains data set and write its checkpoint (module docstring).

    Parameters as :func:`train`; ``max_minutes`` stops after the epoch that passes it.

    Returns
    -------
    dict
        ``{"path", "meta"}`` of the checkpoint written.
    """
    import torch

    from controller.learned import Envelope
    from controller.nets import build_model, count_parameters
    from training.dataset import load_meta, load_split
    from training.loop import LoopConfig, StopPoint, lr, run_loop
    from training.provenance import code_version
    from training.state_io import write_model_checkpoint

    kind = "gain-operator"
    cfg = copy.deepcopy(CONFIGS[kind][config])
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    cfg.update({"config": config, "seed": seed, "device": device})
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    data_dir, out = Path(data_dir), Path(out)
    meta = load_meta(data_dir)
    if meta["kind"] != "gains":
        raise ValueError(f"{data_dir} is a {meta['kind']} data set; --model {kind} needs a gains data set "
                         f"(`pide dataset --gains`)")
    n = int(meta["grid"]["n"])
    tr_raw = load_split(data_dir, "train")
    tr = _Gains(tr_raw)
    va = _Gains(load_split(data_dir, "val"))
    model_args = {"n": n, **cfg["model_args"]}
    torch.manual_seed(seed)
    model = build_model(kind, model_args)
    norm = _normalization(tr, model)
    model.set_normalization(**norm)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    steps_per_epoch = math.ceil(tr.size / cfg["batch_size"])
    out.parent.mkdir(parents=True, exist_ok=True)
    loop = LoopConfig(
        total=cfg["epochs"] * steps_per_epoch, eval_every=steps_per_epoch,
        schedule=lambda step, planned: lr(step, cfg["lr"], planned),
        state_path=out.with_name(out.name + ".state.safetensors"),
        identity={"config": cfg, "dataset_hash": meta["hash"]}, resume=resume, max_minutes=max_minutes,
        stop_at=StopPoint.EVALUATION, desc=f"train {kind}", unit="epoch", steps_per_tick=steps_per_epoch,
        progress=progress)
    result = run_loop(model, opt, _GainsObjective(model, tr, va, cfg["batch_size"], steps_per_epoch, seed, device),
                      loop)
    history, best, stopped_early, seconds = result.history, result.best, result.stopped_early, result.seconds
    model.cpu().eval()
    metrics = {"best_val_loss": best, "final_train_loss": history[-1]["train_loss"],
               "epochs_run": history[-1]["epoch"], "stopped_early": stopped_early,
               "train_seconds": round(seconds, 1), "parameters": count_parameters(model),
               "train_samples": tr.size, "val_samples": va.size}
    metrics.update(_val_metrics(model, va))
    clean = ~tr_raw["noisy"] if "noisy" in tr_raw else np.ones(tr.size, bool)
    env = Envelope.of_delays(tr_raw["tau"].astype(float), tr_raw["w_x"][clean], tr_raw["W_u"][clean],
                             noise_sigma=float(meta["generation"].get("noise_sigma", 0.0))
                             if meta["generation"].get("noisy_frac") else 0.0)
    ck_meta = {
        "model": kind, "model_args": model_args, "normalization": norm, "grid": meta["grid"], "plant": meta["plant"],
        "envelope": env.to_dict(), "training": cfg,
        "dataset": {"path": str(data_dir), "hash": meta["hash"], "counts": meta["counts"],
                    "generation": meta["generation"]},
        "code": {**code_version(), "torch": torch.__version__}, "metrics": metrics, "history": history,
    }
    write_model_checkpoint(out, model, ck_meta)
    return {"path": str(out), "meta": ck_meta}


def _val_metrics(model, va: _Gains) -> dict:
    """Relative error of the gains on the validation split."""
    import torch

    with torch.no_grad():
        pred = torch.cat([model(va.tau[i0:i0 + 4096]) for i0 in range(0, va.size, 4096)]).double().numpy()
    y = va.y.double().numpy()
    rel = np.linalg.norm(pred - y, axis=1) / np.linalg.norm(y, axis=1)
    return {"val_gain_rel_median": float(np.median(rel)), "val_gain_rel_p95": float(np.percentile(rel, 95))}
