"""Cost table of the controllers: per-step latency at batch 1 on one CPU thread, p50 / p99.

    python benchmarks/bench_learned.py [--calls 2000] [--out docs/results/bench_learned]

Rows, in one run: (a) exact law, gains cached; (b) exact law re-solving kernel and gains every
step (what a noisy or changing tau forces); (c) the DeepONet, folded + ONNX Runtime (default),
and with torch (folded + TorchScript, eager) when torch is installed; (d) the FNO, ONNX Runtime
(and eager); (e) the gain operator with cached gains and with a new tau every step; (f) the
DeepONet and the FNO under the runtime-assurance guard, timed in charge of the closed loop (its
monitors expect the norm to keep falling; the share of steps left on the learned law is reported).
The other rows are measured on the states of the exact closed loop of the paper's D1 and D2
examples, with the training time and held-out accuracy of each learned backend beside it
(from the checkpoints and ``pide evaluate --out docs/results/learned_eval.json`` when present).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

try:
    import torch  # noqa: E402  (only for the torch runtime rows)
except ImportError:  # pragma: no cover
    torch = None


def _states(name: str, count: int):
    from controller.backends import make_backend
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate

    sc = load_scenario(name, T=3.0)
    tr = simulate(sc, make_backend("exact", n=sc.n), keep_u=True)
    idx = np.linspace(0, tr.U.size - 1, count).astype(int)
    return sc.tau_samples(), tr.x[idx], tr.u[idx]


def _time(fn, states, calls: int, taus=None) -> np.ndarray:
    tau0, X, Uu = states
    k = len(X)
    for i in range(min(20, calls)):            # warm-up
        fn(tau0 if taus is None else taus[i % len(taus)], X[i % k], Uu[i % k])
    out = np.empty(calls)
    clock = time.perf_counter_ns
    for i in range(calls):
        tau = tau0 if taus is None else taus[(i + 20) % len(taus)]
        t0 = clock()
        fn(tau, X[i % k], Uu[i % k])
        out[i] = clock() - t0
    return out / 1e3                            # microseconds


def _time_closed_loop(backend, name: str, calls: int) -> tuple[np.ndarray, float]:
    """Per-call times [us] of ``backend`` in charge of the closed loop of preset ``name`` for ``calls`` control
    steps (the first 20 left out as warm-up), and the share of the steps on its learned law."""
    from pide.scenario import load_scenario
    from plant_sim.closed_loop import simulate

    base = load_scenario(name)
    sc = load_scenario(name, T=round(calls * base.control_period, 9))
    times = []
    clock = time.perf_counter_ns

    class Timed:
        def control(self, tau, x, u):
            t0 = clock()
            U = backend.control(tau, x, u)
            times.append(clock() - t0)
            return U

    simulate(sc, Timed())
    by_law = backend.telemetry().steps_by_law
    learned = sum(v for k, v in by_law.items() if k != "exact")
    return np.array(times[20:]) / 1e3, learned / max(1, sum(by_law.values()))


def run(calls: int = 2000, resolve_calls: int = 200) -> dict:
    """Measure every row; returns JSON-able results."""
    from controller.backends import make_backend

    if torch is not None:
        torch.set_num_threads(1)
    rows = []
    for name in ("paper-d1", "paper-d2"):
        st = _states(name, 200)
        tau0 = st[0]
        # a new tau every step: the same profile with a relative perturbation of 1e-9 * k (cache miss each time)
        new_taus = [tau0 * (1 + 1e-9 * (k + 1)) for k in range(max(calls, resolve_calls) + 40)]
        exact = make_backend("exact", n=20)
        cases = [("(a) exact, cached gains", exact.control, calls, None),
                 ("(b) exact, kernel + gains re-solved every step", make_backend("exact", n=20, cache_size=1).control,
                  resolve_calls, new_taus)]
        sc_period = 0.025 if name == "paper-d1" else 0.005
        for kind, label in (("deeponet-state", "(c) DeepONet (paper's, state-to-U)"), ("fno", "(d) FNO")):
            try:
                cases.append((f"{label}, ONNX Runtime (default)", make_backend(kind, runtime="onnx").control, calls,
                              None))
                if torch is not None:
                    if kind == "deeponet-state":
                        cases.append((f"{label}, folded + TorchScript",
                                      make_backend(kind, runtime="torchscript").control, calls, None))
                    cases.append((f"{label}, eager (torch)", make_backend(kind, runtime="eager").control, calls, None))
            except Exception as exc:  # noqa: BLE001 - a missing checkpoint leaves its rows out
                print(f"{kind}: {exc}")
        try:
            k = make_backend("deeponet")
            k2 = make_backend("deeponet", cache_size=1)
            cases += [("(g) kernel DeepONet, cached weights", k.control, calls, None),
                      ("(g) kernel DeepONet, new tau every step", k2.control, calls, new_taus)]
        except Exception as exc:  # noqa: BLE001
            print(f"deeponet: {exc}")
        try:
            g = make_backend("gain-operator")
            g2 = make_backend("gain-operator", cache_size=1)
            cases += [("(e) gain operator, cached gains", g.control, calls, None),
                      ("(e) gain operator, new tau every step", g2.control, calls, new_taus)]
        except Exception as exc:  # noqa: BLE001
            print(f"gain-operator: {exc}")
        for label, fn, n_calls, taus in cases:
            us = _time(fn, st, n_calls, taus)
            rows.append({"case": name, "backend": label, "calls": n_calls, "p50_us": float(np.median(us)),
                         "p99_us": float(np.percentile(us, 99)), "mean_us": float(us.mean())})
            print(f"{name:9s} {label:48s} p50 {rows[-1]['p50_us']:9.1f} us  p99 {rows[-1]['p99_us']:9.1f} us")
        # the guard's monitors follow the loop (the norm must keep falling), so it is timed in a closed loop
        for kind, label in (("deeponet-state", "(f) DeepONet + guard"), ("fno", "(f) FNO + guard"),
                            ("deeponet", "(g) kernel DeepONet + guard")):
            try:
                gb = make_backend(kind, guard="exact", control_period=sc_period)
            except Exception as exc:  # noqa: BLE001
                print(f"{kind} + guard: {exc}")
                continue
            us, share = _time_closed_loop(gb, name, calls)
            rows.append({"case": name, "backend": f"{label}, in the closed loop ({100 * share:.0f} % of steps on "
                                                  f"the learned law)", "calls": int(us.size),
                         "p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                         "mean_us": float(us.mean()), "learned_share": share})
            print(f"{name:9s} {rows[-1]['backend']:48s} p50 {rows[-1]['p50_us']:9.1f} us  "
                  f"p99 {rows[-1]['p99_us']:9.1f} us")
    import onnxruntime

    return {"rows": rows, "threads": 1, "torch": getattr(torch, "__version__", None),
            "onnxruntime": onnxruntime.__version__, "machine": platform.machine(), "cpus": os.cpu_count(),
            "load_avg": os.getloadavg()}


def _training_and_accuracy() -> dict:
    from controller.learned import DEFAULT_CHECKPOINTS, load_checkpoint

    out = {}
    ev_path = Path("docs/results/learned_eval.json")
    ev = json.loads(ev_path.read_text()) if ev_path.is_file() else None
    for name, path in DEFAULT_CHECKPOINTS.items():
        try:
            ck = load_checkpoint(path, name)
        except Exception:  # noqa: BLE001
            continue
        info = {"train_seconds": ck.meta["metrics"]["train_seconds"], "parameters": ck.meta["metrics"]["parameters"]}
        t = (ev or {}).get("targets", {}).get(name)
        if t:
            info["targets"] = {k: v["value"] for k, v in t["targets"].items()}
        out[name] = info
    return out


def format_markdown(res: dict) -> str:
    lines = [f"Per-step latency, batch 1, 1 CPU thread (onnxruntime {res['onnxruntime']}, torch {res['torch']}, "
             f"load average {res['load_avg'][0]:.2f} while measuring: the machine is shared).", "",
             "| backend | case | p50 µs | p99 µs |", "| --- | --- | ---: | ---: |"]
    for r in res["rows"]:
        lines.append(f"| {r['backend']} | {r['case']} | {r['p50_us']:.1f} | {r['p99_us']:.1f} |")
    if res.get("learned"):
        lines += ["", "| learned backend | parameters | training time (s) | U error per trajectory median / p95 |",
                  "| --- | ---: | ---: | --- |"]
        for kind, i in res["learned"].items():
            t = i.get("targets", {})
            med = t.get("U error per trajectory median <= 1%")
            p95 = t.get("U error per trajectory p95 <= 3%")
            acc = f"{med:.2%} / {p95:.2%}" if med is not None and p95 is not None else "—"
            lines.append(f"| {kind} | {i['parameters']} | {i['train_seconds']:.0f} | {acc} |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=2000)
    p.add_argument("--resolve-calls", type=int, default=200)
    p.add_argument("--out", type=Path, default=Path("docs/results/bench_learned"),
                   help="writes OUT.json and OUT.md")
    a = p.parse_args()
    res = run(a.calls, a.resolve_calls)
    res["learned"] = _training_and_accuracy()
    md = format_markdown(res)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.with_suffix(".json").write_text(json.dumps(res, indent=1))
    a.out.with_suffix(".md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
