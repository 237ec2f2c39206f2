"""Strict JSON for everything pide prints or sends: no NaN, no Infinity, NumPy and enums as plain values.

Python's ``json`` writes ``NaN`` and ``Infinity`` by default, which is not JSON: a consumer in
another language (or ``jq``) refuses the whole document. Every summary, report and message
field of JSON goes through :func:`jsonable` (non-finite floats become ``null``) and is written
with ``allow_nan=False``, so a non-finite value can never reach a file or a screen as a token
that is not JSON.
"""

from __future__ import annotations

import enum
import json
import math
from pathlib import PurePath
from typing import Any

import numpy as np

__all__ = ["jsonable", "dumps", "loads_strict"]


def jsonable(obj: Any) -> Any:
    """A copy of ``obj`` made of JSON values only.

    NumPy scalars and arrays become Python numbers and lists, enums their value, paths
    strings, tuples and sets lists, mapping keys strings; every non-finite float becomes
    ``None``. Other objects become their ``str``.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, enum.Enum):
        return jsonable(obj.value)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, np.ndarray):
        return [jsonable(v) for v in obj.tolist()]
    if isinstance(obj, dict):
        return {str(jsonable(k)) if not isinstance(k, str) else k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, PurePath):
        return str(obj)
    return str(obj)


def dumps(obj: Any, **kwargs) -> str:
    """``json.dumps`` of :func:`jsonable` ``(obj)`` with ``allow_nan=False`` (keyword arguments passed on)."""
    return json.dumps(jsonable(obj), allow_nan=False, **kwargs)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def loads_strict(text: str | bytes) -> Any:
    """``json.loads`` that refuses ``NaN``, ``Infinity`` and ``-Infinity`` (``ValueError``)."""
    return json.loads(text, parse_constant=_refuse_constant)
