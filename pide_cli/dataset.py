"""``pide dataset``: the command line of :mod:`training.dataset` (closed-loop training data under the exact law)."""

from __future__ import annotations

import argparse
from pathlib import Path

from training.dataset import generate_gains, generate_trajectories

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``pide dataset``."""
    parser.add_argument("--out", required=True, type=Path, help="output directory (required; no default)")
    parser.add_argument("--d1", type=int, default=200, help="number of D1 pairs (paper: 1600; default: %(default)s)")
    parser.add_argument("--d2", type=int, default=40, help="number of D2 pairs (paper: 320; default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the draws and the split (default: %(default)s)")
    parser.add_argument("--scheme", default="upwind",
                        help="plant scheme: upwind (paper) or characteristics (default: %(default)s)")
    parser.add_argument("--n", type=int, default=20, help="grid intervals (default: %(default)s, i.e. 21 points)")
    parser.add_argument("--T", type=float, default=15.0,
                        help="final time of each closed loop, s (default: %(default)s)")
    parser.add_argument("--gains", action="store_true",
                        help="write (tau, w_x, W_u) pairs for the gain operator instead of trajectories")
    parser.add_argument("--kernels", action="store_true",
                        help="write a kernel data set (delays and the delay-dependent part of their kernels) for the "
                             "kernel DeepONet, `pide train --model deeponet` (training.kernel_data); --count delays")
    parser.add_argument("--count", type=int, default=8000,
                        help="--kernels: delays drawn (default: %(default)s)")
    parser.add_argument("--wide-frac", type=float, default=0.4,
                        help="--kernels: share of delays from the wider D2 family (default: %(default)s)")
    parser.add_argument("--operator", action="store_true",
                        help="write an operator data set (delays, exact gains, a bank of states from three plants) "
                             "for the deeponet and fno trainers (training.operator_data)")
    parser.add_argument("--loops-d1", type=int, default=160,
                        help="--operator: bank loops per plant variant, D1 (default: %(default)s)")
    parser.add_argument("--loops-d2", type=int, default=200,
                        help="--operator: bank loops per plant variant, D2 (default: %(default)s)")
    parser.add_argument("--test-d1", type=int, default=60,
                        help="--operator: held-out test pairs, D1 (default: %(default)s)")
    parser.add_argument("--test-d2", type=int, default=40,
                        help="--operator: held-out test pairs, D2 (default: %(default)s)")
    parser.add_argument("--noisy-frac", type=float, default=0.0,
                        help="--gains: extra fraction of sanitized noisy delays; --kernels: share of delays stored "
                             "once more as a filtered noisy measurement (default: %(default)s)")
    parser.add_argument("--noise-sigma", type=float, default=0.05,
                        help="--gains, --kernels: noise std, s (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Generate the data set; print a summary."""
    if args.kernels:
        from training.kernel_data import generate_kernel_data

        meta = generate_kernel_data(args.out, count=args.count, seed=args.seed, n=args.n, wide_frac=args.wide_frac,
                                    noisy_frac=args.noisy_frac, noise_sigma=args.noise_sigma,
                                    progress=not args.quiet)
        c = meta["counts"]
        print(f"{args.out}: kernel data set {meta['hash']} ({meta['rows']} rows from {meta['count']} delays; train "
              f"{c['train']}, val {c['val']}, test {c['test']}) in {meta['seconds']} s")
        return 0
    if args.operator:
        from training.operator_data import generate_operator_data

        meta = generate_operator_data(args.out, d1=args.d1, d2=args.d2, seed=args.seed, n=args.n,
                                      test_d1=args.test_d1, test_d2=args.test_d2, loops_d1=args.loops_d1,
                                      loops_d2=args.loops_d2, T=args.T, progress=not args.quiet)
        c = meta["counts"]
        print(f"{args.out}: operator data set {meta['hash']} (train {c['train']}, val {c['val']}, "
              f"test {c['test']} pairs; {meta['states']} bank states) in {meta['seconds']} s")
        return 0
    if args.gains:
        meta = generate_gains(args.out, args.d1, args.d2, seed=args.seed, n=args.n,
                              noisy_frac=args.noisy_frac, noise_sigma=args.noise_sigma,
                              progress=not args.quiet)
    else:
        meta = generate_trajectories(args.out, args.d1, args.d2, seed=args.seed, scheme=args.scheme,
                                     n=args.n, T=args.T, progress=not args.quiet)
    counts = ", ".join(f"{sp}: {c['pairs']} pairs" + (f" / {c['samples']} samples" if "samples" in c else "")
                       for sp, c in meta["counts"].items())
    print(f"{args.out}: {meta['kind']} data set {meta['hash']} ({counts}) in {meta['seconds']} s")
    return 0
