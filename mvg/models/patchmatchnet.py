"""PatchmatchNet (Wang et al., CVPR 2021) with guided evaluation and an optional guided initialisation.

Pipeline (stages named coarse to fine, 1-based, as everywhere in mvg):

1. A feature pyramid (FPN-style) gives 64/32/16-channel maps at 1/8, 1/4 and 1/2 resolution.
2. At each stage, learned PatchMatch iterations. Each iteration draws per-pixel depth
   hypotheses (stage 1, iteration 1: stratified samples in inverse depth over the whole range;
   otherwise local perturbations of the current depth in inverse depth), adds hypotheses
   *propagated* from learned, adaptively offset neighbours, and *evaluates* them: group-wise
   correlation of warped source features with the reference features, aggregated over source views
   with pixel-wise view weights (estimated once, at stage 1 iteration 1), a 1x1x1 similarity
   network, and adaptive spatial aggregation over learned neighbours weighted by feature and depth
   similarity. A softmax over the hypotheses regresses the depth (in inverse depth at the last
   iteration of the finest stage).
3. A refinement network brings the 1/2-resolution depth to the input resolution with a residual
   guided by the reference image.

**Guidance.** The similarity volume ``[B, G, D, h, w]`` of every guided stage is multiplied by the
peak form of the modulation (:func:`mvg.modulation.guide_volume` with ``form="similarity"``)
before the similarity network, in the first iteration of the stage as the authors do, or in every
iteration with ``guide_all_iterations``. The Gaussian width in ``c_units="interval"`` is the
stage's hypothesis spacing converted from inverse depth to depth at the hint
(``interval = z*^2 * delta(1/z)``).

**Guided initialisation** (``guided_init``; not in the paper, which notes PatchmatchNet gained least
because its random initialisation stayed unguided): at stage-1 pixels with a hint, ``guided_init_samples``
of the ``init_samples`` initial hypotheses are placed around the hint: one at the hint depth, the
rest stratified within ``guided_init_band`` (a fraction of the inverse-depth range) of its inverse
depth; the others stay stratified over the whole range. Pixels without a hint get exactly the
unguided samples. It acts only in a guided model whose guidance includes stage 1.

**Randomness.** In eval mode the initial samples are deterministic (the centre of each stratum)
unless ``eval_init="random"``. In training mode (and then) the in-stratum offsets come from a
``torch.Generator`` owned by the model and seeded with ``Config.seed`` (:meth:`PatchmatchNet.reseed`
restarts it, or continues a given generator state); the global RNG is never used.

**The authors' code** (github.com/FangjinhuaWang/PatchmatchNet) is reproduced with
``propagate_initial=True, neighbor_align_corners=False, eval_init="random",
confidence_upsample="nearest", pose_inverse="general"`` (what ``mvg import-weights --format
patchmatchnet`` sets). The defaults keep mvg's own choices; of these options only
``propagate_initial`` costs time (``propagate_neighbors[0]`` more hypotheses at the first iteration).

Config lists are ordered coarse to fine (stage 1 = 1/8). The authors' lists are ordered fine to
coarse: their ``interval_scale [0.005, 0.0125, 0.025]`` is our ``(0.025, 0.0125, 0.005)``, and so on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mvg.geometry import scale_intrinsics, warp_to_reference
from mvg.models.base import MVSModel, check_batch
from mvg.models.common import masked_smooth_l1, photometric_confidence, upsample_map
from mvg.models.layers import ConvBnReLU
from mvg.modulation import GuidanceConfig, downsample_hints, guide_volume

#: Downscale factor of each stage, coarse to fine.
STAGE_FACTORS: tuple[int, int, int] = (8, 4, 2)
#: Feature channels of each stage, coarse to fine.
STAGE_CHANNELS: tuple[int, int, int] = (64, 32, 16)

_PROPAGATE_NEIGHBORS = (0, 4, 8, 16)
_EVALUATE_NEIGHBORS = (9, 17)
_EVAL_INITS = ("centre", "random")
_CONFIDENCE_UPSAMPLES = ("bilinear", "nearest")
_POSE_INVERSES = ("rigid", "general")

# A similarity volume gets the view-weighted mean of per-view similarities; this keeps the
# denominator positive where every view weight vanishes.
_VIEW_WEIGHT_EPS = 1e-5

GuideFn = Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]
InitFn = Callable[[tuple[int, int]], torch.Tensor]


# --------------------------------------------------------------------------------------------
# Hypothesis sampling
# --------------------------------------------------------------------------------------------


def _stratified_offsets(
    shape: tuple[int, ...], generator: torch.Generator | None, *, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """Offsets in ``[0, 1)`` inside each stratum: 0.5 (deterministic) or uniform from ``generator``."""
    if generator is None:
        return torch.full(shape, 0.5, dtype=dtype, device=device)
    return torch.rand(shape, generator=generator, dtype=dtype, device=device)


def _stratified_inverse(
    inv_far: torch.Tensor,
    inv_near: torch.Tensor,
    num_samples: int,
    size: tuple[int, int],
    generator: torch.Generator | None,
) -> torch.Tensor:
    """``num_samples`` stratified inverse depths over ``[inv_far, inv_near]`` (ascending).

    Args:
        inv_far, inv_near: ``[B]`` inverse of the far and near depth.

    Returns:
        ``[B, N, h, w]``.
    """
    batch = inv_far.shape[0]
    offsets = _stratified_offsets((batch, num_samples, *size), generator, dtype=inv_far.dtype, device=inv_far.device)
    steps = torch.arange(num_samples, dtype=inv_far.dtype, device=inv_far.device).view(1, -1, 1, 1)
    fraction = (steps + offsets) / num_samples
    return inv_far.view(-1, 1, 1, 1) + fraction * (inv_near - inv_far).view(-1, 1, 1, 1)


def initial_samples(
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    num_samples: int,
    size: tuple[int, int],
    *,
    hints: torch.Tensor | None = None,
    num_guided: int = 0,
    band: float = 0.05,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Initial hypotheses of the first PatchMatch iteration, stratified in inverse depth.

    Without hints (or ``num_guided = 0``) the inverse-depth range is cut into ``num_samples``
    equal strata with one sample in each (its centre when ``generator`` is None). At pixels with a
    valid hint ``z*``, ``num_guided`` samples go around the hint: one at ``z*`` and
    ``num_guided - 1`` stratified over ``1/z* +- band * (1/depth_min - 1/depth_max)`` (all clipped
    to the range); the other ``num_samples - num_guided`` are stratified over the whole range.

    Args:
        depth_min, depth_max: ``[B]``.
        num_samples: hypotheses per pixel.
        size: ``(h, w)``.
        hints: ``[B, 1, h, w]`` at this resolution (0 = none), or None.
        num_guided: hypotheses placed around a hint, in ``[0, num_samples)``.
        band: half-width of the guided band as a fraction of the inverse-depth range.
        generator: source of the in-stratum offsets (training); None = stratum centres.

    Returns:
        ``[B, num_samples, h, w]`` depths, sorted by inverse depth (far to near).
    """
    if depth_min.dim() != 1 or depth_max.shape != depth_min.shape:
        raise ValueError(f"depth_min/depth_max: expected two [B] tensors, got {list(depth_min.shape)}, {list(depth_max.shape)}")
    if not 0 <= num_guided < num_samples:
        raise ValueError(f"num_guided: expected an integer in [0, {num_samples}), got {num_guided}")
    inv_far, inv_near = 1.0 / depth_max, 1.0 / depth_min
    inverse = _stratified_inverse(inv_far, inv_near, num_samples, size, generator)
    if hints is None or num_guided == 0:
        return 1.0 / inverse
    if hints.dim() != 4 or hints.shape[1] != 1 or tuple(hints.shape[-2:]) != tuple(size):
        raise ValueError(f"hints: expected [B, 1, {size[0]}, {size[1]}], got {list(hints.shape)}")
    hints = hints.to(inverse.dtype)
    valid = (hints > 0) & torch.isfinite(hints)
    rest = _stratified_inverse(inv_far, inv_near, num_samples - num_guided, size, generator)
    inv_hint = 1.0 / torch.where(valid, hints, torch.ones_like(hints))
    half = (band * (inv_near - inv_far)).view(-1, 1, 1, 1)
    unit = _stratified_inverse(
        torch.full_like(inv_far, -1.0), torch.full_like(inv_far, 1.0), num_guided - 1, size, generator
    )  # stratified over [-1, 1]
    lower, upper = inv_far.view(-1, 1, 1, 1), inv_near.view(-1, 1, 1, 1)
    around = torch.cat([inv_hint, inv_hint + half * unit], dim=1)  # the hint itself, then its band
    around = torch.minimum(torch.maximum(around, lower), upper)
    guided, _ = torch.sort(torch.cat([rest, around], dim=1), dim=1)
    return 1.0 / torch.where(valid, guided, inverse)


def perturbed_samples(
    depth: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor, num_samples: int, interval_scale: float
) -> torch.Tensor:
    """Local perturbation of the current depth in inverse depth.

    Sample ``k`` (``0 <= k < N``) has inverse depth ``1/depth + (k - N//2) * interval_scale *
    (1/depth_min - 1/depth_max)``, clipped to the range; sample ``N//2`` is the current depth.

    Args:
        depth: ``[B, 1, h, w]`` (detached by the caller).
        depth_min, depth_max: ``[B]``.

    Returns:
        ``[B, N, h, w]``.
    """
    if num_samples == 1:
        return depth
    inv_far, inv_near = (1.0 / depth_max).view(-1, 1, 1, 1), (1.0 / depth_min).view(-1, 1, 1, 1)
    steps = torch.arange(num_samples, dtype=depth.dtype, device=depth.device).view(1, -1, 1, 1) - num_samples // 2
    inverse = 1.0 / depth + steps * interval_scale * (inv_near - inv_far)
    return 1.0 / torch.minimum(torch.maximum(inverse, inv_far), inv_near)


# --------------------------------------------------------------------------------------------
# Adaptive sampling grids
# --------------------------------------------------------------------------------------------


def _ring(dilation: int, *, centre: bool) -> list[tuple[int, int]]:
    """The 3x3 pattern at ``dilation`` as ``(dx, dy)``, row-major, with or without the centre."""
    return [
        (dx * dilation, dy * dilation)
        for dy in (-1, 0, 1)
        for dx in (-1, 0, 1)
        if centre or (dx, dy) != (0, 0)
    ]


def propagation_offsets(neighbors: int, dilation: int) -> list[tuple[int, int]]:
    """Fixed ``(dx, dy)`` offsets of the propagation neighbours (4, 8 or 16 of them)."""
    if neighbors == 4:
        return [(0, -dilation), (-dilation, 0), (dilation, 0), (0, dilation)]
    if neighbors == 8:
        return _ring(dilation, centre=False)
    if neighbors == 16:
        ring = _ring(dilation, centre=False)
        return ring + [(2 * dx, 2 * dy) for dx, dy in ring]
    raise ValueError(f"propagate_neighbors: expected one of {_PROPAGATE_NEIGHBORS[1:]}, got {neighbors}")


def evaluation_offsets(neighbors: int, dilation: int) -> list[tuple[int, int]]:
    """Fixed ``(dx, dy)`` offsets of the evaluation neighbours (9 or 17, the centre included)."""
    ring = _ring(dilation, centre=True)
    if neighbors == 9:
        return ring
    if neighbors == 17:
        return ring + [(2 * dx, 2 * dy) for dx, dy in ring if (dx, dy) != (0, 0)]
    raise ValueError(f"evaluate_neighbors: expected one of {_EVALUATE_NEIGHBORS}, got {neighbors}")


def adaptive_grid(offsets: Sequence[tuple[int, int]], learned: torch.Tensor) -> torch.Tensor:
    """Sampling grid of each pixel's neighbours: fixed offsets plus learned per-pixel offsets.

    Args:
        offsets: ``K`` fixed ``(dx, dy)`` in pixels.
        learned: ``[B, 2K, h, w]`` learned offsets in pixels (channel ``2k`` = x, ``2k+1`` = y).

    Returns:
        ``[B, K*h, w, 2]`` grid for ``F.grid_sample(..., align_corners=True)``; neighbour ``k`` of
        pixel ``(i, j)`` is at row ``k*h + i``.
    """
    batch, channels, height, width = learned.shape
    if channels != 2 * len(offsets):
        raise ValueError(f"learned: expected {2 * len(offsets)} channels, got {channels}")
    fixed = torch.tensor(offsets, dtype=learned.dtype, device=learned.device).view(1, -1, 2, 1, 1)
    rows = torch.arange(height, dtype=learned.dtype, device=learned.device).view(1, 1, height, 1)
    cols = torch.arange(width, dtype=learned.dtype, device=learned.device).view(1, 1, 1, width)
    shift = fixed + learned.view(batch, -1, 2, height, width)  # [B, K, 2, h, w]
    u = cols + shift[:, :, 0]
    v = rows + shift[:, :, 1]
    grid = torch.stack([2.0 * u / max(width - 1, 1) - 1.0, 2.0 * v / max(height - 1, 1) - 1.0], dim=-1)
    return grid.reshape(batch, -1, width, 2)


def _sample_neighbors(
    values: torch.Tensor, grid: torch.Tensor, neighbors: int, *, align_corners: bool = True
) -> torch.Tensor:
    """``[B, C, h, w]`` sampled at ``grid [B, K*h, w, 2]`` -> ``[B, C, K, h, w]`` (border padding).

    ``align_corners=False`` reads the grid (built for ``True``, see :func:`adaptive_grid`) as the
    authors' code does: neighbour ``u`` lands at ``u * w / (w - 1) - 0.5``.
    """
    batch, channels, height, width = values.shape
    sampled = F.grid_sample(
        values, grid.to(values.dtype), mode="bilinear", padding_mode="border", align_corners=align_corners
    )
    return sampled.view(batch, channels, neighbors, height, width)


def depth_weight(
    samples: torch.Tensor,
    depth_min: torch.Tensor,
    depth_max: torch.Tensor,
    grid: torch.Tensor,
    neighbors: int,
    interval_scale: float,
    *,
    align_corners: bool = True,
) -> torch.Tensor:
    """Weight of each evaluation neighbour from its inverse-depth difference to the centre.

    ``sigmoid(2 (2 - min(|x_n - x| / interval_scale, 4)))`` with ``x`` the inverse depth
    normalised to ``[0, 1]`` over the range (about 1 for equal depths, 0 beyond 4 intervals).

    Args:
        samples: ``[B, D, h, w]`` hypotheses.
        grid: ``[B, K*h, w, 2]`` evaluation grid.
        align_corners: how ``grid`` is sampled (see :func:`_sample_neighbors`).

    Returns:
        ``[B, D, K, h, w]``, detached.
    """
    with torch.no_grad():
        inv_far, inv_near = (1.0 / depth_max).view(-1, 1, 1, 1), (1.0 / depth_min).view(-1, 1, 1, 1)
        normalised = (1.0 / samples - inv_far) / (inv_near - inv_far)
        around = _sample_neighbors(normalised, grid, neighbors, align_corners=align_corners)
        distance = ((around - normalised.unsqueeze(2)).abs() / interval_scale).clamp(0.0, 4.0)
        return torch.sigmoid(2.0 * (2.0 - distance))


def stage_propagates(
    iteration: int, *, iterations: int, propagate_neighbors: int, coarsest: bool, finest: bool, propagate_initial: bool
) -> bool:
    """Whether 0-based ``iteration`` of a stage adds propagated hypotheses.

    Never with 0 neighbours, nor at the last iteration of the finest stage; at the first iteration
    of the coarsest stage only with ``propagate_initial``.
    """
    if propagate_neighbors == 0:
        return False
    if coarsest and iteration == 0 and not propagate_initial:
        return False  # the initial samples cover the whole range already
    return not (finest and iteration == iterations - 1)


# --------------------------------------------------------------------------------------------
# Networks
# --------------------------------------------------------------------------------------------


class FeaturePyramid(nn.Module):
    """Multi-scale features: ``[B, 3, H, W] -> {"8": [B,64,H/8,W/8], "4": [B,32,..], "2": [B,16,..]}``."""

    def __init__(self) -> None:
        super().__init__()
        self.level1 = nn.Sequential(ConvBnReLU(3, 8), ConvBnReLU(8, 8))
        self.level2 = nn.Sequential(ConvBnReLU(8, 16, 5, 2), ConvBnReLU(16, 16), ConvBnReLU(16, 16))
        self.level4 = nn.Sequential(ConvBnReLU(16, 32, 5, 2), ConvBnReLU(32, 32), ConvBnReLU(32, 32))
        self.level8 = nn.Sequential(ConvBnReLU(32, 64, 5, 2), ConvBnReLU(64, 64), ConvBnReLU(64, 64))
        self.out8 = nn.Conv2d(64, 64, 1, bias=False)
        self.lateral4 = nn.Conv2d(32, 64, 1)
        self.lateral2 = nn.Conv2d(16, 64, 1)
        self.out4 = nn.Conv2d(64, 32, 1, bias=False)
        self.out2 = nn.Conv2d(64, 16, 1, bias=False)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        level2 = self.level2(self.level1(images))
        level4 = self.level4(level2)
        level8 = self.level8(level4)
        top4 = F.interpolate(level8, size=level4.shape[-2:], mode="bilinear", align_corners=False) + self.lateral4(level4)
        top2 = F.interpolate(top4, size=level2.shape[-2:], mode="bilinear", align_corners=False) + self.lateral2(level2)
        return {"8": self.out8(level8), "4": self.out4(top4), "2": self.out2(top2)}


class PointwiseNet(nn.Module):
    """1x1x1 convolutions ``G -> 16 -> 8 -> 1``: ``[B, G, N, h, w] -> [B, N, h, w]`` (logits)."""

    def __init__(self, groups: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            ConvBnReLU(groups, 16, 1, dims=3), ConvBnReLU(16, 8, 1, dims=3), nn.Conv3d(8, 1, 1)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x).squeeze(1)


def group_correlation(ref: torch.Tensor, warped: torch.Tensor, groups: int) -> torch.Tensor:
    """Group-wise correlation: mean over each group's channels of ``ref * warped``.

    Args:
        ref: ``[B, C, h, w]``.
        warped: ``[B, C, N, h, w]``.

    Returns:
        ``[B, G, N, h, w]``.
    """
    batch, channels, num, height, width = warped.shape
    ref = ref.view(batch, groups, channels // groups, 1, height, width)
    return (warped.view(batch, groups, channels // groups, num, height, width) * ref).mean(dim=2)


class PatchmatchStage(nn.Module):
    """The learned PatchMatch iterations of one stage.

    Args:
        channels: feature channels at this stage.
        groups: groups of the group-wise correlation.
        iterations: PatchMatch iterations.
        num_samples: perturbation hypotheses per iteration (the first iteration of the coarsest
            stage uses the initial samples instead).
        interval_scale: perturbation step as a fraction of the inverse-depth range.
        propagation_range: dilation of the propagation pattern (evaluation uses one less).
        propagate_neighbors, evaluate_neighbors: neighbour counts.
        coarsest: this stage initialises the hypotheses and estimates the view weights.
        finest: its last iteration regresses in inverse depth and does not propagate.
        propagate_initial: the coarsest stage's first iteration also propagates (onto the
            initial samples), as the authors' code does.
        align_corners: how the neighbour grids are sampled (see :func:`_sample_neighbors`).
    """

    def __init__(
        self,
        *,
        channels: int,
        groups: int,
        iterations: int,
        num_samples: int,
        interval_scale: float,
        propagation_range: int,
        propagate_neighbors: int,
        evaluate_neighbors: int,
        coarsest: bool,
        finest: bool,
        propagate_initial: bool = False,
        align_corners: bool = True,
    ) -> None:
        super().__init__()
        self.groups = groups
        self.iterations = iterations
        self.num_samples = num_samples
        self.interval_scale = interval_scale
        self.coarsest = coarsest
        self.finest = finest
        self.propagate_initial = propagate_initial
        self.align_corners = align_corners
        self.evaluate_neighbors = evaluate_neighbors
        self.propagate_neighbors = propagate_neighbors
        self.eval_offsets = evaluation_offsets(evaluate_neighbors, propagation_range - 1)
        self.eval_conv = self._offset_conv(channels, 2 * evaluate_neighbors, propagation_range)
        self.prop_offsets: list[tuple[int, int]] = []
        self.prop_conv: nn.Conv2d | None = None
        if any(self.propagates(it) for it in range(iterations)):
            self.prop_offsets = propagation_offsets(propagate_neighbors, propagation_range)
            self.prop_conv = self._offset_conv(channels, 2 * propagate_neighbors, propagation_range)
        self.feature_weight_net = PointwiseNet(groups)
        self.similarity_net = PointwiseNet(groups)
        self.view_weight_net = PointwiseNet(groups) if coarsest else None

    @staticmethod
    def _offset_conv(channels: int, outputs: int, dilation: int) -> nn.Conv2d:
        """Offsets start at zero: the network begins with the fixed patterns."""
        conv = nn.Conv2d(channels, outputs, 3, padding=dilation, dilation=dilation)
        assert conv.bias is not None  # built with a bias
        nn.init.zeros_(conv.weight)
        nn.init.zeros_(conv.bias)
        return conv

    def propagates(self, iteration: int) -> bool:
        """Whether 0-based ``iteration`` adds propagated hypotheses."""
        return stage_propagates(
            iteration,
            iterations=self.iterations,
            propagate_neighbors=self.propagate_neighbors,
            coarsest=self.coarsest,
            finest=self.finest,
            propagate_initial=self.propagate_initial,
        )

    def forward(
        self,
        ref_feature: torch.Tensor,
        src_features: Sequence[torch.Tensor],
        cameras: Mapping[str, torch.Tensor],
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        *,
        depth: torch.Tensor | None,
        view_weights: torch.Tensor | None,
        init: InitFn | None,
        guide: GuideFn,
    ) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """Run the stage.

        Args:
            ref_feature: ``[B, C, h, w]``.
            src_features: ``V-1`` tensors ``[B, C, h, w]``.
            cameras: ``ref_intrinsics [B,3,3]``, ``ref_cam_from_world [B,4,4]``,
                ``src_intrinsics [B,V-1,3,3]``, ``src_cam_from_world [B,V-1,4,4]`` at this stage.
            depth_min, depth_max: ``[B]``.
            depth: ``[B, 1, h, w]`` from the previous stage (None at the coarsest stage).
            view_weights: ``[B, V-1, h, w]`` (None at the coarsest stage).
            init: ``(h, w) -> [B, N0, h, w]`` initial samples (coarsest stage).
            guide: ``(similarity [B,G,D,h,w], samples [B,D,h,w], iteration) -> similarity``.

        Returns:
            ``(depths, score, view_weights)``: per-iteration depths ``[B, h, w]``, the last
            iteration's probabilities ``[B, D, h, w]`` and the detached view weights.
        """
        batch, _, height, width = ref_feature.shape
        eval_grid = adaptive_grid(self.eval_offsets, self.eval_conv(ref_feature))
        prop_grid = None if self.prop_conv is None else adaptive_grid(self.prop_offsets, self.prop_conv(ref_feature))
        feature_weight = torch.sigmoid(self._feature_similarity(ref_feature.detach(), eval_grid))  # [B, K, h, w]
        depths: list[torch.Tensor] = []
        score = ref_feature.new_empty(0)
        for it in range(self.iterations):
            if self.coarsest and it == 0:
                if init is None:
                    raise ValueError("init: the coarsest stage needs an initial-sample function")
                samples = init((height, width))
                if self.propagates(it):
                    assert prop_grid is not None
                    samples = self._propagate(samples, prop_grid)
            else:
                if depth is None:
                    raise ValueError("depth: a stage after the coarsest needs the previous depth")
                samples = perturbed_samples(depth.detach(), depth_min, depth_max, self.num_samples, self.interval_scale)
                if self.propagates(it):
                    assert prop_grid is not None
                    samples = self._propagate(samples, prop_grid)
            weight = depth_weight(
                samples,
                depth_min,
                depth_max,
                eval_grid,
                self.evaluate_neighbors,
                self.interval_scale,
                align_corners=self.align_corners,
            )
            weight = weight * feature_weight.unsqueeze(1)
            weight = weight / weight.sum(dim=2, keepdim=True)
            score, view_weights = self._evaluate(
                ref_feature, src_features, cameras, samples, view_weights, eval_grid, weight, guide, it
            )
            view_weights = view_weights.detach()  # estimated once (with gradient), then fixed, as upstream
            if self.finest and it == self.iterations - 1:
                depth_map = _inverse_regression(score, samples)
            else:
                depth_map = (score * samples).sum(dim=1)
            depths.append(depth_map)
            depth = depth_map.unsqueeze(1)
        assert view_weights is not None
        return depths, score, view_weights

    def _feature_similarity(self, ref_feature: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """Logits of the feature weight of each evaluation neighbour: ``[B, K, h, w]``."""
        # [B, C, K, h, w]
        around = _sample_neighbors(ref_feature, grid, self.evaluate_neighbors, align_corners=self.align_corners)
        return self.feature_weight_net(group_correlation(ref_feature, around, self.groups))

    def _propagate(self, samples: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """Add the neighbours' current depths (the middle sample) and sort: ``[B, D+K, h, w]``."""
        middle = samples[:, samples.shape[1] // 2 : samples.shape[1] // 2 + 1]
        neighbours = _sample_neighbors(middle, grid, self.propagate_neighbors, align_corners=self.align_corners).squeeze(1)
        return torch.sort(torch.cat([samples, neighbours], dim=1), dim=1)[0]

    def _evaluate(
        self,
        ref_feature: torch.Tensor,
        src_features: Sequence[torch.Tensor],
        cameras: Mapping[str, torch.Tensor],
        samples: torch.Tensor,
        view_weights: torch.Tensor | None,
        eval_grid: torch.Tensor,
        weight: torch.Tensor,
        guide: GuideFn,
        iteration: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Score the hypotheses: ``(probabilities [B, D, h, w], view weights [B, V-1, h, w])``."""
        similarity_sum: torch.Tensor | float = 0.0
        weight_sum: torch.Tensor | float = _VIEW_WEIGHT_EPS
        estimated = []
        for i, src in enumerate(src_features):
            warped = warp_to_reference(
                src,
                cameras["src_intrinsics"][:, i],
                cameras["src_cam_from_world"][:, i],
                cameras["ref_intrinsics"],
                cameras["ref_cam_from_world"],
                samples,
            )
            similarity = group_correlation(ref_feature, warped, self.groups)  # [B, G, D, h, w]
            if view_weights is None:
                if self.view_weight_net is None:
                    raise ValueError("view_weights: only the coarsest stage estimates them")
                view_weight = torch.sigmoid(self.view_weight_net(similarity)).amax(dim=1, keepdim=True)
                estimated.append(view_weight)
            else:
                view_weight = view_weights[:, i : i + 1]
            similarity_sum = similarity_sum + similarity * view_weight.unsqueeze(1)
            weight_sum = weight_sum + view_weight.unsqueeze(1)
        if view_weights is None:
            view_weights = torch.cat(estimated, dim=1)
        assert isinstance(similarity_sum, torch.Tensor)
        similarity = guide(similarity_sum / weight_sum, samples, iteration)
        cost = self.similarity_net(similarity)  # [B, D, h, w]
        around = _sample_neighbors(cost, eval_grid, self.evaluate_neighbors, align_corners=self.align_corners)
        cost = (around * weight).sum(dim=2)
        return torch.softmax(cost, dim=1), view_weights


def _inverse_regression(score: torch.Tensor, samples: torch.Tensor) -> torch.Tensor:
    """Depth from the expected sample index, interpolated in inverse depth between the end samples.

    Args:
        score: ``[B, D, h, w]`` probabilities; samples: ``[B, D, h, w]`` (evenly spaced in inverse depth).

    Returns:
        ``[B, h, w]``.
    """
    num = samples.shape[1]
    if num == 1:
        return samples[:, 0]
    steps = torch.arange(num, dtype=score.dtype, device=score.device).view(1, -1, 1, 1)
    index = (score * steps).sum(dim=1)
    first, last = 1.0 / samples[:, 0], 1.0 / samples[:, -1]
    return 1.0 / (first + index / (num - 1) * (last - first))


class Refinement(nn.Module):
    """Half-resolution depth to full resolution with an image-guided residual (normalised depth).

    ``image [B,3,H,W]``, ``depth [B,1,H/2,W/2]``, ``depth_min/max [B]`` -> ``[B,1,H,W]``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.image_conv = ConvBnReLU(3, 8)
        self.depth_convs = nn.Sequential(ConvBnReLU(1, 8), ConvBnReLU(8, 8), ConvBnReLU(8, 8, 3, 2, transpose=True))
        self.fuse = ConvBnReLU(16, 8)
        self.residual = nn.Conv2d(8, 1, 3, padding=1, bias=False)

    def forward(
        self, image: torch.Tensor, depth: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor
    ) -> torch.Tensor:
        low, span = depth_min.view(-1, 1, 1, 1), (depth_max - depth_min).view(-1, 1, 1, 1)
        normalised = (depth - low) / span
        features = torch.cat([self.depth_convs(normalised), self.image_conv(image)], dim=1)
        refined = F.interpolate(normalised, scale_factor=2, mode="nearest") + self.residual(self.fuse(features))
        return refined * span + low


# --------------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------------


def _poses_from_reference(cam_from_world: torch.Tensor) -> torch.Tensor:
    """``[B, V, 4, 4]`` poses re-expressed in the reference camera's frame, through a general inverse.

    View ``v`` becomes ``cam_from_world[:, v] @ inverse(cam_from_world[:, 0])`` (the reference the
    identity), so the warp's rigid inverse of the reference pose is exact; this is the authors'
    ``src_proj @ inverse(ref_proj)`` also for rotations that are not quite orthonormal.
    """
    ref_from_world = torch.linalg.inv(cam_from_world[:, 0])
    out = cam_from_world @ ref_from_world.unsqueeze(1)
    out[:, 0] = torch.eye(4, dtype=out.dtype, device=out.device)
    return out


def _triple(value: Sequence[Any], name: str, kind: type) -> tuple[Any, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 3:
        raise ValueError(f"{name}: expected 3 values (stages coarse to fine), got {value!r}")
    try:
        return tuple(kind(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected 3 {kind.__name__} values, got {value!r}") from exc


class PatchmatchNet(MVSModel):
    """PatchmatchNet; see the module docstring. Stages: 1 = 1/8, 2 = 1/4, 3 = 1/2."""

    name: ClassVar[str] = "patchmatchnet"
    num_stages: ClassVar[int] = 3

    @dataclass(frozen=True)
    class Config:
        """Architecture and guidance options; per-stage tuples are ordered coarse to fine.

        Attributes:
            interval_scale: perturbation step per stage, a fraction of the inverse-depth range.
            propagation_range: dilation of the propagation pattern per stage.
            iterations: PatchMatch iterations per stage.
            num_samples: perturbation hypotheses per stage.
            propagate_neighbors: propagated hypotheses per stage (0, 4, 8 or 16).
            evaluate_neighbors: adaptive-aggregation neighbours per stage (9 or 17).
            groups: groups of the group-wise correlation per stage.
            init_samples: initial hypotheses of the first iteration (authors: 48).
            guide_all_iterations: modulate every iteration, not only the first of each stage.
            guided_init: place ``guided_init_samples`` initial hypotheses around stage-1 hints
                (needs ``guided=True`` and guidance of stage 1).
            guided_init_samples: how many (of ``init_samples``): one at the hint, the rest in the band.
            guided_init_band: half-width of that band, a fraction of the inverse-depth range.
            seed: seed of the sampling generator (training, and ``eval_init="random"``).
            propagate_initial: propagate at the first iteration of stage 1 too, onto the initial
                samples (``init_samples + propagate_neighbors[0]`` hypotheses), as the authors'
                code does; off by default (the initial samples already span the range).
            neighbor_align_corners: sample the learned-neighbour grids (propagation, evaluation,
                feature and depth weights) with ``align_corners=True``, so a neighbour at pixel
                offset ``u`` is read at ``u`` (mvg). ``False`` reproduces the authors' code, whose
                grids are normalised for ``True`` but sampled with ``False`` (a stretch of up to
                half a pixel toward the borders); same cost either way.
            eval_init: the in-stratum offsets of the initial samples in eval mode: ``"centre"``
                (deterministic, mvg) or ``"random"`` (drawn from the model's generator, as the
                authors' code draws them from the global RNG in eval mode too).
            confidence_upsample: how the half-resolution confidence reaches the input resolution:
                ``"bilinear"`` (mvg) or ``"nearest"`` (the authors' code).
            pose_inverse: ``"rigid"`` (mvg's warp inverts the reference pose as ``R^T, -R^T t``) or
                ``"general"`` (a general 4x4 inverse, as the authors' code inverts its projection
                matrices); they differ only for poses whose rotations are not orthonormal (e.g.
                round-off in stored poses, about 1e-5 relative in depth on the HoloLens frames).

        ``mvg import-weights --format patchmatchnet`` sets the last five to the authors' behaviour.
        """

        interval_scale: tuple[float, float, float] = (0.025, 0.0125, 0.005)
        propagation_range: tuple[int, int, int] = (2, 4, 6)
        iterations: tuple[int, int, int] = (2, 2, 1)
        num_samples: tuple[int, int, int] = (16, 8, 8)
        propagate_neighbors: tuple[int, int, int] = (16, 8, 0)
        evaluate_neighbors: tuple[int, int, int] = (9, 9, 9)
        groups: tuple[int, int, int] = (8, 8, 4)
        init_samples: int = 48
        guide_all_iterations: bool = False
        guided_init: bool = False
        guided_init_samples: int = 16
        guided_init_band: float = 0.05
        seed: int = 0
        propagate_initial: bool = False
        neighbor_align_corners: bool = True
        eval_init: str = "centre"
        confidence_upsample: str = "bilinear"
        pose_inverse: str = "rigid"

        def __post_init__(self) -> None:
            for name, kind in (
                ("interval_scale", float),
                ("propagation_range", int),
                ("iterations", int),
                ("num_samples", int),
                ("propagate_neighbors", int),
                ("evaluate_neighbors", int),
                ("groups", int),
            ):
                object.__setattr__(self, name, _triple(getattr(self, name), name, kind))
            if any(not s > 0 for s in self.interval_scale):
                raise ValueError(f"interval_scale: expected positive values, got {self.interval_scale}")
            if any(r < 2 for r in self.propagation_range):
                raise ValueError(f"propagation_range: expected values >= 2, got {self.propagation_range}")
            if any(n < 1 for n in self.iterations) or any(n < 1 for n in self.num_samples):
                raise ValueError(f"iterations/num_samples: expected values >= 1, got {self.iterations}, {self.num_samples}")
            if any(n not in _PROPAGATE_NEIGHBORS for n in self.propagate_neighbors):
                raise ValueError(f"propagate_neighbors: expected values in {_PROPAGATE_NEIGHBORS}, got {self.propagate_neighbors}")
            if any(n not in _EVALUATE_NEIGHBORS for n in self.evaluate_neighbors):
                raise ValueError(f"evaluate_neighbors: expected values in {_EVALUATE_NEIGHBORS}, got {self.evaluate_neighbors}")
            if any(g < 1 or c % g for g, c in zip(self.groups, STAGE_CHANNELS)):
                raise ValueError(f"groups: expected divisors of the stage channels {STAGE_CHANNELS}, got {self.groups}")
            if self.init_samples < 2:
                raise ValueError(f"init_samples: expected >= 2, got {self.init_samples}")
            if not 1 <= self.guided_init_samples < self.init_samples:
                raise ValueError(
                    f"guided_init_samples: expected an integer in [1, {self.init_samples}), got {self.guided_init_samples}"
                )
            if not self.guided_init_band > 0:
                raise ValueError(f"guided_init_band: expected a positive fraction, got {self.guided_init_band}")
            for name, kind in (("propagate_initial", bool), ("neighbor_align_corners", bool)):
                if not isinstance(getattr(self, name), kind):
                    raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
            if self.eval_init not in _EVAL_INITS:
                raise ValueError(f"eval_init: expected one of {_EVAL_INITS}, got {self.eval_init!r}")
            if self.confidence_upsample not in _CONFIDENCE_UPSAMPLES:
                raise ValueError(
                    f"confidence_upsample: expected one of {_CONFIDENCE_UPSAMPLES}, got {self.confidence_upsample!r}"
                )
            if self.pose_inverse not in _POSE_INVERSES:
                raise ValueError(f"pose_inverse: expected one of {_POSE_INVERSES}, got {self.pose_inverse!r}")

        def propagating(self, index: int) -> bool:
            """Whether stage ``index`` (0-based, coarse to fine) ever propagates (has ``prop_conv``)."""
            last = len(STAGE_FACTORS) - 1
            return any(
                stage_propagates(
                    it,
                    iterations=self.iterations[index],
                    propagate_neighbors=self.propagate_neighbors[index],
                    coarsest=index == 0,
                    finest=index == last,
                    propagate_initial=self.propagate_initial,
                )
                for it in range(self.iterations[index])
            )

    def __init__(self, config: PatchmatchNet.Config | None = None, *, guided: bool = False, guidance: GuidanceConfig | None = None) -> None:
        config = config or PatchmatchNet.Config()
        if not isinstance(config, PatchmatchNet.Config):
            raise TypeError(f"config: expected PatchmatchNet.Config, got {type(config).__name__}")
        super().__init__(config, guided=guided, guidance=guidance)
        if config.guided_init and (self.guidance is None or not self.guidance.guides(1)):
            raise ValueError("guided_init: needs a guided model whose guidance includes stage 1 (guided=True, stages None or containing 1)")
        self.feature = FeaturePyramid()
        self.stages = nn.ModuleList(
            PatchmatchStage(
                channels=STAGE_CHANNELS[i],
                groups=config.groups[i],
                iterations=config.iterations[i],
                num_samples=config.num_samples[i],
                interval_scale=config.interval_scale[i],
                propagation_range=config.propagation_range[i],
                propagate_neighbors=config.propagate_neighbors[i],
                evaluate_neighbors=config.evaluate_neighbors[i],
                coarsest=i == 0,
                finest=i == len(STAGE_FACTORS) - 1,
                propagate_initial=config.propagate_initial,
                align_corners=config.neighbor_align_corners,
            )
            for i in range(len(STAGE_FACTORS))
        )
        self.refinement = Refinement()
        self._generators: dict[torch.device, torch.Generator] = {}

    def reseed(
        self, seed: int | None = None, *, state: torch.Tensor | None = None, device: str | torch.device = "cpu"
    ) -> None:
        """Restart the sampling generator (from ``seed``, default ``Config.seed``).

        Args:
            seed: new ``Config.seed``.
            state: instead, continue from this :meth:`torch.Generator.get_state` on ``device``
                (e.g. the global RNG's state, to draw the samples another program drew).
        """
        if seed is not None:
            self.config = dataclasses.replace(self.config, seed=int(seed))
        self._generators.clear()
        if state is not None:
            device = torch.device(device)
            generator = torch.Generator(device=device)
            generator.set_state(state)
            self._generators[device] = generator

    def _generator(self, device: torch.device) -> torch.Generator | None:
        """The sampling generator for ``device``; None in eval mode with ``eval_init="centre"``."""
        if not self.training and self.config.eval_init == "centre":
            return None
        if device not in self._generators:
            self._generators[device] = torch.Generator(device=device).manual_seed(self.config.seed)
        return self._generators[device]

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """``{"depth": [B,H,W], "confidence": [B,H,W], "stage_depths": {"8","4","2","1"},
        "iteration_depths": {"8": [..], "4": [..], "2": [..]}}``."""
        b, v, height, width = check_batch(batch, multiple_of=STAGE_FACTORS[0])
        images = batch["images"]
        dtype, device = images.dtype, images.device
        depth_min = batch["depth_min"].to(device=device, dtype=dtype).reshape(b)
        depth_max = batch["depth_max"].to(device=device, dtype=dtype).reshape(b)
        if bool((depth_min <= 0).any()) or bool((depth_max <= depth_min).any()):
            raise ValueError("batch['depth_min'/'depth_max']: expected 0 < depth_min < depth_max")
        intrinsics = batch["intrinsics"].to(device=device, dtype=dtype)
        cam_from_world = batch["cam_from_world"].to(device=device, dtype=dtype)
        if self.config.pose_inverse == "general":
            cam_from_world = _poses_from_reference(cam_from_world)
        hints = self.hints(batch)

        pyramid = self.feature(images.reshape(b * v, *images.shape[2:]))
        generator = self._generator(device)
        depth: torch.Tensor | None = None
        view_weights: torch.Tensor | None = None
        stage_depths: dict[str, torch.Tensor] = {}
        iteration_depths: dict[str, list[torch.Tensor]] = {}
        score = images.new_empty(0)
        for index, (factor, stage) in enumerate(zip(STAGE_FACTORS, self.stages)):
            key = str(factor)
            features = pyramid[key].reshape(b, v, *pyramid[key].shape[1:])
            stage_k = scale_intrinsics(intrinsics, 1.0 / factor)
            cameras = {
                "ref_intrinsics": stage_k[:, 0],
                "ref_cam_from_world": cam_from_world[:, 0],
                "src_intrinsics": stage_k[:, 1:],
                "src_cam_from_world": cam_from_world[:, 1:],
            }
            size = tuple(features.shape[-2:])
            stage_hints = self._stage_hints(hints, size, index + 1)
            depths, score, view_weights = stage(
                features[:, 0],
                list(features[:, 1:].unbind(1)),
                cameras,
                depth_min,
                depth_max,
                depth=depth,
                view_weights=view_weights,
                init=self._init_fn(depth_min, depth_max, stage_hints, generator) if index == 0 else None,
                guide=self._guide_fn(index, stage_hints, depth_min, depth_max),
            )
            iteration_depths[key] = depths
            stage_depths[key] = depths[-1]
            depth = depths[-1].detach().unsqueeze(1)
            if index < len(STAGE_FACTORS) - 1:
                depth = F.interpolate(depth, scale_factor=2, mode="nearest")
                view_weights = F.interpolate(view_weights, scale_factor=2, mode="nearest")
        assert depth is not None
        refined = self.refinement(images[:, 0], depth, depth_min, depth_max).squeeze(1)
        stage_depths["1"] = refined
        confidence = photometric_confidence(score, 4)
        if self.config.confidence_upsample == "nearest":
            confidence = F.interpolate(confidence.unsqueeze(1), size=(height, width), mode="nearest").squeeze(1)
        else:
            confidence = upsample_map(confidence, (height, width))
        return {
            "depth": refined,
            "confidence": confidence,
            "stage_depths": stage_depths,
            "iteration_depths": iteration_depths,
        }

    def _stage_hints(self, hints: torch.Tensor | None, size: tuple[int, int], stage: int) -> torch.Tensor | None:
        """Hints at a stage's resolution if the stage uses them (modulation or initialisation)."""
        if hints is None or self.guidance is None:
            return None
        if not (self.guidance.guides(stage) or (stage == 1 and self.config.guided_init)):
            return None
        return downsample_hints(hints, size, self.guidance.downsample)

    def _init_fn(
        self,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        stage_hints: torch.Tensor | None,
        generator: torch.Generator | None,
    ) -> InitFn:
        cfg = self.config
        init_hints = stage_hints if cfg.guided_init else None

        def init(size: tuple[int, int]) -> torch.Tensor:
            return initial_samples(
                depth_min,
                depth_max,
                cfg.init_samples,
                size,
                hints=init_hints,
                num_guided=cfg.guided_init_samples if init_hints is not None else 0,
                band=cfg.guided_init_band,
                generator=generator,
            )

        return init

    def _guide_fn(
        self, index: int, stage_hints: torch.Tensor | None, depth_min: torch.Tensor, depth_max: torch.Tensor
    ) -> GuideFn:
        cfg, guidance, stage = self.config, self.guidance, index + 1
        inv_range = 1.0 / depth_min - 1.0 / depth_max  # [B]

        def guide(similarity: torch.Tensor, samples: torch.Tensor, iteration: int) -> torch.Tensor:
            if stage_hints is None or guidance is None or not guidance.guides(stage):
                return similarity
            if iteration > 0 and not cfg.guide_all_iterations:
                return similarity
            # Hypothesis spacing in inverse depth, converted to depth at the hint: z*^2 d(1/z).
            step = cfg.init_samples if index == 0 and iteration == 0 else 1.0 / cfg.interval_scale[index]
            at_hint = torch.where(stage_hints > 0, stage_hints, torch.ones_like(stage_hints))
            interval = at_hint**2 * (inv_range / step).view(-1, 1, 1, 1)
            return guide_volume(
                similarity,
                samples,
                stage_hints,
                config=guidance,
                stage=stage,
                form="similarity",
                interval=interval,
                depth_range=depth_max - depth_min,
                inplace=True,  # the view-weighted mean is a fresh tensor owned here
            )

        return guide

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Smooth L1 summed over every stage and iteration, plus the refined depth (authors' loss)."""
        stages = batch.get("stages")
        if stages is None:
            raise KeyError("batch: missing key 'stages' (per-stage ground truth, see docs/architecture.md)")
        total: torch.Tensor | None = None
        logs: dict[str, float] = {}
        terms: list[tuple[str, str, torch.Tensor]] = [
            (key, f"loss_stage{key}_iter{i + 1}", depth)
            for key, depths in outputs["iteration_depths"].items()
            for i, depth in enumerate(depths)
        ]
        terms.append(("1", "loss_refined", outputs["stage_depths"]["1"]))
        for key, name, pred in terms:
            if key not in stages:
                raise KeyError(f"batch['stages']: missing stage {key!r}")
            target = stages[key]["depth"].to(device=pred.device, dtype=pred.dtype)
            mask = stages[key]["mask"].to(pred.device)
            term = masked_smooth_l1(pred, target, mask)
            logs[name] = float(term.detach())
            total = term if total is None else total + term
        assert total is not None
        logs["loss"] = float(total.detach())
        return total, logs


__all__ = [
    "STAGE_CHANNELS",
    "STAGE_FACTORS",
    "FeaturePyramid",
    "PatchmatchNet",
    "PatchmatchStage",
    "PointwiseNet",
    "Refinement",
    "adaptive_grid",
    "depth_weight",
    "evaluation_offsets",
    "group_correlation",
    "initial_samples",
    "perturbed_samples",
    "propagation_offsets",
    "stage_propagates",
]
