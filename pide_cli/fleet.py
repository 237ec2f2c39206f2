"""``pide fleet``: N plants in one process, each its own realtime run ``<prefix>/p<i>`` on the bus.

Serve them with one controller: ``pide controller --runs 'fleet/*'`` (or several replicas:
``--replica a``, ``--replica b``); started with no endpoint flags, both meet at the local meeting
point. Prints a JSON summary: round-trip percentiles over all plants, states, deadline misses,
overruns and lost controls (from the controller's summaries; ``null`` when they did not all
arrive, which is said on stderr). Exit status 0 when every run ended ok (none ``late``: over its
``--miss-budget`` of missed deadlines) and no control was lost.

``--procs K`` spreads the plants over K processes (one Python interpreter each, so the fleet uses K cores):
this process runs the first share and starts K - 1 copies of itself for the others (``--share J``), each
with its own session (on the same endpoints: a child connects to what this one listens on and listens on an
ephemeral port of the same host) and its own JSON summary line; the exit status is the worst of them.
"""


from __future__ import annotations

import argparse
import subprocess
import sys

from pide.errors import InputError
from pide_cli.local import NODE_COMMAND
from pide_cli.node_command import run_node_command
from pide_cli.session_args import add_session_args
from plant_sim.fleet import FleetNode, fleet_scenarios
from plant_sim.settings import DEFAULT_HOLD_S, DEFAULT_MISS_BUDGET_PCT, DEFAULT_WAIT_TIMEOUT_S
from services import keys
from services.enums import Role

__all__ = ["configure", "run"]

#: the certificate role of this command in secure mode (``--tls``) unless ``--tls-role`` says otherwise
ROLE = Role.PLANT

DEFAULT_PLANTS = 10
DEFAULT_FLEET_RATE_HZ = 100.0
DEFAULT_FLEET_T = 15.0


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide fleet``."""
    parser.add_argument("--plants", type=int, default=DEFAULT_PLANTS, help="number of plants (default: %(default)s)")
    parser.add_argument("--rate", type=float, default=DEFAULT_FLEET_RATE_HZ,
                        help="control periods per wall second of every plant [Hz] (default: %(default)s)")
    parser.add_argument("--T", type=float, default=DEFAULT_FLEET_T,
                        help="horizon of every plant (default: %(default)s)")
    parser.add_argument("--family", choices=("D1", "D2", "both"), default="both",
                        help="delay family of the plants; both alternates D2 and D1 (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the plants' delays and x0 (default: %(default)s)")
    parser.add_argument("--prefix", default="fleet", help="run ids are <prefix>/p<i> (default: %(default)s)")
    parser.add_argument("--hold", type=float, default=DEFAULT_HOLD_S,
                        help="fallback hold of every plant [s] (default: %(default)s)")
    parser.add_argument("--miss-budget", type=float, default=DEFAULT_MISS_BUDGET_PCT, metavar="PCT",
                        help="the share of its deadlines each plant may miss [%%]; past it that run ends 'late' and "
                             "the fleet exits 1 (default: %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=DEFAULT_WAIT_TIMEOUT_S,
                        help="seconds to wait for a controller to serve every run, 0: do not wait "
                             "(default: %(default)s)")
    parser.add_argument("--procs", type=int, default=1,
                        help="processes the plants are spread over (one core each; default: %(default)s)")
    parser.add_argument("--share", type=int, default=None, metavar="J",
                        help="with --procs K: run only share J (0..K-1) of the plants and start no other process "
                             "(what --procs gives its children; default: none, share 0 and start the others)")
    add_session_args(parser)


def share_bounds(plants: int, procs: int, share: int) -> tuple[int, int]:
    """Plant numbers ``[first, last)`` of share ``share`` of ``procs`` (as even as the division allows)."""
    return plants * share // procs, plants * (share + 1) // procs


def child_argv(argv: list[str], share: int) -> list[str]:
    """The command line of share ``share``: the parent's, with its ``--listen`` endpoints turned into ``--connect``
    (a child listens on an ephemeral port of the same host) and ``--share``."""
    out: list[str] = []
    it = iter(argv)
    for a in it:
        if a == "--listen":
            ep = next(it, "")
            out += ["--connect", ep, "--listen", ep.rsplit(":", 1)[0] + ":0"]
        elif a.startswith("--listen="):
            ep = a.split("=", 1)[1]
            out += ["--connect", ep, "--listen", ep.rsplit(":", 1)[0] + ":0"]
        else:
            out.append(a)
    return [*out, "--share", str(share)]


def _prepare(args):
    if not 1 <= args.plants <= 10_000:
        raise InputError(f"--plants must be between 1 and 10000, got {args.plants}")
    if not args.rate > 0:
        raise InputError(f"--rate must be > 0 Hz, got {args.rate}")
    if not 0 <= args.miss_budget <= 100:
        raise InputError(f"--miss-budget must be a share of the deadlines between 0 and 100 %, got {args.miss_budget}")
    if not args.wait_timeout >= 0:
        raise InputError(f"--wait-timeout must be >= 0 s, got {args.wait_timeout}")
    keys.check_run(args.prefix)
    if not 1 <= args.procs <= min(64, args.plants):
        raise InputError(f"--procs must be between 1 and the number of plants ({args.plants}, at most 64), "
                         f"got {args.procs}")
    share = 0 if args.share is None else args.share
    if not 0 <= share < args.procs:
        raise InputError(f"--share must be between 0 and --procs - 1, got {args.share}")
    first, last = share_bounds(args.plants, args.procs, share)
    return first, fleet_scenarios(args.plants, args.seed, args.family, T=args.T)[first:last]


def _make(session, args, prepared, bus) -> FleetNode:
    first, scenarios = prepared
    return FleetNode(session, scenarios, args.prefix, args.rate, args.hold, wait_timeout_s=args.wait_timeout,
                     bus=bus, miss_budget_pct=args.miss_budget, first_index=first,
                     width=max(3, len(str(args.plants - 1))))


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide fleet``."""
    children: list[subprocess.Popen] = []
    if args.procs > 1 and args.share is None and 1 <= args.procs <= min(64, args.plants):
        argv = sys.argv[sys.argv.index("fleet") + 1:] if "fleet" in sys.argv else []
        children = [subprocess.Popen([*NODE_COMMAND, "fleet", *child_argv(argv, j)]) for j in range(1, args.procs)]
    try:
        rc = run_node_command("fleet", args, _prepare, _make, role=ROLE)
    finally:
        for c in children:
            try:
                c.wait(timeout=max(60.0, 3 * args.T))
            except subprocess.TimeoutExpired:
                c.terminate()
                c.wait(timeout=10)
    return max([rc, *(c.returncode or 0 for c in children)])
