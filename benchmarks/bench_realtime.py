"""A steady realtime loop: ``pide up --mode realtime`` with the recorder, each Linux knob tried alone and together.

Usage::

    python benchmarks/bench_realtime.py [--rate 1000] [--seconds 120] [--knobs none pin fifo mlockall gc all]
                                        [--json docs/results/bench_realtime.json]

For every knob set it runs one ``pide up --mode realtime --rate RATE`` of ``--seconds`` wall seconds (the plant
and the controller get the knob; the recorder runs at its usual lower priority) and reports deadline misses
(count and share of the ticks), the round trip (p50, p99, p99.9, max), lost messages and the RSS of each node
(:func:`faults.soak`). The configurations run one after another on the same machine; the load average over
each run is recorded with it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from faults import soak  # noqa: E402

KNOBS = {
    "none": [],
    "pin": ["--pin"],
    "fifo": ["--fifo", "50"],
    "mlockall": ["--mlockall"],
    "gc": ["--gc-freeze"],
    "all": ["--pin", "--fifo", "50", "--mlockall", "--gc-freeze"],
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate", type=float, default=1000.0, help="plant rate [Hz] (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=120.0, help="wall seconds per run (default: %(default)s)")
    p.add_argument("--knobs", nargs="+", default=list(KNOBS), choices=list(KNOBS),
                   help="knob sets to run, in order (default: all)")
    p.add_argument("--json", help="also write the results to this file (default: none)")
    args = p.parse_args()
    rows = []
    for name in args.knobs:
        with tempfile.TemporaryDirectory(prefix=f"pide-rt-{name}-") as d:
            r = soak(Path(d), args.seconds, rate=args.rate, extra=tuple(KNOBS[name]))
        ticks = r.get("steps") or 0
        row = {"knobs": name, "options": " ".join(KNOBS[name]) or "-", "steps": ticks,
               "deadline_misses": r.get("deadline_misses"),
               "miss_pct": 100.0 * (r.get("deadline_misses") or 0) / ticks if ticks else None,
               "rtt_us": r.get("rtt_us"), "lost": r.get("lost"), "published": r.get("published"),
               "recorded": r.get("recorded"), "exit_code": r.get("exit_code"), "load_avg_1min": r.get("load_avg_1min"),
               "rss_spread_mb": {k: v.get("spread_mb") for k, v in r.get("rss", {}).items()},
               "command": r.get("command")}
        rows.append(row)
        rt = row["rtt_us"] or {}
        print(f"{name:9} misses {row['deadline_misses']} ({row['miss_pct']:.3g} %)  rtt p50 {rt.get('p50', 0):.0f} "
              f"p99 {rt.get('p99', 0):.0f} p99.9 {rt.get('p99.9', 0):.0f} max {rt.get('max', 0):.0f} us  lost "
              f"{row['lost']}  load {row['load_avg_1min']}", flush=True)
    out = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
           "rate_hz": args.rate, "seconds": args.seconds, "results": rows}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
