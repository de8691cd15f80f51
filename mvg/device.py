"""Devices: which one a run uses, and moving a collated batch onto it.

:func:`resolve_device` turns ``"auto"``/``"cpu"``/``"cuda"``... into a ``torch.device`` (under
``torchrun``, each process's own GPU, from :class:`DistEnv`); :func:`to_device` moves a batch,
keeping float64 tensors off a device without float64 (:func:`holds_float64`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch


@dataclass(frozen=True)
class DistEnv:
    """This process's place in a torchrun launch (world size 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @classmethod
    def from_environ(cls) -> DistEnv:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        return cls(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str, dist: DistEnv = DistEnv()) -> torch.device:
    """``"auto"`` -> CUDA if available else CPU; under torchrun on CUDA, ``cuda:LOCAL_RANK``."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch build has no CUDA support" if torch.version.cuda is None else "torch finds no CUDA device"
            raise ValueError(f"device: {name!r} requested but CUDA is not available here ({why}); use 'cpu' or 'auto'")
        if dist.distributed:
            device = torch.device("cuda", dist.local_rank)
        elif device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        torch.cuda.set_device(device)
    return device


def holds_float64(device: torch.device | str) -> bool:
    """Whether tensors of ``device`` can be float64 (Apple's ``mps`` cannot)."""
    return torch.device(device).type != "mps"


def to_device(value: Any, device: torch.device) -> Any:
    """``value`` (a tensor, or a dict/list of them, as collated) moved to ``device``; float64
    tensors (a batch's ``ref_cam_from_world``, which fusion reads on the CPU) stay where they
    are on a device without float64, rather than being rounded."""
    if isinstance(value, torch.Tensor):
        if value.dtype == torch.float64 and not holds_float64(device):
            return value
        return value.to(device, non_blocking=True)
    if isinstance(value, Mapping):
        return {k: to_device(v, device) for k, v in value.items()}
    if isinstance(value, list):
        return [to_device(v, device) for v in value]
    return value


__all__ = ["DistEnv", "holds_float64", "resolve_device", "to_device"]
