"""``pide evaluate``: accuracy and closed-loop evaluation of the learned backends.

``pide evaluate [CHECKPOINT ...] [--data DIR] [--json] [--plots DIR]``
(default: both shipped checkpoints). For each checkpoint:

1. **Held-out error of U** on the test trajectories of a trajectory data set
   (pairs never seen in training), against the exact law's ``U`` stored there:

   - per active sample (the headline figure): ``|U_hat - U| / |U|`` over the
     samples with ``|U| >= 0.1 rms_traj(U)``; the others (the state has
     converged, or ``U`` crosses zero) would divide by ~0;
   - per sample, all samples: ``|U_hat - U| / max(|U|, 0.1 rms_traj(U))``;
   - per trajectory: ``||U_hat - U||_2 / ||U||_2`` over the time series.

2. **Closed loops** against the exact law from the same ``(tau, x0)``: the two
   paper examples (``paper-d1``, ``paper-d2``) and the held-out test pairs of
   both classes, on ``t in [0, T]``: ``||x(T)|| / ||x0||`` (L2 on [0, 1]), the
   paper's state error ``e(t) = (sum_i ds |x(s_i,t) - x_NO(s_i,t)|^2)^{1/2}`` (its
   final and largest value), and whether the loop is stabilised.
3. The same with a **noisy delay input**: Gaussian ``sigma = 0.05`` added once
   to the tau samples the controller sees (fixed per case, seeded), for the
   learned backend and for the exact law fed the same noisy samples (the
   exact law gets them through :func:`controller.delay_rules.admissible_tau` when the
   raw samples are not an admissible delay; the learned backends through
   :func:`controller.delay_rules.sanitize_tau`).

Plots like the paper's Fig. 5 (control, ``||x||`` and ``e(t)`` for both examples)
go to ``--plots``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

NOISE_SIGMA = 0.05


# --------------------------------------------------------------------------- metrics
def relative_errors(pred, y, traj) -> dict:
    """Per-sample and per-trajectory relative errors of ``U`` (definitions in the module docstring).

    Parameters
    ----------
    pred, y : ndarray, shape (N,)
        Predicted and exact control.
    traj : ndarray of int, shape (N,)
        Trajectory of each sample.

    Returns
    -------
    dict
        ``sample_median``, ``sample_p95``, ``traj_median``, ``traj_p95``, ``traj_max``,
        ``abs_rmse``.
    """
    pred, y, traj = np.asarray(pred, float), np.asarray(y, float), np.asarray(traj)
    ids, inv = np.unique(traj, return_inverse=True)
    sq = np.bincount(inv, weights=y * y)
    cnt = np.bincount(inv)
    err2 = np.bincount(inv, weights=(pred - y) ** 2)
    rms = np.sqrt(sq / cnt)
    per_sample = np.abs(pred - y) / np.maximum(np.abs(y), 0.1 * rms[inv] + 1e-300)
    per_traj = np.sqrt(err2 / np.maximum(sq, 1e-300))
    active = np.abs(y) >= 0.1 * rms[inv]
    per_active = np.abs(pred - y)[active] / np.abs(y)[active]
    return {"active_median": float(np.median(per_active)), "active_p95": float(np.percentile(per_active, 95)),
            "active_fraction": float(active.mean()),
            "sample_median": float(np.median(per_sample)), "sample_p95": float(np.percentile(per_sample, 95)),
            "traj_median": float(np.median(per_traj)), "traj_p95": float(np.percentile(per_traj, 95)),
            "traj_max": float(per_traj.max()), "abs_rmse": float(np.sqrt(np.mean((pred - y) ** 2))),
            "samples": int(y.size), "trajectories": int(ids.size)}


def state_error(x_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The paper's ``e(t)`` (eq. state_err): ``(sum_i ds |x_ref - x|^2)^{1/2}``, shape (K+1,)."""
    n = x.shape[1] - 1
    return np.sqrt(np.sum((x_ref - x) ** 2, axis=1) / n)


def predict_dataset(backend_kind: str, model_or_backend, data: dict) -> np.ndarray:
    """U of a learned model on every sample of a loaded split, shape (N,)."""
    import torch

    if backend_kind == "deeponet":
        model = model_or_backend
        from controller.delay_rules import sanitize_tau

        tau = np.stack([sanitize_tau(t) for t in data["tau"]]).astype(np.float32)
        out = np.empty(data["U"].shape[0])
        with torch.inference_mode():
            for i0 in range(0, out.size, 4096):
                sl = slice(i0, i0 + 4096)
                u = torch.from_numpy(data["u"][sl])
                t = torch.from_numpy(tau[data["traj"][sl]])[:, :, None].expand(u.shape)
                x = torch.from_numpy(data["x"][sl])[:, :, None].expand(u.shape)
                out[sl] = model(torch.stack([u, t, x], dim=1)).double().numpy()
        return out
    backend = model_or_backend
    out = np.empty(data["U"].shape[0])
    for j in np.unique(data["traj"]):
        sel = data["traj"] == j
        w, Wu = backend.gains(data["tau"][j].astype(np.float64))
        out[sel] = data["x"][sel].astype(np.float64) @ w + data["u"][sel].reshape(sel.sum(), -1) @ Wu.ravel()
    return out


# --------------------------------------------------------------------------- closed loops
def closed_loop_case(sc, backend, exact, noise_seed: int | None = None) -> dict:
    """One closed-loop comparison; with ``noise_seed`` both controllers see the same noisy tau.

    Returns
    -------
    dict
        ``ratio`` (``||x(T)||/||x0||`` of the learned loop), ``ratio_exact``, ``e_final``,
        ``e_max``, plus the time series under ``"series"`` (t, U, U_exact, xnorm, xnorm_exact, e).
    """
    from controller.delay_rules import admissible_tau
    from plant_sim.closed_loop import simulate

    tau = sc.tau_samples()
    obs_l = obs_e = None
    how = "clean"
    if noise_seed is not None:
        rng = np.random.default_rng([noise_seed, 5])
        noisy = tau + rng.normal(0.0, NOISE_SIGMA, tau.size)
        obs_l = noisy
        obs_e, how = admissible_tau(noisy)
    rec = {"noise": how}
    try:
        tr_e = simulate(sc, exact, tau_observed=obs_e)
    except ValueError as exc:
        return {**rec, "error": f"exact: {exc}"}
    try:
        tr_l = simulate(sc, backend, tau_observed=obs_l)
        diverged = False
    except ValueError as exc:         # non-finite U: the loop blew up
        rec["error"] = str(exc)
        diverged = True
    ne = tr_e.x_norm()
    out = {**rec, "ratio_exact": float(ne[-1] / ne[0])}
    if diverged:
        return {**out, "ratio": float("inf"), "e_final": float("inf"), "e_max": float("inf")}
    nl = tr_l.x_norm()
    e = state_error(tr_e.x, tr_l.x)
    out.update({"ratio": float(nl[-1] / nl[0]), "e_final": float(e[-1]), "e_max": float(e.max()),
                "control_us_p50": float(np.median(tr_l.control_s) * 1e6),
                "series": {"t": tr_e.t, "U": tr_l.U, "U_exact": tr_e.U, "xnorm": nl, "xnorm_exact": ne, "e": e}})
    return out


def evaluate(checkpoints, data_dir=None, T: float = 15.0, pairs: int | None = None, plots=None,
             progress: bool = True) -> dict:
    """Run the whole evaluation for each checkpoint; see the module docstring.

    Parameters
    ----------
    checkpoints : list of str or Path or None
        Checkpoint files (None: the shipped defaults of both kinds).
    data_dir : str or Path, optional
        Trajectory data set with the held-out test pairs (default: the DeepONet
        checkpoint's own data set).
    T : float
        Horizon of the closed loops.
    pairs : int, optional
        Use at most this many held-out test pairs per class.
    plots : str or Path, optional
        Directory for the PNG figures.

    Returns
    -------
    dict
        JSON-able results (``models`` -> per-model figures, ``table`` -> markdown).
    """
    from tqdm import tqdm

    from controller.backends import make_backend
    from controller.learned import DEFAULT_CHECKPOINTS, build_from_checkpoint, load_checkpoint
    from training.dataset import load_meta, load_split, scenario_for_pair
    from pide.scenario import load_scenario

    if not checkpoints:
        checkpoints = [DEFAULT_CHECKPOINTS["deeponet"], DEFAULT_CHECKPOINTS["gain-operator"]]
    cks = [load_checkpoint(p) for p in checkpoints]
    if data_dir is None:
        traj_cks = [c for c in cks if c["model"] == "deeponet"]
        if not traj_cks:
            raise ValueError("--data is needed: give a trajectory data set (pide dataset) with test pairs")
        data_dir = traj_cks[0]["dataset"]["path"]
    meta = load_meta(data_dir)
    if meta["kind"] != "trajectories":
        raise ValueError(f"{data_dir}: evaluation needs a trajectory data set, not {meta['kind']!r}")
    test = load_split(data_dir, "test")
    gen = meta["generation"]
    test_pairs = [p for p in meta["pairs"] if p["split"] == "test"]
    if pairs is not None:
        test_pairs = [p for p in test_pairs if p["class"] == 1][:pairs] + \
                     [p for p in test_pairs if p["class"] == 2][:pairs]
    cases = [("paper-d1", None), ("paper-d2", None)] + [(f"test D{p['class']} #{p['k']}", p) for p in test_pairs]
    results: dict = {"data": str(data_dir), "data_hash": meta["hash"], "T": T, "noise_sigma": NOISE_SIGMA,
                     "models": {}}
    t0 = time.perf_counter()
    for ck in cks:
        kind = ck["model"]
        n = int(ck["grid"]["n"])
        backend = make_backend(kind, checkpoint=ck["_path"], n=n)
        model = build_from_checkpoint(ck) if kind == "deeponet" else backend
        pred = predict_dataset(kind, model, test)
        r: dict = {"checkpoint": ck["_path"], "held_out": relative_errors(pred, test["U"], test["traj"]),
                   "training": ck["metrics"], "loops": [], "parameters": ck["metrics"].get("parameters")}
        for d in (1, 2):
            sel = np.isin(test["traj"], [j for j, pid in enumerate(test["pair"])
                                         if meta["pairs"][pid]["class"] == d])
            if sel.any():
                r[f"held_out_D{d}"] = relative_errors(pred[sel], test["U"][sel], test["traj"][sel])
        bar = tqdm(cases, desc=f"closed loops {kind}", unit="case", disable=not progress)
        for ci, (label, p) in enumerate(bar):
            if p is None:
                sc = load_scenario(label, T=T, n=n, scheme=gen.get("scheme", "upwind"))
            else:
                sc = scenario_for_pair(gen["seed"], p["class"], p["k"], n=n, T=T, scheme=gen.get("scheme", "upwind"))
            exact = make_backend("exact", n=n, c=sc.problem.c, f=sc.problem.f)
            for noisy in (False, True):
                res = closed_loop_case(sc, backend, exact, noise_seed=1000 + ci if noisy else None)
                res.update({"case": label, "domain": sc.domain, "noisy": noisy})
                r["loops"].append(res)
        r["summary"] = _summarize(kind, r)
        results["models"][kind] = r
    results["seconds"] = round(time.perf_counter() - t0, 1)
    if plots is not None:
        results["plots"] = make_plots(results, Path(plots))
    results["table"] = format_table(results)
    for r in results["models"].values():
        for loop in r["loops"]:
            loop.pop("series", None)
    return results


def _summarize(kind: str, r: dict) -> dict:
    out = {}
    for noisy in (False, True):
        key = "noisy" if noisy else "clean"
        held = [lp for lp in r["loops"] if lp["noisy"] == noisy and lp["case"].startswith("test")]
        paper = {lp["case"]: lp for lp in r["loops"] if lp["noisy"] == noisy and lp["case"].startswith("paper")}
        ratios = np.array([lp.get("ratio", np.inf) for lp in held])
        ex = np.array([lp.get("ratio_exact", np.nan) for lp in held])
        s = {"held_out_pairs": len(held),
             "stabilized_5pct": int(np.sum(ratios <= 0.05)),
             "below_1pct": int(np.sum(ratios <= 0.01)),
             "within_10x_exact": int(np.sum(ratios <= 10 * np.maximum(ex, 1e-300))),
             # the same, counting a loop below 1e-6 ||x0|| as converged (10x of 1e-12 is round-off)
             "within_10x_exact_or_1e-6": int(np.sum(ratios <= np.maximum(10 * ex, 1e-6))),
             "below_1pct_or_exact": int(np.sum(ratios <= np.maximum(1e-2, ex))),
             "worst_ratio": float(np.max(ratios)) if ratios.size else None,
             "worst_ratio_exact": float(np.nanmax(ex)) if ex.size else None}
        for name, lp in paper.items():
            s[name] = {k: lp.get(k) for k in ("ratio", "ratio_exact", "e_final", "e_max", "noise")}
        out[key] = s
    h = r["held_out"]
    if kind == "deeponet":
        c = out["clean"]
        out["targets"] = {
            "U error median <= 2%": h["active_median"] <= 0.02, "U error p95 <= 5%": h["active_p95"] <= 0.05,
            "every held-out pair ||x(T)|| <= 0.05 ||x0||": c["stabilized_5pct"] == c["held_out_pairs"],
            "paper examples e(T) <= 0.02": all((c[p]["e_final"] or np.inf) <= 0.02 for p in ("paper-d1", "paper-d2")),
        }
    else:
        c = out["clean"]
        out["targets"] = {
            "U error median <= 0.5%": h["active_median"] <= 0.005, "U error p95 <= 1%": h["active_p95"] <= 0.01,
            "every held-out loop within 10x exact": c["within_10x_exact"] == c["held_out_pairs"],
            "every held-out loop ||x(T)|| <= 1e-2 ||x0||": c["below_1pct"] == c["held_out_pairs"],
        }
    return out


def format_table(results: dict) -> str:
    """Markdown tables of the held-out errors and the closed loops."""
    lines = ["| model | params | class | U err, active samples: median | p95 | all samples (floored): median | p95 "
             "| per trajectory: median | p95 | max |",
             "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for kind, r in results["models"].items():
        for key, cls in (("held_out", "all"), ("held_out_D1", "D1"), ("held_out_D2", "D2")):
            h = r.get(key)
            if h is None:
                continue
            lines.append(f"| {kind} | {r.get('parameters') or ''} | {cls} | {h['active_median']:.2%} | "
                         f"{h['active_p95']:.2%} | {h['sample_median']:.2%} | {h['sample_p95']:.2%} | "
                         f"{h['traj_median']:.2%} | {h['traj_p95']:.2%} | {h['traj_max']:.2%} |")
    lines += ["", "| model | delay input | case | ‖x(T)‖/‖x0‖ learned | exact (same τ input) | e(T) | max e |",
              "| --- | --- | --- | ---: | ---: | ---: | ---: |"]
    for kind, r in results["models"].items():
        for noisy in (False, True):
            for lp in r["loops"]:
                if lp["noisy"] != noisy or not lp["case"].startswith("paper"):
                    continue
                lines.append(f"| {kind} | {'noisy σ=0.05' if noisy else 'clean'} | {lp['case']} | "
                             f"{_g(lp.get('ratio'))} | {_g(lp.get('ratio_exact'))} | {_g(lp.get('e_final'))} | "
                             f"{_g(lp.get('e_max'))} |")
            s = r["summary"]["noisy" if noisy else "clean"]
            lines.append(f"| {kind} | {'noisy σ=0.05' if noisy else 'clean'} | {s['held_out_pairs']} held-out pairs: "
                         f"{s['stabilized_5pct']} ≤5%, {s['below_1pct']} ≤1% ({s['below_1pct_or_exact']} ≤ max(1%, exact)), "
                         f"{s['within_10x_exact']} within 10× exact ({s['within_10x_exact_or_1e-6']} counting < 1e-6 as "
                         f"converged) | "
                         f"worst {_g(s['worst_ratio'])} | worst {_g(s['worst_ratio_exact'])} | | |")
    lines += ["", "| model | target | met |", "| --- | --- | --- |"]
    for kind, r in results["models"].items():
        for name, ok in r["summary"]["targets"].items():
            lines.append(f"| {kind} | {name} | {'yes' if ok else 'no'} |")
    return "\n".join(lines)


def _g(v) -> str:
    if v is None:
        return "—"
    if not np.isfinite(v):
        return "diverged"
    return f"{v:.3g}"


def make_plots(results: dict, out: Path) -> list[str]:
    """PNG figures like the paper's Fig. 5: U(t), ||x(t)|| and e(t) for both paper examples."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    files = []
    for kind, r in results["models"].items():
        fig, axes = plt.subplots(3, 2, figsize=(10, 8), sharex="col")
        for col, case in enumerate(("paper-d1", "paper-d2")):
            runs = {lp["noisy"]: lp for lp in r["loops"] if lp["case"] == case and "series" in lp}
            if False not in runs:
                continue
            s0 = runs[False]["series"]
            ax = axes[0, col]
            ax.plot(s0["t"][:-1], s0["U_exact"], "k-", lw=1.2, label="exact")
            ax.plot(s0["t"][:-1], s0["U"], "C0--", lw=1.0, label=kind)
            if True in runs:
                ax.plot(s0["t"][:-1], runs[True]["series"]["U"], "C3:", lw=1.0, label=f"{kind}, noisy τ")
            ax.set_ylabel("U(t)")
            ax.set_title(f"{case}")
            ax.legend(fontsize=8)
            ax = axes[1, col]
            ax.semilogy(s0["t"], s0["xnorm_exact"], "k-", lw=1.2, label="exact")
            ax.semilogy(s0["t"], s0["xnorm"], "C0--", lw=1.0, label=kind)
            if True in runs:
                ax.semilogy(s0["t"], runs[True]["series"]["xnorm"], "C3:", lw=1.0, label=f"{kind}, noisy τ")
            ax.set_ylabel("‖x(t)‖")
            ax = axes[2, col]
            ax.semilogy(s0["t"], np.maximum(s0["e"], 1e-16), "C0-", lw=1.0, label="e(t)")
            if True in runs:
                ax.semilogy(s0["t"], np.maximum(runs[True]["series"]["e"], 1e-16), "C3:", lw=1.0,
                            label="e(t), both noisy τ")
            ax.set_ylabel("e(t)")
            ax.set_xlabel("t")
            ax.legend(fontsize=8)
        fig.suptitle(f"{kind} vs exact law (plant: {results.get('scheme', 'upwind')}, n = 20)")
        fig.tight_layout()
        path = out / f"fig5_{kind}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(str(path))
    return files


# --------------------------------------------------------------------------- CLI
def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``pide evaluate``."""
    parser.add_argument("checkpoints", nargs="*", type=Path,
                        help="checkpoints to evaluate (default: both shipped ones)")
    parser.add_argument("--data", type=Path, help="trajectory data set with held-out test pairs")
    parser.add_argument("--T", type=float, default=15.0, help="closed-loop horizon")
    parser.add_argument("--pairs", type=int, help="at most this many held-out pairs per class")
    parser.add_argument("--plots", type=Path, default=Path("runs/evaluate"), help="directory for PNG plots")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the tables")
    parser.add_argument("--out", type=Path, help="also write the JSON results to this file")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    """Evaluate and print the tables (or JSON)."""
    import torch

    torch.set_num_threads(1)
    res = evaluate(args.checkpoints, data_dir=args.data, T=args.T, pairs=args.pairs, plots=args.plots,
                   progress=not args.quiet and not args.json)
    text = json.dumps(res, indent=1, default=float)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text if args.json else res["table"])
    return 0
