"""The options a backend is built with, and the one check of the backend flags, the same in every command."""

from __future__ import annotations

import importlib
import inspect
import math

from controller.backends import GUARDS, LEARNED, REGISTRY, available
from pide.errors import InputError
from services import keys

__all__ = ["backend_options", "accepted_options", "check_backend_flags", "TAU_NOISE_MAX"]

#: largest ``--tau-noise`` accepted [time units]
TAU_NOISE_MAX = 1.0

#: the command-line flag behind each option a command passes on
_FLAGS = {"checkpoint": "--checkpoint", "kernel_n": "--kernel-n", "tau_noise": "--tau-noise"}


def check_backend_flags(backend: str, shadow: str | None = None, *, checkpoint: str | None = None,
                        kernel_n: int | None = None, guard: str | None = None, shadow_checkpoint: str | None = None,
                        flags: frozenset[str] | None = None, tau_noise: float | None = None) -> None:
    """Refuse backend flags that cannot work together, in one line naming the flag (every command calls this).

    Parameters
    ----------
    backend, shadow : str
        ``--backend`` and ``--shadow``.
    checkpoint, kernel_n, guard, shadow_checkpoint, tau_noise :
        The other backend flags (None: not given).
    flags : frozenset of str, optional
        The backend flags the calling command has (``--checkpoint``, ``--kernel-n``, ...): a hint
        names only those. Default: all of them.

    Raises
    ------
    pide.errors.InputError
        An unknown backend, a shadow equal to the backend, a flag the backend does not take, a
        guard around a backend that is not learned.
    """
    for name, flag in ((backend, "--backend"), (shadow, "--shadow")):
        if name is None:
            continue
        if name not in REGISTRY:
            raise InputError(f"unknown backend {name!r} for {flag}; available: {', '.join(available())}")
        try:
            keys.check_chunk(name, "backend name")
        except ValueError as exc:
            raise InputError(f"{flag}: {exc}") from None
    if shadow is not None and shadow == backend:
        raise InputError(f"--shadow {shadow!r} is the same backend as --backend")
    if tau_noise is not None and not (math.isfinite(tau_noise) and 0.0 <= tau_noise <= TAU_NOISE_MAX):
        raise InputError(f"--tau-noise must be a number in [0, {TAU_NOISE_MAX:g}] s (the delay samples' noise), "
                         f"got {tau_noise!r}")
    _check_takes(backend, {"checkpoint": checkpoint, "kernel_n": kernel_n, "tau_noise": tau_noise}, flags)
    if shadow is not None:
        _check_takes(shadow, {"checkpoint": shadow_checkpoint}, flags, prefix="--shadow-")
    elif shadow_checkpoint:
        raise InputError("--shadow-checkpoint needs --shadow")
    if guard:
        if guard not in GUARDS:
            raise InputError(f"--guard {guard!r}: unknown guard; available: {', '.join(GUARDS)}")
        if backend not in LEARNED:
            raise InputError(f"--guard applies to a learned backend ({', '.join(LEARNED)}), not {backend!r}")


def _check_takes(backend: str, given: dict, flags: frozenset[str] | None, prefix: str = "--") -> None:
    takes = accepted_options(backend)
    for name, value in given.items():
        if value is None or value == "":
            continue
        if name not in takes:
            flag = prefix + name.replace("_", "-")
            usable = [prefix + k.replace("_", "-") for k in sorted(takes) if k in _FLAGS]
            if flags is not None:
                usable = [f for f in usable if f in flags]
            raise InputError(f"{flag} does not apply to the {backend} backend"
                             + (f" (it takes {', '.join(usable)})" if usable else ""))


def backend_options(backend: str, scenario, checkpoint: str | None = None, kernel_n: int | None = None,
                    guard: str | None = None, cache_size: int | None = None, tau_noise: float | None = None) -> dict:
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
    cache_size : int, optional
        Gains kept, passed only to a backend whose factory takes ``cache_size`` (it caches gains).
    tau_noise : float, optional
        ``--tau-noise``: the delay samples' noise [time units] the delay filter assumes (``exact``, ``deeponet``,
        ``deeponet-noisy``).

    Returns
    -------
    dict
        Keyword arguments of ``make_backend`` (with ``guard``: also ``guard`` and ``control_period``).

    Raises
    ------
    pide.errors.InputError
        As :func:`check_backend_flags`.
    """
    check_backend_flags(backend, checkpoint=checkpoint, kernel_n=kernel_n, guard=guard, tau_noise=tau_noise)
    opts: dict = {"n": scenario.n, "c": scenario.problem.c, "f": scenario.problem.f}
    for name, value in (("checkpoint", checkpoint), ("kernel_n", kernel_n), ("tau_noise", tau_noise)):
        if value is not None and value != "":
            opts[name] = value
    if cache_size is not None and "cache_size" in accepted_options(backend):
        opts["cache_size"] = int(cache_size)
    if guard:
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
