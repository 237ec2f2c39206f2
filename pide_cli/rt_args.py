"""The realtime knobs as options of the node commands, and their translation into :class:`services.rt_knobs.RtKnobs`."""

from __future__ import annotations

import argparse
import os

from services.rt_knobs import RtKnobs

__all__ = ["add_rt_args", "knobs_from_args", "knob_argv"]


def add_rt_args(parser: argparse.ArgumentParser) -> None:
    """The realtime knobs as options."""
    g = parser.add_argument_group("realtime knobs (Linux)")
    g.add_argument("--cpus", default="", metavar="LIST",
                   help="pin the process to these CPUs, e.g. 1 or 0,1 (default: no pinning)")
    g.add_argument("--fifo", type=int, default=0, metavar="PRIO",
                   help="run under SCHED_FIFO at this priority 1..99, needs CAP_SYS_NICE (default: 0, the normal "
                        "scheduler)")
    g.add_argument("--mlockall", action="store_true",
                   help="lock the process's memory in RAM: no page faults in the loop (default: off)")
    g.add_argument("--gc-freeze", action="store_true",
                   help="freeze the start-up objects out of the garbage collector and collect less often "
                        "(default: off)")


def knobs_from_args(args: argparse.Namespace) -> RtKnobs:
    """Validated :class:`RtKnobs` from parsed options (``ValueError`` naming the bad option)."""
    cpus = []
    if args.cpus:
        try:
            cpus = sorted({int(c) for c in str(args.cpus).split(",") if c.strip()})
        except ValueError:
            raise ValueError(f"--cpus must be a comma-separated list of CPU numbers, got {args.cpus!r}") from None
        n = os.cpu_count() or 1
        bad = [c for c in cpus if not 0 <= c < n]
        if bad:
            raise ValueError(f"--cpus {args.cpus}: this machine has CPUs 0..{n - 1}")
    if not 0 <= args.fifo <= 99:
        raise ValueError(f"--fifo must be a priority 1..99 (0: off), got {args.fifo}")
    return RtKnobs(cpus=cpus, fifo_priority=args.fifo, mlockall=args.mlockall, gc_freeze=args.gc_freeze)


def knob_argv(knobs: RtKnobs) -> list[str]:
    """The command-line options that reproduce ``knobs`` (for spawning nodes)."""
    out = []
    if knobs.cpus:
        out += ["--cpus", ",".join(str(c) for c in knobs.cpus)]
    if knobs.fifo_priority:
        out += ["--fifo", str(knobs.fifo_priority)]
    if knobs.mlockall:
        out.append("--mlockall")
    if knobs.gc_freeze:
        out.append("--gc-freeze")
    return out
