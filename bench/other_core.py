"""A second build of ``mvg._core`` (for instance the previous commit's ``.so``, copied aside),
for benchmarks that time two builds in the same rounds (``--baseline``)."""

from __future__ import annotations

import contextlib
import importlib.util
from collections.abc import Iterator
from types import ModuleType

import mvg.hints


def load_core(path: str) -> ModuleType:
    """The extension module at ``path``; exits with a message if it is not one."""
    spec = importlib.util.spec_from_file_location("baseline._core", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--baseline: {path} is not a Python extension module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@contextlib.contextmanager
def using_core(module: ModuleType | None) -> Iterator[None]:
    """Within the block, ``mvg.hints`` calls ``module`` (None: its own build)."""
    current = mvg.hints._core
    mvg.hints._core = current if module is None else module
    try:
        yield
    finally:
        mvg.hints._core = current
