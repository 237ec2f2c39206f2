"""The fuzzing properties of tests/test_fuzz.py (pide_testkit.fuzz) with many more examples, and every outcome counted.

Usage::

    python benchmarks/fuzz_long.py [--scale 50] [--seed 0 | --random] [--only NAME ...] [--json]

Each property runs ``scale`` times the examples it has in the test suite (an example of a decoder
property holds a payload and up to ten mutations of it: every one is a case). The output gives, per
property, the examples, the cases, the wall time and the outcomes (``valid``, ``SchemaError: <reason>``,
``ExpressionError``, ...). Any other exception, or a property violated, stops with hypothesis' minimal
failing example and exit status 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pide_testkit import fuzz  # noqa: E402


def run(scale: float, derandomize: bool, only: list[str] | None) -> dict:
    """Run the properties; return ``{name: {"examples", "cases", "seconds", "outcomes"}}``."""
    out = {}
    for name, (_strategy, _check, examples, _batched) in fuzz.PROPERTIES.items():
        if only and name not in only:
            continue
        n = max(1, int(examples * scale))
        outcomes: Counter[str] = Counter()
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")   # overflow in random arrays, SyntaxWarning of ast.parse
            fuzz.property_test(name, n, derandomize, on_outcome=lambda o, seen=outcomes: seen.update([o]))()
        out[name] = {"examples": n, "cases": sum(outcomes.values()), "seconds": round(time.perf_counter() - t0, 2),
                     "outcomes": dict(outcomes.most_common())}
        top = ", ".join(f"{k} {v}" for k, v in outcomes.most_common(3))
        print(f"{name:24s} examples {n:7d}  cases {out[name]['cases']:8d}  {out[name]['seconds']:8.1f} s  ({top})",
              file=sys.stderr, flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scale", type=float, default=50.0,
                   help="examples = scale x the test suite's (default: %(default)s)")
    p.add_argument("--random", action="store_true", help="a new random seed (default: the tests' fixed one)")
    p.add_argument("--only", nargs="*", choices=sorted(fuzz.PROPERTIES), help="run only these properties")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on stdout")
    args = p.parse_args(argv)
    if not args.scale > 0:
        print("fuzz_long: --scale must be > 0", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        res = run(args.scale, not args.random, args.only)
    except Exception as exc:  # noqa: BLE001 - hypothesis re-raises the failing example's exception
        print(f"fuzz_long: a property failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    total = {"examples": sum(r["examples"] for r in res.values()), "cases": sum(r["cases"] for r in res.values()),
             "seconds": round(time.perf_counter() - t0, 1), "unhandled_exceptions": 0}
    if args.json:
        print(json.dumps({"properties": res, "total": total, "scale": args.scale, "derandomize": not args.random},
                         sort_keys=True))
    else:
        print(f"total: {total['examples']} examples, {total['cases']} cases, {total['seconds']} s, "
              f"0 unhandled exceptions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
