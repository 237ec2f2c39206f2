"""The exception root of the project.

:class:`PideError` is the root of the errors the project raises on purpose about what it was given; the
message says what was wrong. The classes under it, each where it is defined:

- :class:`InputError` (here): a value given by the user (an option, a file, a size), and its subclasses
  ``ExpressionError`` (pide.expr), ``ProblemError`` (pide.problem), ``ScenarioError`` (pide.scenario) and
  ``DelayDomainError`` (pide.delay);
- ``SchemaError`` (services.schema): a message on the bus that does not decode;
- ``SecurityError`` (services.security): bad secure-mode input (certificates, roles, access rules);
- ``CheckpointError`` (controller.learned): a learned backend's checkpoint that cannot be used;
- ``FieldRangeError`` (recorder.mcapfile): a value an MCAP record cannot hold;
- ``LiveViewError`` (recorder.foxglove.live): the live view cannot start;
- :class:`RecordingError` (here): writing an output file failed.

All of them but :class:`RecordingError` also derive from :class:`ValueError` (the invalid value is the cause),
so ``except ValueError`` in library code keeps working; :class:`RecordingError` derives from :class:`OSError`.
Some checks still raise a plain ``ValueError``; the ``pide`` command (pide_cli.main) catches ``PideError``,
``ValueError`` and ``OSError`` alike, prints the message on one line and exits with status 2.
tests/test_errors.py checks this list against the packages.
"""

from __future__ import annotations

import os
import stat


class PideError(Exception):
    """Root of every error the project raises on purpose; the message says what was wrong."""


class InputError(PideError, ValueError):
    """A value given by the user (an option, a file, a size) is not acceptable."""


class RecordingError(PideError, OSError):
    """Writing an output file failed (disk full, I/O error, the file taken by someone else).

    The message names the path, the system's reason and what the file keeps; :attr:`errno` is the
    system's error number (None when there is none). ``strerror`` is left empty on purpose, so that
    a handler that prints ``"<filename>: <strerror>"`` for an ``OSError`` prints this message instead.
    """

    def __init__(self, message: str, *, errno: int | None = None, path=None):
        super().__init__(message)
        self.message = message
        self.errno = errno
        self.filename = None if path is None else str(path)

    def __str__(self) -> str:
        return self.message


def file_kind(path) -> str | None:
    """What ``path`` is when it exists but is not a regular file, in words; None for a regular file or nothing.

    Symbolic links are followed (a link to a FIFO is a FIFO); a dangling link is ``"a dangling symbolic link"``.
    """
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return "a dangling symbolic link" if os.path.islink(path) else None
    except OSError:
        return None
    if stat.S_ISREG(mode):
        return None
    for test, words in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                        (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                        (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return words
    return "not a regular file"


def no_such_file(path, what: str = "file") -> InputError:
    """The one wording for an input that is not a readable regular file.

    ``"<path>: no such <what>"`` when nothing is there; when something else is (a directory, a FIFO,
    ``/dev/urandom``), ``"<path>: is a character device, not a regular <what>"`` — never "no such file"
    for a path that exists.
    """
    kind = file_kind(path)
    if kind is not None:
        return InputError(f"{path}: is {kind}, not a regular {what}")
    if os.path.isfile(path) and not os.access(path, os.R_OK):
        return InputError(f"{path}: permission denied (the {what} is not readable)")
    return InputError(f"{path}: no such {what}")


def quote(text: str, limit: int = 80) -> str:
    """``repr`` of ``text`` cut to about ``limit`` characters (for messages about long inputs)."""
    text = str(text)
    if len(text) <= limit:
        return repr(text)
    return repr(text[: limit - 3] + "...") + f" ({len(text)} characters)"
