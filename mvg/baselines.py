"""No-network baselines: a dense depth map from the hints alone, called like a network.

A baseline is a fill of :mod:`mvg.fills` (:data:`BASELINES`: baseline name -> fill name), built by
:func:`build_baseline` and called as ``baseline(batch)`` on a collated sample, like an
:class:`mvg.models.base.MVSModel`: it reads only ``batch["hints"]`` ``[B,1,H,W]`` (the hints of the
batch's guidance: the reference view's own for ``g``, aggregated from every view for ``mvg``,
aggregated and occlusion-filtered for ``fmvg``) and returns ``{"depth": [B,H,W], "confidence":
[B,H,W], "stage_depths": {"1": [B,H,W]}}`` on the hints' device in their dtype, so that
:func:`mvg.evaluate.evaluate`, ``mvg reconstruct`` and the fusion treat it as a network. It has no
parameters.

Names (:data:`BASELINES`):

- ``interpolation``: the fill ``interpolation`` (:func:`mvg.fills.interpolate_hints`: linear over
  the hints' Delaunay triangulation, the nearest hint outside its convex hull; scipy, on the CPU);
- ``prior``: the fill ``plane``, the dense fill GuideNet's ``output=prior`` starts from
  (:func:`mvg.fills.plane_fill`: local plane fits, push-pull fill where no hint is near),
  computed on the hints' device;
- ``bilateral``: the fill ``bilateral`` (:func:`mvg.fills.bilateral_batch_fill`: per pixel, a plane
  fitted to its nearest hints weighted by their distance and by how close their colour in the
  reference image is to the pixel's; in the Rust core, on the CPU). It also reads
  ``batch["images"]``.

The confidence is 1 everywhere in a sample with at least one hint and 0 in a sample without (its
depth is 0 there: "no depth"), so fusion keeps or drops a baseline's pixels by geometric
consistency alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from mvg.fills import FILLS, fill_hints

#: The baselines, ``name: fill`` (a name of :data:`mvg.fills.FILLS`).
BASELINES: dict[str, str] = {"interpolation": "interpolation", "prior": "plane", "bilateral": "bilateral"}


class HintBaseline(nn.Module):
    """A no-network baseline (see the module docstring), with a network's call interface.

    Attributes:
        name: one of :data:`BASELINES`.
        guided: always True (it reads the hints; a batch without hints is an error).
    """

    guided = True

    def __init__(self, name: str) -> None:
        super().__init__()
        if name not in BASELINES:
            raise ValueError(f"baseline: expected one of {sorted(BASELINES)}, got {name!r}")
        self.name = name

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """``batch["hints"]`` ``[B,1,H,W]`` -> ``{"depth", "confidence": [B,H,W], "stage_depths": {"1": depth}}``."""
        hints = batch.get("hints") if isinstance(batch, Mapping) else None
        if not isinstance(hints, torch.Tensor):
            raise ValueError(f"batch: the {self.name} baseline needs batch['hints'] [B, 1, H, W] (a guided dataset)")
        if hints.dim() != 4 or hints.shape[1] != 1 or not hints.is_floating_point():
            raise ValueError(f"batch['hints']: expected a floating-point [B, 1, H, W] tensor, got {hints.dtype} {list(hints.shape)}")
        # a fill of measured depths: no reduced precision even when the caller autocasts
        with torch.autocast(device_type=hints.device.type, enabled=False), torch.no_grad():
            depth = self._fill(hints.float(), batch)
        has_hints = (torch.isfinite(hints) & (hints > 0)).flatten(1).any(dim=1)
        depth = depth.to(hints.dtype)
        confidence = has_hints[:, None, None].to(hints.dtype).expand_as(depth).contiguous()
        return {"depth": depth, "confidence": confidence, "stage_depths": {"1": depth}}

    def _fill(self, hints: torch.Tensor, batch: Mapping[str, Any]) -> torch.Tensor:
        """``[B,1,H,W]`` float32 hints (and, for a fill that reads them, the reference images of
        ``batch``) -> ``[B,H,W]`` float32 dense depth on their device."""
        fill = BASELINES[self.name]
        images = None
        if FILLS[fill].image:
            images = batch.get("images")
            if not isinstance(images, torch.Tensor) or images.dim() != 5 or images.shape[2] != 3:
                got = list(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
                raise ValueError(f"batch['images']: the {self.name} baseline needs the [B, V, 3, H, W] images, got {got}")
            images = images[:, 0]
        return fill_hints(fill, hints, images=images)[0][:, 0]

    def extra_repr(self) -> str:
        return f"name={self.name!r}"


def is_baseline(model: object) -> bool:
    """Whether ``model`` is a no-network baseline (a :class:`HintBaseline`)."""
    return isinstance(model, HintBaseline)


def build_baseline(name: str) -> HintBaseline:
    """The baseline ``name`` (one of :data:`BASELINES`); a ValueError naming the choices otherwise."""
    return HintBaseline(name)


__all__ = ["BASELINES", "HintBaseline", "build_baseline", "is_baseline"]
