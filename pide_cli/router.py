"""``pide router``: a Zenoh router, for running the nodes in client mode or across hosts.

Routers connect to each other into a mesh (``--connect`` another router's endpoint); nodes in
client mode connect to their host's router. This is the same Zenoh router as the ``zenohd`` of
docker-compose.yml, from the Python package, so a test or a host without the zenohd binary can
run one. It routes until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import sys

from services.node import EXIT_OK, EXIT_USAGE, stop_on_signals
from services.session import add_session_args, open_session, options_from_args


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the router's options (the session options; ``--zenoh-mode`` is ignored: always router)."""
    add_session_args(parser)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide router``."""
    try:
        args.zenoh_mode = "peer"          # validated as a peer (listen and connect allowed), opened as a router
        opts = options_from_args(args)
        if not opts.listen:
            raise ValueError("a router needs --listen ENDPOINT (where the nodes and other routers connect)")
        opts.mode = "router"
    except ValueError as exc:
        print(f"pide router: {exc}", file=sys.stderr)
        return EXIT_USAGE
    stop = stop_on_signals()
    try:
        session = open_session(opts)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError, e.g. the address is in use
        print(f"pide router: cannot start on {', '.join(opts.listen)}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"pide router: routing on {', '.join(opts.listen)}"
          + (f", connected to {', '.join(opts.connect)}" if opts.connect else ""), file=sys.stderr, flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return EXIT_OK
