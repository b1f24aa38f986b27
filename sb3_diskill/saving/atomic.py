"""Atomic writes: a file is whole or absent, never truncated, even when its process is killed mid-write.

- :func:`atomic_path`: a temporary file in the target's folder, flushed to disk and moved over the target with
  ``os.replace`` on a clean exit, so that a process killed during the write leaves the old file (or none). SB3
  truncates the target and writes in place.
- :func:`atomic_write_bytes` / :func:`atomic_write_text`: one write through :func:`atomic_path`.
- :func:`zip_target`: the file SB3's ``save`` writes for a path (``.zip`` added when it has no suffix).

A save killed before its rename leaves its temporary file behind; the next save of the same target removes those
that no running save holds (an exclusive ``flock`` marks a temporary file in use).
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "zip_target"]

_TEMPORARY_FLAGS = os.O_RDWR | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)


def _temporary_name(target: Path) -> re.Pattern[str]:
    """The names of ``target``'s temporary files: ``.<name>.<8 characters>.tmp`` (also ``tempfile.mkstemp``'s)."""
    return re.compile(rf"\.{re.escape(target.name)}\.[a-z0-9_]{{8}}\.tmp")


def _lock(fd: int) -> bool:
    """Take the exclusive lock that marks a temporary file as in use; False when another process holds it.

    The lock goes with the open file, so the kernel releases it when its process dies (even by SIGKILL).
    """
    if fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:
        return True  # a file system without flock (some NFS): no lock to take, none to respect
    return True


def _remove_stale_temporaries(target: Path) -> None:
    """Remove the temporary files of ``target`` that no running save holds (left by a process killed mid-save)."""
    pattern = _temporary_name(target)
    try:
        entries = [entry.path for entry in os.scandir(target.parent) if pattern.fullmatch(entry.name)]
    except OSError:
        return  # an unreadable folder: the save itself reports the error
    for path in entries:
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            continue  # renamed or removed meanwhile, or a symlink: not ours
        try:
            if _lock(fd):
                os.unlink(path)  # on Windows (no fcntl) a file another save has open cannot be removed: skipped
        except OSError:
            pass
        finally:
            os.close(fd)


def _create_temporary(target: Path) -> tuple[int, Path, int]:
    """Create a new temporary file next to ``target`` and lock it; the open descriptor, its path and final mode.

    The final mode is ``0o666`` less the process umask, as ``open(target, "w")`` gives a new file (``mkstemp``
    gives 0600): the kernel applies the umask on creation, so it is never read (``os.umask`` can only be read by
    setting it, a race with other threads). Until the rename the owner may read and write the file.
    """
    for _ in range(100):
        path = target.parent / f".{target.name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(path, _TEMPORARY_FLAGS | getattr(os, "O_BINARY", 0), 0o666)
        except FileExistsError:
            continue
        if not _lock(fd):
            os.close(fd)  # a concurrent save's cleanup took it between our open and lock: it removes it
            continue
        mode = stat.S_IMODE(os.fstat(fd).st_mode)
        try:
            if mode & 0o600 != 0o600:  # a umask such as 0o277: SB3 reopens the file to write it
                os.chmod(path, mode | 0o600)
        except OSError:
            path.unlink(missing_ok=True)
            os.close(fd)
            raise
        return fd, path, mode
    raise FileExistsError(errno.EEXIST, "no unused temporary file name", str(target))


def _names(error: OSError, path: Path) -> bool:
    """Whether ``error`` is about ``path`` (as its ``filename`` or ``filename2``)."""
    return any(
        isinstance(name, (str, os.PathLike)) and os.fspath(name) == os.fspath(path)
        for name in (error.filename, error.filename2)
    )


def _about_target(error: OSError, target: Path) -> OSError:
    """``error`` told of ``target`` rather than of its temporary file (the subclass follows the errno)."""
    if error.errno is None:
        return OSError(f"cannot write {target}: {error}")
    return OSError(error.errno, error.strerror, str(target))


@contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """A temporary path next to ``target``; on a clean exit its file is synced and moved onto ``target``.

    The temporary file is in the same folder (``os.replace`` is atomic only within one file system), is named
    ``.<target name>.<8 random characters>.tmp`` (ending in ``.tmp`` so that SB3 adds no ``.zip``) and is
    created with the mode ``open(target, "w")`` gives a new file (``0o666`` less the umask), which ``target``
    then has. If the block raises, the temporary file is removed and ``target`` is left as it was.

    A save killed before its rename leaves its temporary file behind: each save first removes those of the same
    ``target`` (that name pattern, in that folder, nothing else) that no running save holds. A save holds an
    exclusive ``flock`` on its temporary file until it ends, which the kernel drops when its process dies.

    An ``OSError`` of creating, syncing or renaming the temporary file, or one raised by the block that names
    it, is raised again naming ``target`` (same errno, so the same subclass: ``PermissionError``, ...), with the
    original as ``__cause__``.

    :param target: the final path (its folder is created if needed)
    :return: the temporary path to write to
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(target)
    try:
        fd, tmp, final_mode = _create_temporary(target)
    except OSError as error:
        raise _about_target(error, target) from error
    if fcntl is None:
        os.close(fd)  # Windows: an open file cannot be replaced; nothing to hold without flock
        fd = -1
    try:
        try:
            yield tmp
        except OSError as error:
            if _names(error, tmp):
                raise _about_target(error, target) from error
            raise
        try:
            with open(tmp, "rb+") as file:  # the data on disk before the rename: a crash leaves old or new, not torn
                os.fsync(file.fileno())
            if stat.S_IMODE(os.stat(tmp).st_mode) != final_mode:
                os.chmod(tmp, final_mode)
            os.replace(tmp, target)
        except OSError as error:
            raise _about_target(error, target) from error
    finally:
        tmp.unlink(missing_ok=True)  # before the lock goes: no moment where another save could take it as stale
        if fd >= 0:
            os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`atomic_path`)."""
    atomic_write_bytes(path, text.encode())


def zip_target(path: str | os.PathLike) -> Path:
    """The file SB3's ``save`` writes for ``path``: the path itself, with ``.zip`` added when it has no suffix."""
    path = Path(path)
    return path if path.suffix else Path(f"{path}.zip")
