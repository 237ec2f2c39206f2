"""Study: how the sampled exact law behaves on plants of different fidelity and sensor grids.

Run:  python benchmarks/study_sensitivity.py [--T 16] [--json out.json]

For each paper example it runs the exact law (gains on the published grid n) on
- the paper's upwind plant on the published grid, and
- the exact-transport plant on a fine grid M with point-sampled or averaged sensors,
and prints ||x(t)|| / ||x0|| at a few times.
"""

from __future__ import annotations

import argparse
import json

from controller.backends import make_backend
from plant_sim.closed_loop import simulate
from pide.scenario import load_scenario

TIMES = (2, 4, 8, 16)


def row(name: str, n: int, scheme: str, M: int | None, sensor: str, T: float) -> dict:
    kw = {"n": n, "scheme": scheme, "T": T}
    if scheme == "characteristics":
        kw.update(plant_cells=M, sensor=sensor)
    sc = load_scenario(name, **kw)
    traj = simulate(sc, make_backend("exact", n=n))
    xn = traj.x_norm()
    out = {"scenario": name, "n": n, "plant": scheme if scheme == "upwind" else f"characteristics M={M}",
           "sensor": sensor if scheme == "characteristics" else "grid", "wall_s": traj.wall_s}
    for t in TIMES:
        if t <= T:
            out[f"t={t}"] = float(xn[int(round(t / sc.control_period))] / xn[0])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=16.0)
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    for name in ("paper-d1", "paper-d2"):
        for n in (20, 40):
            rows.append(row(name, n, "upwind", None, "grid", args.T))
            for M in (200, 400):
                for sensor in ("point", "average"):
                    rows.append(row(name, n, "characteristics", M, sensor, args.T))
    cols = [f"t={t}" for t in TIMES if t <= args.T]
    print("| scenario | n | plant | sensor | " + " | ".join(f"‖x({c[2:]})‖/‖x0‖" for c in cols) + " |")
    print("|---" * (4 + len(cols)) + "|")
    for r in rows:
        print(f"| {r['scenario']} | {r['n']} | {r['plant']} | {r['sensor']} | " + " | ".join(f"{r[c]:.1e}" for c in cols) + " |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
