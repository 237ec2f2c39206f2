"""The start of every node command: its options checked before any session opens, then
:func:`services.node.run_node`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from pide.errors import PideError
from pide_cli.error_lines import error_line
from pide_cli.rt_args import knobs_from_args
from pide_cli.session_args import options_from_args
from services import runtime
from services.node import EXIT_USAGE, Node, NodeResult, run_node

__all__ = ["run_node_command"]


def run_node_command(command: str, args: argparse.Namespace, prepare: Callable[[argparse.Namespace], Any],
                     make_node: Callable[..., Node | NodeResult], *, role: str | None = None,
                     print_json: bool = True) -> int:
    """Check a node command's options, then run the node (:func:`services.node.run_node`).

    Parameters
    ----------
    command : str
        The verb (``plant``, ``controller``, ``recorder``, ...): logger name and message prefix.
    args : argparse.Namespace
        Parsed options, including the session options of :func:`pide_cli.session_args.add_session_args`
        (and the realtime knobs of :func:`pide_cli.rt_args.add_rt_args` where the command has them).
    prepare : callable
        ``prepare(args) -> object``: validates the options and builds what does not need the bus
        (scenario, backends, files). A :class:`~pide.errors.PideError`, ``ValueError`` or
        ``OSError`` here, or in the session options or the knobs (checked after it), is bad input:
        one line on stderr and exit status 2, before any session is opened.
    make_node : callable
        ``make_node(session, args, prepared, bus) -> Node``: the node (or a :class:`NodeResult` when it
        refuses to serve), as :func:`services.node.run_node` takes it.
    role : str, optional
        The certificate role of secure mode when ``--tls-role`` is not given (default: ``command``).
    print_json : bool
        Print the result's summary as one JSON line on stdout.

    Returns
    -------
    int
        0 when the node's status is ``ok``, 1 when the run failed, 2 for bad input.
    """
    runtime.setup_logging(command)
    try:
        prepared = prepare(args)
        bus = options_from_args(args, default_role=role or command)
        knobs = knobs_from_args(args) if hasattr(args, "fifo") else None
    except (PideError, ValueError, OSError) as exc:
        print(f"pide {command}: {error_line(exc, args)}", file=sys.stderr)
        return EXIT_USAGE
    return run_node(command, bus, lambda session, opts: make_node(session, args, prepared, opts), knobs=knobs,
                    print_json=print_json)
