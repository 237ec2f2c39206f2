"""``pide report RUN.mcap [--plot DIR]``: the report's command line; the report itself is :mod:`recorder.report`."""

from __future__ import annotations

import argparse

from recorder.report import print_report

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``pide report``."""
    parser.add_argument("mcap", help="recorded run (.mcap)")
    parser.add_argument("--plot", metavar="DIR",
                        help="write <run>.latency.png, <run>.x_norm.png and <run>.U.png into DIR (default: none)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace plots of this run already in DIR (default: refuse, nothing is written)")
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object on stdout")


def run(args: argparse.Namespace) -> int:
    """Entry point of ``pide report``: exit 0 with a report, 2 when the file is unreadable or holds nothing."""
    return print_report(args.mcap, plot_dir=args.plot, overwrite=args.overwrite, as_json=args.json)
