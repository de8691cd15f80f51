"""The checkpoints shipped inside the package (``mvg/checkpoints/``): where they are, and which
one is the default network of each hint mode (``mvg demo``, ``mvg reconstruct`` without ``--ckpt``,
:meth:`mvg.infer.DepthEstimator.from_checkpoint` without a path).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from mvg.errors import CheckpointError

#: The packaged network of each hint mode: file names in :func:`checkpoint_dir`.
DEMO_CHECKPOINTS = {"none": "patchmatchnet-dtu.pt", "fmvg": "recommended.pt"}


def checkpoint_dir() -> Path:
    """The folder of the checkpoints shipped with mvg (package data ``mvg/checkpoints/``)."""
    return Path(str(resources.files("mvg").joinpath("checkpoints")))


def packaged_checkpoint(name: str, *, option: str = "--ckpt") -> Path:
    """Path of a checkpoint shipped in ``mvg/checkpoints/``; a clear error when it is missing.

    ``option`` names the flag that gives a checkpoint instead (for the message).
    """
    path = checkpoint_dir() / name
    if not path.is_file():
        raise CheckpointError(
            f"{path}: packaged checkpoint not found (this mvg install ships without it; "
            f"train one with `mvg train` and pass {option} CKPT, or reinstall mvg)"
        )
    return path


__all__ = ["DEMO_CHECKPOINTS", "checkpoint_dir", "packaged_checkpoint"]
