"""MVSNet (Yao et al., "MVSNet: Depth Inference for Unstructured Multi-view Stereo", ECCV 2018).

A stride-4 2-D feature network (8-16-32 channels), one variance volume over the batch's
``depth_values`` at 1/4 resolution, a 3-D U-Net regulariser, ``softmax(-cost)`` and soft-argmin
depth, photometric confidence, and a bilinear x4 upsampling of depth and confidence to the input
resolution (no refinement network, as trained by the guided-MVS authors). The guided variant
modulates the volume (its only stage, index 1) before regularisation. Two options give a guided
network that is exactly the unguided one when the hints are missing (trained on top of a frozen
unguided network, see ``train.freeze``):

- ``Config.hint_branch`` adds a :class:`~mvg.models.hintbranch.HintBranch` residual, computed from
  the hints alone, to the regularised cost;
- ``Config.guided_regularizer`` regularises the *unmodulated* volume with the (unguided)
  regulariser ``R`` and adds what a trainable copy ``R'`` of it changes between the modulated and
  the unmodulated volume: ``R(V) + R'(V_g) - R'(V)``. Without hints ``V_g = V`` and the residual
  is skipped; with ``R'`` starting as a copy of ``R`` (``--init`` from an unguided checkpoint
  copies it) the network starts as ``R(V_g)``, the unguided network fed the modulated volume.
  ``Config.guided_features`` also gives the residual its own copy ``F'`` of the feature network:
  ``R(V) + R'(V'_g) - R'(V')`` with ``V'`` built from ``F'`` features, still exactly ``R(V)``
  without hints.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from mvg.geometry import scale_intrinsics
from mvg.models.base import MVSModel, check_batch
from mvg.models.common import stage_loss, uniform_hypotheses, upsample_map
from mvg.models.costvolume import CostRegNet, geometry_dtype, regress_depth, variance_volume
from mvg.models.hintbranch import HintBranch
from mvg.models.layers import ConvBnReLU
from mvg.modulation import GuidanceConfig, guide_volume, stage_hint_volume

#: Downscale factor of the feature maps and the cost volume.
STRIDE = 4


class FeatureNet(nn.Module):
    """MVSNet's feature extractor: 8 conv layers, two of them stride 2 (5x5).

    Args:
        base_channels: channels at full resolution (8); ``2 base`` at 1/2 and ``4 base`` out.

    Shapes: ``[N, 3, H, W] -> [N, 4 base, H/4, W/4]``.
    """

    def __init__(self, base_channels: int = 8) -> None:
        super().__init__()
        if base_channels < 1:
            raise ValueError(f"base_channels: expected >= 1, got {base_channels}")
        b = base_channels
        self.out_channels = 4 * b
        self.layers = nn.Sequential(
            ConvBnReLU(3, b),
            ConvBnReLU(b, b),
            ConvBnReLU(b, 2 * b, 5, 2),
            ConvBnReLU(2 * b, 2 * b),
            ConvBnReLU(2 * b, 2 * b),
            ConvBnReLU(2 * b, 4 * b, 5, 2),
            ConvBnReLU(4 * b, 4 * b),
            nn.Conv2d(4 * b, 4 * b, 3, padding=1),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # noqa: D102
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected [N, 3, H, W], got {list(images.shape)}")
        return self.layers(images)


class MVSNet(MVSModel):
    """MVSNet with an optional guided variant (one stage, at 1/4 resolution)."""

    name: ClassVar[str] = "mvsnet"
    num_stages: ClassVar[int] = 1

    @dataclass(frozen=True)
    class Config:
        """Architecture.

        Attributes:
            num_depths: None sweeps the batch's ``depth_values`` (the paper's experiments use 128);
                an integer resamples ``num_depths`` planes uniformly over ``[depth_min, depth_max)``.
            feature_base_channels: feature channels at full resolution (8, giving 32 out).
            reg_base_channels: first-level channels of the 3-D U-Net (8).
            loss_stage: ``"1"`` (smooth L1 on the upsampled depth, as the guided-MVS authors
                trained) or ``"4"`` (on the 1/4-resolution depth, as Yao et al.).
            hint_branch: hidden channels of a :class:`~mvg.models.hintbranch.HintBranch` (guided
                models only), 0 = none. Without hints it adds exactly zero.
            guided_regularizer: add the residual of a trainable copy of the regulariser between
                the modulated and the unmodulated volume (guided models only; see the module).
            guided_features: with ``guided_regularizer``, build that residual's volumes from a
                trainable copy of the feature network.
            warp_align_corners: False reproduces a warp normalised for ``grid_sample``'s
                ``align_corners=True`` but run under PyTorch 1.8's ``False`` (the guided-MVS
                authors' checkpoints; :func:`mvg.geometry.warp_to_reference`).
        """

        num_depths: int | None = None
        feature_base_channels: int = 8
        reg_base_channels: int = 8
        loss_stage: str = "1"
        hint_branch: int = 0
        guided_regularizer: bool = False
        guided_features: bool = False
        warp_align_corners: bool = True

        def __post_init__(self) -> None:
            if self.num_depths is not None and int(self.num_depths) < 2:
                raise ValueError(f"num_depths: expected None or >= 2, got {self.num_depths}")
            if self.feature_base_channels < 1 or self.reg_base_channels < 1:
                raise ValueError(
                    "feature_base_channels, reg_base_channels: expected >= 1, got "
                    f"{self.feature_base_channels}, {self.reg_base_channels}"
                )
            if self.loss_stage not in ("1", "4"):
                raise ValueError(f"loss_stage: expected '1' or '4', got {self.loss_stage!r}")
            if int(self.hint_branch) < 0:
                raise ValueError(f"hint_branch: expected 0 (none) or a channel count >= 1, got {self.hint_branch}")
            if self.guided_features and not self.guided_regularizer:
                raise ValueError("guided_features: needs guided_regularizer (the copied features feed its residual)")

    def __init__(self, config: Config, *, guided: bool = False, guidance: GuidanceConfig | None = None) -> None:
        super().__init__(config, guided=guided, guidance=guidance)
        self.feature = FeatureNet(config.feature_base_channels)
        self.regularizer = CostRegNet(self.feature.out_channels, config.reg_base_channels)
        if config.hint_branch and not guided:
            raise ValueError("hint_branch: needs a guided model (the branch reads the hints)")
        self.hint_branch = HintBranch(int(config.hint_branch)) if config.hint_branch else None
        if config.guided_regularizer and not guided:
            raise ValueError("guided_regularizer: needs a guided model (the copy reads the modulated volume)")
        self.guided_regularizer = (
            CostRegNet(self.feature.out_channels, config.reg_base_channels) if config.guided_regularizer else None
        )
        self.guided_feature = FeatureNet(config.feature_base_channels) if config.guided_features else None

    def initialise_new(self, missing: list[str]) -> list[str]:
        """A guided regulariser (guided feature network) that a checkpoint lacks starts as a copy
        of its regulariser (feature network)."""
        copies = {"guided_regularizer": self.regularizer, "guided_feature": self.feature}
        for name, source in copies.items():
            copy, prefix = getattr(self, name), name + "."
            # Only a copy the checkpoint lacks entirely (BatchNorm never reports its step counter missing).
            if copy is None or not {prefix + k for k, _ in copy.named_parameters()} <= set(missing):
                continue
            copy.load_state_dict(source.state_dict())
            missing = [k for k in missing if not k.startswith(prefix)]
        return missing

    def hypotheses(self, batch: Mapping[str, Any], like: torch.Tensor) -> torch.Tensor:
        """The ``[B, D]`` planes swept: the batch's ``depth_values`` or ``Config.num_depths`` resampled
        (on the device of ``like``, in at least float32)."""
        geometry = {"device": like.device, "dtype": geometry_dtype(like.dtype)}
        if self.config.num_depths is None:
            planes = batch["depth_values"].to(**geometry)
        else:
            planes = uniform_hypotheses(
                batch["depth_min"].to(**geometry), batch["depth_max"].to(**geometry), int(self.config.num_depths)
            )
        if planes.shape[1] < 2:
            raise ValueError(f"batch['depth_values']: expected at least 2 hypotheses, got {planes.shape[1]}")
        return planes

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.base.MVSModel`; ``stage_depths`` has keys ``"4"`` and ``"1"``."""
        b, v, height, width = check_batch(batch, multiple_of=STRIDE)
        images = batch["images"]
        planes = self.hypotheses(batch, images)
        intrinsics = scale_intrinsics(batch["intrinsics"].to(planes), 1.0 / STRIDE)
        cameras = (intrinsics, batch["cam_from_world"].to(planes))
        volume = self._volume(self.feature, images, cameras, planes, self.config.warp_align_corners)
        hints = self.hints(batch)
        widths = {
            "interval": (planes[:, -1] - planes[:, 0]) / (planes.shape[1] - 1),
            "depth_range": (batch["depth_max"] - batch["depth_min"]).to(planes),
        }
        if self.guided_regularizer is None:
            # The volume is ours: modulated in place, no second full-size allocation.
            cost = self.regularizer(self._modulated(volume, planes, hints, widths, inplace=True))
        else:
            cost = self.regularizer(volume)
            residual = self._guided_residual(volume, planes, hints, widths, images, cameras)
            if residual is not None:
                cost = cost + residual
        if self.hint_branch is not None:
            guide = stage_hint_volume(
                planes[:, :, None, None], hints, tuple(cost.shape[-2:]), config=self.guidance, stage=1, **widths
            )
            if guide is not None:
                cost = cost + self.hint_branch(guide.to(cost.dtype))
        result = regress_depth(cost, planes)
        depth = upsample_map(result.depth, (height, width))
        confidence = upsample_map(result.confidence, (height, width))
        return {"depth": depth, "confidence": confidence, "stage_depths": {str(STRIDE): result.depth, "1": depth}}

    @staticmethod
    def _volume(
        feature: nn.Module,
        images: torch.Tensor,
        cameras: tuple[torch.Tensor, torch.Tensor],
        planes: torch.Tensor,
        align_corners: bool = True,
    ) -> torch.Tensor:
        """The ``[B, C, D, h, w]`` variance volume of ``feature``'s maps of the ``[B, V, 3, H, W]``
        images, with ``cameras`` the 1/4-resolution intrinsics and the poses."""
        b, v = images.shape[:2]
        features = feature(images.flatten(0, 1)).unflatten(0, (b, v))
        return variance_volume(features, *cameras, planes, align_corners=align_corners)

    def _modulated(
        self, volume: torch.Tensor, planes: torch.Tensor, hints: torch.Tensor | None, widths: dict, *, inplace: bool
    ) -> torch.Tensor:
        """The ``[B, C, D, h, w]`` volume modulated by the hints (``volume`` itself when unguided)."""
        return guide_volume(
            volume, planes[:, :, None, None], hints, config=self.guidance, stage=1, form="variance", inplace=inplace,
            **widths,
        )  # fmt: skip

    def _guided_residual(
        self,
        volume: torch.Tensor,
        planes: torch.Tensor,
        hints: torch.Tensor | None,
        widths: dict,
        images: torch.Tensor,
        cameras: tuple[torch.Tensor, torch.Tensor],
    ) -> torch.Tensor | None:
        """``R'(V_g) - R'(V)`` (``[B, D, h, w]``; ``V`` from ``F'`` with ``guided_features``), zero
        for the samples without a hint; None when no sample has one."""
        if hints is None or self.guidance is None or self.guided_regularizer is None or not self.guidance.guides(1):
            return None
        has_hints = (hints > 0).flatten(1).any(1)
        if not bool(has_hints.any()):
            return None
        if self.guided_feature is not None:
            volume = self._volume(self.guided_feature, images, cameras, planes, self.config.warp_align_corners)
        guided = self._modulated(volume, planes, hints, widths, inplace=False)
        residual = self.guided_regularizer(guided) - self.guided_regularizer(volume)
        return residual * has_hints.to(residual.dtype)[:, None, None, None]

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Smooth L1 on valid GT at ``Config.loss_stage``."""
        return stage_loss(outputs["stage_depths"], batch["stages"], {self.config.loss_stage: 1.0})


__all__ = ["FeatureNet", "MVSNet"]
