"""The backend flags every command shares the same way: ``--guard`` and ``--tau-noise`` (checked by
:func:`controller.options.check_backend_flags`)."""

from __future__ import annotations

import argparse

from controller.backends import GUARDS

__all__ = ["add_guard_arg", "add_tau_noise_arg"]


def add_guard_arg(parser: argparse.ArgumentParser) -> None:
    """``--guard LAW``: the runtime-assurance guard around a learned backend (same flag in every command)."""
    parser.add_argument("--guard", choices=GUARDS, default=None,
                        help="run a learned backend under the runtime-assurance guard: its U while the monitors hold "
                             "(training envelope, bound and jump of U, decay of the state), this law when one fails, "
                             "back with hysteresis (default: no guard)")


def add_tau_noise_arg(parser: argparse.ArgumentParser) -> None:
    """``--tau-noise SIGMA``: the delay filter for noisy delay samples (same flag in every command)."""
    parser.add_argument("--tau-noise", type=float, default=None, metavar="SIGMA",
                        help="standard deviation of the noise of the measured delay samples, s: exact, deeponet and "
                             "deeponet-noisy then smooth them (a spline whose residual matches SIGMA) and project them "
                             "onto the delay class before building the law (default: none; deeponet-noisy: 0.05)")
