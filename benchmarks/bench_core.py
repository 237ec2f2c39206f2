"""Benchmark of the numerical core: kernel solve, gain build, control step, whole closed loop.

Run:  python benchmarks/bench_core.py [--quick] [--json out.json]

Every figure is a percentile over repeated calls after warm-up, on the monotonic
``time.perf_counter`` clock. The closed-loop rows compare, in the same run, the exact law
with gains cached per tau (this project) against the same law re-solving the kernel and
the gains at every control step (what the paper's Table I timed for its numerical controller).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from controller.backends import make_backend
from controller.backstepping import solve_kernel
from controller.gains import build_gains
from pide.delay import DelayProfile
from pide.scenario import load_scenario
from plant_sim.closed_loop import simulate
from services.schema import decode_state, encode_state

PRESETS = {"D1": "paper-d1", "D2": "paper-d2"}


def timed(fn, repeats: int, warmup: int = 3) -> np.ndarray:
    """Wall times of ``repeats`` calls of ``fn`` after ``warmup`` calls (seconds)."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    clock = time.perf_counter
    for i in range(repeats):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q))


def bench_kernel(quick: bool) -> list[dict]:
    rows = []
    for dom, preset in PRESETS.items():
        sc = load_scenario(preset)
        for n in (20, 40, 100, 200):
            s = np.linspace(0, 1, n + 1)
            samples = sc.problem.tau(s)
            prof = DelayProfile.from_samples(samples)
            reps = (10 if quick else 50) if n <= 40 else (3 if quick else 10)
            t_prof = timed(lambda samples=samples: DelayProfile.from_samples(samples), reps)
            t_kern = timed(lambda prof=prof, n=n: solve_kernel(prof, n), reps)
            t_gain = timed(lambda prof=prof, n=n: build_gains(solve_kernel(prof, n), n), max(3, reps // 2))
            rows.append({"domain": dom, "n": n, "profile_ms_p50": pct(t_prof, 50) * 1e3,
                         "kernel_ms_p50": pct(t_kern, 50) * 1e3, "kernel_ms_p90": pct(t_kern, 90) * 1e3,
                         "gains_total_ms_p50": pct(t_gain, 50) * 1e3})
    return rows


def bench_step(quick: bool) -> list[dict]:
    rows = []
    for n in (20, 40, 100):
        sc = load_scenario("paper-d2", n=n)
        b = make_backend("exact", n=n)
        rng = np.random.default_rng(0)
        tau, x, u = sc.tau_samples(), rng.normal(size=n + 1), rng.normal(size=(n + 1, n + 1))
        b.control(tau, x, u)
        g = b.gains(tau)
        reps = 2000 if quick else 20000
        t_b = timed(lambda b=b, tau=tau, x=x, u=u: b.control(tau, x, u), reps, warmup=100)
        t_g = timed(lambda g=g, x=x, u=u: g.control(x, u), reps, warmup=100)
        # the controller node's call: a state as the codec decodes it (checked there), cached weights
        st = decode_state(encode_state("bench", 1, 0.1, tau, x, u, send_mono_ns=1, send_wall_ns=1))
        t_d = timed(lambda b=b, st=st: b.control_decoded(st), reps, warmup=100)
        rows.append({"n": n, "backend_us_p50": pct(t_b, 50) * 1e6, "backend_us_p99": pct(t_b, 99) * 1e6,
                     "decoded_us_p50": pct(t_d, 50) * 1e6, "decoded_us_p99": pct(t_d, 99) * 1e6,
                     "dot_us_p50": pct(t_g, 50) * 1e6, "dot_us_p99": pct(t_g, 99) * 1e6})
    return rows


def bench_loop(quick: bool) -> list[dict]:
    rows = []
    for dom, preset in PRESETS.items():
        for ds_label, n in (("0.08", 12), ("0.05", 20), ("0.025", 40)):
            sc = load_scenario(preset, n=n)
            # cached gains: the whole run, including the one gain build, median of repeats
            walls = []
            for _ in range(2 if quick else 5):
                t0 = time.perf_counter()
                traj = simulate(sc, make_backend("exact", n=n))
                walls.append(time.perf_counter() - t0)
            xn = traj.x_norm()
            row = {"domain": dom, "ds": ds_label, "n": n, "steps": sc.steps, "plant_steps": sc.steps * sc.substeps(),
                   "cached_s": float(np.median(walls)), "final_ratio": float(xn[-1] / xn[0])}
            if not quick or n <= 20:
                t0 = time.perf_counter()
                simulate(sc, make_backend("exact", n=n, cache_size=0))
                row["resolve_every_step_s"] = time.perf_counter() - t0
                row["speedup"] = row["resolve_every_step_s"] / row["cached_s"]
            rows.append(row)
    return rows


def machine() -> str:
    return (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}, numpy {np.__version__}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, skip the slowest baselines")
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args()
    res = {"machine": machine(), "kernel": bench_kernel(args.quick), "step": bench_step(args.quick),
           "loop": bench_loop(args.quick)}
    print(f"machine: {res['machine']}\n")
    print("| class | n | tau profile (ms) | kernel p50 (ms) | kernel p90 (ms) | kernel + gains p50 (ms) |")
    print("|---|---|---|---|---|---|")
    for r in res["kernel"]:
        print(f"| {r['domain']} | {r['n']} | {r['profile_ms_p50']:.2f} | {r['kernel_ms_p50']:.2f} | "
              f"{r['kernel_ms_p90']:.2f} | {r['gains_total_ms_p50']:.2f} |")
    print("\n| n | exact backend U step p50 / p99 (us) | decoded state p50 / p99 (us) "
          "| bare dot product p50 / p99 (us) |")
    print("|---|---|---|---|")
    for r in res["step"]:
        print(f"| {r['n']} | {r['backend_us_p50']:.1f} / {r['backend_us_p99']:.1f} | "
              f"{r['decoded_us_p50']:.1f} / {r['decoded_us_p99']:.1f} | "
              f"{r['dot_us_p50']:.1f} / {r['dot_us_p99']:.1f} |")
    print("\n| class | ds (n) | control steps (plant steps) | T = 16 cached gains (s) | re-solve every step (s) "
          "| speed-up | ||x(16)||/||x0|| |")
    print("|---|---|---|---|---|---|---|")
    for r in res["loop"]:
        rs = f"{r['resolve_every_step_s']:.2f}" if "resolve_every_step_s" in r else "-"
        sp = f"{r['speedup']:.0f}x" if "speedup" in r else "-"
        print(f"| {r['domain']} | {r['ds']} ({r['n']}) | {r['steps']} ({r['plant_steps']}) | {r['cached_s']:.3f} "
              f"| {rs} | {sp} | {r['final_ratio']:.1e} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
