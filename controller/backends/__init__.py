"""Controller backends: every controller maps a sampled state to U with ``control(tau, x, u)``.

``make_backend(name, guard=None, **options)`` builds one by name. Backends are imported lazily,
and none of the inference paths imports torch (the torch runtimes of the learned operators are
separate modules reached by name). To add a backend, write its module with a factory
``make(**options)`` and add one line to :data:`REGISTRY`.

Common options: ``n`` (published grid cells, default 20), ``c`` and ``f`` (plant coefficients
as in :func:`controller.backstepping.solve_kernel`, default the paper's). Learned backends take
``checkpoint``; ``deeponet`` / ``fno`` also ``runtime`` (``"onnx"``, ``"eager"``, ``"torchscript"``)
and ``threads``. Unknown options raise TypeError.

``guard="exact"`` wraps a learned backend in the runtime-assurance guard
(:mod:`controller.backends.guard`); it needs ``control_period`` (seconds) and takes the
:class:`~controller.backends.guard.GuardConfig` fields as further options.
"""

from __future__ import annotations

import importlib

from controller.backends.base import Backend, BackendBase, BackendEvent, BackendTelemetry, check_batch, check_state  # noqa: F401

#: backend name -> "module:factory"
REGISTRY: dict[str, str] = {
    "exact": "controller.backends.exact:make",
    "zero": "controller.backends.zero:make",
    "deeponet": "controller.backends.kernel_deeponet:make",
    "deeponet-noisy": "controller.backends.kernel_deeponet:make_noisy",
    "deeponet-state": "controller.backends.deeponet:make",
    "deeponet-state-noisy": "controller.backends.deeponet:make_noisy",
    "fno": "controller.backends.fno:make",
    "fno-noisy": "controller.backends.fno:make_noisy",
    "gain-operator": "controller.backends.gain_operator:make",
}
#: the backends a guard can wrap
LEARNED = ("deeponet", "deeponet-noisy", "deeponet-state", "deeponet-state-noisy", "fno", "fno-noisy",
           "gain-operator")
#: fallback laws of the guard
GUARDS = ("exact",)


def available() -> list[str]:
    """Names accepted by :func:`make_backend`."""
    return sorted(REGISTRY)


def make_backend(name: str, guard: str | None = None, **options) -> Backend:
    """Build the backend called ``name`` with ``options`` (see the backend's ``make``).

    Parameters
    ----------
    name : str
        One of :func:`available`.
    guard : {None, "exact"}
        Wrap a learned backend in the runtime-assurance guard with the exact law as fallback.
    **options
        The backend's options; with a guard also ``control_period`` and the guard's thresholds.

    Raises
    ------
    ValueError
        Unknown backend or guard, or a guard on a backend that is not learned.
    TypeError
        An option the backend (or the guard) does not take.
    """
    try:
        target = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; available: {', '.join(available())}") from None
    guard_cfg = None
    if guard is not None:
        if guard not in GUARDS:
            raise ValueError(f"unknown guard {guard!r}; available: {', '.join(GUARDS)}")
        if name not in LEARNED:
            raise ValueError(f"--guard applies to a learned backend ({', '.join(LEARNED)}), not {name!r}")
        from controller.backends.guard import guard_options

        options, guard_cfg = guard_options(options)
    module, factory = target.split(":")
    backend = getattr(importlib.import_module(module), factory)(**options)
    if guard_cfg is None:
        return backend
    from controller.backends.guard import wrap

    return wrap(backend, options, **guard_cfg)
