"""``pide train``: fit a learned backend and write a self-describing checkpoint.

``pide train --model deeponet --data DIR --out models/deeponet.pt [--config cpu|paper]``
    The paper's DeepONet on a trajectory data set (``pide dataset``): smooth L1
    loss on the normalised control (the paper's loss), Adam, one-cycle schedule.
``pide train --model gain-operator --data DIR --out models/gain_operator.pt``
    The gain operator on a gains data set (``pide dataset --gains``): mean squared
    error of the gains in physical units (scaled by one global constant), which
    is the error of ``U`` on a state of unit size, Adam, cosine schedule.

Both print a progress bar with the train and validation loss, stop early on
``--max-minutes``, save ``OUT.state.pt`` after every epoch (``--resume`` picks it
up, bit for bit), and write OUT with the model's arguments, state_dict,
normalisation, grid, plant, training configuration, data set hash, code version,
final metrics and the loss history (:mod:`controller.learned`).  The best epoch
by validation loss is the one written to OUT.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from pathlib import Path

import numpy as np

#: named training configurations; command-line options override single fields.
CONFIGS = {
    "deeponet": {
        # ~20-30 min on 2 shared CPU cores: 36 epochs of 150k random samples (5.4M sample passes)
        "cpu": {"epochs": 36, "batch_size": 512, "lr": 2e-3, "weight_decay": 0.0, "threads": 2,
                "beta": 1.0, "schedule": "onecycle", "samples_per_epoch": 150_000,
                "model_args": {"state_scaling": "rms"}},
        # all data (pide dataset --d1 1600 --d2 320: 1.92M samples), 250 full epochs; for a GPU (--device cuda)
        "paper": {"epochs": 250, "batch_size": 256, "lr": 1e-3, "weight_decay": 0.0, "threads": 0,
                  "beta": 1.0, "schedule": "onecycle", "samples_per_epoch": None,
                  "model_args": {"state_scaling": "rms"}},
    },
    "gain-operator": {
        # ~5 min on 2 shared CPU cores for 40000 (tau, gains) pairs (pide dataset --gains --d1 10000 --d2 30000)
        "cpu": {"epochs": 60, "batch_size": 128, "lr": 2e-3, "weight_decay": 0.0, "threads": 2,
                "schedule": "cosine", "model_args": {}},
        "paper": {"epochs": 1000, "batch_size": 128, "lr": 2e-3, "weight_decay": 0.0, "threads": 0,
                  "schedule": "cosine", "model_args": {"hidden": 512, "row_hidden": 256}},
    },
}


# --------------------------------------------------------------------------- data
class _Arrays:
    """Training tensors of one split, with the model-specific input/target views."""

    def __init__(self, kind: str, data: dict):
        import torch

        self.kind = kind
        if kind == "deeponet":
            self.tau = torch.from_numpy(np.ascontiguousarray(data["tau"], np.float32))
            self.traj = torch.from_numpy(data["traj"].astype(np.int64))
            self.x = torch.from_numpy(np.ascontiguousarray(data["x"], np.float32))
            self.u = torch.from_numpy(np.ascontiguousarray(data["u"], np.float32))
            self.y = torch.from_numpy(np.ascontiguousarray(data["U"], np.float32))
        else:
            self.tau = torch.from_numpy(np.ascontiguousarray(data["tau"], np.float32))
            n1 = self.tau.shape[1]
            self.y = torch.from_numpy(np.concatenate(
                [data["w_x"].reshape(-1, n1), data["W_u"].reshape(-1, n1 * n1)], axis=1).astype(np.float32))
        self.size = int(self.y.shape[0])
        # class index (0: D1, 1: D2) of each sample, for class-dependent loss weights
        if kind == "deeponet":
            self.cls = torch.zeros(self.size, dtype=torch.long)
        else:
            self.cls = torch.from_numpy(data["domain"].astype(np.int64) - 1)

    def inputs(self, idx):
        """Model input of the samples ``idx`` (a LongTensor)."""
        import torch

        if self.kind == "deeponet":
            u = self.u[idx]
            shape = u.shape
            t = self.tau[self.traj[idx]][:, :, None].expand(shape)
            x = self.x[idx][:, :, None].expand(shape)
            return torch.stack([u, t, x], dim=1)
        return self.tau[idx]


def _normalization(kind: str, tr: _Arrays, model) -> dict:
    """Normalisation constants from the training split (after the model's state scaling)."""
    import torch

    from controller.nets import row_features, tau_features

    if kind == "deeponet":
        acc = torch.zeros(3, dtype=torch.float64)
        acc2 = torch.zeros(3, dtype=torch.float64)
        ys, cnt = [], 0
        with torch.no_grad():
            for i0 in range(0, tr.size, 8192):
                idx = torch.arange(i0, min(i0 + 8192, tr.size))
                z, m = model.scaled_input(tr.inputs(idx))
                z = z.double()
                acc += z.mean(dim=(2, 3)).sum(0)
                acc2 += z.square().mean(dim=(2, 3)).sum(0)
                ys.append((tr.y[idx] / m).double())
                cnt += idx.numel()
        mean = acc / cnt
        std = torch.sqrt(torch.clamp(acc2 / cnt - mean.square(), min=1e-16))
        y = torch.cat(ys)
        return {"in_mean": mean.tolist(), "in_std": std.tolist(),
                "out_mean": float(y.mean()), "out_std": float(y.std())}
    feats = tau_features(tr.tau.double())
    rows = row_features(tr.tau.double(), model.spline.double()).reshape(-1, model.n_row)
    y = tr.y.double()
    n1 = model.n + 1
    s_w, s_W = float(y[:, :n1].std()), float(y[:, n1:].std())
    return {"feat_mean": feats.mean(0).tolist(), "feat_std": feats.std(0).tolist(),
            "row_mean": rows.mean(0).tolist(), "row_std": rows.std(0).tolist(),
            "out_mean": y.mean(0).tolist(), "out_std": [s_w] * n1 + [s_W] * (n1 * n1)}


# --------------------------------------------------------------------------- training
def train(kind: str, data_dir, out, config: str = "cpu", overrides: dict | None = None,
          resume: bool = False, max_minutes: float | None = None, seed: int = 0,
          device: str = "cpu", progress: bool = True) -> dict:
    """Train one model and write its checkpoint.

    Parameters
    ----------
    kind : {"deeponet", "gain-operator"}
    data_dir : str or Path
        A ``pide dataset`` directory of the matching kind (trajectories / gains).
    out : str or Path
        Checkpoint to write; ``OUT.state.pt`` holds the resumable state.
    config : {"cpu", "paper"}
        Named configuration (:data:`CONFIGS`).
    overrides : dict, optional
        Fields of the configuration to replace (``epochs``, ``batch_size``, ``lr``, ...).
    resume : bool
        Continue from ``OUT.state.pt``.
    max_minutes : float, optional
        Stop after the epoch during which this wall time is exceeded.
    seed : int
        Seed of initialisation and shuffling.
    device : str
        Torch device.

    Returns
    -------
    dict
        The checkpoint written (without the state_dict printed).
    """
    import torch
    from tqdm import tqdm

    from controller.learned import FORMAT
    from controller.nets import build_model, count_parameters
    from training.dataset import _code_version, dataset_hash, load_meta, load_split

    if kind not in CONFIGS:
        raise ValueError(f"unknown model {kind!r}; choose one of {sorted(CONFIGS)}")
    cfg = copy.deepcopy(CONFIGS[kind][config])
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    cfg.update({"config": config, "seed": seed, "device": device})
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    data_dir, out = Path(data_dir), Path(out)
    meta = load_meta(data_dir)
    want = "trajectories" if kind == "deeponet" else "gains"
    if meta["kind"] != want:
        raise ValueError(f"{data_dir} is a {meta['kind']} data set; --model {kind} needs a {want} data set "
                         f"(`pide dataset{' --gains' if want == 'gains' else ''}`)")
    n = int(meta["grid"]["n"])
    tr = _Arrays(kind, load_split(data_dir, "train"))
    va = _Arrays(kind, load_split(data_dir, "val"))
    model_args = {"n": n, **cfg["model_args"]}
    torch.manual_seed(seed)
    model = build_model(kind, model_args)
    norm = _normalization(kind, tr, model)
    model.set_normalization(**norm)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"], weight_decay=cfg["weight_decay"])
    per_epoch = min(tr.size, int(cfg.get("samples_per_epoch") or tr.size))
    steps_per_epoch = math.ceil(per_epoch / cfg["batch_size"])
    total = cfg["epochs"] * steps_per_epoch
    if cfg["schedule"] == "onecycle":
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg["lr"], total_steps=total, pct_start=0.15)
    else:
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda k: 0.5 * (1 + math.cos(math.pi * min(k, total) / total)))
    gen = torch.Generator().manual_seed(seed)
    state_path = out.with_name(out.name + ".state.pt")
    history: list[dict] = []
    start_epoch, best, best_state, spent = 0, math.inf, None, 0.0
    if resume and state_path.is_file():
        st = torch.load(state_path, map_location=device, weights_only=False)
        if st["config"] != cfg or st["dataset_hash"] != meta["hash"]:
            raise ValueError(f"{state_path}: saved with another configuration or data set; "
                             "delete it or drop --resume")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        gen.set_state(st["generator"])
        start_epoch, history, best, best_state, spent = (st["epoch"], st["history"], st["best"],
                                                         st["best_state"], st["seconds"])
    if kind == "deeponet":
        def prepare(inp, y):
            z, m = model.scaled_input(inp)
            return z, y / m

        def loss_fn(pred_norm, y, cls):
            return torch.nn.functional.smooth_l1_loss(pred_norm, (y - model.out_mean) / model.out_std,
                                                      beta=cfg["beta"])
    else:
        def prepare(inp, y):
            return inp, y

        def loss_fn(pred_norm, y, cls):
            return torch.mean((pred_norm - (y - model.out_mean) / model.out_std) ** 2)

    def evaluate_loss(arr: _Arrays) -> float:
        model.eval()
        tot, cnt = 0.0, 0
        with torch.no_grad():
            for i0 in range(0, arr.size, 4096):
                idx = torch.arange(i0, min(i0 + 4096, arr.size))
                z, y = prepare(arr.inputs(idx).to(device), arr.y[idx].to(device))
                tot += float(loss_fn(model.forward_normalized(z), y, arr.cls[idx].to(device))) * idx.numel()
                cnt += idx.numel()
        return tot / cnt

    t_start = time.perf_counter() - spent
    bar = tqdm(range(start_epoch, cfg["epochs"]), desc=f"train {kind}", unit="epoch", disable=not progress,
               initial=start_epoch, total=cfg["epochs"])
    stopped_early = False
    for epoch in bar:
        model.train()
        perm = torch.randperm(tr.size, generator=gen)[:per_epoch]
        run_loss, seen = 0.0, 0
        inner = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}", unit="batch", leave=False,
                     disable=not progress or kind != "deeponet")
        for b in inner:
            idx = perm[b * cfg["batch_size"]:(b + 1) * cfg["batch_size"]]
            z, y = prepare(tr.inputs(idx).to(device), tr.y[idx].to(device))
            loss = loss_fn(model.forward_normalized(z), y, tr.cls[idx].to(device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            run_loss += float(loss.detach()) * idx.numel()
            seen += idx.numel()
            if b % 20 == 0:
                inner.set_postfix(loss=f"{run_loss / seen:.3e}")
        val = evaluate_loss(va)
        rec = {"epoch": epoch + 1, "train_loss": run_loss / seen, "val_loss": val,
               "lr": float(opt.param_groups[0]["lr"]), "seconds": round(time.perf_counter() - t_start, 1)}
        history.append(rec)
        if val < best:
            best, best_state = val, {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        bar.set_postfix(train=f"{rec['train_loss']:.3e}", val=f"{val:.3e}")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "generator": gen.get_state(), "epoch": epoch + 1, "history": history, "best": best,
                    "best_state": best_state, "seconds": time.perf_counter() - t_start, "config": cfg,
                    "dataset_hash": meta["hash"]}, state_path)
        if max_minutes is not None and time.perf_counter() - t_start > 60 * max_minutes and epoch + 1 < cfg["epochs"]:
            stopped_early = True
            break
    model.load_state_dict(best_state)
    model.cpu().eval()
    seconds = time.perf_counter() - t_start
    metrics = {"best_val_loss": best, "final_train_loss": history[-1]["train_loss"],
               "epochs_run": history[-1]["epoch"], "stopped_early": stopped_early,
               "train_seconds": round(seconds, 1), "parameters": count_parameters(model),
               "train_samples": tr.size, "val_samples": va.size}
    metrics.update(_val_metrics(kind, model, va))
    ck = {
        "format": FORMAT, "model": kind, "model_args": model_args,
        "state_dict": {k: v.cpu() for k, v in model.state_dict().items()},
        "normalization": norm, "grid": meta["grid"], "plant": meta["plant"],
        "training": cfg, "dataset": {"path": str(data_dir), "hash": meta["hash"], "counts": meta["counts"],
                                     "generation": meta["generation"]},
        "code": {**_code_version(), "torch": torch.__version__}, "metrics": metrics, "history": history,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(ck, out)
    return ck


def _val_metrics(kind: str, model, va: _Arrays) -> dict:
    """Relative errors on the validation split (definitions as in ``pide evaluate``)."""
    import torch

    with torch.no_grad():
        preds = []
        for i0 in range(0, va.size, 4096):
            idx = torch.arange(i0, min(i0 + 4096, va.size))
            preds.append(model(va.inputs(idx)))
        pred = torch.cat(preds).double().numpy()
    y = va.y.double().numpy()
    if kind == "deeponet":
        from training.evaluate import relative_errors

        r = relative_errors(pred, y, va.traj.numpy())
        return {"val_" + k: v for k, v in r.items()}
    rel = np.linalg.norm(pred - y, axis=1) / np.linalg.norm(y, axis=1)
    return {"val_gain_rel_median": float(np.median(rel)), "val_gain_rel_p95": float(np.percentile(rel, 95))}


# --------------------------------------------------------------------------- CLI
def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``pide train``."""
    parser.add_argument("--model", required=True, choices=sorted(CONFIGS), help="which network")
    parser.add_argument("--data", required=True, type=Path, help="data set directory (pide dataset)")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint to write, e.g. models/deeponet.pt")
    parser.add_argument("--config", default="cpu", choices=["cpu", "paper"], help="named configuration")
    parser.add_argument("--epochs", type=int, help="override the number of epochs")
    parser.add_argument("--batch-size", type=int, help="override the batch size")
    parser.add_argument("--lr", type=float, help="override the peak learning rate")
    parser.add_argument("--samples-per-epoch", type=int,
                        help="random training samples drawn per epoch (default: all, or the config's)")
    parser.add_argument("--threads", type=int, help="torch CPU threads (0: torch default)")
    parser.add_argument("--device", default="cpu", help="torch device (cuda for --config paper)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", action="store_true", help="continue from OUT.state.pt")
    parser.add_argument("--max-minutes", type=float, help="stop after the epoch that passes this wall time")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Train and print the final metrics as JSON."""
    ck = train(args.model, args.data, args.out, config=args.config,
               overrides={"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr,
                          "threads": args.threads, "samples_per_epoch": args.samples_per_epoch},
               resume=args.resume, max_minutes=args.max_minutes, seed=args.seed, device=args.device,
               progress=not args.quiet)
    print(json.dumps({"checkpoint": str(args.out), **ck["metrics"]}, indent=1))
    return 0
