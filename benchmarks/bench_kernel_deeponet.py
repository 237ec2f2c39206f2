"""Cost of the kernel DeepONet (``--backend deeponet``) against the exact law: a new delay's weights, a control step.

    PYTHONPATH=. python benchmarks/bench_kernel_deeponet.py [--json] [--repeats 30]

For the paper's D1 and D2 examples at ``n = 20`` on the outlet history (``dt = 0.005``; H = 701 for paper-d1):

- **new delay**: wall time of the weights of a delay not seen before (the network pass and the kernel, then the
  history weights ``w_x``, ``w_h``), median and p90 over ``--repeats`` fresh backends (each the first call after
  a warm-up on another delay, so imports and first-touch costs are excluded);
- **control step**: ``control(tau, x, history)`` with the weights cached, median and p99 over 2000 steps after 200
  of warm-up (the checks of shape and finiteness and one dot product of length n+1+H).

The exact law is measured in the same run, so the ratio is of one machine at one moment.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from controller.backends import make_backend
from pide.delay_state import OutletHistory, history_length


def _new_delay_s(name: str, tau: np.ndarray, dt: float, H: int, repeats: int) -> list[float]:
    other = tau * 1.01
    out = []
    rng = np.random.default_rng(0)
    for _ in range(repeats):
        b = make_backend(name)
        b.control(other, np.zeros(tau.size), OutletHistory(np.zeros(history_length(other.max(), dt)), dt))
        x, y = rng.normal(size=tau.size), rng.normal(size=H)
        t0 = time.perf_counter()
        b.control(tau, x, OutletHistory(y, dt))
        out.append(time.perf_counter() - t0)
    return out


def _step_s(name: str, tau: np.ndarray, dt: float, H: int, steps: int = 2000, warm: int = 200) -> list[float]:
    b = make_backend(name)
    rng = np.random.default_rng(1)
    x, hist = rng.normal(size=tau.size), OutletHistory(rng.normal(size=H), dt)
    for _ in range(warm):
        b.control(tau, x, hist)
    out = []
    for _ in range(steps):
        t0 = time.perf_counter()
        b.control(tau, x, hist)
        out.append(time.perf_counter() - t0)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    s = np.linspace(0.0, 1.0, 21)
    dt = 0.005
    res = {}
    for case, tau in (("paper-d1", 3 + 0.5 * np.cos(5 * np.arccos(s))), ("paper-d2", 0.5 * np.exp(-1.6 * s))):
        H = history_length(tau.max(), dt)
        for name in ("deeponet", "exact"):
            nd = np.array(_new_delay_s(name, tau, dt, H, args.repeats)) * 1e3
            st = np.array(_step_s(name, tau, dt, H)) * 1e6
            res[f"{case} {name}"] = {"H": H, "new_delay_ms_median": float(np.median(nd)),
                                     "new_delay_ms_p90": float(np.percentile(nd, 90)),
                                     "step_us_median": float(np.median(st)),
                                     "step_us_p99": float(np.percentile(st, 99))}
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print("| case | backend | H | new delay [ms] median / p90 | control step [µs] median / p99 |")
        print("|---|---|---:|---|---|")
        for k, v in res.items():
            case, name = k.split()
            print(f"| {case} | {name} | {v['H']} | {v['new_delay_ms_median']:.2f} / {v['new_delay_ms_p90']:.2f} | "
                  f"{v['step_us_median']:.1f} / {v['step_us_p99']:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
