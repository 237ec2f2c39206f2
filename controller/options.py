"""The options a backend is built with, the same for every command that builds one."""

from __future__ import annotations


def backend_options(backend: str, scenario, checkpoint: str | None = None, kernel_n: int | None = None) -> dict:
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

    Returns
    -------
    dict
        Keyword arguments of ``make_backend``.

    Raises
    ------
    ValueError
        ``kernel_n`` given for a backend other than ``exact``.
    """
    opts: dict = {"n": scenario.n, "c": scenario.problem.c, "f": scenario.problem.f}
    if checkpoint:
        opts["checkpoint"] = checkpoint
    if kernel_n:
        if backend != "exact":
            raise ValueError("--kernel-n applies to the exact backend only")
        opts["kernel_n"] = kernel_n
    return opts
