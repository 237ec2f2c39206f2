"""Which implementation of the hot path runs: the compiled modules, or the Python references they equal.

Three small C modules (``services._wire_native``, ``pide._sums_native`` and
``plant_sim._upwind_native``) are built when the package is installed, where a C compiler is found.
Each does what a piece of Python does, bit for bit (tested against it), in far fewer instructions:
the State and Control codec, NumPy's pairwise sums of products (the exact law's U and the plant's
``||x||``), and one control period of the upwind plant.
The Python code stays the reference, and it is what runs where a module was not built or with
``PIDE_NATIVE=0`` in the environment (read when the module using it is imported).
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

__all__ = ["NATIVE_ENV", "load"]

#: set to "0" to run the Python references even where the compiled modules are built
NATIVE_ENV = "PIDE_NATIVE"


def load(name: str) -> ModuleType | None:
    """The compiled module ``name`` (the caller's own, e.g. ``"services._wire_native"``), or None when it is not
    built or ``PIDE_NATIVE=0`` is set."""
    if os.environ.get(NATIVE_ENV) == "0":
        return None
    try:
        return importlib.import_module(name)
    except ImportError:
        return None
