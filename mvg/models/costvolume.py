"""The variance cost volume and its 3-D U-Net regulariser, shared by MVSNet, CAS-MVSNet and UCSNet.

A variance volume (Yao et al. 2018, Eq. 2) is the per-channel variance, over the ``V`` views, of the
reference features and the source features warped onto each hypothesis depth. Low variance means the
views agree, so the regulariser's output is read as a *matching cost* and turned into a probability
with ``softmax(-cost)`` over the hypotheses (:func:`regress_depth`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from mvg.geometry import warp_to_reference
from mvg.models.common import photometric_confidence, soft_argmin
from mvg.models.layers import ConvBnReLU, Norm


def geometry_dtype(features_dtype: torch.dtype) -> torch.dtype:
    """The dtype for depths and cameras next to features of ``features_dtype``: at least float32
    (half precision cannot hold depths such as 935.2 to better than 0.5)."""
    return torch.promote_types(features_dtype, torch.float32)


def variance_volume(
    features: torch.Tensor,
    intrinsics: torch.Tensor,
    cam_from_world: torch.Tensor,
    hypotheses: torch.Tensor,
    *,
    align_corners: bool = True,
) -> torch.Tensor:
    """Variance of the views' features over plane-sweep hypotheses.

    Args:
        features: ``[B, V, C, h, w]`` feature maps; view 0 is the reference.
        intrinsics: ``[B, V, 3, 3]`` at the feature resolution.
        cam_from_world: ``[B, V, 4, 4]``.
        hypotheses: ``[B, D, h, w]`` per-pixel depths or ``[B, D]`` fronto-parallel planes.
        align_corners: how the warp samples (:func:`mvg.geometry.warp_to_reference`).

    Returns:
        ``[B, C, D, h, w]``: ``mean_v(f_v^2) - mean_v(f_v)^2``. Source pixels that fall outside a
        source image contribute zero features, as in the reference implementations.

    Without autograd (inference) the sums are accumulated in place to halve the peak memory.
    """
    if features.dim() != 5:
        raise ValueError(f"features: expected [B, V, C, h, w], got {list(features.shape)}")
    batch, views, _, height, width = features.shape
    if views < 2:
        raise ValueError(f"features: expected at least 2 views, got {views}")
    if tuple(intrinsics.shape) != (batch, views, 3, 3):
        raise ValueError(f"intrinsics: expected [{batch}, {views}, 3, 3], got {list(intrinsics.shape)}")
    if tuple(cam_from_world.shape) != (batch, views, 4, 4):
        raise ValueError(f"cam_from_world: expected [{batch}, {views}, 4, 4], got {list(cam_from_world.shape)}")
    if hypotheses.dim() not in (2, 4) or hypotheses.shape[0] != batch:
        raise ValueError(
            f"hypotheses: expected [{batch}, D, {height}, {width}] or [{batch}, D], got {list(hypotheses.shape)}"
        )
    if hypotheses.dim() == 4 and tuple(hypotheses.shape[-2:]) != (height, width):
        raise ValueError(f"hypotheses: expected [{batch}, D, {height}, {width}], got {list(hypotheses.shape)}")
    in_place = not (torch.is_grad_enabled() and features.requires_grad)
    ref = features[:, 0].unsqueeze(2)  # [B, C, 1, h, w]
    total: torch.Tensor | None = None
    squares: torch.Tensor | None = None
    for view in range(1, views):
        warped = warp_to_reference(
            features[:, view],
            intrinsics[:, view],
            cam_from_world[:, view],
            intrinsics[:, 0],
            cam_from_world[:, 0],
            hypotheses,
            ref_size=(height, width),
            align_corners=align_corners,
        )
        if total is None or squares is None:
            total = warped + ref
            squares = torch.addcmul(ref * ref, warped, warped)
        elif in_place:
            total.add_(warped)
            squares.addcmul_(warped, warped)
        else:
            total = total + warped
            squares = torch.addcmul(squares, warped, warped)
    assert total is not None and squares is not None
    if in_place:
        return squares.div_(views).sub_(total.div_(views).square_())
    return squares / views - (total / views).square()


class CostRegNet(nn.Module):
    """The 3-D U-Net of MVSNet/CasMVSNet/UCSNet: a cost volume to one cost per hypothesis.

    Three stride-2 levels with ``base, 2 base, 4 base, 8 base`` channels, additive skips and
    transposed convolutions back up, then a 3x3x3 convolution to one channel. Inputs whose ``D``,
    ``h`` or ``w`` is not a multiple of 8 are replicate-padded and the output is cropped back.

    Args:
        in_channels: channels of the cost volume.
        base_channels: channels of the first level (8 in all three papers).
        norm: normalisation of every block.

    Shapes: ``[B, C, D, h, w] -> [B, D, h, w]``.
    """

    #: Spatial and depth sizes must be multiples of this (three stride-2 levels).
    multiple = 8

    def __init__(self, in_channels: int, base_channels: int = 8, *, norm: Norm = "batch") -> None:
        super().__init__()
        b = base_channels

        def conv(cin: int, cout: int, stride: int = 1) -> ConvBnReLU:
            return ConvBnReLU(cin, cout, 3, stride, dims=3, norm=norm)

        def up(cin: int, cout: int) -> ConvBnReLU:
            return ConvBnReLU(cin, cout, 3, 2, dims=3, norm=norm, transpose=True)

        self.conv0 = conv(in_channels, b)
        self.down1 = nn.Sequential(conv(b, 2 * b, 2), conv(2 * b, 2 * b))
        self.down2 = nn.Sequential(conv(2 * b, 4 * b, 2), conv(4 * b, 4 * b))
        self.down3 = nn.Sequential(conv(4 * b, 8 * b, 2), conv(8 * b, 8 * b))
        self.up3 = up(8 * b, 4 * b)
        self.up2 = up(4 * b, 2 * b)
        self.up1 = up(2 * b, b)
        self.prob = nn.Conv3d(b, 1, 3, padding=1, bias=False)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:  # noqa: D102
        if volume.dim() != 5:
            raise ValueError(f"volume: expected [B, C, D, h, w], got {list(volume.shape)}")
        sizes = volume.shape[2:]
        pads = [(-s) % self.multiple for s in sizes]
        if any(pads):
            volume = F.pad(volume, (0, pads[2], 0, pads[1], 0, pads[0]), mode="replicate")
        level0 = self.conv0(volume)
        level1 = self.down1(level0)
        level2 = self.down2(level1)
        x = level2 + self.up3(self.down3(level2))
        x = level1 + self.up2(x)
        x = level0 + self.up1(x)
        cost = self.prob(x).squeeze(1)
        return cost[:, : sizes[0], : sizes[1], : sizes[2]]


class DepthRegression(NamedTuple):
    """What a stage regresses from its regularised cost volume."""

    depth: torch.Tensor  #: ``[B, h, w]`` expected depth
    probability: torch.Tensor  #: ``[B, D, h, w]`` softmax over hypotheses
    confidence: torch.Tensor  #: ``[B, h, w]`` photometric confidence (no gradient)


def regress_depth(cost: torch.Tensor, hypotheses: torch.Tensor) -> DepthRegression:
    """``softmax(-cost)`` over hypotheses, soft-argmin depth and photometric confidence.

    Args:
        cost: ``[B, D, h, w]`` regularised matching cost (low = likely).
        hypotheses: ``[B, D, h, w]`` or ``[B, D]``.
    """
    if cost.dim() != 4:
        raise ValueError(f"cost: expected [B, D, h, w], got {list(cost.shape)}")
    probability = torch.softmax(-cost, dim=1)
    return DepthRegression(
        depth=soft_argmin(probability, hypotheses),
        probability=probability,
        confidence=photometric_confidence(probability),
    )


__all__ = ["CostRegNet", "DepthRegression", "geometry_dtype", "regress_depth", "variance_volume"]
