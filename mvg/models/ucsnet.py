"""UCSNet (Cheng et al., "Deep Stereo using Adaptive Thin Volume Representation with Uncertainty
Awareness", CVPR 2020).

A three-stage cascade (:mod:`mvg.models.cascade`) on U-Net-decoder features. Stage 1 sweeps
``num_depths[0]`` planes over the whole range of the batch's ``depth_values``. After each stage the
per-pixel uncertainty ``u = λ sqrt(sum_d p_d (z_d - d)^2)`` (``λ`` = ``lamb``, the standard deviation
of the hypothesis distribution) defines the next stage's *adaptive thin volume*: ``num_depths[s]``
hypotheses evenly over ``[max(d - u, 0), d + u]``, with ``d`` and ``u`` detached and bilinearly
upsampled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from mvg.models.cascade import (
    CascadeMVSModel,
    StageOutput,
    base_interval,
    hypotheses_between,
    normalize_common_fields,
    stage_tuple,
    uniform_stage_hypotheses,
    upsample_detached,
)
from mvg.models.fpn import Decoder


def stage_uncertainty(previous: StageOutput, lamb: float) -> torch.Tensor:
    """``λ`` times the standard deviation of a stage's hypothesis distribution, ``[B, h, w]``."""
    spread = (previous.hypotheses - previous.depth.unsqueeze(1)).square()
    return lamb * (previous.probability * spread).sum(dim=1).clamp_min(0.0).sqrt()


class UCSNet(CascadeMVSModel):
    """UCSNet with optional guidance of any subset of its three stages."""

    name: ClassVar[str] = "ucsnet"
    decoder: ClassVar[Decoder] = "unet"

    @dataclass(frozen=True)
    class Config:
        """Architecture (defaults: the configuration the paper's models were trained with).

        Attributes:
            num_depths: hypotheses per stage, coarse to fine (64, 32, 8).
            lamb: the uncertainty scale λ (1.5): a thin volume spans ``d +- λ σ``.
            min_uncertainty: floor of ``λ σ`` in units of the input spacing Δ, so that a saturated
                probability never collapses a thin volume to zero width (not in the paper).
            feature_base_channels: feature channels at full resolution (8; 32/16/8 per stage).
            reg_base_channels: first-level channels of each stage's 3-D U-Net (8, 8, 8).
            stage_loss_weights: smooth-L1 weights per stage (0.5, 1, 2).
        """

        num_depths: tuple[int, int, int] = (64, 32, 8)
        lamb: float = 1.5
        min_uncertainty: float = 0.01
        feature_base_channels: int = 8
        reg_base_channels: tuple[int, int, int] = (8, 8, 8)
        stage_loss_weights: tuple[float, float, float] = (0.5, 1.0, 2.0)

        def __post_init__(self) -> None:
            object.__setattr__(self, "num_depths", stage_tuple("num_depths", self.num_depths, int))
            if any(d < 2 for d in self.num_depths):
                raise ValueError(f"num_depths: expected at least 2 hypotheses per stage, got {self.num_depths}")
            if not (self.lamb > 0):
                raise ValueError(f"lamb: expected a positive uncertainty scale, got {self.lamb}")
            if not (self.min_uncertainty > 0):
                raise ValueError(f"min_uncertainty: expected a positive floor, got {self.min_uncertainty}")
            normalize_common_fields(self)

    def stage_hypotheses(
        self, stage: int, previous: StageOutput | None, depth_values: torch.Tensor, size: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Uniform planes at stage 0; the adaptive thin volume ``[max(d - u, 0), d + u]`` afterwards."""
        num_depths = self.config.num_depths[stage]
        if previous is None:
            return uniform_stage_hypotheses(depth_values, num_depths, size)
        with torch.no_grad():
            centre = upsample_detached(previous.depth, size)
            floor = (self.config.min_uncertainty * base_interval(depth_values))[:, None, None]
            uncertainty = upsample_detached(stage_uncertainty(previous, self.config.lamb), size)
            uncertainty = torch.maximum(uncertainty, floor)
        return hypotheses_between((centre - uncertainty).clamp_min(0.0), centre + uncertainty, num_depths)


__all__ = ["UCSNet", "stage_uncertainty"]
