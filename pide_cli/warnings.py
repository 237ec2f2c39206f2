"""The warning lines a command prints before a run whose settings are known not to settle.

The rules are :func:`pide.settle.known_issues` (measured, see its docstring); this module only
prints them the same way in every command (one line each on stderr, the run still starts).
"""

from __future__ import annotations

__all__ = ["settle_warnings"]


def settle_warnings(scenario, backend: str | None) -> list[str]:
    """The known-not-to-settle warnings of ``scenario`` under ``backend`` (empty when none applies)."""
    from pide.settle import known_issues

    return list(known_issues(scenario, backend))
