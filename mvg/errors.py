"""The exceptions mvg raises for bad input.

Every error that a user can cause (a wrong argument, a missing or corrupt file) is one of
these, or a plain :class:`ValueError`/:class:`TypeError` from an argument check. The
``mvg`` command line turns them into a single line on stderr and a non-zero exit code.
"""

from __future__ import annotations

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


class CheckpointError(MvgError, ValueError):
    """A checkpoint cannot be loaded (missing, corrupt, or of another model)."""


class MissingDependencyError(MvgError, ImportError):
    """An optional package that a command needs is not installed (see :func:`mvg.extras.require`).

    The message names the command, the package and the ``pip install`` line of the extra that
    provides it.
    """


__all__ = ["CheckpointError", "DataError", "MissingDependencyError", "MvgError"]
