"""Training of the state-input operators (``deeponet``, ``fno``) on an operator data set.

``pide train --model deeponet --data data/op --out runs/dn/deeponet.safetensors [--noisy]``

What the network learns from (each switchable in the configuration, for the ablation):

- batches made on the fly (:mod:`training.sampler`): states of several plants, perturbed and
  synthetic states, a random sign, each labelled with the exact ``U`` of its delay;
- ``grad_weight > 0``: supervision of the input gradient. The exact ``U`` is linear in the
  state with the gains as its gradient, so the network's gradient with respect to the
  (state-scaled) ``u`` and ``x`` channels is fitted to ``(W_u, w_x)`` too (double
  backpropagation): 462 numbers per sample instead of one;
- ``state_scaling="rms"`` (model argument): degree-1 homogeneity, the network sees each state
  scaled to unit RMS size and its output is scaled back.

Loss: ``mean (N - U/m)^2 / s^2 + grad_weight mean sum (dN - g)^2 / s^2`` with ``N`` the
network's control of the scaled state, ``m`` the state's RMS size, ``s`` the output scale and
``g`` the gains. Adam with linear warm-up and cosine decay. With ``minutes`` in the
configuration the number of steps is set from the measured speed so that the run fits that
wall time (re-estimated at every evaluation, so a busy machine shortens the run instead of
overrunning it); with ``steps`` it is fixed (and a resumed run is the same run). Every
``eval_every`` steps: the per-trajectory relative error of ``U`` along exact closed loops of
validation pairs on the three plant variants (the selection metric is its 95th percentile);
the best model is the one written.
"""

from __future__ import annotations

import copy
import math
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from training.sampler import BatchSampler, SamplerConfig

#: named configurations of the operator trainer; command-line options override single fields
CONFIGS = {
    "deeponet": {
        "cpu": {"minutes": 40.0, "steps": None, "batch_size": 512, "lr": 1e-3, "warmup": 300,
                "grad_weight": 1.0, "threads": 2, "eval_every": 500, "min_lr_frac": 0.02,
                "model_args": {"state_scaling": "rms"}, "sampler": {}},
    },
    "fno": {
        # the Fourier layers are memory-bound on a CPU (about 10x the DeepONet's time per sample here), so
        # the FNO trains without the gradient term (2.5x per step) on smaller batches to see more of them
        "cpu": {"minutes": 30.0, "steps": None, "batch_size": 128, "lr": 2e-3, "warmup": 200,
                "grad_weight": 0.0, "threads": 2, "eval_every": 500, "min_lr_frac": 0.02,
                "model_args": {"width": 16, "modes": 6, "layers": 4, "head": 32, "state_scaling": "rms"},
                "sampler": {}},
    },
}
#: the delay noise of the noisy-delay models (DN_d, FN_d), seconds, and the fraction of noisy rows
NOISY_SAMPLER = {"noisy_frac": 0.75, "noise_sigma": 0.05}


# --------------------------------------------------------------------------- inputs
def stack_input(tau, x, u):
    """Network input ``[u, tau tiled, x tiled]`` (torch, shape (B, 3, n+1, n+1)) from float32 arrays."""
    import torch

    u = torch.from_numpy(np.ascontiguousarray(u, np.float32))
    t = torch.from_numpy(np.ascontiguousarray(tau, np.float32))[:, :, None].expand(u.shape)
    xx = torch.from_numpy(np.ascontiguousarray(x, np.float32))[:, :, None].expand(u.shape)
    return torch.stack([u, t, xx], dim=1)


# --------------------------------------------------------------------------- validation loops
def validation_loops(data, split: str = "val", per_class: int = 12, variants=None, T: float = 15.0,
                     strides=(3, 15), cache_dir=None) -> dict:
    """States and exact ``U`` along exact closed loops of ``per_class`` pairs of each class of ``split``.

    Returns
    -------
    dict of ndarray
        ``tau (N, n+1)``, ``x (N, n+1)``, ``u (N, n+1, n+1)``, ``U (N,)``, ``traj (N,)`` (one id per
        loop), ``variant (N,)`` (index into ``variants``), ``row (N,)`` (the pair). Cached as
        ``{split}_loops_*.npz`` in ``cache_dir``. ``per_class=None``: every pair of the split.
    """
    from controller.backends.exact import ExactBackend
    from plant_sim.closed_loop import simulate
    from training.dataset import scenario_for_pair
    from training.plants import PlantVariant, make_variant_plant

    variants = [v.value for v in PlantVariant] if variants is None else list(variants)
    key = f"{split}_loops_{per_class}_{'-'.join(variants)}_{T:g}_{strides[0]}-{strides[1]}.npz"
    if cache_dir is not None and (Path(cache_dir) / key).is_file():
        with np.load(Path(cache_dir) / key) as z:
            return {k: z[k] for k in z.files}
    meta = data.meta
    rows = data.pairs(split)
    chosen = [r for c in (1, 2) for r in rows[data.cls[rows] == c][:per_class]]
    out = {k: [] for k in ("tau", "x", "u", "U", "traj", "variant", "row")}
    tid = 0
    for row in chosen:
        p = meta["pairs"][row]
        sc0 = scenario_for_pair(meta["generation"]["seed"], p["class"], p["k"], n=data.n, T=T)
        stride = strides[0] if p["class"] == 1 else strides[1]
        for vi, v in enumerate(variants):
            sc, plant = make_variant_plant(sc0, v)
            tr = simulate(sc, ExactBackend(n=data.n, cache_size=1), plant=plant, keep_u=True)
            k = np.arange(0, tr.U.size, stride)
            out["tau"].append(np.repeat(data.tau[row][None], k.size, axis=0))
            out["x"].append(tr.x[k])
            out["u"].append(tr.u[k])
            out["U"].append(tr.U[k])
            out["traj"].append(np.full(k.size, tid))
            out["variant"].append(np.full(k.size, vi))
            out["row"].append(np.full(k.size, row))
            tid += 1
    res = {k: np.concatenate(v) for k, v in out.items()}
    for k in ("tau", "x", "u"):
        res[k] = res[k].astype(np.float32)
    if cache_dir is not None:
        np.savez(Path(cache_dir) / key, **res)
    return res


def predict(model, tau, x, u, batch: int = 4096) -> np.ndarray:
    """Physical ``U`` of a torch model on arrays of states, shape (N,)."""
    import torch

    out = np.empty(len(x))
    with torch.inference_mode():
        for i0 in range(0, len(x), batch):
            sl = slice(i0, i0 + batch)
            out[sl] = model(stack_input(tau[sl], x[sl], u[sl])).double().numpy()
    return out


def trajectory_errors(pred, U, traj) -> np.ndarray:
    """Per-trajectory relative error ``||U_hat - U||_2 / ||U||_2``, one value per trajectory id."""
    ids, inv = np.unique(traj, return_inverse=True)
    err2 = np.bincount(inv, weights=(pred - U) ** 2)
    sq = np.bincount(inv, weights=U * U)
    return np.sqrt(err2 / np.maximum(sq, 1e-300))


# --------------------------------------------------------------------------- training
def _normalization(model, sampler: BatchSampler, batches: int = 16, size: int = 2048) -> dict:
    """Input channel mean/std (after state scaling) and output mean/std of ``U/m`` from sampled batches."""
    import torch

    zs, ys = [], []
    with torch.no_grad():
        for b in range(batches):
            bt = sampler.batch(10 ** 9 + b, size)   # steps no run reaches
            z, m = model.scaled_input(stack_input(bt.tau, bt.x, bt.u))
            zs.append(z.double())
            ys.append(torch.from_numpy(bt.U).double() / m.double())
    z = torch.cat(zs)
    y = torch.cat(ys)
    return {"in_mean": z.mean(dim=(0, 2, 3)).tolist(), "in_std": z.std(dim=(0, 2, 3)).tolist(),
            "out_mean": 0.0, "out_std": float(y.std())}


def _lr(cfg: dict, step: int, total: int) -> float:
    if step < cfg["warmup"]:
        return cfg["lr"] * (step + 1) / cfg["warmup"]
    p = min(1.0, (step - cfg["warmup"]) / max(1, total - cfg["warmup"]))
    lo = cfg["min_lr_frac"]
    return cfg["lr"] * (lo + (1 - lo) * 0.5 * (1 + math.cos(math.pi * p)))


def train_operator(kind: str, data_dir, out, config: str = "cpu", overrides: dict | None = None,
                   noisy: bool = False, resume: bool = False, max_minutes: float | None = None,
                   seed: int = 0, progress: bool = True, val_per_class: int = 12) -> dict:
    """Train a ``deeponet`` or ``fno`` and write its checkpoint (module docstring).

    Parameters
    ----------
    kind : {"deeponet", "fno"}
    data_dir : str or Path
        An operator data set (``pide dataset --operator``).
    out : str or Path
        Checkpoint to write (``.safetensors``); ``OUT.state.safetensors`` holds the resume state.
    config : str
        Named configuration (:data:`CONFIGS`).
    overrides : dict, optional
        Fields to replace; ``sampler`` and ``model_args`` are merged key by key.
    noisy : bool
        Train with noisy delay inputs (:data:`NOISY_SAMPLER`): the paper's DN_d / FN_d.
    resume : bool
        Continue from the resume file.
    max_minutes : float, optional
        Hard stop (after the step that passes it).
    seed : int
        Seed of the initialisation and of the batches.
    val_per_class : int
        Validation pairs per class for the model selection.

    Returns
    -------
    dict
        ``{"path", "meta"}`` of the checkpoint written.
    """
    import torch
    from tqdm import tqdm

    from controller.learned import PROBE_SEED, Envelope, probe_inputs
    from controller.nets import build_model, count_parameters
    from training.dataset import _code_version
    from training.operator_data import load_operator_data
    from training.state_io import load_resume, save_resume, write_model_checkpoint

    if kind not in CONFIGS:
        raise ValueError(f"unknown operator model {kind!r}; choose one of {sorted(CONFIGS)}")
    cfg = copy.deepcopy(CONFIGS[kind][config])
    for k, v in (overrides or {}).items():
        if v is None:
            continue
        if k in ("sampler", "model_args"):
            cfg[k] = {**cfg[k], **v}
        else:
            cfg[k] = v
    if noisy:
        cfg["sampler"] = {**NOISY_SAMPLER, **cfg["sampler"]}
    cfg.update({"config": config, "seed": seed, "noisy": bool(noisy)})
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    data_dir, out = Path(data_dir), Path(out)
    data = load_operator_data(data_dir)
    scfg = SamplerConfig.from_dict(cfg["sampler"])
    sampler = BatchSampler(data, scfg, split="train", seed=seed)
    val = validation_loops(data, "val", per_class=val_per_class, T=float(data.meta["generation"]["T"]),
                           cache_dir=data_dir)
    model_args = {"n": data.n, **cfg["model_args"]}
    torch.manual_seed(seed)
    model = build_model(kind, model_args)
    norm = _normalization(model, sampler)
    model.set_normalization(**norm)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    out.parent.mkdir(parents=True, exist_ok=True)
    state_path = out.with_name(out.name + ".state.safetensors")
    history: list[dict] = []
    step, best, best_state, spent = 0, math.inf, None, 0.0
    total = int(cfg["steps"]) if cfg.get("steps") else None
    if resume and state_path.is_file():
        info, best_state = load_resume(state_path, model, opt)
        if info["config"] != cfg or info["dataset_hash"] != data.hash:
            raise ValueError(f"{state_path}: saved with another configuration or data set; delete it or drop --resume")
        step, history, best, spent, total = info["step"], info["history"], info["best"], info["seconds"], info["total"]
        run_v, run_g, seen = info["running"]
    gw = float(cfg["grad_weight"])
    out_std = float(model.out_std)
    B = int(cfg["batch_size"])

    def loss_on(bt):
        inp = stack_input(bt.tau, bt.x, bt.u)
        z, m = model.scaled_input(inp)
        z = z.detach().requires_grad_(gw > 0)
        pred = model.predict_normalized(z)
        target = (torch.from_numpy(bt.U) / m - model.out_mean) / out_std
        loss_v = torch.mean((pred - target) ** 2)
        if gw <= 0:
            return loss_v, loss_v.detach(), torch.zeros(())
        (g,) = torch.autograd.grad(pred.sum(), z, create_graph=True)
        gu = g[:, 0] * out_std
        gx = g[:, 2].sum(dim=2) * out_std
        err = ((gu - torch.from_numpy(bt.W_u)) ** 2).sum(dim=(1, 2)) + ((gx - torch.from_numpy(bt.w_x)) ** 2).sum(dim=1)
        loss_g = err.mean() / out_std ** 2
        return loss_v + gw * loss_g, loss_v.detach(), loss_g.detach()

    def evaluate_val() -> dict:
        model.eval()
        pred = predict(model, val["tau"], val["x"], val["u"])
        model.train()
        e = trajectory_errors(pred, val["U"], val["traj"])
        return {"val_traj_median": float(np.median(e)), "val_traj_p95": float(np.percentile(e, 95)),
                "val_traj_max": float(e.max())}

    pool = ThreadPoolExecutor(1)
    t_start = time.perf_counter() - spent
    budget_s = 60.0 * float(cfg["minutes"]) if cfg.get("minutes") and not cfg.get("steps") else None
    if total is None:
        total = 10 ** 9 if budget_s else 1000
    bar = tqdm(total=total, initial=step, desc=f"train {kind}{' (noisy)' if noisy else ''}", unit="step",
               disable=not progress)
    nxt = pool.submit(sampler.batch, step, B)
    if not (resume and state_path.is_file()):
        run_v = run_g = 0.0
        seen = 0
    t_mark, step_mark = time.perf_counter(), step
    eval_cost = 0.0
    stopped_early = False
    model.train()
    while step < total:
        bt = nxt.result()
        nxt = pool.submit(sampler.batch, step + 1, B)
        for gr in opt.param_groups:
            gr["lr"] = _lr(cfg, step, total)
        loss, lv, lg = loss_on(bt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        run_v += float(lv)
        run_g += float(lg)
        seen += 1
        bar.update(1)
        elapsed = time.perf_counter() - t_start
        if budget_s and step >= 50 and step % 50 == 0:
            # refit the schedule to the wall-time budget from the recent speed (a shared machine's load varies)
            now = time.perf_counter()
            per = (now - t_mark) / max(1, step - step_mark)
            t_mark, step_mark = now, step
            left = budget_s - elapsed - eval_cost
            total = max(step + 1, step + int(left / per)) if left > 0 else step
            bar.total = total
        if step % cfg["eval_every"] == 0 or step >= total:
            t_eval = time.perf_counter()
            rec = {"step": step, "loss_value": run_v / seen, "loss_grad": run_g / seen,
                   "lr": opt.param_groups[0]["lr"], "seconds": round(elapsed, 1), **evaluate_val()}
            history.append(rec)
            run_v = run_g = 0.0
            seen = 0
            if np.isfinite(rec["val_traj_p95"]) and rec["val_traj_p95"] < best:
                best = rec["val_traj_p95"]
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            bar.set_postfix(loss=f"{rec['loss_value']:.2e}", grad=f"{rec['loss_grad']:.2e}",
                            val_p95=f"{rec['val_traj_p95']:.2%}")
            eval_cost = time.perf_counter() - t_eval
            t_mark = time.perf_counter()
            step_mark = step
            save_resume(state_path, model, opt, best_state,
                        {"step": step, "history": history, "best": best, "seconds": elapsed, "total": total,
                         "config": cfg, "dataset_hash": data.hash, "running": [0.0, 0.0, 0]})
        if max_minutes is not None and elapsed > 60 * max_minutes and step < total:
            stopped_early = True
            save_resume(state_path, model, opt, best_state,
                        {"step": step, "history": history, "best": best, "seconds": elapsed, "total": total,
                         "config": cfg, "dataset_hash": data.hash, "running": [run_v, run_g, seen]})
            break
    bar.close()
    pool.shutdown(wait=True)
    if best_state is None:
        best_state = model.state_dict()
    model.load_state_dict(best_state)
    model.eval()
    seconds = time.perf_counter() - t_start
    final = evaluate_val()
    train_rows = data.pairs("train")
    taus_seen = data.tau[train_rows]
    if noisy:
        from controller.delay_rules import sanitize_tau_batch

        rng = np.random.default_rng([seed, 4242])
        noisy_taus = [sanitize_tau_batch(taus_seen + rng.normal(0.0, scfg.noise_sigma, taus_seen.shape))
                      for _ in range(4)]
        taus_seen = np.concatenate([taus_seen, *noisy_taus])
    env = Envelope.of_delays(taus_seen, data.w_x[train_rows], data.W_u[train_rows],
                             noise_sigma=scfg.noise_sigma if noisy else 0.0)
    probes = probe_inputs(data.n)
    with torch.inference_mode():
        probe_U = model(torch.from_numpy(probes)).double().numpy().tolist()
    metrics = {**final, "best_val_traj_p95": best, "steps": step, "stopped_early": stopped_early,
               "train_seconds": round(seconds, 1), "parameters": count_parameters(model)}
    meta = {
        "model": kind, "model_args": model_args, "normalization": norm, "grid": data.meta["grid"],
        "plant": data.meta["plant"], "envelope": env.to_dict(), "training": cfg,
        "dataset": {"path": str(data_dir), "hash": data.hash, "counts": data.meta["counts"],
                    "generation": data.meta["generation"], "states": data.meta["states"]},
        "code": {**_code_version(), "torch": torch.__version__}, "metrics": metrics, "history": history,
        "probes": {"seed": PROBE_SEED, "count": len(probes), "U": probe_U},
        "noisy_delay": bool(noisy),
    }
    write_model_checkpoint(out, model, meta)
    return {"path": str(out), "meta": meta}
