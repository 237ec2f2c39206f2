"""Paths given on the command line, checked before any work is done, and output files that never replace data.

A directory where a file is expected gets a named file inside it; a path through a file, or a
parent that cannot be created, is refused with one line that names the path. An input that is
not a regular file (a directory, a FIFO, ``/dev/urandom``) is named as what it is.

Outputs are created, never truncated: :func:`create_exclusive` opens a new file with
``O_CREAT | O_EXCL`` and refuses an existing one in one line (unless told to replace it, and
never while another process is writing it), and :func:`create_unique` / :func:`unique_path`
give ``<stem><suffix>``, then ``<stem>-2<suffix>``, ... in a directory. Every file this project
writes goes through one of them, so no run's data is replaced silently.
"""

from __future__ import annotations

import errno as _errno
import fcntl
import os
import stat
from pathlib import Path

from pide.errors import InputError, file_kind, no_such_file

#: ``unique_path`` tries ``<stem>-2`` .. ``<stem>-<MAX_SUFFIX>`` before giving up
MAX_SUFFIX = 9999
#: the size limit of an input read by :func:`read_input` when the caller names none [bytes]
MAX_INPUT_BYTES = 1024 * 1024


#: the final component of an output is never followed (a link planted there is refused, not written through)
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def _blocking_file(path: Path) -> Path | None:
    """The first existing ancestor of ``path`` that is a file, not a directory (None if there is none)."""
    for parent in reversed(path.parents):
        if parent.exists() and not parent.is_dir():
            return parent
    return None


def _prepare_output(p: Path, what: str) -> None:
    """Check that ``p`` can be a regular file (no file on its way, not a FIFO or device) and create its parent.

    Raises ``InputError`` naming the path and what is wrong; nothing is written.
    """
    blocker = _blocking_file(p)
    if blocker is not None:
        raise InputError(f"cannot write the {what} {p}: {blocker} is a file, not a directory")
    kind = file_kind(p)
    if kind is not None:
        raise InputError(f"cannot write the {what} {p}: it is {kind}, not a regular file")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the directory of the {what} {p}: {exc.strerror or exc}") from None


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
        A path through a file, an existing path that is not a regular file (a FIFO, a device), or a
        parent that cannot be created.
    """
    p = Path(path)
    if p.is_dir() or str(path).endswith(("/", "\\")):
        p = p / default_name
    _prepare_output(p, what)
    return p


def input_file(path: str | Path, what: str = "file", limit: int | None = None) -> Path:
    """``path`` if it is an existing regular file that can be read (and, with ``limit``, of at most that size).

    For inputs read by a library that opens the path itself (an MCAP recording, a checkpoint);
    inputs read here whole go through :func:`read_input`.

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for the message.
    limit : int, optional
        Largest size accepted [bytes] (default: none).

    Raises
    ------
    InputError
        ``"<path>: no such <what>"``, or what the path is instead (``is a directory``, ``is a FIFO``,
        ``is a character device``, ``permission denied``), or its size over ``limit``.
    """
    p = Path(path)
    if not p.is_file() or not os.access(p, os.R_OK):
        raise no_such_file(p, what)
    if limit is not None and p.stat().st_size > limit:
        raise InputError(f"{p}: the {what} is {p.stat().st_size:,} bytes; the limit is {limit:,}")
    return p


def read_input(path: str | Path, what: str = "file", limit: int = MAX_INPUT_BYTES, *,
               limit_name: str = "MAX_INPUT_BYTES") -> bytes:
    """The bytes of an input file, read as a regular file of at most ``limit`` bytes: the one check of every input.

    The file is opened with ``O_NONBLOCK`` (a FIFO never blocks the open) and checked on the open
    descriptor (``fstat``: what is read is what was checked, also through a symbolic link): a
    directory, FIFO, socket or device (``/dev/zero``, ``/dev/urandom``) is refused before a byte is
    read, and at most ``limit + 1`` bytes are ever read (a file that grows while read is refused too).

    Parameters
    ----------
    path : str or Path
    what : str
        What the file is, for the message (``"scenario file"``, ``"CA certificate"``).
    limit : int
        Largest size accepted [bytes].
    limit_name : str
        The name of the limit, given in the refusal.

    Raises
    ------
    InputError
        One line naming the path and what is wrong (no such file, not a regular file, over the limit,
        unreadable).
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise no_such_file(p, what) from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read the {what}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise no_such_file(p, what)
        if st.st_size > limit:
            raise InputError(f"{p}: the {what} is {st.st_size:,} bytes; the limit is {limit:,} ({limit_name})")
        chunks, got = [], 0
        while got <= limit:
            chunk = os.read(fd, min(1 << 16, limit + 1 - got))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        if got > limit:
            raise InputError(f"{p}: the {what} grew past {limit:,} bytes while read ({limit_name})")
        return b"".join(chunks)
    except OSError as exc:
        raise InputError(f"{p}: cannot read the {what}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)


def _being_written(path: Path) -> bool:
    """True when another process holds the write lock that :func:`create_exclusive` takes on its files."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        return exc.errno in (_errno.EWOULDBLOCK, _errno.EAGAIN)
    finally:
        os.close(fd)   # closing releases a lock taken here
    return False


def create_exclusive(path: str | Path, *, overwrite: bool = False, what: str = "output file",
                     hint: str = "--overwrite", lock: bool = True, mode: int = 0o644, take_empty: bool = False):
    """Create ``path`` for writing; never truncate an existing file.

    The file is opened with ``O_CREAT | O_EXCL | O_NOFOLLOW`` (parent directories are created): a
    symbolic link at ``path`` is refused, also one to an empty file, never written through. With
    ``lock``, holds an exclusive advisory lock (``flock``) for as long as the returned file object
    is open, so that a second writer, even one told to overwrite, can see it is being written.

    Parameters
    ----------
    path : str or Path
    overwrite : bool
        Replace an existing regular file: it is unlinked, then a new one is created (a process that
        still has the old one open keeps its own copy). Refused while another process writes it.
    what : str
        What the file is, for the messages (``"recording"``, ``"plot"``).
    hint : str
        The option that allows replacing, named in the refusal.
    lock : bool
        Take the writer's lock on the new file.
    mode : int
        Permission bits of the new file (before the umask).
    take_empty : bool
        Take over an existing *empty* regular file that no other writer holds (one made by an earlier
        check of the path): it holds no data, so nothing is replaced.

    Returns
    -------
    io.BufferedWriter
        Open for binary writing at offset 0; ``.name`` is the path.

    Raises
    ------
    InputError
        One line naming the path: it exists (and ``overwrite`` is False), it is not a regular file
        (a directory, a FIFO, a device), another process is writing it, or it cannot be created.
    """
    p = Path(path)
    _prepare_output(p, what)
    if overwrite and p.is_file():
        if _being_written(p):
            raise InputError(f"{p}: another process is writing this {what}; not replaced")
        try:
            p.unlink()
        except OSError as exc:
            raise InputError(f"cannot replace the {what} {p}: {exc.strerror or exc}") from None
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW, mode)
    except FileExistsError:
        if p.is_symlink():
            raise InputError(f"{p}: is a symbolic link (to {os.readlink(p)}); an output is never written through a "
                             f"link (remove it, or name the file itself)") from None
        taken = _take_empty(p, lock) if take_empty else None
        if taken is not None:
            return os.fdopen(taken, "wb")
        raise InputError(f"{p}: the {what} exists; not replaced (choose another path, or {hint} to replace it)") \
            from None
    except OSError as exc:
        raise InputError(f"cannot create the {what} {p}: {exc.strerror or exc}") from None
    if lock:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:   # a file system without flock: the exclusive create alone protects the file
            pass
    return os.fdopen(fd, "wb")


def _take_empty(p: Path, lock: bool) -> int | None:
    """An fd open for writing on ``p`` if it is an empty regular file no other writer holds, else None.

    A symbolic link is never taken (``O_NOFOLLOW``), even to an empty file: what is written is the
    path named, not a file elsewhere.
    """
    if p.is_symlink() or not p.is_file() or p.stat().st_size or _being_written(p):
        return None
    try:
        fd = os.open(p, os.O_WRONLY | os.O_NONBLOCK | _NOFOLLOW)   # never through a link, never a FIFO's wait
    except OSError:
        return None
    try:
        if lock:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        st = os.fstat(fd)
        if stat.S_ISREG(st.st_mode) and st.st_size == 0:
            os.set_blocking(fd, True)
            return fd
    except OSError:
        pass
    os.close(fd)
    return None


def unique_path(directory: str | Path, stem: str, suffix: str) -> Path:
    """The first of ``<stem><suffix>``, ``<stem>-2<suffix>``, ``<stem>-3<suffix>``, ... not in ``directory``.

    Only a name: use :func:`create_unique` to create it without a race with another writer.

    Raises
    ------
    InputError
        All names up to ``<stem>-``:data:`MAX_SUFFIX` are taken.
    """
    d = Path(directory)
    for k in range(1, MAX_SUFFIX + 1):
        p = d / (f"{stem}{suffix}" if k == 1 else f"{stem}-{k}{suffix}")
        if not os.path.lexists(p):
            return p
    raise InputError(f"{d}: {stem}{suffix} and {stem}-2{suffix} .. {stem}-{MAX_SUFFIX}{suffix} all exist")


def create_unique(directory: str | Path, stem: str, suffix: str, *, what: str = "output file", lock: bool = True):
    """Create the first free name of :func:`unique_path` exclusively; return ``(path, file object)``.

    A name taken between the check and the creation (another writer) moves on to the next one.

    Raises
    ------
    InputError
        As :func:`unique_path` and :func:`create_exclusive`.
    """
    d = output_dir(directory, f"directory of the {what}")
    for _ in range(MAX_SUFFIX):
        p = unique_path(d, stem, suffix)
        try:
            return p, create_exclusive(p, what=what, lock=lock)
        except InputError:
            if not os.path.lexists(p):
                raise
    raise InputError(f"{d}: no free name for {stem}{suffix}")
