"""``pide train``: the command line of :mod:`training.train` (fit a learned backend, write its checkpoint)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pide.errors import InputError
from training.train import train

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``pide train``."""
    parser.add_argument("--model", required=True, choices=["deeponet", "deeponet-state", "fno", "gain-operator"],
                        help="which network (required; no default)")
    parser.add_argument("--data", required=True, type=Path,
                        help="data set directory: pide dataset --kernels (deeponet), --operator (deeponet-state, fno) "
                             "or --gains (gain-operator); required, no default")
    parser.add_argument("--out", required=True, type=Path,
                        help="checkpoint to write, e.g. runs/dn/deeponet.safetensors (required; no default)")
    parser.add_argument("--config", default="cpu", choices=["cpu", "paper"],
                        help="named configuration (default: %(default)s)")
    parser.add_argument("--noisy", action="store_true", help="deeponet / fno: train with noisy delays (DN_d, FN_d)")
    parser.add_argument("--minutes", type=float,
                        help="deeponet / fno: wall-time budget the schedule is fitted to, minutes "
                             "(default: the configuration's)")
    parser.add_argument("--steps", type=int,
                        help="deeponet / fno: fixed number of steps instead of --minutes (default: none)")
    parser.add_argument("--grad-weight", type=float,
                        help="deeponet / fno: weight of the input-gradient supervision (0: value loss only; "
                             "default: the configuration's)")
    parser.add_argument("--epochs", type=int,
                        help="gain-operator: override the number of epochs (default: the configuration's)")
    parser.add_argument("--batch-size", type=int, help="override the batch size (default: the configuration's)")
    parser.add_argument("--lr", type=float, help="override the peak learning rate (default: the configuration's)")
    parser.add_argument("--threads", type=int,
                        help="torch CPU threads (0: torch's own choice; default: the configuration's)")
    parser.add_argument("--device", default="cpu", help="torch device (gain-operator; default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the initialisation and the batches (default: %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT.state.safetensors")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing checkpoint OUT (default: refuse it before training)")
    parser.add_argument("--max-minutes", type=float,
                        help="hard stop after the epoch / step that passes this wall time, minutes (default: none)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Train and print the final metrics as JSON."""
    if args.out.exists() and not (args.overwrite or args.resume):
        raise InputError(f"{args.out}: the checkpoint exists; not replaced (choose another --out, --resume to "
                         "continue its training, or --overwrite to replace it)")
    if args.model == "gain-operator":
        ov = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr, "threads": args.threads}
    else:
        if args.config != "cpu":
            raise ValueError(f"--config {args.config}: the {args.model} trainer has the 'cpu' configuration only")
        ov = {"batch_size": args.batch_size, "lr": args.lr, "threads": args.threads, "grad_weight": args.grad_weight}
        if args.steps:
            ov.update({"steps": args.steps, "minutes": None})
        elif args.minutes:
            ov["minutes"] = args.minutes
    res = train(args.model, args.data, args.out, config=args.config, overrides=ov, resume=args.resume,
                max_minutes=args.max_minutes, seed=args.seed, device=args.device, progress=not args.quiet,
                noisy=args.noisy)
    print(json.dumps({"checkpoint": res["path"], **res["meta"]["metrics"]}, indent=1))
    return 0
