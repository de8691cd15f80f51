"""Shared pytest fixtures: real-data locations, slow-test gating, device/dtype choices."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("MVG_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--runslow") or os.environ.get("MVG_SLOW") == "1":
        return
    skip_slow = pytest.mark.skip(reason="slow test: run with --runslow or MVG_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


def shared_scene(name: str) -> Path:
    """Path of ``../shared/data/<name>``; skips the test with a reason when it is absent."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"shared data {name!r} not found at {path} (set MVG_SHARED_DATA)")
    return path


@pytest.fixture
def shared_data():
    """Fixture form of :func:`shared_scene`: ``shared_data("dvmvs-hololens")``."""
    return shared_scene


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a module of tiny networks.

    On a shared 2-core machine, oversubscribed intra-op threads make tiny nets 5-10x slower.
    Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``.
    """
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def moved_world(cam_from_world: np.ndarray, offset) -> np.ndarray:
    """``cam_from_world [..,4,4]`` of the same cameras in a world whose origin is ``offset`` away
    (world points ``x`` become ``x + offset``): georeferenced coordinates."""
    to_old = np.eye(4)
    to_old[:3, 3] = -np.asarray(offset, np.float64)
    return cam_from_world @ to_old


def skewed(cam_from_world: np.ndarray, amount: float = 4e-6) -> np.ndarray:
    """``cam_from_world [..,4,4]`` with rotations scaled by ``1 + amount``: rigid only to the
    precision of real pose files (the HoloLens poses' rotations are off by 4e-6)."""
    out = np.array(cam_from_world, np.float64)
    out[..., :3, :3] *= 1.0 + amount
    return out
