"""The exceptions mvg raises for bad input.

Every error that a user can cause (a wrong argument, a missing or corrupt file) is one of
these, or a plain :class:`ValueError`/:class:`TypeError` from an argument check. The
``mvg`` command line turns them into a single line on stderr and a non-zero exit code.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path


class MvgError(Exception):
    """Base class of mvg's own errors."""


class DataError(MvgError, ValueError):
    """A file is missing, corrupt or inconsistent with the rest of a scene.

    The message always names the file and the problem.
    """

    def __init__(self, path: str | Path, problem: str | None = None) -> None:
        if problem is None:
            # Re-created from its message alone (torch DataLoader workers re-raise that way).
            self.path: Path | None = None
            self.problem = str(path)
            super().__init__(self.problem)
            return
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class WriteError(MvgError, OSError):
    """A file or folder cannot be written: the disk is full, the file system is read-only, the
    path is a directory, a parent is a file, ... (see :func:`write_error`).

    The message names the path and the cause in one line: ``PATH: cannot write: CAUSE``. The
    ``mvg`` command line exits with :data:`EXIT_IO` on it (2 is for bad input).
    """

    def __init__(self, path: str | Path, cause: str, code: int | None = None) -> None:
        self.message = f"{path}: cannot write: {cause}"
        if code is None:
            super().__init__(self.message)
        else:  # errno and strerror set, as on the OSError it stands for
            super().__init__(code, self.message)
        self.path = Path(path)
        self.cause = cause

    def __str__(self) -> str:
        return self.message


#: The exit status of the ``mvg`` command line when it cannot write its output (a usage error is 2).
EXIT_IO = 3

#: The cause named for each errno of a failed write.
WRITE_CAUSES: dict[int, str] = {
    errno.ENOSPC: "no space left on device",
    errno.EROFS: "read-only file system",
    errno.EISDIR: "is a directory",
    errno.ENOTDIR: "not a directory (a parent is a file)",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EEXIST: "exists and is not a directory",
    errno.EFBIG: "file too large (the file-size limit, ulimit -f)",
    errno.EDQUOT: "disk quota exceeded",
    errno.ENAMETOOLONG: "file name too long",
    errno.EIO: "input/output error",
    errno.ENOENT: "no such directory",
}


def write_error(path: str | Path, exc: OSError) -> WriteError:
    """The :class:`WriteError` of ``path`` for the OSError ``exc`` of writing it (the one
    mapping of errno to cause)."""
    code = exc.errno
    cause = WRITE_CAUSES.get(code) if code is not None else None
    if cause is None:
        cause = (os.strerror(code) if code is not None else str(exc) or type(exc).__name__).lower()
    return WriteError(path, cause, code)


class CheckpointError(MvgError, ValueError):
    """A checkpoint cannot be loaded (missing, corrupt, or of another model)."""


class MissingDependencyError(MvgError, ImportError):
    """An optional package that a command needs is not installed (see :func:`mvg.extras.require`).

    The message names the command, the package and the ``pip install`` line of the extra that
    provides it.
    """


__all__ = ["EXIT_IO", "WRITE_CAUSES", "CheckpointError", "DataError", "MissingDependencyError", "MvgError", "WriteError", "write_error"]
