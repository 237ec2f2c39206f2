"""``pide plant``: the plant node's command line (options, their checks, the node's start).

The node itself is :class:`plant_sim.node.PlantNode`; the run-pacing options are shared with ``pide up``
(:func:`add_run_args`, :func:`settings_from_args`).
"""

from __future__ import annotations

import argparse
import math

from pide_cli.node_command import run_node_command
from pide_cli.rt_args import add_rt_args
from pide_cli.scenario_args import add_scenario_args, scenario_from_args
from pide_cli.session_args import add_session_args
from plant_sim.node import ROLE, PlantNode
from plant_sim.settings import (
    DEFAULT_HOLD_S,
    DEFAULT_LINGER_S,
    DEFAULT_MISS_BUDGET_PCT,
    DEFAULT_RATE_HZ,
    DEFAULT_REPUBLISH_S,
    DEFAULT_TIMEOUT_S,
    PlantSettings,
)
from services import keys
from services.enums import NodeName, RunMode

__all__ = ["add_run_args", "settings_from_args", "configure", "run"]


def add_run_args(parser: argparse.ArgumentParser) -> None:
    """The run-pacing options shared by ``pide plant`` and ``pide up``."""
    parser.add_argument("--mode", choices=[m.value for m in (RunMode.LOCKSTEP, RunMode.REALTIME)],
                        default=RunMode.LOCKSTEP.value,
                        help="lockstep: each state waits for its control (deterministic, equals pide simulate); "
                             "realtime: a fixed-rate clock with deadline misses and fallback (default: %(default)s)")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                        help="realtime: control periods per wall second [Hz] (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                        help="lockstep: seconds to wait for each control, and for a vanished controller to come "
                             "back (default: %(default)s)")
    parser.add_argument("--hold", type=float, default=DEFAULT_HOLD_S,
                        help="realtime fallback: hold the newest valid U at most this long [s], then U = 0 "
                             "(default: %(default)s)")
    parser.add_argument("--miss-budget", type=float, default=DEFAULT_MISS_BUDGET_PCT, metavar="PCT",
                        help="realtime: the share of deadlines a run may miss [%%]; past it the run ends 'late' "
                             "(exit status 1) (default: %(default)s)")


def settings_from_args(args: argparse.Namespace) -> PlantSettings:
    """Validated :class:`PlantSettings` from parsed options."""
    return PlantSettings(mode=RunMode(args.mode), rate_hz=args.rate, timeout_s=args.timeout, hold_s=args.hold,
                         republish_s=getattr(args, "republish", DEFAULT_REPUBLISH_S),
                         miss_budget_pct=getattr(args, "miss_budget", DEFAULT_MISS_BUDGET_PCT)).validate()


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the plant's options."""
    add_scenario_args(parser)
    parser.add_argument("--run", default="default", help="run id: key prefix pide/<run>/ (default: %(default)s)")
    add_run_args(parser)
    parser.add_argument("--republish", type=float, default=DEFAULT_REPUBLISH_S,
                        help="lockstep: publish the awaited state again after this many seconds, 0: never "
                             "(default: %(default)s)")
    parser.add_argument("--wait-for", default="controller",
                        help="comma-separated nodes to wait for before starting (liveliness), '' for none "
                             "(default: %(default)s)")
    parser.add_argument("--wait-timeout", type=float, default=None,
                        help="seconds to wait for the --wait-for nodes, then give up (default: wait until stopped)")
    parser.add_argument("--linger", type=float, default=DEFAULT_LINGER_S,
                        help="seconds to keep the session after the end message, so it drains (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    add_session_args(parser)
    add_rt_args(parser)


def _prepare(args):
    keys.check_run(args.run)
    wait = [keys.check_chunk(w.strip(), "node name") for w in args.wait_for.split(",") if w.strip()]
    if args.wait_timeout is not None and not (args.wait_timeout > 0 and math.isfinite(args.wait_timeout)):
        raise ValueError(f"--wait-timeout must be a finite number of seconds > 0, got {args.wait_timeout}")
    if not (args.linger >= 0 and math.isfinite(args.linger)):
        raise ValueError(f"--linger must be a finite number of seconds >= 0, got {args.linger}")
    return scenario_from_args(args), settings_from_args(args), wait


def _make(session, args, prepared, bus) -> PlantNode:
    sc, settings, wait = prepared
    return PlantNode(session, sc, args.run, settings, bus=bus, wait=wait, wait_timeout_s=args.wait_timeout,
                     linger_s=args.linger)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide plant``."""
    return run_node_command(NodeName.PLANT, args, _prepare, _make, role=ROLE, print_json=args.json)
