"""``pide fleet``: N plants in one process, each its own realtime run ``<prefix>/p<i>`` on the bus.

Serve them with one controller: ``pide controller --runs 'fleet/*'`` (or several replicas:
``--replica a``, ``--replica b``). Prints a JSON summary: round-trip percentiles over all plants,
states, deadline misses, overruns and lost controls (from the controller's summaries).
"""

from __future__ import annotations

import argparse
import json
import sys

from pide.errors import PideError
from plant_sim.fleet import FleetNode, fleet_scenarios
from plant_sim.node import DEFAULT_HOLD_S, DEFAULT_WAIT_TIMEOUT_S
from services import keys
from services.enums import NodeStatus
from services.node import EXIT_USAGE, stop_on_signals
from services.session import add_session_args, open_session, options_from_args

DEFAULT_PLANTS = 10
DEFAULT_FLEET_RATE_HZ = 100.0
DEFAULT_FLEET_T = 15.0


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide fleet``."""
    parser.add_argument("--plants", type=int, default=DEFAULT_PLANTS, help="number of plants (default: %(default)s)")
    parser.add_argument("--rate", type=float, default=DEFAULT_FLEET_RATE_HZ,
                        help="control periods per wall second of every plant [Hz] (default: %(default)s)")
    parser.add_argument("--T", type=float, default=DEFAULT_FLEET_T, help="horizon of every plant (default: %(default)s)")
    parser.add_argument("--family", choices=("D1", "D2", "both"), default="both",
                        help="delay family of the plants; both alternates D2 and D1 (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the plants' delays and x0 (default: %(default)s)")
    parser.add_argument("--prefix", default="fleet", help="run ids are <prefix>/p<i> (default: %(default)s)")
    parser.add_argument("--hold", type=float, default=DEFAULT_HOLD_S,
                        help="fallback hold of every plant [s] (default: %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=DEFAULT_WAIT_TIMEOUT_S,
                        help="seconds to wait for a controller to serve every run, 0: do not wait "
                             "(default: %(default)s)")
    add_session_args(parser)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide fleet``."""
    try:
        if not 1 <= args.plants <= 10_000:
            raise ValueError(f"--plants must be between 1 and 10000, got {args.plants}")
        if not args.rate > 0:
            raise ValueError(f"--rate must be > 0 Hz, got {args.rate}")
        keys.check_run(args.prefix)
        scenarios = fleet_scenarios(args.plants, args.seed, args.family, T=args.T)
        opts = options_from_args(args)
    except (PideError, ValueError) as exc:
        print(f"pide fleet: {exc}", file=sys.stderr)
        return EXIT_USAGE
    stop = stop_on_signals()
    with FleetNode(open_session(opts), scenarios, args.prefix, args.rate, args.hold) as node:
        node.start()
        if args.wait_timeout > 0:
            missing = node.wait_for_controllers(args.wait_timeout, stop)
            if missing:
                print(f"pide fleet: no controller serves {len(missing)} of {args.plants} runs after "
                      f"{args.wait_timeout} s (e.g. {missing[0]}); start one with: pide controller --runs "
                      f"'{args.prefix}/*' --connect <this fleet's endpoint>", file=sys.stderr)
                return 1
        result = node.serve(stop)
    lost = result.summary["lost"]
    if lost is None:
        # controllers that keep serving (no --exit-on-end) or died send no summary: the count is unknown, not bad
        print(f"pide fleet: lost controls unknown: controller summaries arrived for "
              f"{result.summary['runs_with_controller_summary']} of {args.plants} runs", file=sys.stderr, flush=True)
    print(json.dumps({"status": result.status.value, "reason": result.reason, **result.summary}, sort_keys=True))
    return 0 if result.status is NodeStatus.OK and not lost else 1
