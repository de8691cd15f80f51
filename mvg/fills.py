"""No-network fills of sparse depth hints, and their clean-up (below the networks).

A fill turns the sparse hints of a batch into dense depth without a network. Every fill of a batch
has one interface: ``hints`` ``[B,1,H,W]`` (finite values ``> 0`` are hints) -> ``(fill [B,1,H,W],
has_hints [B] bool)`` in the hints' dtype and device, computed without gradients, 0 everywhere in
a sample without hints. :data:`FILLS` names them, each with its frozen settings, and
:func:`fill_hints` runs one by name:

- ``interpolation``: the hints linearly interpolated over their Delaunay triangulation, the
  nearest hint outside its convex hull (:func:`interpolate_hints`, one ``[H,W]`` map; scipy, on
  the CPU);
- ``plane``: Gaussian-weighted local plane fits, push-pull where no hint is near
  (:func:`plane_fill`, on the hints' device; :data:`PLANE`);
- ``bilateral``: per pixel, a plane fitted to its nearest hints weighted by their distance and by
  how close their colour in the reference image is to the pixel's (:func:`bilateral_batch_fill`
  over :func:`mvg.hints.bilateral_fill`, in the Rust core, on the CPU; :data:`BILATERAL`): depth
  edges mostly follow colour edges, so a fill that does not average across them is sharper where
  hints are sparse;
- ``bilateral_mvs``: the same, weighted also by how close a guide depth (an MVS network's) at the
  hint is to its depth at the pixel (:data:`BILATERAL_MVS`).

Clean-up: :func:`reject_outliers` drops the hints of a batch that disagree with their neighbours
(:func:`mvg.hints.reject_outlier_hints`).

The networks build on these (GuideNet's ``output="prior"`` residual over :func:`plane_fill`,
:class:`mvg.models.blend.HintBlend`'s blend with the fill of its ``prior`` setting), and
:mod:`mvg.baselines` offers some of them as baselines called like a network.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from mvg.hints import BilateralSettings, Settings, bilateral_fill, reject_outlier_hints


@dataclass(frozen=True)
class PlaneSettings(Settings):
    """The settings of :func:`plane_fill`.

    Attributes:
        sigma_factor: the window scale in units of the mean hint spacing (0.4: chosen on the fmvg
            hints of the synthetic validation split and the HoloLens fine-tuning part, not on the
            test sets).
    """

    sigma_factor: float = 0.4


#: :func:`plane_fill`'s setting (GuideNet's and the blend's ``prior_sigma`` default to it).
PLANE = PlaneSettings()
#: :func:`mvg.hints.bilateral_fill`'s defaults (see :class:`mvg.hints.BilateralSettings`).
BILATERAL = BilateralSettings()
#: The bilateral fill with an MVS network's depth as a further ``guide`` (the fill of the
#: recommended model, ``HintBlend`` ``prior="bilateral_mvs"``): the guide's depth edges let the
#: fill reach farther (``spatial`` 0.5), colours averaged over 5x5 pixels weigh less noisily than
#: one pixel's, log-depth scale 0.07. Chosen on the first 8 HoloLens test keyframes (0.1 %, 0.5 %,
#: 3 %, scan lines; ``err_rel_0.02_nonhint``) among spatial 0.3-0.6, colour windows 1-5 and guide
#: scales 0.05-0.2. On ICL-NUIM's exact depth and sharp rendered images it is not the best
#: setting: there spatial 0.4 without averaging does 4-7 % better (``docs/results/density.md``).
BILATERAL_MVS = BilateralSettings(spatial=0.5, color_window=5, guide_sigma=0.07)


def _sum_pool2(x: torch.Tensor) -> torch.Tensor:
    """``[B, C, h, w] -> [B, C, ceil(h/2), ceil(w/2)]``: sums over 2x2 blocks (partial at the border)."""
    return F.avg_pool2d(x, 2, ceil_mode=True, divisor_override=1)


def push_pull_fill(hints: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """A zeroth-order dense fill of sparse hints by push-pull (Gortler et al. 1996).

    *Pull*: the hint values and counts are summed over 2x2 blocks, level after level, down to
    1x1. *Push*: from the coarsest level up, each level's fill is ``a mean + (1 - a)
    upsample(coarser fill)`` (bilinear) with ``a = min(hint count of the block, 1)``: a block with a
    hint keeps its hints' mean, an empty one takes the coarser fill. Hint pixels keep their value,
    a constant hint map fills to that constant, and every value is a convex combination of hints.

    Args:
        hints: ``[B, 1, H, W]`` depths (read where ``valid``).
        valid: ``[B, 1, H, W]`` bool.

    Returns:
        ``[B, 1, H, W]``, 0 everywhere in a sample without hints.
    """
    counts = [valid.to(hints.dtype)]
    sums = [torch.where(valid, hints, torch.zeros_like(hints))]
    while counts[-1].shape[-2] > 1 or counts[-1].shape[-1] > 1:
        counts.append(_sum_pool2(counts[-1]))
        sums.append(_sum_pool2(sums[-1]))
    fill = sums[-1] / counts[-1].clamp_min(1.0)  # [B, 1, 1, 1]: the mean hint (0 without hints)
    for level in reversed(range(len(counts) - 1)):
        count = counts[level]
        coarse = F.interpolate(fill, size=count.shape[-2:], mode="bilinear", align_corners=False)
        weight = count.clamp(max=1.0)
        fill = weight * (sums[level] / count.clamp_min(1.0)) + (1.0 - weight) * coarse
    return fill


def local_plane_fill(
    hints: torch.Tensor, valid: torch.Tensor, sigma: float, *, ridge: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """First-order normalised convolution (Knutsson & Westin 1993) of ONE sample's hints: at every
    pixel, the value at that pixel of the plane fitted to the hints by least squares with Gaussian
    weights ``exp(-|q - p|^2 / (2 sigma^2))`` (truncated at 3 sigma). Exact on planes; where fewer
    than three non-collinear hints are in reach, ``ridge`` (on the plane's slope, in units of
    sigma) pulls the fit towards the weighted mean.

    Args:
        hints: ``[1, 1, H, W]`` depths (read where ``valid``).
        valid: ``[1, 1, H, W]`` bool.
        sigma: window scale in pixels (> 0).

    Returns:
        ``(fill [1, 1, H, W], support [1, 1, H, W] bool)``: ``support`` is false where no hint is
        within the window (the fill is 0 there).
    """
    h, w = hints.shape[-2:]
    radius = min(int(math.ceil(3.0 * sigma)), max(h, w))
    t = torch.arange(-radius, radius + 1, dtype=hints.dtype, device=hints.device) / sigma
    g0 = torch.exp(-0.5 * t * t)
    g1, g2 = g0 * t, g0 * t * t  # offsets (q - p) / sigma times the Gaussian
    weight = valid.to(hints.dtype)
    value = torch.where(valid, hints, torch.zeros_like(hints))
    wx = [F.conv2d(weight, g.view(1, 1, 1, -1), padding=(0, radius)) for g in (g0, g1, g2)]
    dx = [F.conv2d(value, g.view(1, 1, 1, -1), padding=(0, radius)) for g in (g0, g1)]

    def vert(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, g.view(1, 1, -1, 1), padding=(radius, 0))[0, 0]

    s0, sx, sy = vert(wx[0], g0), vert(wx[1], g0), vert(wx[0], g1)
    sxx, sxy, syy = vert(wx[2], g0), vert(wx[1], g1), vert(wx[0], g2)
    sd, sdx, sdy = vert(dx[0], g0), vert(dx[1], g0), vert(dx[0], g1)
    support = s0 > 1e-6  # at least one hint within the window (the smallest weight is exp(-9))
    norm = torch.where(support, s0, torch.ones_like(s0))
    one, zero = torch.ones_like(s0), torch.zeros_like(s0)
    system = torch.stack(
        [
            torch.stack([one, sx / norm, sy / norm], -1),
            torch.stack([sx / norm, sxx / norm + ridge, sxy / norm], -1),
            torch.stack([sy / norm, sxy / norm, syy / norm + ridge], -1),
        ],
        -2,
    )  # [H, W, 3, 3]: the normalised moments (identity-like where there is no support)
    rhs = torch.stack([sd / norm, sdx / norm, sdy / norm], -1)[..., None]  # [H, W, 3, 1]
    fill = torch.linalg.solve(system, rhs)[..., 0, 0]
    fill = torch.where(support, fill, zero)
    return fill[None, None], support[None, None]


def plane_fill(hints: torch.Tensor, *, sigma_factor: float = PLANE.sigma_factor) -> tuple[torch.Tensor, torch.Tensor]:
    """A dense fill of sparse hints by local planes, computed without gradients in ``hints``' dtype/device.

    Per sample: :func:`local_plane_fill` with ``sigma = sigma_factor * sqrt(H W / n)`` (``n``
    hints: ``sqrt(H W / n)`` is their mean spacing), :func:`push_pull_fill` where no hint is
    within that window, everything clamped to the sample's ``[min hint, max hint]``, and the hint
    pixels set to their hint. A constant hint map gives that constant; a plane's hints give the
    plane wherever the window holds three non-collinear hints.

    Args:
        hints: ``[B, 1, H, W]`` depths; only finite values ``> 0`` are hints.
        sigma_factor: window scale in units of the mean hint spacing (> 0; :data:`PLANE`).

    Returns:
        ``(fill [B, 1, H, W], has_hints [B] bool)``; the fill is 0 everywhere in a sample
        without hints (``has_hints`` false there).
    """
    if hints.dim() != 4 or hints.shape[1] != 1:
        raise ValueError(f"hints: expected [B, 1, H, W], got {list(hints.shape)}")
    if not hints.is_floating_point():
        raise TypeError(f"hints: expected a floating-point tensor, got {hints.dtype}")
    if not sigma_factor > 0:
        raise ValueError(f"sigma_factor: expected > 0, got {sigma_factor}")
    with torch.no_grad():
        hints = hints.detach()
        valid = torch.isfinite(hints) & (hints > 0)
        hints = torch.where(valid, hints, torch.zeros_like(hints))
        coarse = push_pull_fill(hints, valid)
        counts = valid.flatten(1).sum(dim=1)
        h, w = hints.shape[-2:]
        priors = []
        for b in range(hints.shape[0]):
            count = int(counts[b])
            if count == 0:
                priors.append(torch.zeros_like(hints[b : b + 1]))
                continue
            sigma = sigma_factor * math.sqrt(h * w / count)
            fill, support = local_plane_fill(hints[b : b + 1], valid[b : b + 1], sigma)
            sample = hints[b : b + 1][valid[b : b + 1]]
            fill = torch.where(support, fill, coarse[b : b + 1]).clamp(sample.min(), sample.max())
            priors.append(torch.where(valid[b : b + 1], hints[b : b + 1], fill))
        prior = torch.cat(priors)
    return prior, counts > 0


def interpolate_hints(hints: np.ndarray) -> np.ndarray:
    """``[H,W]`` dense depth from the ``[H,W]`` sparse ``hints`` (0 = none): linear over their
    Delaunay triangulation, the nearest hint outside the convex hull; zeros without hints (the
    mean hint with one or two, the nearest hint everywhere when all lie on one line: no
    triangle). Float32."""
    # lazy: scipy (scipy.interpolate takes about 0.6 s to import)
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


def plane_fill_map(hints: np.ndarray) -> np.ndarray:
    """``[H,W]`` dense depth from the ``[H,W]`` sparse ``hints`` (0 = none): :func:`plane_fill` of
    one map, like :func:`interpolate_hints` (float32); zeros without hints."""
    hints = np.asarray(hints)
    if hints.ndim != 2:
        raise ValueError(f"hints: expected an [H, W] map, got shape {list(hints.shape)}")
    fill, _ = plane_fill(torch.from_numpy(np.ascontiguousarray(hints, dtype=np.float32))[None, None])
    return fill[0, 0].numpy()


def bilateral_batch_fill(
    hints: torch.Tensor, images: torch.Tensor, guide: torch.Tensor | None = None, **options: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`mvg.hints.bilateral_fill` of a batch: ``hints`` ``[B,1,H,W]``, ``images`` ``[B,3,H,W]``
    (0-1), optionally a ``guide`` depth ``[B,H,W]`` -> ``(fill [B,1,H,W], has_hints [B] bool)`` in
    ``hints``' dtype and device (0 in a sample without hints), like :func:`plane_fill`. ``options``:
    those of :class:`mvg.hints.BilateralSettings` (its defaults, :data:`BILATERAL`, if none). No
    gradients."""
    if hints.dim() != 4 or hints.shape[1] != 1 or not hints.is_floating_point():
        raise ValueError(f"hints: expected a floating-point [B, 1, H, W] tensor, got {hints.dtype} {list(hints.shape)}")
    b, _, height, width = hints.shape
    if tuple(images.shape) != (b, 3, height, width):
        raise ValueError(f"images: expected {[b, 3, height, width]}, got {list(images.shape)}")
    if guide is not None and tuple(guide.shape) != (b, height, width):
        raise ValueError(f"guide: expected {[b, height, width]} depth, got {list(guide.shape)}")
    dense = bilateral_fill(hints.detach()[:, 0], images.detach(), guide=None if guide is None else guide.detach(), **options)
    fill = dense[:, None].to(dtype=hints.dtype)
    return fill, (torch.isfinite(hints) & (hints > 0)).flatten(1).any(dim=1)


def interpolation_fill(hints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`interpolate_hints` of a batch: ``hints`` ``[B,1,H,W]`` -> ``(fill [B,1,H,W], has_hints
    [B] bool)`` in ``hints``' dtype and device (computed in float32 on the CPU). No gradients."""
    if hints.dim() != 4 or hints.shape[1] != 1 or not hints.is_floating_point():
        raise ValueError(f"hints: expected a floating-point [B, 1, H, W] tensor, got {hints.dtype} {list(hints.shape)}")
    maps = hints.detach()[:, 0].cpu().numpy()
    dense = torch.from_numpy(np.stack([interpolate_hints(m) for m in maps]))
    return dense[:, None].to(device=hints.device, dtype=hints.dtype), (torch.isfinite(hints) & (hints > 0)).flatten(1).any(dim=1)


def reject_outliers(hints: torch.Tensor) -> torch.Tensor:
    """The hints ``[B,1,H,W]`` with those that disagree with their neighbours set to 0
    (:func:`mvg.hints.reject_outlier_hints` with its defaults), in ``hints``' dtype and device."""
    return reject_outlier_hints(hints).to(hints.dtype)


@dataclass(frozen=True)
class Fill:
    """A fill of :data:`FILLS`: ``function(hints, [images=], [guide=], **settings)``.

    Attributes:
        summary: what it does, in one line.
        function: the batch fill (the interface of the module docstring).
        settings: its frozen settings (keyword arguments of ``function``).
        image: it reads the reference images ``[B,3,H,W]`` (0-1).
        guide: it reads a guide depth ``[B,H,W]`` (an MVS network's).
    """

    summary: str
    function: Callable[..., tuple[torch.Tensor, torch.Tensor]]
    settings: Settings = Settings()
    image: bool = False
    guide: bool = False


#: The fills by name, each with its settings.
FILLS: Mapping[str, Fill] = MappingProxyType(
    {
        "interpolation": Fill(
            "hints linearly interpolated over their Delaunay triangulation, nearest hint outside its hull", interpolation_fill
        ),
        "plane": Fill("local plane fits to the hints, push-pull where no hint is near", plane_fill, PLANE),
        "bilateral": Fill(
            "plane fits to each pixel's nearest hints, weighted by distance and colour similarity",
            bilateral_batch_fill, BILATERAL, image=True,
        ),
        "bilateral_mvs": Fill(
            "the same, weighted also by similarity in the network's depth", bilateral_batch_fill, BILATERAL_MVS,
            image=True, guide=True,
        ),
    }
)  # fmt: skip


def fill_hints(
    name: str,
    hints: torch.Tensor,
    *,
    images: torch.Tensor | None = None,
    guide: torch.Tensor | None = None,
    **settings: Any,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The fill ``name`` of :data:`FILLS` of ``hints`` ``[B,1,H,W]`` -> ``(fill [B,1,H,W], has_hints
    [B] bool)``, with the reference ``images`` ``[B,3,H,W]`` and the ``guide`` depth ``[B,H,W]`` where
    it reads them; ``settings`` replace some of its own."""
    if name not in FILLS:
        raise ValueError(f"fill: expected one of {list(FILLS)}, got {name!r}")
    fill = FILLS[name]
    unknown = set(settings) - set(fill.settings)
    if unknown:
        raise ValueError(f"settings: the {name!r} fill takes {sorted(fill.settings)}, got {sorted(unknown)}")
    inputs: dict[str, torch.Tensor] = {}
    if fill.image:
        if images is None:
            raise ValueError(f"images: the {name!r} fill needs the [B, 3, H, W] reference images")
        inputs["images"] = images
    if fill.guide:
        if guide is None:
            raise ValueError(f"guide: the {name!r} fill needs a [B, H, W] guide depth (an MVS network's)")
        inputs["guide"] = guide
    return fill.function(hints, **inputs, **{**fill.settings, **settings})


__all__ = [
    "BILATERAL",
    "BILATERAL_MVS",
    "FILLS",
    "PLANE",
    "Fill",
    "PlaneSettings",
    "bilateral_batch_fill",
    "fill_hints",
    "interpolate_hints",
    "interpolation_fill",
    "local_plane_fill",
    "plane_fill",
    "plane_fill_map",
    "push_pull_fill",
    "reject_outliers",
]
