"""The interface every mvg network implements."""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from torch import nn

from mvg.modulation import GuidanceConfig


def check_batch(batch: Mapping[str, Any], *, multiple_of: int = 1) -> tuple[int, int, int, int]:
    """Validate the keys every network reads; return ``(B, V, H, W)``.

    Expects ``images [B,V,3,H,W]``, ``intrinsics [B,V,3,3]``, ``cam_from_world [B,V,4,4]``,
    ``depth_min [B]``, ``depth_max [B]``, ``depth_values [B,D]``, optional ``hints [B,1,H,W]``.
    ``multiple_of``: ``H`` and ``W`` must be multiples of it (a network's total stride).
    """
    for key in ("images", "intrinsics", "cam_from_world", "depth_values", "depth_min", "depth_max"):
        if key not in batch:
            raise KeyError(f"batch: missing key {key!r} (see docs/architecture.md for the sample layout)")
    images = batch["images"]
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"batch['images']: expected [B, V, 3, H, W], got {list(images.shape)}")
    b, v, _, h, w = images.shape
    if v < 2:
        raise ValueError(f"batch['images']: expected at least 2 views (reference + source), got {v}")
    if h % multiple_of or w % multiple_of:
        raise ValueError(f"batch['images']: expected H and W divisible by {multiple_of}, got H={h}, W={w}")
    if tuple(batch["intrinsics"].shape) != (b, v, 3, 3):
        raise ValueError(f"batch['intrinsics']: expected [{b}, {v}, 3, 3], got {list(batch['intrinsics'].shape)}")
    if tuple(batch["cam_from_world"].shape) != (b, v, 4, 4):
        raise ValueError(
            f"batch['cam_from_world']: expected [{b}, {v}, 4, 4], got {list(batch['cam_from_world'].shape)}"
        )
    if batch["depth_values"].dim() != 2 or batch["depth_values"].shape[0] != b:
        raise ValueError(f"batch['depth_values']: expected [{b}, D], got {list(batch['depth_values'].shape)}")
    hints = batch.get("hints")
    if hints is not None and tuple(hints.shape) != (b, 1, h, w):
        raise ValueError(f"batch['hints']: expected [{b}, 1, {h}, {w}], got {list(hints.shape)}")
    return b, v, h, w


class MVSModel(nn.Module, abc.ABC):
    """Base class: holds the guidance settings and the config needed to rebuild the model.

    Subclasses set ``name``, define a frozen dataclass ``Config``, implement ``forward(batch)``
    returning ``{"depth": [B,H,W], "confidence": [B,H,W], "stage_depths": {key: [B,h,w]}}`` and
    ``loss(outputs, batch)``.
    """

    name: ClassVar[str] = ""
    #: Number of guidable stages (1-based indices 1..num_stages, coarse to fine).
    num_stages: ClassVar[int] = 1

    def __init__(self, config: Any, *, guided: bool = False, guidance: GuidanceConfig | None = None) -> None:
        super().__init__()
        self.config = config
        self.guided = bool(guided)
        self.guidance = (guidance or GuidanceConfig()) if guided else None
        if self.guidance is not None and self.guidance.stages is not None:
            bad = [s for s in self.guidance.stages if s > self.num_stages]
            if bad:
                raise ValueError(f"guidance.stages: {self.name} has stages 1..{self.num_stages}, got {bad}")

    def hints(self, batch: Mapping[str, Any]) -> torch.Tensor | None:
        """The batch's ``[B,1,H,W]`` hints if this model is guided, else None."""
        if not self.guided:
            return None
        hints = batch.get("hints")
        if hints is None:
            return None
        hints = hints.to(device=batch["images"].device, dtype=batch["images"].dtype)
        # Only finite, positive depths are hints (the core's convention); inf/NaN become "no hint".
        return torch.where(torch.isfinite(hints) & (hints > 0), hints, torch.zeros_like(hints))

    def initialise_new(self, missing: list[str]) -> list[str]:
        """After loading a checkpoint that lacks the weights ``missing`` (their names), give those
        that start from loaded ones their values; return the names left at their fresh values."""
        return missing

    def config_dict(self) -> dict[str, Any]:
        """Everything :func:`mvg.models.build_model` needs to rebuild this model."""
        return {
            "name": self.name,
            "guided": self.guided,
            "guidance": None if self.guidance is None else self.guidance.to_dict(),
            "config": dataclasses.asdict(self.config),
        }

    @abc.abstractmethod
    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Depth, confidence and per-stage depths for a collated batch."""

    @abc.abstractmethod
    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """``(loss, logs)``: the paper's training loss for ``outputs = self(batch)``."""


__all__ = ["MVSModel", "check_batch"]
