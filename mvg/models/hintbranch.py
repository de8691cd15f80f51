"""A learned hint branch: a residual on a stage's regularised cost computed from the hints alone.

The Gaussian modulation (:mod:`mvg.modulation`) puts each hint into the cost volume at its own
pixel; how far that reaches into the pixels around it is left to the cost regulariser, which then
has to serve both guided and unguided inputs. :class:`HintBranch` instead reads the stage's
:func:`mvg.modulation.hint_volume` (``v g``: the hint Gaussians, zero where there is no hint) with
a small dilated 3-D network and adds its output to the regularised cost. Its convolutions have no
bias and no normalisation, so **without hints its output is exactly zero** and the network is,
to the bit, the network without the branch. Trained on top of a frozen unguided network
(``train.freeze``), it gives a guided model that falls back to the unguided one when the hints
are missing, the failure the paper states as its limitation.
"""

from __future__ import annotations

import torch
from torch import nn

from mvg.models.layers import ConvBnReLU


class HintBranch(nn.Module):
    """Dilated 3-D convolutions from a hint volume to a cost residual.

    Args:
        channels: hidden channels (> 0).

    Shapes: ``[B, D, h, w] -> [B, D, h, w]`` (receptive field 17 cells in D, h and w).
    The last convolution starts at zero, so a new branch changes nothing until trained.
    """

    def __init__(self, channels: int = 8) -> None:
        super().__init__()
        if channels < 1:
            raise ValueError(f"channels: expected >= 1, got {channels}")
        last = nn.Conv3d(channels, 1, 3, padding=1, bias=False)
        nn.init.zeros_(last.weight)
        self.layers = nn.Sequential(
            *(
                ConvBnReLU(1 if i == 0 else channels, channels, 3, dims=3, dilation=d, norm="none", bias=False)
                for i, d in enumerate((1, 2, 4))
            ),
            last,
        )

    def forward(self, hint_volume: torch.Tensor) -> torch.Tensor:  # noqa: D102
        if hint_volume.dim() != 4:
            raise ValueError(f"hint_volume: expected [B, D, h, w], got {list(hint_volume.shape)}")
        return self.layers(hint_volume.unsqueeze(1)).squeeze(1)


__all__ = ["HintBranch"]
