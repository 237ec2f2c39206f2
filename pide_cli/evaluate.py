"""``pide evaluate``: the command line of :mod:`training.evaluate` (the learned backends against the exact law)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pide.errors import InputError
from training.evaluate import DEFAULT_MODELS, DEFAULT_RUNS, evaluate, merge, write_results

__all__ = ["configure", "checkpoint_args", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``pide evaluate``."""
    parser.add_argument("--data", type=Path, default=Path("data/op"),
                        help="operator data set with the held-out test pairs (pide dataset --operator; "
                             "default: %(default)s)")
    parser.add_argument("--models", default=",".join(DEFAULT_MODELS),
                        help="comma-separated learned backends (default: %(default)s)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="MODEL=PATH",
                        help="use this checkpoint for MODEL (repeatable; default: the shipped ones)")
    parser.add_argument("--variants",
                        help="comma-separated plant variants (default: "
                             "upwind,upwind-late,characteristics,characteristics-history)")
    parser.add_argument("--no-guard", action="store_true", help="skip the guarded runs")
    parser.add_argument("--T", type=float, default=15.0, help="closed-loop horizon, s (default: %(default)s)")
    parser.add_argument("--pairs", type=int, help="at most this many held-out pairs per class (default: all)")
    parser.add_argument("--plots", type=Path, help="directory for the Fig. 5 reproduction (default: no plots)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the tables")
    parser.add_argument("--out", type=Path, help="also write the JSON results to this file (default: none)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out file (default: refuse it before evaluating)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--merge", nargs="+", type=Path, metavar="JSON",
                        help="merge the --out files of evaluations of different models instead of evaluating "
                             "(default: evaluate)")


def checkpoint_args(items: list[str]) -> dict:
    """``--checkpoint MODEL=PATH`` options as ``{model: path}``; ValueError naming a malformed one."""
    cks = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--checkpoint {item!r}: expected MODEL=PATH")
        k, v = item.split("=", 1)
        cks[k] = v
    return cks


def run(args: argparse.Namespace) -> int:
    """Evaluate (or merge earlier results) and print the tables (or JSON)."""
    if args.out and args.out.exists() and not args.overwrite:
        raise InputError(f"{args.out}: the results file exists; not replaced (choose another --out, or --overwrite "
                         "to replace it)")
    if args.merge:
        res = merge([json.loads(Path(p).read_text()) for p in args.merge])
    else:
        res = evaluate([m for m in args.models.split(",") if m], checkpoints=checkpoint_args(args.checkpoint),
                       data_dir=args.data, T=args.T, per_class=args.pairs,
                       variants=args.variants.split(",") if args.variants else None,
                       runs=[r for r in DEFAULT_RUNS if not (args.no_guard and r[2])], plots=args.plots,
                       progress=not args.quiet and not args.json)
    write_results(res, args.out, args.json, overwrite=args.overwrite)
    return 0
