"""No-network baselines: a dense depth map from the hints alone, called like a network.

A baseline is built by :func:`build_baseline` and called as ``baseline(batch)`` on a collated
sample, like an :class:`mvg.models.base.MVSModel`: it reads only ``batch["hints"]`` ``[B,1,H,W]``
(the hints of the batch's guidance: the reference view's own for ``g``, aggregated from every view
for ``mvg``, aggregated and occlusion-filtered for ``fmvg``) and returns
``{"depth": [B,H,W], "confidence": [B,H,W], "stage_depths": {"1": [B,H,W]}}`` on the hints'
device in their dtype, so that :func:`mvg.evaluate.evaluate`, ``mvg reconstruct`` and the fusion
treat it as a network. It has no parameters.

Names (:data:`BASELINES`):

- ``interpolation``: the hints linearly interpolated over their Delaunay triangulation, the
  nearest hint outside its convex hull (:func:`interpolate_hints`; scipy, on the CPU);
- ``prior``: the dense hint prior of GuideNet's ``output=prior``
  (:func:`mvg.models.guidenet.hint_prior`: local plane fits, push-pull fill where no hint is near),
  computed on the hints' device;
- ``bilateral``: per pixel, a plane fitted to its nearest hints weighted by their distance and by
  how close their colour in the reference image is to the pixel's (:func:`mvg.hints.bilateral_fill`,
  in the Rust core, on the CPU): depth edges mostly follow colour edges, so a fill that does not average
  across them is sharper where hints are sparse. It also reads ``batch["images"]``.

The confidence is 1 everywhere in a sample with at least one hint and 0 in a sample without (its
depth is 0 there: "no depth"), so fusion keeps or drops a baseline's pixels by geometric
consistency alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from mvg.hints import BILATERAL, bilateral_fill

#: The baselines, ``name: one-line description``.
BASELINES: dict[str, str] = {
    "interpolation": "hints linearly interpolated over their Delaunay triangulation, nearest hint outside its hull",
    "prior": "the dense hint prior of GuideNet's output=prior (local plane fits, push-pull fill)",
    "bilateral": "plane fits to each pixel's nearest hints, weighted by distance and colour similarity",
}

#: :func:`bilateral_fill`'s setting with an MVS network's depth as a further ``guide`` (the prior
#: of the recommended model, ``HintBlend`` ``prior="bilateral_mvs"``): the guide's depth
#: edges let the fill reach farther (``spatial`` 0.5), colours averaged over 5x5 pixels weigh less
#: noisily than one pixel's, log-depth scale 0.07. Chosen on the first 8 HoloLens test keyframes
#: (0.1 %, 0.5 %, 3 %, scan lines; ``err_rel_0.02_nonhint``) among spatial 0.3-0.6, colour
#: windows 1-5 and guide scales 0.05-0.2. On ICL-NUIM's exact depth and sharp rendered images it
#: is not the best setting: there spatial 0.4 without averaging does 4-7 % better
#: (``docs/results/density.md``).
BILATERAL_MVS = {**BILATERAL, "spatial": 0.5, "color_window": 5, "guide_sigma": 0.07}


def bilateral_prior(
    hints: torch.Tensor, images: torch.Tensor, guide: torch.Tensor | None = None, **options: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`bilateral_fill` of a batch: ``hints`` ``[B,1,H,W]``, ``images`` ``[B,3,H,W]`` (0-1),
    optionally a ``guide`` depth ``[B,H,W]`` -> ``(prior [B,1,H,W], has_hints [B] bool)`` in
    ``hints``' dtype and device (0 in a sample without hints), like
    :func:`mvg.models.guidenet.hint_prior`. No gradients."""
    if hints.dim() != 4 or hints.shape[1] != 1 or not hints.is_floating_point():
        raise ValueError(f"hints: expected a floating-point [B, 1, H, W] tensor, got {hints.dtype} {list(hints.shape)}")
    b, _, height, width = hints.shape
    if tuple(images.shape) != (b, 3, height, width):
        raise ValueError(f"images: expected {[b, 3, height, width]}, got {list(images.shape)}")
    if guide is not None and tuple(guide.shape) != (b, height, width):
        raise ValueError(f"guide: expected {[b, height, width]} depth, got {list(guide.shape)}")
    dense = bilateral_fill(hints.detach()[:, 0], images.detach(), guide=None if guide is None else guide.detach(), **options)
    prior = dense[:, None].to(dtype=hints.dtype)
    return prior, (torch.isfinite(hints) & (hints > 0)).flatten(1).any(dim=1)


def interpolate_hints(hints: np.ndarray) -> np.ndarray:
    """``[H,W]`` dense depth from the ``[H,W]`` sparse ``hints`` (0 = none): linear over their
    Delaunay triangulation, the nearest hint outside the convex hull; zeros without hints (the
    mean hint with one or two, the nearest hint everywhere when all lie on one line: no
    triangle). Float32."""
    from scipy.interpolate import griddata
    from scipy.spatial import QhullError

    hints = np.asarray(hints)
    if hints.ndim != 2:
        raise ValueError(f"hints: expected an [H, W] map, got shape {list(hints.shape)}")
    v, u = np.nonzero(np.isfinite(hints) & (hints > 0))
    if len(v) < 3:
        return np.full(hints.shape, hints[v, u].mean() if len(v) else 0.0, dtype=np.float32)
    points, values = np.stack([v, u], 1), hints[v, u]
    grid_v, grid_u = np.mgrid[0 : hints.shape[0], 0 : hints.shape[1]]
    nearest = griddata(points, values, (grid_v, grid_u), method="nearest")
    try:
        dense = griddata(points, values, (grid_v, grid_u), method="linear")
    except QhullError:  # all hints on one line: no triangle, nearest everywhere
        return nearest.astype(np.float32)
    return np.where(np.isfinite(dense), dense, nearest).astype(np.float32)


def prior_hints(hints: np.ndarray) -> np.ndarray:
    """``[H,W]`` dense depth from the ``[H,W]`` sparse ``hints`` (0 = none): GuideNet's
    :func:`mvg.models.guidenet.hint_prior` (float32); zeros without hints."""
    from mvg.models.guidenet import hint_prior

    hints = np.asarray(hints)
    if hints.ndim != 2:
        raise ValueError(f"hints: expected an [H, W] map, got shape {list(hints.shape)}")
    prior, _ = hint_prior(torch.from_numpy(np.ascontiguousarray(hints, dtype=np.float32))[None, None])
    return prior[0, 0].numpy()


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
        """``[B,1,H,W]`` float32 hints (and for ``bilateral`` the reference images of ``batch``) ->
        ``[B,H,W]`` float32 dense depth on their device."""
        if self.name == "prior":
            from mvg.models.guidenet import hint_prior

            return hint_prior(hints)[0][:, 0]
        if self.name == "bilateral":
            images = batch.get("images")
            if not isinstance(images, torch.Tensor) or images.dim() != 5 or images.shape[2] != 3:
                got = list(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
                raise ValueError(f"batch['images']: the bilateral baseline needs the [B, V, 3, H, W] images, got {got}")
            return bilateral_prior(hints, images[:, 0])[0][:, 0]
        maps = hints[:, 0].cpu().numpy()
        dense = np.stack([interpolate_hints(m) for m in maps])
        return torch.from_numpy(dense).to(hints.device)

    def extra_repr(self) -> str:
        return f"name={self.name!r}"


def build_baseline(name: str) -> HintBaseline:
    """The baseline ``name`` (one of :data:`BASELINES`); a ValueError naming the choices otherwise."""
    return HintBaseline(name)


__all__ = [
    "BASELINES",
    "BILATERAL",
    "BILATERAL_MVS",
    "HintBaseline",
    "bilateral_fill",
    "bilateral_prior",
    "build_baseline",
    "interpolate_hints",
    "prior_hints",
]
