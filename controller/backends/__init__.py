"""Controller backends: every controller maps a sampled state to U with ``control(tau, x, u)``.

``make_backend(name, **options)`` builds one by name. Backends are imported lazily, so
that the exact law never pays for importing torch. To add a backend, write its module
with a factory ``make(**options)`` and add one line to :data:`REGISTRY`.

Common options: ``n`` (published grid cells, default 20), ``c`` and ``f`` (plant
coefficients as in :func:`controller.backstepping.solve_kernel`, default the paper's).
"""

from __future__ import annotations

import importlib

from controller.backends.base import Backend, check_state  # noqa: F401  (re-exported)

#: backend name -> "module:factory"
REGISTRY: dict[str, str] = {
    "exact": "controller.backends.exact:make",
    "zero": "controller.backends.zero:make",
    "deeponet": "controller.backends.deeponet:make",
    "gain-operator": "controller.backends.gain_operator:make",
}


def available() -> list[str]:
    """Names accepted by :func:`make_backend`."""
    return sorted(REGISTRY)


def make_backend(name: str, **options) -> Backend:
    """Build the backend called ``name`` with ``options`` (see the backend's ``make``)."""
    try:
        target = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown backend {name!r}; available: {', '.join(available())}") from None
    module, factory = target.split(":")
    return getattr(importlib.import_module(module), factory)(**options)
