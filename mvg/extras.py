"""Optional dependencies: import them through :func:`require`, which explains a missing one.

mvg's optional features need packages outside ``[project] dependencies`` of ``pyproject.toml``;
each is in an extra of ``[project.optional-dependencies]``:

==============  =========  ==========================================
module          extra      needed by
==============  =========  ==========================================
``pycolmap``    ``sfm``    ``mvg sfm`` (:mod:`mvg.sfm`)
==============  =========  ==========================================

Every import of such a module goes through ``require(module, extra=..., command=...)``, so
that a missing package ends in one :class:`mvg.errors.MissingDependencyError` naming the
command, the package and the install line (the ``mvg`` command line prints it as
``mvg sfm: error: ...`` and exits with status 2), never in a traceback from deep inside.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from mvg.errors import MissingDependencyError


def install_command(extra: str) -> str:
    """The shell line that installs mvg's optional dependencies ``extra``: ``pip install 'mvg[sfm]'``."""
    return f"pip install 'mvg[{extra}]'"


def _is_missing(exc: ModuleNotFoundError, module: str) -> bool:
    """Whether ``exc`` says that ``module`` itself (or a parent package of it) is absent.

    A module that is installed but fails on a missing module of its own is not "missing".
    """
    name = exc.name or ""
    return name == module or module.startswith(name + ".")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def require(module: str, *, extra: str, command: str, package: str | None = None) -> ModuleType:
    """Import the optional module ``module`` for ``command``, or raise a one-line explanation.

    Args:
        module: the import name (``"pycolmap"``).
        extra: the extra of ``pyproject.toml`` that provides it (``"sfm"``).
        command: what needs it, as the user calls it (``"mvg sfm"``).
        package: the distribution name, when it differs from ``module``.

    Returns:
        The imported module.

    Raises:
        MissingDependencyError: ``module`` is not installed, or is installed but cannot be
            imported (the message then quotes the import error).
    """
    for name, value in (("module", module), ("extra", extra), ("command", command)):
        if not isinstance(value, str) or not value:
            raise ValueError(f"{name}: expected a non-empty string, got {value!r}")
    shown = package or module
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        if isinstance(exc, ModuleNotFoundError) and _is_missing(exc, module):
            problem = "which is not installed; install it with"
        else:
            problem = f"which is installed but cannot be imported ({_one_line(exc)}); reinstall it with"
        message = f"{command} needs the optional package {shown}, {problem}: {install_command(extra)}"
        raise MissingDependencyError(message, name=module) from exc


__all__ = ["install_command", "require"]
