"""CAS-MVSNet (Gu et al., "Cascade Cost Volume for High-Resolution Multi-View Stereo", CVPR 2020).

A three-stage cascade (:mod:`mvg.models.cascade`) on FPN features. Stage 1 sweeps ``num_depths[0]``
planes over the whole range of the batch's ``depth_values``; stage ``s > 1`` places
``num_depths[s]`` per-pixel hypotheses evenly over ``d_prev +- num_depths[s] / 2 * r_s * Δ``, where
``d_prev`` is the previous stage's depth (detached, bilinearly upsampled), ``r_s`` the interval
ratio and ``Δ = (d_last - d_0) / D`` the spacing of the batch's ``depth_values``. The range is not
clamped (as trained by the authors, ``Align_Corners_Range=False``).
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


class CasMVSNet(CascadeMVSModel):
    """CAS-MVSNet with optional guidance of any subset of its three stages."""

    name: ClassVar[str] = "cas_mvsnet"
    decoder: ClassVar[Decoder] = "fpn"

    @dataclass(frozen=True)
    class Config:
        """Architecture (defaults: the configuration the paper's models were trained with).

        Attributes:
            num_depths: hypotheses per stage, coarse to fine (48, 32, 8).
            interval_ratios: stage spacing in units of the input spacing Δ (4, 2, 1); the first
                stage's entry is unused (it sweeps the full range).
            feature_base_channels: FPN channels at full resolution (8; 32/16/8 per stage).
            reg_base_channels: first-level channels of each stage's 3-D U-Net (8, 8, 8).
            stage_loss_weights: smooth-L1 weights per stage (0.5, 1, 2).
            warp_align_corners: see :func:`mvg.models.cascade.normalize_common_fields` (True).
        """

        num_depths: tuple[int, int, int] = (48, 32, 8)
        interval_ratios: tuple[float, float, float] = (4.0, 2.0, 1.0)
        feature_base_channels: int = 8
        reg_base_channels: tuple[int, int, int] = (8, 8, 8)
        stage_loss_weights: tuple[float, float, float] = (0.5, 1.0, 2.0)
        warp_align_corners: bool = True

        def __post_init__(self) -> None:
            object.__setattr__(self, "num_depths", stage_tuple("num_depths", self.num_depths, int))
            if any(d < 2 for d in self.num_depths):
                raise ValueError(f"num_depths: expected at least 2 hypotheses per stage, got {self.num_depths}")
            object.__setattr__(self, "interval_ratios", stage_tuple("interval_ratios", self.interval_ratios, float))
            normalize_common_fields(self)

    def stage_hypotheses(
        self, stage: int, previous: StageOutput | None, depth_values: torch.Tensor, size: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Uniform planes at stage 0; ``d_prev +- D_s / 2 * r_s * Δ`` per pixel afterwards."""
        num_depths = self.config.num_depths[stage]
        if previous is None:
            return uniform_stage_hypotheses(depth_values, num_depths, size)
        centre = upsample_detached(previous.depth, size)
        half_width = (num_depths / 2 * self.config.interval_ratios[stage]) * base_interval(depth_values)
        half_width = half_width[:, None, None]
        hypotheses, _ = hypotheses_between(centre - half_width, centre + half_width, num_depths)
        return hypotheses, 2 * half_width[:, 0, 0] / (num_depths - 1)


__all__ = ["CasMVSNet"]
