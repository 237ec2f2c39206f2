"""``pide fleet``: N plants in one process, each its own realtime run ``<prefix>/p<i>`` on the bus.

Serve them with one controller: ``pide controller --runs 'fleet/*'`` (or several replicas:
``--replica a``, ``--replica b``); started with no endpoint flags, both meet at the local meeting
point. Prints a JSON summary: round-trip percentiles over all plants, states, deadline misses,
overruns and lost controls (from the controller's summaries; ``null`` when they did not all
arrive, which is said on stderr). Exit status 0 when every run ended ok (none ``late``: over its
``--miss-budget`` of missed deadlines) and no control was lost.
"""

from __future__ import annotations

import argparse

from pide.errors import InputError
from plant_sim.fleet import FleetNode, fleet_scenarios
from plant_sim.settings import DEFAULT_HOLD_S, DEFAULT_MISS_BUDGET_PCT, DEFAULT_WAIT_TIMEOUT_S
from services import keys
from services.enums import Role
from services.node import run_node
from services.session import add_session_args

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
    add_session_args(parser)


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
    return fleet_scenarios(args.plants, args.seed, args.family, T=args.T)


def _make(session, args, scenarios, bus) -> FleetNode:
    return FleetNode(session, scenarios, args.prefix, args.rate, args.hold, wait_timeout_s=args.wait_timeout,
                     bus=bus, miss_budget_pct=args.miss_budget)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide fleet``."""
    return run_node("fleet", args, _prepare, _make, role=ROLE)
