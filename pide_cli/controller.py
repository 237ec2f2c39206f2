"""``pide controller``: the controller node's command line (options, their translation into a
:class:`~controller.config.ControllerConfig`, the node's start).

The node itself is :class:`controller.node.ControllerNode`.
"""

from __future__ import annotations

import argparse
import os

from controller.backends import available
from controller.config import DEFAULT_META_TIMEOUT_S, ControllerConfig
from controller.node import ROLE, ControllerNode
from pide_cli.backend_args import add_guard_arg, add_tau_noise_arg
from pide_cli.node_command import run_node_command
from pide_cli.rt_args import add_rt_args
from pide_cli.session_args import add_session_args
from services.enums import NodeName

__all__ = ["configure", "config_from_args", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the controller's options."""
    parser.add_argument("--backend", default="exact",
                        help=f"backend applied: {', '.join(available())} (default: %(default)s)")
    parser.add_argument("--shadow", default=os.environ.get("PIDE_SHADOW") or None,
                        help="second backend computed on the same input, published on pide/<run>/shadow/<name> "
                             "and never applied (env PIDE_SHADOW; default: none)")
    parser.add_argument("--checkpoint", help="checkpoint of a learned --backend (default: the shipped one)")
    parser.add_argument("--shadow-checkpoint", help="checkpoint of a learned --shadow (default: the shipped one)")
    parser.add_argument("--kernel-n", type=int,
                        help="exact backend: grid on which the kernel is solved (default: the run's n)")
    add_guard_arg(parser)
    add_tau_noise_arg(parser)
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--run", default=None, help="run id to serve: key prefix pide/<run>/ (default: default)")
    g.add_argument("--runs", default=None, metavar="PATTERN",
                   help="serve every run matching PATTERN, with Zenoh wildcards: 'fleet/*' (default: one run)")
    parser.add_argument("--replica", default=None, metavar="NAME",
                        help="share the runs with other controllers of the same --replica-group by rendezvous "
                             "hashing (default: serve every run alone)")
    parser.add_argument("--replica-group", default="default", help="replica group (default: %(default)s)")
    parser.add_argument("--join", action="store_true",
                        help="serve the run even if another controller already does (default: refuse)")
    parser.add_argument("--exit-on-end", action="store_true",
                        help="exit when the run ends (the plant's end summary, or its liveliness token gone); "
                             "with --runs, when every run seen has ended (default: serve until stopped)")
    parser.add_argument("--meta-timeout", type=float, default=DEFAULT_META_TIMEOUT_S,
                        help="seconds a run metadata query may take (default: %(default)s)")
    parser.add_argument("--wait-for", default="",
                        help="comma-separated nodes of the run (recorder, plant) to see alive before declaring "
                             "that this controller serves it, so that no control is put before they are reached "
                             "(pide up: recorder; default: none)")
    add_session_args(parser)
    add_rt_args(parser)


def config_from_args(args: argparse.Namespace) -> ControllerConfig:
    """The validated settings of ``pide controller`` from its parsed options."""
    return ControllerConfig(runs=args.runs or args.run or "default", backend=args.backend, shadow=args.shadow,
                            checkpoint=args.checkpoint, shadow_checkpoint=args.shadow_checkpoint,
                            kernel_n=args.kernel_n, guard=args.guard, tau_noise=args.tau_noise,
                            meta_timeout_s=args.meta_timeout, replica=args.replica, group=args.replica_group,
                            exit_on_end=args.exit_on_end, join=args.join,
                            wait_for=tuple(n.strip() for n in args.wait_for.split(",") if n.strip())).validate()


def _make(session, args, config: ControllerConfig, bus) -> ControllerNode:
    return ControllerNode(session, config, bus=bus)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide controller``."""
    return run_node_command(NodeName.CONTROLLER, args, config_from_args, _make, role=ROLE)
