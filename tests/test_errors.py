"""Every exception class of the packages is a PideError, and pide/errors.py's docstring names each one.

The classes are found by reading the sources (every ``class ...Error(...)`` of the packages), not from a list
kept beside the code, so an error class added as a bare ``ValueError`` (or left out of the docstring) fails here.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import pide.errors
from pide.errors import PideError, RecordingError

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pide", "services", "plant_sim", "controller", "recorder", "training", "pide_cli")


def _error_classes() -> list[tuple[str, str]]:
    """(module, class name) of every top-level class named ``*Error`` in the packages' sources (the root aside)."""
    out = []
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            if f.name.endswith("_pb2.py"):
                continue
            for node in ast.parse(f.read_text()).body:
                if isinstance(node, ast.ClassDef) and node.name.endswith("Error") and node.name != "PideError":
                    module = ".".join(f.relative_to(ROOT).with_suffix("").parts)
                    out.append((module, node.name))
    return out


ERRORS = _error_classes()


def test_the_sources_define_the_error_classes_this_test_is_about():
    names = {name for _, name in ERRORS}
    # the ones the issue named, so that a broken search (finding nothing) cannot pass the tests below
    assert {"CheckpointError", "SecurityError", "LiveViewError", "SchemaError", "InputError"} <= names, names


@pytest.mark.parametrize("module, name", ERRORS, ids=[n for _, n in ERRORS])
def test_every_error_class_is_a_pide_error_and_a_value_error_or_the_recording_one(module, name):
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, PideError), f"{module}.{name} is not a PideError: {cls.__mro__}"
    if cls is RecordingError:
        assert issubclass(cls, OSError)
    else:   # except ValueError in library code keeps catching it
        assert issubclass(cls, ValueError), f"{module}.{name} is not a ValueError: {cls.__mro__}"


def test_the_docstring_of_pide_errors_names_every_error_class_and_where_it_lives():
    doc = pide.errors.__doc__ or ""
    for module, name in ERRORS:
        if module == "pide.errors":
            assert f":class:`{name}` (here)" in doc, name
        else:
            assert f"``{name}`` ({module})" in doc, (module, name)
