"""UCSNet (Cheng et al., "Deep Stereo using Adaptive Thin Volume Representation with Uncertainty
Awareness", CVPR 2020).

A three-stage cascade (:mod:`mvg.models.cascade`) on U-Net-decoder features. Stage 1 sweeps
``num_depths[0]`` planes over the whole range of the batch's ``depth_values``. After each stage the
per-pixel uncertainty ``u = λ sqrt(sum_d p_d (z_d - d)^2)`` (``λ`` = ``lamb``, the standard deviation
of the hypothesis distribution) defines the next stage's *adaptive thin volume*: ``num_depths[s]``
hypotheses evenly over ``[max(d - u, 0), d + u]``, with ``d`` and ``u`` detached and bilinearly
upsampled.

Two options reproduce the authors' code (``touristCheng/UCSNet``; :mod:`mvg.weights.ucsnet` sets
them when importing its weights): ``min_uncertainty=0`` (no floor under ``λ σ``) and
``first_stage_range="depth_range"`` (stage 1 spans ``[depth_min, depth_max]``, what its test set
passes as ``depth_values``, instead of the ends of the batch's ``depth_values``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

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


def range_depth_values(batch: Mapping[str, Any]) -> torch.Tensor:
    """``D`` planes from ``depth_min`` to ``depth_max`` inclusive, ``[B, D]`` (``D`` of the batch's
    ``depth_values``, in its dtype and device)."""
    depth_values = batch["depth_values"]
    if depth_values.dim() != 2 or depth_values.shape[1] < 2:
        raise ValueError(f"batch['depth_values']: expected [B, D] with D >= 2, got {list(depth_values.shape)}")
    geometry = {"dtype": depth_values.dtype, "device": depth_values.device}
    lower = batch["depth_min"].to(**geometry).reshape(-1, 1, 1)
    upper = batch["depth_max"].to(**geometry).reshape(-1, 1, 1)
    if lower.shape[0] != depth_values.shape[0] or upper.shape[0] != depth_values.shape[0]:
        raise ValueError(
            f"batch['depth_min'], batch['depth_max']: expected [{depth_values.shape[0]}], "
            f"got {list(batch['depth_min'].shape)}, {list(batch['depth_max'].shape)}"
        )
    planes, _ = hypotheses_between(lower, upper, depth_values.shape[1])
    return planes[:, :, 0, 0]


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
                probability never collapses a thin volume to zero width (not in the paper; 0 turns
                it off, as in the authors' code).
            first_stage_range: what stage 1's uniform planes span: ``"depth_values"`` (default) the
                first to the last of the batch's ``depth_values``; ``"depth_range"`` the batch's
                ``[depth_min, depth_max]`` (the authors' test set passes ``[min, max]`` as its
                ``depth_values``).
            feature_base_channels: feature channels at full resolution (8; 32/16/8 per stage).
            reg_base_channels: first-level channels of each stage's 3-D U-Net (8, 8, 8).
            stage_loss_weights: smooth-L1 weights per stage (0.5, 1, 2).
            warp_align_corners: see :func:`mvg.models.cascade.normalize_common_fields` (True).
        """

        num_depths: tuple[int, int, int] = (64, 32, 8)
        lamb: float = 1.5
        min_uncertainty: float = 0.01
        first_stage_range: Literal["depth_values", "depth_range"] = "depth_values"
        feature_base_channels: int = 8
        reg_base_channels: tuple[int, int, int] = (8, 8, 8)
        stage_loss_weights: tuple[float, float, float] = (0.5, 1.0, 2.0)
        warp_align_corners: bool = True

        def __post_init__(self) -> None:
            object.__setattr__(self, "num_depths", stage_tuple("num_depths", self.num_depths, int))
            if any(d < 2 for d in self.num_depths):
                raise ValueError(f"num_depths: expected at least 2 hypotheses per stage, got {self.num_depths}")
            if not (self.lamb > 0):
                raise ValueError(f"lamb: expected a positive uncertainty scale, got {self.lamb}")
            if not (self.min_uncertainty >= 0):
                raise ValueError(f"min_uncertainty: expected a floor >= 0, got {self.min_uncertainty}")
            if self.first_stage_range not in ("depth_values", "depth_range"):
                raise ValueError(
                    f"first_stage_range: expected 'depth_values' or 'depth_range', got {self.first_stage_range!r}"
                )
            normalize_common_fields(self)

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.cascade.CascadeMVSModel`; with ``first_stage_range="depth_range"``
        the cascade sees ``D`` planes from ``depth_min`` to ``depth_max`` inclusive as its
        ``depth_values`` (``D`` as in the batch, so the floor's Δ keeps its scale)."""
        if self.config.first_stage_range == "depth_range":
            batch = {**batch, "depth_values": range_depth_values(batch)}
        return super().forward(batch)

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


__all__ = ["UCSNet", "range_depth_values", "stage_uncertainty"]
