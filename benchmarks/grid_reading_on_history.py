"""How far a law that reads the delay state on the grid can get on the faithful plant.

Every learned backend of the project takes the delay state as the (n+1)^2 grid; on the
``characteristics-history`` plant (training/plants.py) it resamples the outlet history onto that grid
(``pide.delay_state.as_grid``). This study puts the *exact* gains on that resampled grid ("grid reading",
what a perfect learned grid law would be) beside the exact law on the history itself, on the held-out
pairs of ``pide evaluate`` and the paper's two examples, clean delays:

- ``||x(T)|| / ||x0||`` of each law in charge (T = 15), and how many loops end below 0.05;
- the U error per trajectory ``||U_grid - U_hist||_2 / ||U_hist||_2`` of the grid reading evaluated on the
  history law's own closed-loop states (a shadow, never applied).

``PYTHONPATH=. python benchmarks/grid_reading_on_history.py --data DIR [--pairs 24] [--json]``
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from controller.backends.exact import ExactBackend
from pide.delay_state import as_grid
from training.evaluate import _cases
from training.fleet import run_fleet
from training.operator_data import load_operator_data
from training.plants import PlantVariant, make_variant_plant


class GridReading:
    """The exact gains on the grid read from whatever delay state is given (a history is resampled)."""

    def __init__(self, n: int):
        self.n = n
        self.exact = ExactBackend(n=n)

    def control_batch(self, tau, x, u) -> np.ndarray:
        return self.exact.control_batch(tau, x, as_grid(u, tau, self.n))


def study(data_dir, per_class: int | None, T: float = 15.0) -> dict:
    data = load_operator_data(data_dir)
    cases = _cases(data, per_class, T)
    out: dict = {"data_hash": data.hash, "T": T, "per_class": per_class, "classes": {}}
    for cls in (1, 2):
        group = [c for c in cases if c["class"] == cls]
        pairs = [make_variant_plant(c["sc"], PlantVariant.CHARACTERISTICS_HISTORY) for c in group]
        plants = [p for _, p in pairs]
        sc0 = pairs[0][0]
        tau = np.stack([p.observe().tau for p in plants])
        t0 = time.perf_counter()
        hist = run_fleet(plants, ExactBackend(n=data.n), tau, sc0.steps, sc0.control_period,
                         shadows={"grid": (GridReading(data.n), tau)})
        grid = run_fleet(plants, GridReading(data.n), tau, sc0.steps, sc0.control_period)
        rh, rg, err = hist.ratio(), grid.ratio(), hist.shadow_errors("grid")
        test = np.array([c["case"].startswith("test") for c in group])
        out["classes"][f"D{cls}"] = {
            "loops": int(test.sum()), "control_period": sc0.control_period, "seconds": time.perf_counter() - t0,
            "history_law": {"settled": int(np.sum(rh[test] <= 0.05)), "median": float(np.median(rh[test])),
                            "max": float(np.max(rh[test]))},
            "grid_reading": {"settled": int(np.sum(rg[test] <= 0.05)), "median": float(np.median(rg[test])),
                             "max": float(np.max(rg[test]))},
            "grid_reading_u_error": {"median": float(np.median(err[test])),
                                     "p95": float(np.percentile(err[test], 95)), "max": float(np.max(err[test]))},
            "paper": {c["case"]: {"history_law": float(rh[j]), "grid_reading": float(rg[j]),
                                  "grid_reading_u_error": float(err[j])}
                      for j, c in enumerate(group) if not test[j]},
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="operator data set with the held-out test pairs")
    ap.add_argument("--pairs", type=int, default=24, help="held-out pairs per class (default: %(default)s)")
    ap.add_argument("--json", action="store_true", help="print JSON (default: a table)")
    args = ap.parse_args(argv)
    res = study(args.data, args.pairs)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print("| class | law in charge | loops ≤ 0.05‖x0‖ | median ‖x(T)‖/‖x0‖ | max | paper example |")
    print("|---|---|---:|---:|---:|---:|")
    for cls, r in res["classes"].items():
        paper = next(iter(r["paper"].values()))
        for law, key in (("exact law on the history", "history_law"), ("exact gains on the grid read", "grid_reading")):
            print(f"| {cls} | {law} | {r[key]['settled']}/{r['loops']} | {r[key]['median']:.3g} | {r[key]['max']:.3g} "
                  f"| {paper[key]:.3g} |")
        e = r["grid_reading_u_error"]
        print(f"| {cls} | grid reading's U error on the history law's loops | median {e['median']:.2%} | "
              f"p95 {e['p95']:.2%} | max {e['max']:.2%} | {paper['grid_reading_u_error']:.2%} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
