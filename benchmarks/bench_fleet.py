"""A fleet of plants against one controller: the target point and the largest load that holds the targets.

Usage::

    python benchmarks/bench_fleet.py [--backends exact gain-operator deeponet] [--seconds 120]
                                     [--points 100x100 ...] [--sweep] [--json docs/results/bench_fleet.json]

Each point ``NxHZ`` is one ``pide bench fleet --plants N --rate HZ --seconds S --backend B`` (N plants in one
process, one ``pide controller --runs`` process, loopback peer mode). Targets: round trip p99 <= 2 ms, deadline
misses <= 1 %, lost 0. ``--sweep`` then raises N x rate (doubling the rate at N = 100, then N at that rate) until
a point misses a target, per backend, and reports the largest one that held.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path
from types import SimpleNamespace

from pide_cli import bench_fleet

TARGET_P99_US, TARGET_MISS = bench_fleet.TARGET_P99_US, bench_fleet.TARGET_MISS


def point(backend: str, plants: int, rate: float, seconds: float, replicas: int = 1, procs: int = 1) -> dict:
    args = SimpleNamespace(plants=plants, rate=rate, seconds=seconds, backend=backend, family="both", seed=0,
                           hold=0.25, json=True, replicas=replicas, procs=procs)
    r = bench_fleet.fleet(args)
    r["holds"] = not bench_fleet.why_not(r)
    r["load"] = os.getloadavg()[0]
    print(f"{backend:14} {plants:4d} x {rate:5g} Hz  replicas {replicas}: p99 {r['rtt_us']['p99']:.4g} us, "
          f"misses {100 * r['miss_rate']:.3g} %, lost {r['lost']}  -> {'holds' if r['holds'] else 'misses'}"
          f"  (load {r['load']:.1f})", flush=True)
    return r


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backends", nargs="+", default=["exact", "gain-operator", "deeponet"])
    p.add_argument("--seconds", type=float, default=120.0, help="wall seconds per point (default: %(default)s)")
    p.add_argument("--points", nargs="*", default=["100x100"], help="NxHZ points to run (default: 100x100)")
    p.add_argument("--sweep", action="store_true", help="also search the largest N x rate that holds")
    p.add_argument("--replicas", type=int, default=1, help="controller replicas (default: %(default)s)")
    p.add_argument("--json", help="write the results to this file (default: none)")
    args = p.parse_args()
    out = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
           "seconds": args.seconds, "targets": {"rtt_p99_us": TARGET_P99_US, "miss_rate": TARGET_MISS, "lost": 0},
           "points": [], "largest": {}}
    def keep(r: dict) -> None:
        """Record a point: printed at once and the JSON file rewritten, so an interrupted sweep keeps what it has."""
        out["points"].append(r)
        print(json.dumps(r, sort_keys=True, default=float), flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(out, indent=1, sort_keys=True, default=float))

    for b in args.backends:
        for pt in args.points:
            n, hz = pt.lower().split("x")
            keep(point(b, int(n), float(hz), args.seconds, args.replicas))
        if args.sweep:
            best = None
            for n, hz in [(5, 100), (10, 100), (25, 100), (50, 100), (100, 100), (100, 200), (200, 100), (100, 400),
                          (200, 200), (400, 100)]:
                r = point(b, n, hz, min(args.seconds, 60.0), args.replicas)
                keep(r)
                if r["holds"] and (best is None or n * hz > best[0] * best[1]):
                    best = (n, hz)
                elif not r["holds"] and n * hz > 5 * 100:
                    break
            out["largest"][b] = {"plants": best[0], "rate_hz": best[1], "states_per_s": best[0] * best[1]} \
                if best else None
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, sort_keys=True, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
