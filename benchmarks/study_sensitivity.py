"""Study: the exact law on plants of different fidelity, sensors, delay states, control periods and grids.

Run (CPU heavy: about 12 minutes on 2 shared cores):

    nice python benchmarks/study_sensitivity.py --json docs/results/sensitivity.json --md docs/results/sensitivity.md

It runs the exact law (kernel on the published grid n, gains per delay) in closed loop, T = 16, on

- the paper's upwind plant on the published grid (its delay state is its own u grid), and
- the exact-transport plant (``characteristics``, M = 200 or 400) with point or averaged sensors and the
  delay state as the (n+1)^2 grid u or as the outlet history of y (docs/MATH.md, "The law on the outlet history"),
  its delayed source integrated against the history (the default) or by Heun's end points (the plant before
  issue 17, rows "Heun source"),

for the paper's two examples and for held-out draws of both of the paper's families
(:func:`pide.families.random_scenario`, seeded with ``numpy.random.default_rng([SEED, 2026, class, i])``, a
stream no training set of the project uses).
It reports ``||x(T)|| / ||x0||`` (median and worst over the draws), the largest ratio over the last 4 time units (a
loop that only passes through small values shows there), checks issue 17's targets, measures what the history law
costs (gain build and control step against the grid law, in the same run) and states the byte size of both delay
states.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass

import numpy as np

from controller.backends import make_backend
from pide.delay_state import history_length
from pide.families import random_scenario
from pide.scenario import load_scenario
from plant_sim import make_plant
from plant_sim.characteristics import CharacteristicsPlant
from plant_sim.closed_loop import simulate

SEED = 17
DRAWS = 12
T_END = 16.0
TAIL = 4.0


@dataclass(frozen=True)
class Config:
    """One plant / sensor / delay state / control period / grid setting."""

    scheme: str
    sensor: str
    delay_state: str
    control_period: float
    n: int
    cells: int = 200
    source: str = "quadrature"

    @property
    def plant(self) -> str:
        if self.scheme == "upwind":
            return "upwind"
        return f"characteristics M={self.cells}" + (" (Heun source)" if self.source == "heun" else "")

    def make_plant(self, sc):
        return CharacteristicsPlant(sc, delayed_source=self.source) if self.scheme == "characteristics" else None

    def apply(self, sc):
        kw = dict(n=self.n, control_period=self.control_period, scheme=self.scheme, T=T_END)
        if self.scheme == "characteristics":
            kw.update(plant_cells=self.cells, sensor=self.sensor, delay_state=self.delay_state)
        else:
            kw.update(sensor="point", delay_state="grid")
        return sc.with_overrides(**kw)


def closed_loop(sc, cfg: Config) -> dict:
    """``||x(T)|| / ||x0||`` and the largest ratio over the last TAIL time units (inf: the law's U was not finite)."""
    t0 = time.perf_counter()
    try:
        xn = simulate(sc, make_backend("exact", n=sc.n), plant=cfg.make_plant(sc)).x_norm()
    except ValueError:
        return {"final": float("inf"), "tail_max": float("inf"), "wall_s": time.perf_counter() - t0}
    tail = int(round(TAIL / sc.control_period))
    with np.errstate(over="ignore", invalid="ignore"):
        final, tail_max = float(xn[-1] / xn[0]), float(xn[-tail - 1:].max() / xn[0])
    return {"final": final if np.isfinite(final) else float("inf"),
            "tail_max": tail_max if np.isfinite(tail_max) else float("inf"), "wall_s": time.perf_counter() - t0}


def paper_configs(name: str) -> list[Config]:
    own = 0.025 if name == "paper-d1" else 0.005
    out = [Config("upwind", "point", "grid", cp, n) for n in (20, 40) for cp in sorted({own, 0.005, 0.025})]
    out += [Config("characteristics", sensor, ds, cp, n) for n in (20, 40) for sensor in ("point", "average")
            for ds in ("grid", "history") for cp in (0.025, 0.01, 0.005)]
    out += [Config("characteristics", sensor, "history", cp, 20, cells=400) for sensor in ("point", "average")
            for cp in (0.005, 0.0025)]
    out += [Config("characteristics", sensor, ds, 0.005, 20, source="heun") for sensor in ("point", "average")
            for ds in ("grid", "history")]
    return out


def family_configs(domain: str) -> list[Config]:
    own = 0.025 if domain == "D1" else 0.005
    out = [Config("upwind", "point", "grid", own, 20)]
    out += [Config("characteristics", sensor, ds, cp, 20) for sensor in ("point", "average")
            for ds in ("grid", "history") for cp in (0.025, 0.005)]
    out += [Config("characteristics", sensor, "history", 0.005, 40) for sensor in ("point", "average")]
    out += [Config("characteristics", "point", "history", 0.01, 20)]
    sensor = "point" if domain == "D1" else "average"
    out += [Config("characteristics", sensor, "history", cp, 20, cells=400) for cp in (0.005, 0.0025)]
    out += [Config("characteristics", sensor, "history", 0.005, 20, source="heun") for sensor in ("point", "average")]
    return out


def draws(domain: str, count: int) -> list:
    cls = 1 if domain == "D1" else 2
    return [random_scenario(np.random.default_rng([SEED, 2026, cls, i]), domain, T=T_END)[0] for i in range(count)]


def row_of(case: str, cfg: Config, results: list[dict]) -> dict:
    finals = np.array([r["final"] for r in results])
    tails = np.array([r["tail_max"] for r in results])
    return {"case": case, "plant": cfg.plant, "sensor": cfg.sensor if cfg.scheme == "characteristics" else "grid",
            "delay_state": cfg.delay_state, "control_period": cfg.control_period, "n": cfg.n,
            "loops": len(results), "median": float(np.median(finals)), "worst": float(finals.max()),
            "tail_worst": float(tails.max()), "wall_s": float(sum(r["wall_s"] for r in results))}


def law_cost(repeats: int = 20000) -> dict:
    """Gain build and control step of the history law against the grid law, same state, same process."""
    sc = load_scenario("paper-d1", scheme="characteristics", control_period=0.005)
    plants = [make_plant(sc), make_plant(sc.with_overrides(delay_state="grid"))]
    for k in range(800):                      # past max tau: a state whose history holds no start of the run
        for p in plants:
            p.step(np.sin(0.01 * k))
    o, grid_o = (p.observe() for p in plants)
    out = {}
    builds = {"grid": [], "history": []}
    for _ in range(7):
        for kind, u in (("grid", grid_o.u), ("history", o.history)):
            b = make_backend("exact", n=sc.n)
            t0 = time.perf_counter()
            b.control(o.tau, o.x, u)
            builds[kind].append(time.perf_counter() - t0)
    for kind in builds:
        out[f"build_{kind}_ms_p50"] = float(np.median(builds[kind]) * 1e3)
    steps = {}
    for kind, u in (("grid", grid_o.u), ("history", o.history)):
        b = make_backend("exact", n=sc.n)
        for _ in range(2000):
            b.control(o.tau, o.x, u)
        ts = np.empty(repeats)
        clock = time.perf_counter
        for i in range(repeats):
            t0 = clock()
            b.control(o.tau, o.x, u)
            ts[i] = clock() - t0
        steps[kind] = ts
        out[f"step_{kind}_us_p50"] = float(np.median(ts) * 1e6)
        out[f"step_{kind}_us_p99"] = float(np.percentile(ts, 99) * 1e6)
    out["step_ratio_p50"] = out["step_history_us_p50"] / out["step_grid_us_p50"]
    out["history_length"] = o.history.length
    return out


def state_bytes() -> list[dict]:
    """float64 bytes of x, tau and either delay state (the arrays only, not the message framing)."""
    out = []
    for name in ("paper-d1", "paper-d2"):
        for n, M in ((20, 200), (100, 200), (100, 400)):
            sc = load_scenario(name, scheme="characteristics", n=n, plant_cells=M)
            H = history_length(sc.problem.profile.tau_max, 1.0 / M)
            out.append({"case": name, "n": n, "M": M, "x_tau_bytes": 2 * 8 * (n + 1), "grid_u_bytes": 8 * (n + 1) ** 2,
                        "history_samples": H, "history_bytes": 8 * H})
    return out


TARGETS = [
    # (what, case, config, statistic, bound)
    ("paper-d1, point sensors", "paper-d1", Config("characteristics", "point", "history", 0.005, 20), "worst", 0.03),
    ("paper-d2, averaged sensors", "paper-d2", Config("characteristics", "average", "history", 0.005, 20), "worst",
     5e-3),
    ("D1 family, point sensors: median", "D1 family", Config("characteristics", "point", "history", 0.005, 20),
     "median", 5e-3),
    ("D1 family, point sensors: every loop", "D1 family", Config("characteristics", "point", "history", 0.005, 20),
     "worst", 0.1),
    ("D2 family, averaged sensors: median", "D2 family", Config("characteristics", "average", "history", 0.005, 20),
     "median", 5e-3),
    ("D2 family, averaged sensors: every loop", "D2 family",
     Config("characteristics", "average", "history", 0.005, 20), "worst", 0.1),
]


def fmt(v: float) -> str:
    return "diverged" if not np.isfinite(v) else f"{v:.1e}"


def markdown(rows: list[dict], targets: list[dict], cost: dict, sizes: list[dict], meta: dict) -> str:
    lines = [f"Machine: {meta['machine']}; `{meta['command']}`; T = {T_END:g}, seed {SEED}, {meta['draws']} held-out "
             f"draws per family; the exact law with the kernel on the published grid n; {meta['wall_s']:.0f} s.", "",
             "## Issue 17 targets (characteristics M = 200, control period 0.005, history delay state, n = 20)", "",
             "| target | measured ‖x(16)‖/‖x0‖ | bound | met |", "|---|---|---|---|"]
    for t in targets:
        lines.append(f"| {t['what']} | {fmt(t['measured'])} | {t['bound']:g} | {'yes' if t['met'] else 'NO'} |")
    lines += ["", "## ‖x(T)‖/‖x0‖ (draws: median / worst; tail: the largest ratio over the last 4 time units)", "",
              "| case | plant | sensor | delay state | control period | n | ‖x(16)‖/‖x0‖ | worst | tail worst |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        med = fmt(r["median"]) if r["loops"] > 1 else fmt(r["worst"])
        worst = fmt(r["worst"]) if r["loops"] > 1 else ""
        lines.append(f"| {r['case']} | {r['plant']} | {r['sensor']} | {r['delay_state']} | {r['control_period']:g} | "
                     f"{r['n']} | {med} | {worst} | {fmt(r['tail_worst'])} |")
    lines += ["", "## What the history law costs (paper-d1, n = 20, H = "
              f"{cost['history_length']}; exact backend, same process)", "",
              "| | grid law | history law |", "|---|---|---|",
              f"| gain build, first call (ms, p50 of 7) | {cost['build_grid_ms_p50']:.1f} | "
              f"{cost['build_history_ms_p50']:.1f} |",
              f"| control step, cached (us, p50 / p99) | {cost['step_grid_us_p50']:.1f} / "
              f"{cost['step_grid_us_p99']:.1f} | {cost['step_history_us_p50']:.1f} / "
              f"{cost['step_history_us_p99']:.1f} |",
              "", f"History step / grid step (p50): {cost['step_ratio_p50']:.2f}.", "",
              "## Size of the delay state (float64 arrays)", "",
              "| case | n | M | x + tau (bytes) | grid u (bytes) | history samples | history (bytes) |",
              "|---|---|---|---|---|---|---|"]
    for s in sizes:
        lines.append(f"| {s['case']} | {s['n']} | {s['M']} | {s['x_tau_bytes']} | {s['grid_u_bytes']} | "
                     f"{s['history_samples']} | {s['history_bytes']} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=DRAWS, help="held-out draws per family (default: %(default)s)")
    ap.add_argument("--json", help="write the rows, targets, costs and sizes here")
    ap.add_argument("--md", help="write the markdown tables here")
    args = ap.parse_args()
    t_start = time.perf_counter()
    rows: list[dict] = []
    for name in ("paper-d1", "paper-d2"):
        base = load_scenario(name)
        for cfg in paper_configs(name):
            rows.append(row_of(name, cfg, [closed_loop(cfg.apply(base), cfg)]))
        print(f"{name}: {len(paper_configs(name))} settings", file=sys.stderr)
    for domain in ("D1", "D2"):
        family = draws(domain, args.draws)
        for cfg in family_configs(domain):
            rows.append(row_of(f"{domain} family", cfg, [closed_loop(cfg.apply(sc), cfg) for sc in family]))
            print(f"{domain} family: {cfg}", file=sys.stderr)
    targets = []
    for what, case, cfg, stat, bound in TARGETS:
        r = next(r for r in rows if r["case"] == case and r["plant"] == cfg.plant and r["sensor"] == cfg.sensor
                 and r["delay_state"] == cfg.delay_state and r["control_period"] == cfg.control_period
                 and r["n"] == cfg.n)
        targets.append({"what": what, "measured": r[stat], "bound": bound, "met": bool(r[stat] <= bound)})
    cost = law_cost()
    sizes = state_bytes()
    meta = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
                       f"numpy {np.__version__}",
            "command": "nice python benchmarks/study_sensitivity.py --json docs/results/sensitivity.json "
                       "--md docs/results/sensitivity.md" + (f" --draws {args.draws}" if args.draws != DRAWS else ""),
            "draws": args.draws, "seed": SEED, "T": T_END, "wall_s": time.perf_counter() - t_start}
    md = markdown(rows, targets, cost, sizes, meta)
    print(md)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"meta": meta, "targets": targets, "rows": rows, "law_cost": cost, "state_bytes": sizes}, fh,
                      indent=1)
    if args.md:
        with open(args.md, "w") as fh:
            fh.write(md)
    return 0 if all(t["met"] for t in targets) else 1


if __name__ == "__main__":
    raise SystemExit(main())
