"""Output paths given on the command line, checked before any work is done.

A directory where a file is expected gets a named file inside it; a path through a file, or a
parent that cannot be created, is refused with one line that names the path.
"""

from __future__ import annotations

from pathlib import Path

from pide.errors import InputError


def _blocking_file(path: Path) -> Path | None:
    """The first existing ancestor of ``path`` that is a file, not a directory (None if there is none)."""
    for parent in reversed(path.parents):
        if parent.exists() and not parent.is_dir():
            return parent
    return None


def output_dir(path: str | Path, what: str = "output directory") -> Path:
    """``path`` as a directory that exists (created with its parents).

    Raises
    ------
    InputError
        ``path`` is an existing file, goes through a file, or cannot be created.
    """
    p = Path(path)
    blocker = _blocking_file(p / "x")
    if blocker is not None:
        raise InputError(f"cannot use {p} as the {what}: {blocker} is a file, not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the {what} {p}: {exc.strerror or exc}") from None
    return p


def output_file(path: str | Path, default_name: str, what: str = "output file") -> Path:
    """Where to write a file: ``path`` itself, or ``path/default_name`` when ``path`` is a directory.

    The parent directory is created. Nothing is written.

    Raises
    ------
    InputError
        A path through a file, or a parent that cannot be created.
    """
    p = Path(path)
    if p.is_dir() or str(path).endswith(("/", "\\")):
        p = p / default_name
    blocker = _blocking_file(p)
    if blocker is not None:
        raise InputError(f"cannot write the {what} {p}: {blocker} is a file, not a directory")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the directory of the {what} {p}: {exc.strerror or exc}") from None
    return p
