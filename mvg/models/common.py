"""Depth regression, confidence, hypotheses, losses and box sums shared by the networks."""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F


def box_sum(x: torch.Tensor, window: int) -> torch.Tensor:
    """Sum of ``x`` ``[B, C, H, W]`` over the ``window x window`` box around each pixel (the box
    clipped to the image), from prefix sums: O(1) per pixel whatever the window. Integer input is
    summed exactly (int64); floating-point input in float64 (float32 on ``mps``, which has none).

    Returns:
        ``[B, C, H, W]`` in ``x``'s dtype (int64 for integer input).
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window: expected an odd number of pixels >= 1, got {window}")
    if x.dim() != 4:
        raise ValueError(f"x: expected [B, C, H, W], got {list(x.shape)}")
    r = window // 2
    if x.is_floating_point():
        # float64 prefix sums: float32 loses digits over a 512-pixel row
        wide = torch.float32 if x.device.type == "mps" else torch.float64
        out_dtype = x.dtype
    else:
        wide = out_dtype = torch.int64
    sums = F.pad(x.to(wide), (r + 1, r)).cumsum(-1)
    sums = sums[..., window:] - sums[..., :-window]
    sums = F.pad(sums, (0, 0, r + 1, r)).cumsum(-2)
    sums = sums[..., window:, :] - sums[..., :-window, :]
    return sums.to(out_dtype)


def box_area(height: int, width: int, window: int, like: torch.Tensor) -> torch.Tensor:
    """``[H, W]`` number of pixels of each clipped ``window`` box (:func:`box_sum` of ones), in
    ``like``'s dtype and device."""
    r = window // 2

    def inside(n: int) -> torch.Tensor:
        i = torch.arange(n, device=like.device)
        return (i + r).clamp(max=n - 1) - (i - r).clamp(min=0) + 1

    return (inside(height)[:, None] * inside(width)[None, :]).to(like.dtype)


def uniform_hypotheses(depth_min: torch.Tensor, depth_max: torch.Tensor, num_depths: int) -> torch.Tensor:
    """``num_depths`` planes ``depth_min + i (depth_max - depth_min) / num_depths``.

    Args:
        depth_min, depth_max: ``[B]``.

    Returns:
        ``[B, D]`` (``depth_max`` itself excluded, as in the MVSNet data loaders).
    """
    if num_depths < 1:
        raise ValueError(f"num_depths: expected >= 1, got {num_depths}")
    steps = torch.arange(num_depths, dtype=depth_min.dtype, device=depth_min.device)
    interval = (depth_max - depth_min) / num_depths
    return depth_min[:, None] + steps[None, :] * interval[:, None]


def soft_argmin(probability: torch.Tensor, hypotheses: torch.Tensor) -> torch.Tensor:
    """Expected depth ``sum_d p_d z_d``.

    Args:
        probability: ``[B, D, h, w]`` (sums to 1 over D).
        hypotheses: ``[B, D, h, w]`` or ``[B, D]``.

    Returns:
        ``[B, h, w]``.
    """
    if hypotheses.dim() == 2:
        hypotheses = hypotheses[:, :, None, None]
    return (probability * hypotheses).sum(dim=1)


def photometric_confidence(probability: torch.Tensor, window: int = 4) -> torch.Tensor:
    """MVSNet's confidence: probability mass of the ``window`` hypotheses around the expected index.

    Args:
        probability: ``[B, D, h, w]``.

    Returns:
        ``[B, h, w]`` in [0, 1].
    """
    num_depths = probability.shape[1]
    with torch.no_grad():
        window = min(window, num_depths)
        padded = F.pad(probability.unsqueeze(1), (0, 0, 0, 0, window // 2 - 1 + window % 2, window // 2))
        mass = F.avg_pool3d(padded, (window, 1, 1), stride=1).squeeze(1) * window  # [B, D, h, w]
        steps = torch.arange(num_depths, dtype=probability.dtype, device=probability.device)
        index = (probability * steps[None, :, None, None]).sum(dim=1).long().clamp(0, num_depths - 1)
        return torch.gather(mass, 1, index.unsqueeze(1)).squeeze(1)


def upsample_map(values: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of ``[B, h, w]`` maps to ``size``."""
    if tuple(values.shape[-2:]) == tuple(size):
        return values
    return F.interpolate(values.unsqueeze(1), size=size, mode="bilinear", align_corners=False).squeeze(1)


def masked_smooth_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 (beta = 1) over valid pixels; 0 (with a gradient path) when none is valid.

    Args:
        pred, target: ``[B, h, w]``.
        mask: ``[B, h, w]`` bool.
    """
    if pred.shape != target.shape or pred.shape != mask.shape:
        raise ValueError(f"pred/target/mask: shapes differ: {list(pred.shape)}, {list(target.shape)}, {list(mask.shape)}")
    mask = mask.bool()
    if not bool(mask.any()):
        return pred.sum() * 0.0
    return F.smooth_l1_loss(pred[mask], target[mask].to(pred.dtype), beta=1.0)


def masked_log_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, *, scale: float = 0.0) -> torch.Tensor:
    """Mean ``|log pred - log target|`` over valid pixels with ``target > 0``; 0 (with a gradient
    path) when none is valid. A relative error whose gradient does not fade as the error shrinks.

    With ``scale > 0`` the mean of the Geman-McClure ``x^2 / (x^2 + scale^2)`` of ``x = log pred -
    log target`` instead: about the fraction of pixels off by more than ``scale`` (relative),
    made smooth, so training spends its gradient on pixels near that tolerance rather than on the
    few far off it (the metric ``err_rel_0.02`` counts pixels; L1 weighs them by their error).

    Args:
        pred, target: ``[B, h, w]``.
        mask: ``[B, h, w]`` bool.
        scale: 0 (L1) or the robust loss's relative scale (> 0).
    """
    if pred.shape != target.shape or pred.shape != mask.shape:
        raise ValueError(f"pred/target/mask: shapes differ: {list(pred.shape)}, {list(target.shape)}, {list(mask.shape)}")
    if not scale >= 0:
        raise ValueError(f"scale: expected >= 0, got {scale}")
    target = target.to(pred)
    mask = mask.to(pred.device).bool() & (target > 0)
    if not bool(mask.any()):
        return pred.sum() * 0.0
    tiny = torch.finfo(pred.dtype).tiny  # a depth of 0 reached by rounding: finite, not -inf
    error = pred[mask].clamp_min(tiny).log() - target[mask].log()
    if scale == 0:
        return error.abs().mean()
    squared = error * error
    return (squared / (squared + scale * scale)).mean()


def stage_loss(
    stage_depths: Mapping[str, torch.Tensor],
    stages: Mapping[str, Mapping[str, torch.Tensor]],
    weights: Mapping[str, float],
) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum of :func:`masked_smooth_l1` over stages.

    Args:
        stage_depths: ``{"4": [B, h, w], ...}`` predicted depths keyed by downscale factor.
        stages: the batch's ``stages`` dict (``{"4": {"depth": [B, h, w], "mask": [B, h, w]}}``).
        weights: ``{"4": 0.5, "2": 1.0, "1": 2.0}``.

    Returns:
        ``(loss, {"loss_stage4": ..., ...})``.
    """
    total: torch.Tensor | None = None
    logs: dict[str, float] = {}
    for key, weight in weights.items():
        if key not in stage_depths or key not in stages:
            raise KeyError(f"stage {key!r}: missing from the outputs or the batch's 'stages'")
        pred = stage_depths[key]
        target = stages[key]["depth"].to(pred.device)
        mask = stages[key]["mask"].to(pred.device)
        loss = masked_smooth_l1(pred, target, mask)
        logs[f"loss_stage{key}"] = float(loss.detach())
        total = weight * loss if total is None else total + weight * loss
    assert total is not None, "weights must name at least one stage"
    logs["loss"] = float(total.detach())
    return total, logs


__all__ = [
    "box_area",
    "box_sum",
    "masked_log_l1",
    "masked_smooth_l1",
    "photometric_confidence",
    "soft_argmin",
    "stage_loss",
    "uniform_hypotheses",
    "upsample_map",
]
