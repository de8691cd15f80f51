"""Atomic file writes: write to a temporary file in the same folder, then rename.

A reader never sees a half-written file, and a crash during a write leaves the previous
version of the file in place. The temporary file is ``.NAME.mvg-tmp-XXXXXXXX`` next to
``NAME`` (:data:`TEMP_MARK`); one that a killed process left behind is removed by
:func:`remove_stale_temps` (``mvg train`` calls it on its run folder when it starts).

Every failure to write (a full disk, a read-only file system, a folder where the file should
be, a parent that is a file, ...) raises :class:`mvg.errors.WriteError`, which names the path
and the cause in one line (:func:`mvg.errors.write_error`); the previous file is left as it
was and the temporary file is removed.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import BinaryIO

from mvg.errors import WriteError, write_error

#: What the names of the temporary files of an atomic write contain: ``.NAME.mvg-tmp-XXXXXXXX``.
TEMP_MARK = ".mvg-tmp-"
_TEMP_NAME = re.compile(r"\..+" + re.escape(TEMP_MARK) + r"[A-Za-z0-9_]+")


def _umask() -> int:
    """The process umask, read without changing it where /proc allows (os.umask is racy)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _non_folder(folder: Path) -> Path | None:
    """The nearest existing one of ``folder`` and its parents when it is not a directory (a file
    where a folder is needed), else None."""
    for path in (folder, *folder.parents):
        if path.exists():
            return None if path.is_dir() else path
    return None


def make_folder(path: str | os.PathLike[str], *, writing: str | os.PathLike[str] | None = None) -> Path:
    """Create the folder ``path`` and its parents (nothing if it exists). A failure raises
    :class:`mvg.errors.WriteError` naming ``writing`` (the file to be written there; default
    ``path``) and the cause: the file that stands where a folder is needed, or the OS's."""
    folder = Path(path)
    named = folder if writing is None else Path(writing)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        blocker = _non_folder(folder)
        if blocker is None:
            raise write_error(named, exc) from None
        raise WriteError(named, f"{blocker} is a file, not a directory", errno.ENOTDIR) from None
    return folder


def _open_temp(target: Path) -> tuple[Path, BinaryIO]:
    """A new temporary file next to ``target``, open for writing, with the permissions of a
    file made by ``open`` (mkstemp makes 0600)."""
    fd, name = tempfile.mkstemp(prefix=f".{target.name}{TEMP_MARK}", dir=target.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        return Path(name), os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        os.unlink(name)
        raise


@contextlib.contextmanager
def _temporary(path: str | os.PathLike[str]) -> Iterator[tuple[Path, BinaryIO]]:
    """The temporary file of an atomic write of ``path`` (its path and a binary handle open for
    writing); renamed onto ``path`` after the block, removed on an exception (OSErrors become
    :class:`mvg.errors.WriteError`)."""
    target = Path(path)
    if target.is_dir():
        raise WriteError(target, "is a directory, not a file")
    make_folder(target.parent, writing=target)
    try:
        tmp, handle = _open_temp(target)
    except OSError as exc:
        raise write_error(target, exc) from None
    try:
        with handle:
            yield tmp, handle
            handle.flush()
            os.fsync(handle.fileno())  # make the bytes durable before the rename
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise write_error(target, exc) from None
        raise


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """Yield a binary file open for writing; on success its bytes are made durable and it is
    renamed onto ``path``.

    >>> with atomic_file("out.bin") as handle:  # doctest: +SKIP
    ...     handle.write(b"hello")

    An OSError inside the block or while finishing the file (the disk is full, the file
    system is read-only, ``path`` is a folder, ...) raises :class:`mvg.errors.WriteError`
    naming ``path`` and the cause; on any exception the temporary file is removed and
    ``path`` is untouched.
    """
    with _temporary(path) as (_, handle):
        yield handle


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it is renamed onto ``path``.

    >>> with atomic_path("out.txt") as tmp:  # doctest: +SKIP
    ...     tmp.write_text("hello")

    For writers that need a path rather than a file object; prefer :func:`atomic_file`, since
    only OSErrors become :class:`mvg.errors.WriteError` (a writer of its own may report a full
    disk otherwise). On an exception the temporary file is removed and ``path`` is untouched.
    """
    with _temporary(path) as (tmp, _):
        yield tmp


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_file(path) as handle:
        handle.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def is_stale_temp(path: str | os.PathLike[str]) -> bool:
    """Whether ``path``'s name is that of an atomic write's temporary file (``.NAME.mvg-tmp-XXXX``)."""
    return _TEMP_NAME.fullmatch(Path(path).name) is not None


def remove_stale_temps(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files that interrupted atomic writes left in ``folder`` (not in its
    subfolders; no other file); returns those removed. Call it only where no other process is
    writing (``mvg train`` on its own run folder when it starts or resumes)."""
    root = Path(folder)
    if not root.is_dir():
        return []
    removed = []
    for entry in sorted(root.iterdir()):
        if is_stale_temp(entry) and entry.is_file() and not entry.is_symlink():
            with contextlib.suppress(FileNotFoundError):
                entry.unlink()
                removed.append(entry)
    return removed


def refuse_overwriting(out: str | os.PathLike[str], inputs: Mapping[str, str | os.PathLike[str] | None], *, option: str = "--out") -> None:
    """Raise ValueError when ``out`` is one of ``inputs`` (``{option: path}``): the same file by
    its name, through a symlink, ``./``, ``..`` or a hard link. Call it before reading anything."""
    target = Path(out)
    for name, given in inputs.items():
        if given is None:
            continue
        source = Path(given)
        same = os.path.realpath(target) == os.path.realpath(source)
        if not same and target.exists() and source.exists():
            with contextlib.suppress(OSError):
                same = os.path.samefile(target, source)
        if same:
            raise ValueError(f"{option}: {target} is the same file as {name} {source}; writing it would replace the input (choose another {option})")


__all__ = [
    "TEMP_MARK",
    "atomic_file",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "is_stale_temp",
    "make_folder",
    "refuse_overwriting",
    "remove_stale_temps",
]
