"""``pide replay RUN.mcap``: the replay's command line (its options; the bus replay's start, the offline one's run).

What it does is :mod:`recorder.replay`: :func:`~recorder.replay.prepare_replay` and
:class:`~recorder.replay.ReplayNode` on the bus, :func:`~recorder.replay.replay_offline` without it.
"""

from __future__ import annotations

import argparse

from controller.backends import available
from pide_cli.node_command import run_node_command
from pide_cli.session_args import add_session_args
from recorder.replay import (
    DEFAULT_ANSWER_TIMEOUT_S,
    DEFAULT_WAIT_TIMEOUT_S,
    ROLE,
    ReplayNode,
    prepare_replay,
    replay_offline,
)

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide replay``."""
    parser.add_argument("mcap", help="recorded run (.mcap)")
    parser.add_argument("--offline", action="store_true", help="evaluate --backend on the states, no middleware")
    parser.add_argument("--backend", default="exact",
                        help=f"offline: backend to evaluate: {', '.join(available())} (default: %(default)s)")
    parser.add_argument("--checkpoint", help="offline: checkpoint of a learned backend (default: the shipped one)")
    parser.add_argument("--rate", default="original",
                        help="bus: 'original' timing, 'max', or a rate in Hz (default: %(default)s)")
    parser.add_argument("--run", default=None, help="bus: run id of the replay (default: <original>-replay)")
    parser.add_argument("--wait-for", default="controller",
                        help="bus: nodes to wait for before publishing, '' for none (default: %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=DEFAULT_WAIT_TIMEOUT_S,
                        help="bus: seconds to wait for the --wait-for nodes (default: %(default)s)")
    parser.add_argument("--answer-timeout", type=float, default=DEFAULT_ANSWER_TIMEOUT_S,
                        help="bus: seconds to wait for the last answers after the last state (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    add_session_args(parser)


def _prepare(args: argparse.Namespace):
    return prepare_replay(args.mcap, run=args.run, rate=args.rate, wait_for=args.wait_for,
                          wait_timeout_s=args.wait_timeout, answer_timeout_s=args.answer_timeout)


def _make(session, args: argparse.Namespace, prepared, bus) -> ReplayNode:
    log, run, wait = prepared
    return ReplayNode(session, log, run, args.rate, wait, args.wait_timeout, args.answer_timeout, bus=bus,
                      human=not args.json)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide replay``."""
    if not args.offline:
        return run_node_command("replay", args, _prepare, _make, role=ROLE, print_json=args.json)
    return replay_offline(args.mcap, args.backend, args.checkpoint, as_json=args.json)
