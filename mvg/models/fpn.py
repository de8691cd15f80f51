"""The three-scale 2-D feature extractor of the cascade networks (CAS-MVSNet, UCSNet).

Both papers use the same stride-4 encoder (``base``, ``2 base``, ``4 base`` channels at 1, 1/2 and
1/4 resolution) and differ in the decoder that brings the coarse features back up:

- ``decoder="fpn"`` (CasMVSNet, Gu et al. 2020): a feature pyramid network. The coarser map is
  upsampled (nearest, x2) and added to a 1x1 lateral projection of the encoder map, then a 3x3
  convolution produces the stage's features.
- ``decoder="unet"`` (UCSNet, Cheng et al. 2020): a U-Net decoder. A transposed convolution
  upsamples, the encoder map is concatenated, a 3x3 convolution fuses them, and a 1x1 convolution
  produces the stage's features.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from mvg.models.layers import ConvBnReLU

Decoder = Literal["fpn", "unet"]


class _UpFuse(nn.Module):
    """U-Net decoder step: transposed conv x2, concatenate the skip, 3x3 conv-bn-relu."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.up = ConvBnReLU(in_channels, out_channels, 3, 2, transpose=True)
        self.fuse = ConvBnReLU(2 * out_channels, out_channels, 3)

    def forward(self, skip: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return self.fuse(torch.cat([self.up(coarse), skip], dim=1))


class FeaturePyramid(nn.Module):
    """Features at 1/4, 1/2 and full resolution.

    Args:
        base_channels: channels of the full-resolution level (8 in both papers).
        decoder: ``"fpn"`` or ``"unet"`` (see the module docstring).

    Shapes: ``[N, 3, H, W]`` with ``H`` and ``W`` multiples of 4 ->
    ``{"4": [N, 4b, H/4, W/4], "2": [N, 2b, H/2, W/2], "1": [N, b, H, W]}``.
    """

    def __init__(self, base_channels: int = 8, decoder: Decoder = "fpn") -> None:
        super().__init__()
        if decoder not in ("fpn", "unet"):
            raise ValueError(f"decoder: expected 'fpn' or 'unet', got {decoder!r}")
        if base_channels < 1:
            raise ValueError(f"base_channels: expected >= 1, got {base_channels}")
        b = base_channels
        self.decoder = decoder
        self.out_channels = {"4": 4 * b, "2": 2 * b, "1": b}
        self.enc1 = nn.Sequential(ConvBnReLU(3, b), ConvBnReLU(b, b))
        self.enc2 = nn.Sequential(ConvBnReLU(b, 2 * b, 5, 2), ConvBnReLU(2 * b, 2 * b), ConvBnReLU(2 * b, 2 * b))
        self.enc4 = nn.Sequential(
            ConvBnReLU(2 * b, 4 * b, 5, 2), ConvBnReLU(4 * b, 4 * b), ConvBnReLU(4 * b, 4 * b)
        )
        self.out4 = nn.Conv2d(4 * b, 4 * b, 1, bias=False)
        if decoder == "fpn":
            self.lateral2 = nn.Conv2d(2 * b, 4 * b, 1)
            self.lateral1 = nn.Conv2d(b, 4 * b, 1)
            self.out2 = nn.Conv2d(4 * b, 2 * b, 3, padding=1, bias=False)
            self.out1 = nn.Conv2d(4 * b, b, 3, padding=1, bias=False)
        else:
            self.up2 = _UpFuse(4 * b, 2 * b)
            self.up1 = _UpFuse(2 * b, b)
            self.out2 = nn.Conv2d(2 * b, 2 * b, 1, bias=False)
            self.out1 = nn.Conv2d(b, b, 1, bias=False)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:  # noqa: D102
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected [N, 3, H, W], got {list(images.shape)}")
        if images.shape[-2] % 4 or images.shape[-1] % 4:
            raise ValueError(f"images: expected H and W divisible by 4, got {list(images.shape[-2:])}")
        full = self.enc1(images)
        half = self.enc2(full)
        quarter = self.enc4(half)
        if self.decoder == "fpn":
            inner2 = F.interpolate(quarter, scale_factor=2.0, mode="nearest") + self.lateral2(half)
            inner1 = F.interpolate(inner2, scale_factor=2.0, mode="nearest") + self.lateral1(full)
        else:
            inner2 = self.up2(half, quarter)
            inner1 = self.up1(full, inner2)
        return {"4": self.out4(quarter), "2": self.out2(inner2), "1": self.out1(inner1)}


__all__ = ["Decoder", "FeaturePyramid"]
