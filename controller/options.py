"""The options a backend is built with, the same for every command that builds one."""

from __future__ import annotations

import importlib
import inspect

from controller.backends import GUARDS, LEARNED, REGISTRY
from pide.errors import InputError

#: the command-line flag behind each option a command passes on
_FLAGS = {"checkpoint": "--checkpoint", "kernel_n": "--kernel-n"}


def backend_options(backend: str, scenario, checkpoint: str | None = None, kernel_n: int | None = None,
                    guard: str | None = None) -> dict:
    """Options for :func:`controller.backends.make_backend` from a scenario and the command's flags.

    Parameters
    ----------
    backend : str
        Backend name (``--backend``).
    scenario : pide.scenario.Scenario
        Gives the grid ``n`` and the coefficients ``c(s)``, ``f(s, q)``.
    checkpoint : str, optional
        ``--checkpoint`` of a learned backend.
    kernel_n : int, optional
        ``--kernel-n``: the exact backend's kernel grid.
    guard : {None, "exact"}
        ``--guard``: wrap a learned backend in the runtime-assurance guard (it needs the scenario's
        control period, added here).

    Returns
    -------
    dict
        Keyword arguments of ``make_backend`` (with ``guard``: also ``guard`` and ``control_period``).

    Raises
    ------
    pide.errors.InputError
        A flag the backend does not take (``--checkpoint`` for the exact law, ``--kernel-n`` for a
        learned backend), or an unknown backend.
    """
    opts: dict = {"n": scenario.n, "c": scenario.problem.c, "f": scenario.problem.f}
    given = {"checkpoint": checkpoint, "kernel_n": kernel_n}
    takes = accepted_options(backend)
    for name, value in given.items():
        if value is None or value == "":
            continue
        if name not in takes:
            usable = [_FLAGS[k] for k in sorted(takes) if k in _FLAGS]
            raise InputError(f"{_FLAGS[name]} does not apply to the {backend} backend"
                             + (f" (it takes {', '.join(usable)})" if usable else " (it takes no such option)"))
        opts[name] = value
    if guard:
        if backend not in LEARNED:
            raise InputError(f"--guard applies to a learned backend ({', '.join(LEARNED)}), not {backend!r}")
        opts["guard"] = guard
        opts["control_period"] = scenario.control_period
    return opts


def accepted_options(backend: str) -> set[str]:
    """Keyword options the backend's factory takes (from its signature; the registry names the factory)."""
    try:
        module, factory = REGISTRY[backend].split(":")
    except KeyError:
        raise InputError(f"unknown backend {backend!r}; available: {', '.join(sorted(REGISTRY))}") from None
    fn = getattr(importlib.import_module(module), factory)
    params = inspect.signature(fn).parameters.values()
    return {p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def add_guard_arg(parser) -> None:
    """``--guard LAW``: the runtime-assurance guard around a learned backend (same flag in every command)."""
    parser.add_argument("--guard", choices=GUARDS, default=None,
                        help="run a learned backend under the runtime-assurance guard: its U while the monitors hold "
                             "(training envelope, bound and jump of U, decay of the state), this law when one fails, "
                             "back with hysteresis (default: no guard)")
