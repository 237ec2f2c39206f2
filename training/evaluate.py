"""``pide evaluate``: the learned backends against the exact law on held-out pairs, four plants, clean and noisy
delays.

``pide evaluate [--data data/op] [--models deeponet,fno,deeponet-noisy,fno-noisy,gain-operator] [--plots DIR]``

Held-out cases: the *test* pairs of an operator data set (:mod:`training.operator_data`; split by
pair, never trained on) and the paper's two examples (presets ``paper-d1``, ``paper-d2``), each on
the plant variants of :mod:`training.plants`: ``upwind``, ``upwind-late``, ``characteristics``
(``M = 200``, the averaged sensor, the grid delay state) and ``characteristics-history`` (the faithful
plant: the outlet history as the delay state, answered by the exact law's history weights, point
sensors and a control period of 0.005 in D1, averaged sensors in D2); ``n = 20``, ``T = 15``. Two
delay inputs: *clean* (the true samples) and *noisy* (Gaussian ``sigma = 0.05`` added once to the
samples the controller sees, seeded per case). With noisy samples the exact law and the kernel DeepONets
(``deeponet``, ``deeponet-noisy``) read them through the delay filter
(:func:`controller.delay_rules.filter_tau`, ``tau_noise = sigma``: a smoothing spline whose residual matches
the noise, then the class projection); the grid-state networks (``deeponet-state``, ``fno``, ...) get them
through :func:`controller.delay_rules.sanitize_tau`, as they were trained; the history plant then publishes
enough history for the longest delay a controller is told. On a history plant a kernel DeepONet is given
the history itself (its history weights), a grid-state network the history read on its grid.

Figures (definitions):

- **U error along exact loops, per trajectory**: ``||U_hat - U||_2 / ||U||_2`` over the time
  series of the exact law's closed loop (true delay) on each plant, ``U_hat`` the learned law on
  the same states, fed the clean (or the noisy) delay, ``U`` the exact law of the true delay;
- **closed loops**: the learned law in charge, ``||x(T)|| / ||x0||`` (L2 on [0, 1]) beside the exact
  law's on the same plant with the same delay input, and the paper's
  ``e(t) = (sum_i ds |x_exact - x_learned|^2)^(1/2)``.

Targets (issue 10, item 1), judged per model in its regime (clean models on clean delays,
``-noisy`` models on noisy ones):

1. per-trajectory U error over all held-out loops on the three grid-state plants
   (:data:`training.plants.TRAINING_VARIANTS`): median <= 1 %, p95 <= 3 %;
2. every held-out loop ``||x(T)|| <= 0.05 ||x0||`` on ``upwind`` and on ``upwind-late``;
3. ``characteristics`` and ``characteristics-history`` (each): every held-out loop within 2x the exact
   law's ``||x(T)||`` or ``<= 0.05 ||x0||``;
4. the paper examples: ``e(T) <= 0.02`` or ``||x(T)||`` within 2x of the exact law's, on every plant.

The learned laws also run under the runtime-assurance guard (:mod:`controller.backends.guard`,
``DEFAULT_RUNS``); its figures report the same targets and the share of steps on each law. The U
error is computed on the exact loops' states every 2nd (D1) / 5th (D2) control step.

:func:`evaluate` runs the phases in order: :func:`load` (data set, cases, delays, backends),
:func:`describe` (the results' header), :func:`score_u_along_exact_loops`, :func:`run_closed_loops`,
:func:`targets`, :func:`make_plots`, :func:`format_tables`; ``--merge`` joins earlier results
(:func:`merge`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.learned import model_kind

__all__ = ["NOISE_SIGMA", "DEFAULT_MODELS", "DEFAULT_RUNS", "ERROR_STRIDES", "state_error", "regime", "Evaluation",
           "load", "describe", "score_u_along_exact_loops", "run_closed_loops", "measure_cost", "evaluate", "merge",
           "targets", "format_tables", "make_plots", "write_results"]

NOISE_SIGMA = 0.05
DEFAULT_MODELS = ("deeponet", "deeponet-noisy", "deeponet-state", "fno", "deeponet-state-noisy", "fno-noisy",
                  "gain-operator")
#: closed-loop runs: (model, delay input, guarded); each model in its regime, the clean DeepONet and the gain
#: operator also with noisy delays, and the guard around the neural operators
DEFAULT_RUNS = (("deeponet", "clean", False), ("deeponet", "noisy", False), ("deeponet-noisy", "noisy", False),
                ("deeponet-noisy", "clean", False), ("deeponet", "clean", True), ("deeponet-noisy", "noisy", True),
                ("deeponet-state", "clean", False), ("deeponet-state", "noisy", False), ("fno", "clean", False),
                ("deeponet-state-noisy", "noisy", False), ("deeponet-state-noisy", "clean", False),
                ("fno-noisy", "noisy", False), ("gain-operator", "clean", False), ("gain-operator", "noisy", False),
                ("deeponet-state", "clean", True), ("deeponet-state", "noisy", True), ("fno", "clean", True),
                ("deeponet-state-noisy", "noisy", True), ("fno-noisy", "noisy", True))
#: time strides of the exact loops' states on which the U error is computed (D1, D2): the error of a
#: time series sampled every 2nd / 5th control step (periods 0.025 / 0.005 s)
ERROR_STRIDES = (2, 5)


def state_error(x_ref: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The paper's ``e(t)`` (eq. state_err): ``(sum_i ds |x_ref - x|^2)^{1/2}``, shape (..., K+1)."""
    n = x.shape[-1] - 1
    return np.sqrt(np.sum((x_ref - x) ** 2, axis=-1) / n)


def regime(model: str) -> str:
    """The delay input a model is judged on: ``"noisy"`` for the ``-noisy`` models, else ``"clean"``."""
    return "noisy" if model.endswith("-noisy") else "clean"


@dataclass
class Evaluation:
    """What the phases of :func:`evaluate` share (made by :func:`load`).

    Attributes
    ----------
    data : training.operator_data.OperatorData
        The data set holding the held-out test pairs.
    data_dir : str or Path
        Where it was read from (also the cache of the exact loops' states).
    T : float
        Horizon [s].
    per_class : int or None
        At most this many test pairs per class.
    variants : list of str
        Plant variants (:class:`training.plants.PlantVariant` values).
    cases : list of dict
        The held-out cases: ``case`` (name), ``class``, ``seed``, ``row`` (test pair row or None for a
        paper example), ``sc`` (scenario), ``tau`` (n+1,), ``tau_noisy`` (n+1,) the samples seen with
        noise, ``tau_noisy_exact`` and ``noise_rule`` the delay the exact law builds its law for from them (the
        delay filter's output).
    learned : dict of str to Backend
        The unguarded learned backends by model name (clean delay input).
    learned_noisy : dict of str to Backend
        The same for the noisy delay input: a kernel DeepONet with the delay filter on, the others the same
        instance as in ``learned``.
    runs : list of (str, str, bool)
        Closed-loop runs ``(model, "clean" | "noisy", guarded)`` of the models in ``learned``.
    checkpoints : dict
        ``model -> checkpoint path`` given by the caller (default: the shipped ones).
    runtime : str
        Runtime of the deeponet / fno backends.
    models : list of str
        The models asked for, in the caller's order.
    """

    data: object
    data_dir: object
    T: float
    per_class: int | None
    variants: list
    cases: list
    learned: dict
    learned_noisy: dict
    runs: list
    checkpoints: dict
    runtime: str
    models: list

    def backend_options(self, model: str, regime: str = "clean") -> dict:
        """The options of ``model``: ``runtime`` of a state-to-U network when it is not the default ONNX Runtime,
        and for a model that filters its delay input (a kernel DeepONet) ``tau_noise`` with noisy delays."""
        kind = model_kind(model)
        if kind == "kernel-deeponet":
            return {"tau_noise": NOISE_SIGMA if regime == "noisy" else 0.0}
        neural = kind in ("deeponet", "fno")
        return {"runtime": self.runtime} if neural and self.runtime != "onnx" else {}


def _cases(data, per_class: int | None, T: float):
    from pide.scenario import load_scenario
    from training.pairs import scenario_for_pair

    rows = data.pairs("test")
    out = []
    for i, name in enumerate(("paper-d1", "paper-d2")):
        out.append({"case": name, "class": 1 if name.endswith("d1") else 2, "sc": load_scenario(name, T=T),
                    "seed": 10 ** 6 + i, "row": None})
    for c in (1, 2):
        sel = rows[data.cls[rows] == c]
        if per_class is not None:
            sel = sel[:per_class]
        for r in sel:
            p = data.meta["pairs"][int(r)]
            out.append({"case": f"test D{c} #{p['k']}", "class": c, "seed": int(r), "row": int(r),
                        "sc": scenario_for_pair(data.meta["generation"]["seed"], c, p["k"], n=data.n, T=T)})
    return out


def load(models=DEFAULT_MODELS, checkpoints: dict | None = None, data_dir="data/op", T: float = 15.0,
         per_class: int | None = None, variants=None, runs=DEFAULT_RUNS, runtime: str = "onnx") -> Evaluation:
    """Phase 1: the data set, the held-out cases with their clean and noisy delays, and the learned backends.

    Parameters as :func:`evaluate`.
    """
    from controller.backends import make_backend
    from controller.delay_rules import admissible_tau, filter_tau
    from training.operator_data import load_operator_data
    from training.plants import PlantVariant

    checkpoints = checkpoints or {}
    data = load_operator_data(data_dir)
    variants = [PlantVariant(v).value for v in (variants or [v.value for v in PlantVariant])]
    cases = _cases(data, per_class, T)
    ev = Evaluation(data=data, data_dir=data_dir, T=T, per_class=per_class, variants=variants, cases=cases,
                    learned={}, learned_noisy={}, runs=[], checkpoints=checkpoints, runtime=runtime,
                    models=list(models))
    ev.learned = {m: make_backend(m, checkpoint=checkpoints.get(m), n=data.n, **ev.backend_options(m)) for m in models}
    ev.learned_noisy = {m: (make_backend(m, checkpoint=checkpoints.get(m), n=data.n,
                                         **ev.backend_options(m, "noisy"))
                            if model_kind(m) == "kernel-deeponet" else b) for m, b in ev.learned.items()}
    ev.runs = [(m, reg, bool(g)) for m, reg, g in runs if m in ev.learned]
    for c in cases:
        tau = c["sc"].tau_samples()
        rng = np.random.default_rng([1000 + c["seed"], 5])
        c["tau"] = tau
        c["tau_noisy"] = tau + rng.normal(0.0, NOISE_SIGMA, tau.size)
        c["tau_noisy_exact"], how = admissible_tau(filter_tau(c["tau_noisy"], sigma=NOISE_SIGMA))
        c["noise_rule"] = f"filtered, {how}"
    return ev


def describe(ev: Evaluation) -> dict:
    """The header of the results: data, horizon, noise, plants, models, runs, cases and checkpoints."""
    guarded = sorted({(m, reg) for m, reg, g in ev.runs if g})
    return {"data": str(ev.data_dir), "data_hash": ev.data.hash, "T": ev.T, "noise_sigma": NOISE_SIGMA,
            "variants": ev.variants, "models": list(ev.models), "runs": [list(r) for r in ev.runs],
            "guarded": [list(g) for g in guarded],
            "cases": [{"case": c["case"], "class": c["class"], "noise_rule": c["noise_rule"]} for c in ev.cases],
            "checkpoints": {m: str(b.checkpoint.path) for m, b in ev.learned.items()},
            "parameters": {m: b.checkpoint.meta.get("metrics", {}).get("parameters") for m, b in ev.learned.items()}}


def score_u_along_exact_loops(ev: Evaluation) -> dict:
    """Phase 2: the U error of every learned model along the exact law's closed loops of the held-out pairs.

    Returns
    -------
    dict
        ``"{model}|{clean|noisy}" -> variant -> case -> ||U_hat - U||_2 / ||U||_2`` over the loop's
        states every :data:`ERROR_STRIDES` control steps; empty without test pairs.
    """
    from pide.delay_state import OutletHistory
    from training.train_operator import validation_loops

    errors: dict = {}
    by_row = {c["row"]: c for c in ev.cases if c["row"] is not None}
    if not by_row:
        return errors
    loops = validation_loops(ev.data, "test", per_class=ev.per_class, variants=ev.variants, T=ev.T,
                             strides=ERROR_STRIDES, cache_dir=ev.data_dir)
    noisy_tau = np.stack([by_row[int(r)]["tau_noisy"] for r in loops["row"]])
    ids = np.unique(loops["traj"])
    for m in ev.learned:
        for reg, tin in (("clean", loops["tau"]), ("noisy", noisy_tau)):
            b = ev.learned[m] if reg == "clean" else ev.learned_noisy[m]
            pred = np.empty(len(loops["U"]))
            for t in ids:
                rows = np.flatnonzero(loops["traj"] == t)
                H = int(loops["H"][rows[0]])
                if H and getattr(b, "capabilities", None) is not None and b.capabilities.takes_decoded_state:
                    # a law on the history itself (a kernel DeepONet): given the history, as the service does
                    hist = OutletHistory(loops["y"][rows, -H:].astype(float), float(loops["history_dt"][rows[0]]),
                                         t=loops["t"][rows])
                    pred[rows] = b.control_batch(tin[rows].astype(float), loops["x"][rows].astype(float), hist)
                else:
                    pred[rows] = b.control_batch(tin[rows], loops["x"][rows], loops["u"][rows])
            err2 = np.bincount(loops["traj"], weights=(pred - loops["U"]) ** 2, minlength=ids.size)
            ref2 = np.bincount(loops["traj"], weights=loops["U"] ** 2, minlength=ids.size)
            e = np.sqrt(err2 / np.maximum(ref2, 1e-300))
            for t in ids:
                first = np.argmax(loops["traj"] == t)
                v = ev.variants[int(loops["variant"][first])]
                errors.setdefault(f"{m}|{reg}", {}).setdefault(v, {})[by_row[int(loops["row"][first])]["case"]] = \
                    float(e[t])
    return errors


def run_closed_loops(ev: Evaluation, progress: bool = True) -> tuple[dict, dict, dict]:
    """Phase 3: every run with the learned law in charge, beside the exact law, lockstep per plant and class.

    Returns
    -------
    loops : dict
        ``name -> "clean" | "noisy" -> variant -> case -> record`` (``ratio`` ``||x(T)|| / ||x0||``,
        ``ratio_exact``, ``x_final``, ``x_final_exact``, ``e_final``, ``e_max``, ``diverged``); ``name`` is
        the model, ``+guard`` for a guarded run.
    guard : dict
        ``name -> delay input -> "variant Dc" -> {steps_by_law, switches, events}`` of the guarded runs.
    series : dict
        ``(paper case, variant) -> (name, delay input) -> {t, x, U, e}``: the time series for the figures.
    """
    from tqdm import tqdm

    from controller.backends import make_backend
    from controller.backends.exact import ExactBackend
    from training.fleet import run_fleet
    from training.plants import make_variant_plant

    loops: dict = {}
    guard: dict = {}
    series: dict = {}
    n, cases = ev.data.n, ev.cases
    jobs = [(v, cls) for v in ev.variants for cls in (1, 2)]
    bar = tqdm(jobs, desc="closed loops", unit="group", disable=not progress)
    for v, cls in bar:
        idx = [i for i, c in enumerate(cases) if c["class"] == cls]
        if not idx:
            continue
        group = [cases[i] for i in idx]
        # a history plant publishes enough of y for the longest delay any of its controllers is told
        pairs = [make_variant_plant(c["sc"], v, history_span=max(float(np.max(c[k])) for k in
                                                                  ("tau", "tau_noisy", "tau_noisy_exact")))
                 for c in group]
        plants = [p for _, p in pairs]
        sc0 = pairs[0][0]
        steps, period = sc0.steps, sc0.control_period
        tau_c = np.stack([c["tau"] for c in group])
        tau_n = np.stack([c["tau_noisy"] for c in group])
        bar.set_postfix(variant=v, cls=cls, run="exact")
        ref = {"clean": run_fleet(plants, ExactBackend(n=n), tau_c, steps, period),
               "noisy": run_fleet(plants, ExactBackend(n=n, tau_noise=NOISE_SIGMA), tau_n, steps, period)}
        for m, reg, with_guard in ev.runs:
            bar.set_postfix(variant=v, cls=cls, run=f"{m}{'+guard' if with_guard else ''} {reg}")
            if with_guard:
                backend = make_backend(m, guard="exact", checkpoint=ev.checkpoints.get(m), n=n, control_period=period,
                                       **ev.backend_options(m, reg))
            else:
                backend = ev.learned[m] if reg == "clean" else ev.learned_noisy[m]
            tin = tau_c if reg == "clean" else tau_n
            run = run_fleet(plants, backend, tin, steps, period)
            e = state_error(ref[reg].x, run.x)
            ratio, ratio_ex = run.ratio(), ref[reg].ratio()
            xn_ex = ref[reg].x_norm()[:, -1]
            xn = np.where(run.diverged, np.inf, run.x_norm()[:, -1])
            tel = backend.telemetry().steps_by_law if with_guard else {}
            events = [e_.text for e_ in backend.drain_events()] if with_guard else []
            name = f"{m}+guard" if with_guard else m
            for j, i in enumerate(idx):
                rec = {"ratio": float(ratio[j]), "ratio_exact": float(ratio_ex[j]), "x_final": float(xn[j]),
                       "x_final_exact": float(xn_ex[j]),
                       "e_final": float(e[j, -1]) if np.isfinite(e[j, -1]) else float("inf"),
                       "e_max": float(np.nanmax(e[j])) if np.isfinite(e[j]).any() else float("inf"),
                       "diverged": bool(run.diverged[j])}
                loops.setdefault(name, {}).setdefault(reg, {}).setdefault(v, {})[cases[i]["case"]] = rec
                if cases[i]["case"].startswith("paper"):
                    series.setdefault((cases[i]["case"], v), {})[(name, reg)] = {
                        "t": run.t, "x": run.x[j], "U": run.U[j], "e": e[j]}
                    series[(cases[i]["case"], v)][("exact", reg)] = {"t": ref[reg].t, "x": ref[reg].x[j],
                                                                   "U": ref[reg].U[j], "e": np.zeros(run.t.size)}
            if with_guard:
                guard.setdefault(name, {}).setdefault(reg, {})[f"{v} D{cls}"] = {
                    "steps_by_law": tel, "switches": sum(1 for t in events if "-> exact" in t), "events": events[:20]}
    return loops, guard, series


def measure_cost(ev: Evaluation, repeats: int = 5, steps: int = 300) -> dict:
    """Phase 4: what each learned backend (and the exact law) costs on the outlet history of paper-d1 (n = 20,
    dt = 0.005, H = 701): the first control of a delay not seen before (its weights built, or one network pass),
    and a control step once the delay is known; medians over ``repeats`` fresh backends and ``steps`` steps [s].

    Returns
    -------
    dict
        ``model -> {"new_delay_s", "step_s"}`` (``"exact"`` included).
    """
    import time as _time

    from controller.backends import make_backend
    from pide.delay_state import OutletHistory, history_length

    s = np.linspace(0.0, 1.0, ev.data.n + 1)
    tau = 3 + 0.5 * np.cos(5 * np.arccos(s))
    dt = 0.005
    H = history_length(float(tau.max()), dt)
    rng = np.random.default_rng(0)
    x, hist = rng.normal(size=s.size), OutletHistory(rng.normal(size=H), dt)
    out = {}
    for m in ["exact", *ev.learned]:
        opts = {} if m == "exact" else {"checkpoint": ev.checkpoints.get(m), **ev.backend_options(m)}
        first, per = [], []
        for k in range(repeats):
            b = make_backend(m, n=ev.data.n, **opts)
            b.control(tau * 0.99, x, hist)                        # warm: imports, first touch
            t0 = _time.perf_counter()
            b.control(tau * (1.0 - 1e-3 * (k + 1)), x, hist)
            first.append(_time.perf_counter() - t0)
        for _ in range(steps):
            t0 = _time.perf_counter()
            b.control(tau * (1.0 - 1e-3 * repeats), x, hist)
            per.append(_time.perf_counter() - t0)
        out[m] = {"new_delay_s": float(np.median(first)), "step_s": float(np.median(per[steps // 10:]))}
    return out


def evaluate(models=DEFAULT_MODELS, checkpoints: dict | None = None, data_dir="data/op", T: float = 15.0,
             per_class: int | None = None, variants=None, runs=DEFAULT_RUNS, plots=None,
             progress: bool = True, runtime: str = "onnx") -> dict:
    """Run the evaluation (module docstring): load, score U along exact loops, run the closed loops,
    judge the targets, draw the figures, write the tables.

    Parameters
    ----------
    models : sequence of str
        Backend names of the learned models.
    checkpoints : dict, optional
        ``model -> checkpoint path`` (default: the shipped ones).
    data_dir : str or Path
        Operator data set with the held-out test pairs.
    T : float
        Horizon, seconds.
    per_class : int, optional
        Use at most this many test pairs of each class.
    variants : sequence of str, optional
        Plant variants (default all four).
    runs : sequence of (model, "clean" | "noisy", guarded)
        Closed-loop runs (those of models not in ``models`` are skipped).
    plots : str or Path, optional
        Directory for the Fig. 5 reproduction.
    runtime : str
        Runtime of the deeponet / fno backends (``"onnx"``; ``"eager"`` for checkpoints without an export).

    Returns
    -------
    dict
        JSON-able results: ``cases``, per-model ``errors`` and ``loops``, ``targets``, ``table``.
    """
    t0 = time.perf_counter()
    ev = load(models, checkpoints=checkpoints, data_dir=data_dir, T=T, per_class=per_class, variants=variants,
              runs=runs, runtime=runtime)
    res = describe(ev)
    res["errors"] = score_u_along_exact_loops(ev)
    res["loops"], guard, series = run_closed_loops(ev, progress=progress)
    if guard:
        res["guard"] = guard
    res["targets"] = targets(res)
    res["cost"] = measure_cost(ev)
    res["seconds"] = round(time.perf_counter() - t0, 1)
    if plots is not None:
        res["plots"] = make_plots(series, Path(plots), res)
    res["table"] = format_tables(res)
    return res


def merge(results: list[dict]) -> dict:
    """One result from several evaluations of different models on the same data, cases and plants."""
    out = json.loads(json.dumps(results[0]))
    for r in results[1:]:
        if r["data_hash"] != out["data_hash"] or r["variants"] != out["variants"] or r["T"] != out["T"]:
            raise ValueError("merge: results of different data sets, plants or horizons")
        out["models"] += [m for m in r["models"] if m not in out["models"]]
        out["runs"] += [x for x in r["runs"] if x not in out["runs"]]
        out["guarded"] += [g for g in r["guarded"] if g not in out["guarded"]]
        for key in ("checkpoints", "parameters", "errors", "loops", "guard", "cost"):
            out.setdefault(key, {}).update(r.get(key, {}))
        out["seconds"] = out.get("seconds", 0) + r.get("seconds", 0)
    out["targets"] = targets(out)
    out["table"] = format_tables(out)
    return out


def _pooled_errors(res: dict, key: str, variants=None) -> np.ndarray:
    d = res["errors"].get(key, {})
    return np.array([e for v, per in d.items() if variants is None or v in variants
                     for c, e in per.items() if c.startswith("test")])


def targets(res: dict) -> dict:
    """Met / not met of the four targets of the module docstring, per model in its regime."""
    from training.plants import TRAINING_VARIANTS, PlantVariant

    out = {}
    names = list(res["models"]) + [f"{m}+guard" for m, _ in res["guarded"]]
    for name in names:
        base = name.removesuffix("+guard")
        reg = regime(base)
        if name.endswith("+guard") and [base, reg] not in res["guarded"]:
            continue
        loops = res["loops"].get(name, {}).get(reg, {})
        t: dict = {}
        if not name.endswith("+guard"):
            e = _pooled_errors(res, f"{base}|{reg}", [v.value for v in TRAINING_VARIANTS])
            if e.size:
                t["U error per trajectory median <= "
                  "1%"] = {"value": float(np.median(e)), "met": bool(np.median(e) <= 0.01)}
                t["U error per trajectory p95 <= 3%"] = {"value": float(np.percentile(e, 95)),
                                                          "met": bool(np.percentile(e, 95) <= 0.03)}
        for v in ("upwind", "upwind-late"):
            if v in loops:
                r = np.array([rec["ratio"] for c, rec in loops[v].items() if c.startswith("test")])
                if not r.size:      # --pairs 0: the paper examples only
                    continue
                t[f"every held-out loop ||x(T)|| <= 0.05 ||x0|| on {v}"] = {
                    "value": f"{int(np.sum(r <= 0.05))}/{r.size}, worst {np.max(r):.3g}",
                    "met": bool(np.all(r <= 0.05))}
        for v in (PlantVariant.CHARACTERISTICS.value, PlantVariant.CHARACTERISTICS_HISTORY.value):
            recs = [rec for c, rec in loops.get(v, {}).items() if c.startswith("test")]
            if recs:
                ok = [rec["ratio"] <= 0.05 or rec["x_final"] <= 2 * rec["x_final_exact"] for rec in recs]
                worst = max((rec["x_final"] / max(rec["x_final_exact"], 1e-300) for rec in recs
                             if rec["ratio"] > 0.05), default=0.0)
                t[f"{v}: every held-out loop within 2x exact or <= 0.05 ||x0||"] = {
                    "value": f"{sum(ok)}/{len(ok)}, worst x(T)/x_exact(T) {worst:.3g}", "met": bool(all(ok))}
        paper = [(v, c, rec) for v, per in loops.items() for c, rec in per.items() if c.startswith("paper")]
        if paper:
            ok = [rec["e_final"] <= 0.02 or rec["x_final"] <= 2 * rec["x_final_exact"] for _, _, rec in paper]
            worst = max(rec["e_final"] for _, _, rec in paper)
            t["paper examples e(T) <= 0.02 or within 2x exact, every plant"] = {
                "value": f"{sum(ok)}/{len(ok)}, largest e(T) {worst:.3g}", "met": bool(all(ok))}
        out[name] = {"regime": reg, "targets": t}
    return out


def _g(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    if not np.isfinite(v):
        return "diverged"
    return f"{v:.3g}"


def format_tables(res: dict) -> str:
    """Markdown: U errors by model, plant and input; closed loops; paper examples; guard; targets."""
    lines = ["| model | delay input | plant | U err per trajectory: median | p95 | max |",
             "| --- | --- | --- | ---: | ---: | ---: |"]
    for m in res["models"]:
        for reg in ("clean", "noisy"):
            for v in res["variants"] + ["all"]:
                e = _pooled_errors(res, f"{m}|{reg}", None if v == "all" else [v])
                if e.size:
                    lines.append(f"| {m} | {reg} | {v} | {np.median(e):.2%} | {np.percentile(e, 95):.2%} | "
                                 f"{e.max():.2%} |")
    lines += ["", "| model | delay input | plant | held-out loops ≤ 5% | worst ‖x(T)‖/‖x0‖ | exact law's worst |",
              "| --- | --- | --- | ---: | ---: | ---: |"]
    for name, per_reg in res["loops"].items():
        for reg, per_v in per_reg.items():
            for v, per in per_v.items():
                recs = [rec for c, rec in per.items() if c.startswith("test")]
                if not recs:        # --pairs 0: the paper examples only (next table)
                    continue
                r = np.array([rec["ratio"] for rec in recs])
                rx = np.array([rec["ratio_exact"] for rec in recs])
                lines.append(f"| {name} | {reg} | {v} | {int(np.sum(r <= 0.05))}/{r.size} | {_g(float(r.max()))} | "
                             f"{_g(float(rx.max()))} |")
    lines += ["", "| model | delay input | plant | case | ‖x(T)‖/‖x0‖ | exact | e(T) | max e |",
              "| --- | --- | --- | --- | ---: | ---: | ---: | ---: |"]
    for name, per_reg in res["loops"].items():
        for reg, per_v in per_reg.items():
            for v, per in per_v.items():
                for c, rec in per.items():
                    if c.startswith("paper"):
                        lines.append(f"| {name} | {reg} | {v} | {c} | {_g(rec['ratio'])} | {_g(rec['ratio_exact'])} | "
                                     f"{_g(rec['e_final'])} | {_g(rec['e_max'])} |")
    if res.get("guard"):
        lines += ["", "| guarded model | delay input | plant, class | steps on the learned law | on exact | switches |",
                  "| --- | --- | --- | ---: | ---: | ---: |"]
        for name, per_reg in res["guard"].items():
            for reg, per in per_reg.items():
                for grp, g in per.items():
                    st = g["steps_by_law"]
                    tot = max(1, sum(st.values()))
                    on_ex = st.get("exact", 0)
                    lines.append(f"| {name} | {reg} | {grp} | {1 - on_ex / tot:.1%} | {on_ex / tot:.1%} | "
                                 f"{g['switches']} |")
    if res.get("cost"):
        lines += ["", "| backend | new delay (weights or one pass) [ms] | control step [µs] |", "| --- | ---: | ---: |"]
        for name, c in res["cost"].items():
            lines.append(f"| {name} | {c['new_delay_s'] * 1e3:.2f} | {c['step_s'] * 1e6:.1f} |")
    lines += ["", "| model | judged on | target | measured | met |", "| --- | --- | --- | --- | --- |"]
    for name, t in res["targets"].items():
        for tgt, val in t["targets"].items():
            v = val["value"]
            v = f"{v:.2%}" if isinstance(v, float) else v
            lines.append(f"| {name} | {t['regime']} delays | {tgt} | {v} | {'met' if val['met'] else 'not met'} |")
    return "\n".join(lines)


def make_plots(series: dict, out: Path, res: dict) -> list[str]:
    """The paper's Fig. 5 layout for paper-d1 and paper-d2 on the upwind plant: U(t), x(s,t), e(t).

    The paper's DN (``deeponet-state``) and FN with the clean delay, DN_d and FN_d with the noisy one, and the
    kernel DeepONet (``deeponet``, KDN; ``deeponet-noisy``, KDN_d), each against the exact law.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    files = []
    panels = [("deeponet-state", "clean", "DN"), ("fno", "clean", "FN"), ("deeponet-state-noisy", "noisy", "DN_d"),
              ("fno-noisy", "noisy", "FN_d"), ("deeponet", "clean", "KDN"), ("deeponet-noisy", "noisy", "KDN_d")]
    for case in ("paper-d1", "paper-d2"):
        ser = series.get((case, "upwind"))
        if not ser:
            continue
        avail = [(m, reg, lab) for m, reg, lab in panels if (m, reg) in ser]
        fig = plt.figure(figsize=(3.2 * (len(avail) + 1), 8.5))
        gs = fig.add_gridspec(3, len(avail) + 1, height_ratios=[1, 1.2, 1])
        axU = fig.add_subplot(gs[0, :])
        ex = ser[("exact", "clean")]
        axU.plot(ex["t"][:-1], ex["U"], "k-", lw=1.4, label="exact")
        for ci, (m, reg, lab) in enumerate(avail):
            s = ser[(m, reg)]
            axU.plot(s["t"][:-1], s["U"], f"C{ci}--", lw=1.0, label=f"{lab} ({reg} τ)")
        axU.set_ylabel("U(t)")
        axU.set_xlabel("t")
        axU.legend(fontsize=8, ncol=5)
        axU.set_title(f"{case}, upwind plant, n = 20 (paper's Fig. 5): clean τ, and noisy τ (σ = 0.05) for the _d "
                      "models", fontsize=10)
        t_show = 10.0 if case == "paper-d1" else 4.0
        vmax = np.nanmax(np.abs(ex["x"]))
        for ci, (lab, s) in enumerate([("exact", ex)] + [(lab, ser[(m, reg)]) for m, reg, lab in avail]):
            ax = fig.add_subplot(gs[1, ci])
            xs = np.nan_to_num(s["x"], nan=0.0)
            ax.imshow(xs.T, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-vmax, vmax=vmax,
                      extent=[s["t"][0], s["t"][-1], 0, 1])
            ax.set_title(f"x(s,t): {lab}", fontsize=9)
            ax.set_xlim(0.0, t_show)
            ax.set_xlabel("t")
            if ci == 0:
                ax.set_ylabel("s")
        axE = fig.add_subplot(gs[2, :])
        for ci, (m, reg, lab) in enumerate(avail):
            s = ser[(m, reg)]
            axE.semilogy(s["t"], np.maximum(np.nan_to_num(s["e"], nan=1e6), 1e-16), f"C{ci}-", lw=1.0,
                         label=f"{lab}: e(t) vs exact ({reg} τ)")
        axE.set_ylabel("e(t)")
        axE.set_xlabel("t")
        axE.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"fig5_{case}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        files.append(str(path))
    return files


def write_results(res: dict, out: Path | None, as_json: bool, overwrite: bool = False) -> None:
    """Write the JSON results to ``out`` (if given; an existing file only with ``overwrite``) and print them,
    or the tables."""
    from pide.paths import create_exclusive

    text = json.dumps(res, indent=1, default=float)
    if out:
        with create_exclusive(out, overwrite=overwrite, what="results file") as fh:
            fh.write(text.encode())
    print(text if as_json else res["table"])
