"""Building blocks shared by every network: one conv-norm-ReLU block for 2-D and 3-D."""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

Norm = Literal["batch", "group", "none"]


class ConvBnReLU(nn.Sequential):
    """Convolution (or transposed convolution), normalisation, ReLU; 2-D or 3-D.

    Args:
        in_channels, out_channels: channel counts.
        kernel_size, stride, dilation: as in ``nn.Conv2d``/``nn.Conv3d``.
        dims: 2 or 3.
        padding: defaults to ``dilation * (kernel_size // 2)`` ("same" for stride 1).
        norm: ``"batch"``, ``"group"`` (``groups`` groups) or ``"none"``.
        relu: append a ReLU.
        transpose: use a transposed convolution (upsampling by ``stride``);
            ``output_padding`` defaults to ``stride - 1`` so that sizes double exactly.

    Shapes: ``[B, C_in, (D,) H, W] -> [B, C_out, (D,) H', W']``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        *,
        dims: int = 2,
        padding: int | None = None,
        dilation: int = 1,
        norm: Norm = "batch",
        groups: int = 8,
        relu: bool = True,
        transpose: bool = False,
        output_padding: int | None = None,
        bias: bool | None = None,
    ) -> None:
        if dims not in (2, 3):
            raise ValueError(f"dims: expected 2 or 3, got {dims}")
        if norm not in ("batch", "group", "none"):
            raise ValueError(f"norm: expected 'batch', 'group' or 'none', got {norm!r}")
        padding = dilation * (kernel_size // 2) if padding is None else padding
        bias = norm == "none" if bias is None else bias
        layers: list[nn.Module] = []
        if transpose:
            conv_t = nn.ConvTranspose2d if dims == 2 else nn.ConvTranspose3d
            out_pad = stride - 1 if output_padding is None else output_padding
            layers.append(
                conv_t(in_channels, out_channels, kernel_size, stride, padding, out_pad, bias=bias, dilation=dilation)
            )
        else:
            conv = nn.Conv2d if dims == 2 else nn.Conv3d
            layers.append(conv(in_channels, out_channels, kernel_size, stride, padding, dilation, bias=bias))
        if norm == "batch":
            layers.append((nn.BatchNorm2d if dims == 2 else nn.BatchNorm3d)(out_channels))
        elif norm == "group":
            layers.append(nn.GroupNorm(min(groups, out_channels), out_channels))
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102 (shape check)
        expected = 4 if isinstance(self[0], (nn.Conv2d, nn.ConvTranspose2d)) else 5
        if x.dim() != expected:
            raise ValueError(f"input: expected a {expected}-D tensor, got {list(x.shape)}")
        return super().forward(x)


__all__ = ["ConvBnReLU"]
