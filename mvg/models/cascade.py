"""The coarse-to-fine cascade shared by CAS-MVSNet and UCSNet.

Three stages at 1/4, 1/2 and full resolution (keys ``"4"``, ``"2"``, ``"1"``; guided stage indices
1, 2, 3). Each stage places its depth hypotheses (the one thing the two networks do differently:
:meth:`CascadeMVSModel.stage_hypotheses`), builds a variance volume from the pyramid features of its
resolution, modulates it with the hints if the stage is guided, regularises it with its own 3-D
U-Net and regresses depth with soft-argmin. The previous stage's output reaches the next one only
through the hypotheses, and it is detached (``grad_method="detach"`` in both papers).
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from mvg.geometry import scale_intrinsics
from mvg.models.base import MVSModel, check_batch
from mvg.models.common import stage_loss
from mvg.models.costvolume import CostRegNet, geometry_dtype, regress_depth, variance_volume
from mvg.models.fpn import Decoder, FeaturePyramid
from mvg.modulation import GuidanceConfig, guide_volume

#: Stage keys (downscale factors) from coarse to fine.
STAGE_KEYS = ("4", "2", "1")


class StageOutput(NamedTuple):
    """One stage's result, as the next stage sees it."""

    depth: torch.Tensor  #: ``[B, h, w]``
    probability: torch.Tensor  #: ``[B, D, h, w]``
    hypotheses: torch.Tensor  #: ``[B, D, h, w]``
    confidence: torch.Tensor  #: ``[B, h, w]``


def stage_tuple(name: str, value: Sequence[Any], kind: type, *, positive: bool = True) -> tuple[Any, ...]:
    """Validate a per-stage config field: one value per cascade stage, coarse to fine."""
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != len(STAGE_KEYS):
        raise ValueError(f"{name}: expected {len(STAGE_KEYS)} values (one per stage, coarse to fine), got {value!r}")
    out = tuple(kind(v) for v in value)
    if positive and any(not (v > 0) for v in out):
        raise ValueError(f"{name}: expected positive values, got {value!r}")
    return out


def normalize_common_fields(config: Any) -> None:
    """Validate and normalise the fields every cascade ``Config`` shares (in ``__post_init__``).

    ``reg_base_channels`` and ``stage_loss_weights`` become per-stage tuples;
    ``feature_base_channels`` must be positive; ``warp_align_corners`` (False reproduces a warp
    normalised for ``grid_sample``'s ``align_corners=True`` but run under PyTorch 1.8's ``False``,
    the guided-MVS authors' checkpoints; :func:`mvg.geometry.warp_to_reference`) a bool.
    """
    object.__setattr__(config, "reg_base_channels", stage_tuple("reg_base_channels", config.reg_base_channels, int))
    object.__setattr__(
        config,
        "stage_loss_weights",
        stage_tuple("stage_loss_weights", config.stage_loss_weights, float, positive=False),
    )
    if config.feature_base_channels < 1:
        raise ValueError(f"feature_base_channels: expected >= 1, got {config.feature_base_channels}")
    if not isinstance(config.warp_align_corners, bool):
        raise ValueError(f"warp_align_corners: expected a bool, got {config.warp_align_corners!r}")


def base_interval(depth_values: torch.Tensor) -> torch.Tensor:
    """The input hypotheses' spacing ``(d_last - d_0) / D`` per sample, ``[B]`` (CasMVSNet's Δ)."""
    return (depth_values[:, -1] - depth_values[:, 0]) / depth_values.shape[1]


def uniform_stage_hypotheses(
    depth_values: torch.Tensor, num_depths: int, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """First-stage hypotheses: ``num_depths`` planes from ``d_0`` to ``d_last`` inclusive.

    Args:
        depth_values: ``[B, D]`` the batch's hypotheses.
        num_depths: number of planes.
        size: ``(h, w)`` of the stage.

    Returns:
        ``(hypotheses [B, num_depths, h, w] (an expanded view), interval [B])``.
    """
    start, stop = depth_values[:, 0], depth_values[:, -1]
    interval = (stop - start) / (num_depths - 1)
    steps = torch.arange(num_depths, dtype=depth_values.dtype, device=depth_values.device)
    planes = start[:, None] + steps[None, :] * interval[:, None]
    return planes[:, :, None, None].expand(-1, -1, *size), interval


def upsample_detached(values: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear (``align_corners=False``) resize of a detached ``[B, h, w]`` map to ``size``."""
    values = values.detach()
    if tuple(values.shape[-2:]) == tuple(size):
        return values
    return F.interpolate(values.unsqueeze(1), size=size, mode="bilinear", align_corners=False).squeeze(1)


def hypotheses_between(lower: torch.Tensor, upper: torch.Tensor, num_depths: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``num_depths`` per-pixel hypotheses evenly spaced from ``lower`` to ``upper`` inclusive.

    Args:
        lower, upper: ``[B, h, w]``.

    Returns:
        ``(hypotheses [B, num_depths, h, w], interval [B, 1, h, w])``.
    """
    interval = ((upper - lower) / (num_depths - 1)).unsqueeze(1)
    steps = torch.arange(num_depths, dtype=lower.dtype, device=lower.device)[None, :, None, None]
    return lower.unsqueeze(1) + steps * interval, interval


class CascadeMVSModel(MVSModel):
    """Base of the three-stage cascade networks.

    Subclasses set ``name``, ``decoder`` and a ``Config`` with at least ``num_depths``,
    ``feature_base_channels``, ``reg_base_channels`` and ``stage_loss_weights`` (per-stage tuples,
    coarse to fine), and implement :meth:`stage_hypotheses`.
    """

    num_stages: ClassVar[int] = len(STAGE_KEYS)
    decoder: ClassVar[Decoder] = "fpn"

    def __init__(self, config: Any, *, guided: bool = False, guidance: GuidanceConfig | None = None) -> None:
        super().__init__(config, guided=guided, guidance=guidance)
        self.feature = FeaturePyramid(config.feature_base_channels, self.decoder)
        self.regularizers = nn.ModuleList(
            CostRegNet(self.feature.out_channels[key], channels)
            for key, channels in zip(STAGE_KEYS, config.reg_base_channels)
        )

    @abc.abstractmethod
    def stage_hypotheses(
        self, stage: int, previous: StageOutput | None, depth_values: torch.Tensor, size: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Hypotheses of 0-based ``stage`` at ``size`` and their spacing.

        Args:
            stage: 0-based stage index (0 = 1/4 resolution).
            previous: the previous stage's output (None at stage 0).
            depth_values: ``[B, D]`` the batch's hypotheses.
            size: ``(h, w)`` of the stage.

        Returns:
            ``(hypotheses [B, D_s, h, w], interval [B] or [B, 1, h, w])``.
        """

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.base.MVSModel`; ``stage_depths`` has keys ``"4"``, ``"2"``, ``"1"``."""
        b, v, _, _ = check_batch(batch, multiple_of=4)
        images = batch["images"]
        hints = self.hints(batch)
        geometry = {"device": images.device, "dtype": geometry_dtype(images.dtype)}
        depth_values = batch["depth_values"].to(**geometry)
        depth_range = (batch["depth_max"] - batch["depth_min"]).to(**geometry)
        cam_from_world = batch["cam_from_world"].to(**geometry)
        intrinsics = batch["intrinsics"].to(**geometry)
        features = self.feature(images.flatten(0, 1))
        previous: StageOutput | None = None
        stage_depths: dict[str, torch.Tensor] = {}
        for index, key in enumerate(STAGE_KEYS):
            stage_features = features[key].unflatten(0, (b, v))
            size = (stage_features.shape[-2], stage_features.shape[-1])
            hypotheses, interval = self.stage_hypotheses(index, previous, depth_values, size)
            volume = variance_volume(
                stage_features,
                scale_intrinsics(intrinsics, 1.0 / int(key)),
                cam_from_world,
                hypotheses,
                align_corners=self.config.warp_align_corners,
            )
            volume = guide_volume(
                volume,
                hypotheses,
                hints,
                config=self.guidance,
                stage=index + 1,
                form="variance",
                inplace=True,  # the volume is ours: no second full-size allocation
                interval=interval,
                depth_range=depth_range,
            )
            result = regress_depth(self.regularizers[index](volume), hypotheses)
            previous = StageOutput(result.depth, result.probability, hypotheses, result.confidence)
            stage_depths[key] = result.depth
        assert previous is not None
        return {"depth": previous.depth, "confidence": previous.confidence, "stage_depths": stage_depths}

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """``sum_s w_s smooth_l1(stage_s)`` on valid GT, ``w = stage_loss_weights`` (0.5, 1, 2)."""
        weights = dict(zip(STAGE_KEYS, self.config.stage_loss_weights))
        return stage_loss(outputs["stage_depths"], batch["stages"], weights)


__all__ = [
    "STAGE_KEYS",
    "CascadeMVSModel",
    "StageOutput",
    "base_interval",
    "hypotheses_between",
    "stage_tuple",
    "uniform_stage_hypotheses",
    "upsample_detached",
]
