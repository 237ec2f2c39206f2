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
``g`` the gains. Adam with linear warm-up and cosine decay (:func:`training.loop.lr`), in the one
training loop (:func:`training.loop.run_loop`). With ``minutes`` in the
configuration the number of steps is set from the measured speed so that the run fits that
wall time (re-estimated every 50 steps, so a busy machine shortens the run instead of
overrunning it); with ``steps`` it is fixed (and a resumed run is the same run). Every
``eval_every`` steps: the per-trajectory relative error of ``U`` along exact closed loops of
validation pairs on the three plant variants (the selection metric is its 95th percentile);
the best model is the one written.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from controller.input_layout import Channel, pack
from training.sampler import BatchSampler, SamplerConfig

__all__ = ["CONFIGS", "NOISY_SAMPLER", "stack_input", "validation_loops", "predict", "trajectory_errors",
           "train_operator"]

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
    """The network input of B states as a torch tensor, shape (B, 3, n+1, n+1), float32.

    :func:`controller.input_layout.pack` (the layout every runtime uses) of ``tau`` [s], ``x`` (B, n+1)
    and ``u`` (B, n+1, n+1).
    """
    import torch

    return torch.from_numpy(pack(tau, x, u))


# --------------------------------------------------------------------------- validation loops
def validation_loops(data, split: str = "val", per_class: int = 12, variants=None, T: float = 15.0,
                     strides=(3, 15), cache_dir=None) -> dict:
    """States and exact ``U`` along exact closed loops of ``per_class`` pairs of each class of ``split``.

    Parameters
    ----------
    data : training.operator_data.OperatorData
        The data set whose pairs are run.
    split : str
        Which split's pairs.
    per_class : int or None
        Pairs per class (None: every pair of the split).
    variants : sequence of str, optional
        Plant variants (default :data:`training.plants.TRAINING_VARIANTS`).
    T : float
        Horizon of each loop [time units].
    strides : tuple of int
        Keep every ``strides[c-1]``-th control step of a ``D{c}`` loop at the pair's own control period; a
        variant with a shorter period keeps the same sample times (the stride scaled by the period ratio).
    cache_dir : path, optional
        Where the result is cached as ``{split}_loops_*.npz``.

    Returns
    -------
    dict of ndarray
        ``tau (N, n+1)``, ``x (N, n+1)``, ``u (N, n+1, n+1)``, ``U (N,)``, ``traj (N,)`` (one id per
        loop), ``variant (N,)`` (index into ``variants``), ``row (N,)`` (the pair). ``U`` is the exact law
        the loop ran under: on a plant that publishes an outlet history, the history law, and ``u`` the
        history read on the grid at the lags of the pair's delay (:func:`pide.delay_state.as_grid`, the
        rule a learned backend applies). The histories themselves: ``y (N, Hmax)`` (each row's ``H`` newest
        samples right-aligned, zeros before; all zero on a grid-state plant), ``H (N,)`` (0 on a grid-state
        plant), ``t (N,)`` (the state's time) and ``history_dt (N,)``.
    """
    from controller.backends.exact import ExactBackend
    from pide.delay_state import OutletHistory, as_grid
    from plant_sim.closed_loop import simulate
    from training.pairs import scenario_for_pair
    from training.plants import TRAINING_VARIANTS, make_variant_plant

    variants = [v.value for v in TRAINING_VARIANTS] if variants is None else list(variants)
    key = f"{split}_loops_{per_class}_{'-'.join(variants)}_{T:g}_{strides[0]}-{strides[1]}_y.npz"
    if cache_dir is not None and (Path(cache_dir) / key).is_file():
        with np.load(Path(cache_dir) / key) as z:
            return {k: z[k] for k in z.files}
    meta = data.meta
    rows = data.pairs(split)
    chosen = [r for c in (1, 2) for r in rows[data.cls[rows] == c][:per_class]]
    out: dict[str, list] = {k: [] for k in ("tau", "x", "u", "U", "traj", "variant", "row", "y", "H", "t",
                                            "history_dt")}
    tid = 0
    for row in chosen:
        p = meta["pairs"][row]
        sc0 = scenario_for_pair(meta["generation"]["seed"], p["class"], p["k"], n=data.n, T=T)
        for vi, v in enumerate(variants):
            sc, plant = make_variant_plant(sc0, v)
            stride = (strides[0] if p["class"] == 1 else strides[1]) * round(sc0.control_period / sc.control_period)
            tr = simulate(sc, ExactBackend(n=data.n, cache_size=1), plant=plant, keep_u=True)
            k = np.arange(0, tr.U.size, stride)
            tau = np.repeat(data.tau[row][None], k.size, axis=0)
            if tr.history is not None:
                u = as_grid(OutletHistory(tr.history[k], tr.extra["history_dt"], t=tr.t[k]), tau, data.n)
                y, hdt = tr.history[k], float(tr.extra["history_dt"])
            else:
                u = tr.u[k]
                y, hdt = np.zeros((k.size, 0)), 0.0
            out["y"].append(y)
            out["H"].append(np.full(k.size, y.shape[1]))
            out["t"].append(tr.t[k])
            out["history_dt"].append(np.full(k.size, hdt))
            out["tau"].append(tau)
            out["x"].append(tr.x[k])
            out["u"].append(u)
            out["U"].append(tr.U[k])
            out["traj"].append(np.full(k.size, tid))
            out["variant"].append(np.full(k.size, vi))
            out["row"].append(np.full(k.size, row))
            tid += 1
    hmax = max(y.shape[1] for y in out["y"])
    out["y"] = [np.pad(y, ((0, 0), (hmax - y.shape[1], 0))) for y in out["y"]]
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


class _OperatorObjective:
    """The operator trainer's part of the loop: sampled batches, value (+ gradient) loss, validation loops."""

    score_key = "val_traj_p95"

    def __init__(self, model, sampler: BatchSampler, val: dict, batch_size: int, grad_weight: float):
        self.model, self.sampler, self.val = model, sampler, val
        self.batch_size, self.gw = int(batch_size), float(grad_weight)
        self.out_std = float(model.out_std)

    def batch(self, step: int):
        return self.sampler.batch(step, self.batch_size)

    def loss(self, bt):
        """Module docstring: value loss of the scaled state, plus ``grad_weight`` times the gradient loss."""
        import torch

        model, gw, out_std = self.model, self.gw, self.out_std
        z, m = model.scaled_input(stack_input(bt.tau, bt.x, bt.u))
        z = z.detach().requires_grad_(gw > 0)
        pred = model.predict_normalized(z)
        target = (torch.from_numpy(bt.U) / m - model.out_mean) / out_std
        loss_v = torch.mean((pred - target) ** 2)
        if gw <= 0:
            return loss_v, {"loss_value": float(loss_v.detach()), "loss_grad": 0.0}, 1
        (g,) = torch.autograd.grad(pred.sum(), z, create_graph=True)
        gu = g[:, int(Channel.U)] * out_std
        gx = g[:, int(Channel.X)].sum(dim=2) * out_std              # x is tiled along r: its gradient is the row sum
        err = ((gu - torch.from_numpy(bt.W_u)) ** 2).sum(dim=(1, 2)) + ((gx - torch.from_numpy(bt.w_x)) ** 2).sum(dim=1)
        loss_g = err.mean() / out_std ** 2
        return loss_v + gw * loss_g, {"loss_value": float(loss_v.detach()), "loss_grad": float(loss_g.detach())}, 1

    def validate(self) -> dict:
        """Per-trajectory U error along the validation loops: median, p95, max."""
        self.model.eval()
        pred = predict(self.model, self.val["tau"], self.val["x"], self.val["u"])
        e = trajectory_errors(pred, self.val["U"], self.val["traj"])
        return {"val_traj_median": float(np.median(e)), "val_traj_p95": float(np.percentile(e, 95)),
                "val_traj_max": float(e.max())}

    def record(self, step: int, means: dict, lr: float, seconds: float) -> dict:
        return {"step": step, "loss_value": means["loss_value"], "loss_grad": means["loss_grad"], "lr": lr,
                "seconds": seconds, **self.validate()}

    def describe(self, rec: dict) -> dict:
        return {"loss": f"{rec['loss_value']:.2e}", "grad": f"{rec['loss_grad']:.2e}",
                "val_p95": f"{rec['val_traj_p95']:.2%}"}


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

    from controller.learned import PROBE_SEED, Envelope, probe_inputs
    from controller.nets import build_model, count_parameters
    from training.loop import LoopConfig, StopPoint, lr, run_loop
    from training.operator_data import load_operator_data
    from training.provenance import code_version
    from training.state_io import write_model_checkpoint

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
    budget_s = 60.0 * float(cfg["minutes"]) if cfg.get("minutes") and not cfg.get("steps") else None
    total = int(cfg["steps"]) if cfg.get("steps") else (10 ** 9 if budget_s else 1000)
    loop = LoopConfig(
        total=total, eval_every=int(cfg["eval_every"]),
        schedule=lambda step, planned: lr(step, cfg["lr"], planned, warmup=cfg["warmup"], min_frac=cfg["min_lr_frac"]),
        state_path=out.with_name(out.name + ".state.safetensors"),
        identity={"config": cfg, "dataset_hash": data.hash}, resume=resume, budget_s=budget_s,
        max_minutes=max_minutes, stop_at=StopPoint.STEP, prefetch=True,
        desc=f"train {kind}{' (noisy)' if noisy else ''}", unit="step", progress=progress)
    objective = _OperatorObjective(model, sampler, val, cfg["batch_size"], cfg["grad_weight"])
    result = run_loop(model, opt, objective, loop)
    step, history, best, stopped_early, seconds = (result.step, result.history, result.best, result.stopped_early,
                                                   result.seconds)
    final = objective.validate()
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
        "code": {**code_version(), "torch": torch.__version__}, "metrics": metrics, "history": history,
        "probes": {"seed": PROBE_SEED, "count": len(probes), "U": probe_U},
        "noisy_delay": bool(noisy),
    }
    write_model_checkpoint(out, model, meta)
    return {"path": str(out), "meta": meta}
