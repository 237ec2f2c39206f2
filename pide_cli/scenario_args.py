"""Command-line flags shared by every command that builds a scenario (``plant``, ``simulate``, ``up``)."""

from __future__ import annotations

import argparse


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    """``--scenario`` and its overrides, spelled the same in every command."""
    p.add_argument("--scenario", default="paper-d2",
                   help="preset name (paper-d1, paper-d2) or path to a TOML file (default: %(default)s)")
    p.add_argument("--scheme", choices=["upwind", "characteristics"], help="plant scheme (default: the scenario's)")
    p.add_argument("--n", type=int, help="published grid cells (default: the scenario's, 20 for the presets)")
    p.add_argument("--T", type=float, help="horizon (default: the scenario's)")
    p.add_argument("--control-period", type=float, help="sample-and-hold period of U (default: the scenario's)")
    p.add_argument("--dt", type=float, help="upwind plant step (default: from CFL)")
    p.add_argument("--plant-cells", type=int,
                   help="characteristics plant grid M, a multiple of n (default: the scenario's, 200 for the presets)")
    p.add_argument("--sensor", choices=["point", "average"],
                   help="characteristics plant: point samples or local averages (default: the scenario's, point)")
    p.add_argument("--delay-state", choices=["grid", "history"],
                   help="what the plant gives the controller as the delay state: the (n+1)^2 grid u or the outlet "
                        "history of y (default: the scenario's, else the plant's: history for characteristics, "
                        "grid for upwind, which has no history)")


def scenario_from_args(args):
    """:func:`pide.scenario.load_scenario` with the overrides given on the command line.

    Raises
    ------
    pide.scenario.ScenarioError
        Naming the field that is wrong.
    """
    from pide.scenario import load_scenario

    return load_scenario(args.scenario, n=args.n, T=args.T, scheme=args.scheme, control_period=args.control_period,
                         dt=args.dt, plant_cells=args.plant_cells, sensor=getattr(args, "sensor", None),
                         delay_state=getattr(args, "delay_state", None))
