"""The exception root of the project.

Every error that a user's input can cause (a scenario, an option, a file, a message on the bus,
a checkpoint) is a :class:`PideError`; the ``pide`` command prints its message on one line and
exits with status 2. The concrete classes also derive from :class:`ValueError` (the invalid
value is the cause), so ``except ValueError`` in library code keeps working.
"""

from __future__ import annotations


class PideError(Exception):
    """Root of every error the project raises on purpose; the message says what was wrong."""


class InputError(PideError, ValueError):
    """A value given by the user (an option, a file, a size) is not acceptable."""


def no_such_file(path, what: str = "file") -> InputError:
    """The one wording for a missing input: ``"<path>: no such <what>"``."""
    return InputError(f"{path}: no such {what}")


def quote(text: str, limit: int = 80) -> str:
    """``repr`` of ``text`` cut to about ``limit`` characters (for messages about long inputs)."""
    text = str(text)
    if len(text) <= limit:
        return repr(text)
    return repr(text[: limit - 3] + "...") + f" ({len(text)} characters)"
