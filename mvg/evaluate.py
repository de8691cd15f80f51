"""Depth-map metrics (the paper's Table 1-4 numbers) and the evaluation loop.

The paper's ">1, >2, >3, >4" numbers are the fraction of valid-GT pixels whose absolute depth
error exceeds 1, 2, 3, 4 **raw depth units** (mm on DTU, scene units on BlendedMVG; the "px"
label of the paper is a misnomer), computed per image and then averaged over images. Because
units differ per dataset we also report relative-error thresholds and the MAE. Every metric is
computed twice: over all valid-GT pixels (what the paper does, hint pixels included) and over
the valid-GT pixels that are not hints (suffix ``_nonhint``).

Names (also the keys of ``mvg eval --json``): ``err_abs_1`` .. ``err_abs_4``,
``err_rel_0.01``, ``err_rel_0.02``, ``err_rel_0.05``, ``mae``, the same with ``_nonhint``, and
``images`` (the number of images averaged).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvg.config import GUIDANCE_MODES, DataConfig, from_dict
from mvg.data.io import write_pfm
from mvg.device import to_device
from mvg.progress import track

log = logging.getLogger(__name__)

#: Absolute-error thresholds, in raw depth units.
ABS_THRESHOLDS: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0)
#: Relative-error thresholds, as fractions of the GT depth.
REL_THRESHOLDS: tuple[float, ...] = (0.01, 0.02, 0.05)
#: Suffix of the metrics over valid-GT pixels that are not hints.
NONHINT_SUFFIX = "_nonhint"


def _abs_name(threshold: float) -> str:
    return f"err_abs_{threshold:g}"


def _rel_name(threshold: float) -> str:
    return f"err_rel_{threshold:g}"


#: Names of the per-group metrics, in table order.
METRIC_NAMES: tuple[str, ...] = (
    *(_abs_name(t) for t in ABS_THRESHOLDS),
    *(_rel_name(t) for t in REL_THRESHOLDS),
    "mae",
)


def _as_tensor(x: torch.Tensor | np.ndarray, name: str) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x)
    if isinstance(x, torch.Tensor):
        return x
    raise TypeError(f"{name}: expected a torch tensor or numpy array, got {type(x).__name__}")


def image_metrics(
    pred: torch.Tensor | np.ndarray,
    gt: torch.Tensor | np.ndarray,
    mask: torch.Tensor | np.ndarray | None = None,
) -> dict[str, float] | None:
    """The metrics of one depth map over its valid-GT pixels.

    A GT pixel is valid when it is finite and ``> 0`` (and ``mask`` is true there). A
    prediction that is not finite counts as a prediction of 0 (a large error), never as a
    skipped pixel, so that a network cannot improve its score by giving up.

    Args:
        pred: ``[H, W]`` predicted depth.
        gt: ``[H, W]`` ground-truth depth, ``<= 0`` / non-finite = invalid.
        mask: optional ``[H, W]`` bool restricting the pixels.

    Returns:
        ``{name: value}`` for :data:`METRIC_NAMES`, or None when no pixel is valid.
    """
    pred_t = _as_tensor(pred, "pred")
    gt_t = _as_tensor(gt, "gt")
    if pred_t.dim() != 2 or pred_t.shape != gt_t.shape:
        raise ValueError(f"pred/gt: expected two [H, W] maps of one shape, got {list(pred_t.shape)} and {list(gt_t.shape)}")
    _, pred_v, gt_v = _scored_pixels(pred_t, gt_t, mask)
    if pred_v.numel() == 0:
        return None
    dtype = pred_v.dtype
    abs_err = (pred_v - gt_v).abs()
    rel_err = abs_err / gt_v
    out: dict[str, float] = {}
    for t in ABS_THRESHOLDS:
        out[_abs_name(t)] = float((abs_err > t).to(dtype).mean())
    for t in REL_THRESHOLDS:
        out[_rel_name(t)] = float((rel_err > t).to(dtype).mean())
    out["mae"] = float(abs_err.mean())
    return out


def _scored_pixels(
    pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | np.ndarray | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(valid [H,W] bool, pred [N], gt [N])``: the valid-GT pixels (finite, ``> 0``, and in
    ``mask``) of two ``[H, W]`` maps, in a floating dtype of at least float32, with a non-finite
    prediction counted as 0 (a large error, never a skipped pixel)."""
    dtype = torch.promote_types(torch.promote_types(pred.dtype, gt.dtype), torch.float32)
    pred, gt = pred.to(dtype), gt.to(dtype)
    valid = torch.isfinite(gt) & (gt > 0)
    if mask is not None:
        mask_t = _as_tensor(mask, "mask")
        if mask_t.shape != gt.shape:
            raise ValueError(f"mask: expected shape {list(gt.shape)}, got {list(mask_t.shape)}")
        valid &= mask_t.to(device=gt.device, dtype=torch.bool)
    pred_v = pred[valid]
    return valid, torch.where(torch.isfinite(pred_v), pred_v, torch.zeros_like(pred_v)), gt[valid]


def _nonhint_mask(hints: torch.Tensor | np.ndarray | None) -> torch.Tensor | None:
    """``[H, W]`` bool: the pixels that are not hints (finite ``> 0``), or None without hints."""
    if hints is None:
        return None
    hints_t = _as_tensor(hints, "hints")
    return ~(torch.isfinite(hints_t) & (hints_t > 0))


def depth_metrics(
    pred: torch.Tensor | np.ndarray,
    gt: torch.Tensor | np.ndarray,
    hints: torch.Tensor | np.ndarray | None = None,
) -> dict[str, float]:
    """Both metric groups of one image: all valid-GT pixels, and those that are not hints.

    Args:
        pred, gt: ``[H, W]``.
        hints: ``[H, W]`` hint map (``> 0`` = hint) or None (no hints: both groups are equal).

    Returns:
        ``{name: value, name + "_nonhint": value}``; a group with no valid pixel is absent.
    """
    out: dict[str, float] = {}
    all_pixels = image_metrics(pred, gt)
    if all_pixels is not None:
        out.update(all_pixels)
    nonhint = image_metrics(pred, gt, _nonhint_mask(hints))
    if nonhint is not None:
        out.update({name + NONHINT_SUFFIX: value for name, value in nonhint.items()})
    return out


#: Names of the confidence metrics: ``err_rel_0.02`` of the non-hint valid-GT pixels in the more
#: confident half of an image, and in the less confident half (:func:`confidence_halves`).
CONFIDENCE_HALVES: tuple[str, ...] = ("err_rel_0.02_confident", "err_rel_0.02_unconfident")


def confidence_halves(
    pred: torch.Tensor | np.ndarray,
    confidence: torch.Tensor | np.ndarray,
    gt: torch.Tensor | np.ndarray,
    hints: torch.Tensor | np.ndarray | None = None,
) -> dict[str, float]:
    """Whether a confidence ranks the errors: ``err_rel_0.02`` of the more confident half of one
    image's non-hint valid-GT pixels, and of the other half (:data:`CONFIDENCE_HALVES`).

    The pixels are ordered by ``confidence`` (ties in pixel order); with an odd count the middle
    pixel goes to the less confident half. A confidence that ranks errors well gives the confident
    half a small fraction of the other's error.

    Args:
        pred, confidence, gt: ``[H, W]``; hints: ``[H, W]`` (``> 0`` = hint) or None.

    Returns:
        Both names, or ``{}`` when fewer than 2 pixels are valid.
    """
    pred_t, conf_t, gt_t = _as_tensor(pred, "pred"), _as_tensor(confidence, "confidence"), _as_tensor(gt, "gt")
    if pred_t.dim() != 2 or pred_t.shape != gt_t.shape or conf_t.shape != gt_t.shape:
        raise ValueError(
            f"pred/confidence/gt: expected [H, W] maps of one shape, got {list(pred_t.shape)}, "
            f"{list(conf_t.shape)} and {list(gt_t.shape)}"
        )
    valid, pred_v, gt_v = _scored_pixels(pred_t, gt_t, _nonhint_mask(hints))
    count = pred_v.numel()
    if count < 2:
        return {}
    wrong = ((pred_v - gt_v).abs() > 0.02 * gt_v).to(pred_v.dtype)
    conf_v = conf_t.to(torch.float64)[valid]
    conf_v = torch.where(torch.isfinite(conf_v), conf_v, torch.full_like(conf_v, -math.inf))
    order = torch.sort(conf_v, descending=True, stable=True).indices
    half = count // 2
    return {CONFIDENCE_HALVES[0]: float(wrong[order[:half]].mean()), CONFIDENCE_HALVES[1]: float(wrong[order[half:]].mean())}


class DepthMetrics:
    """Per-image averaging of :func:`depth_metrics` over a dataset.

    >>> acc = DepthMetrics()
    >>> acc.update(pred, gt, hints)  # doctest: +SKIP  ([B, H, W] or [H, W])
    >>> acc.compute()  # doctest: +SKIP
    """

    def __init__(self) -> None:
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self.images = 0

    def update(
        self,
        pred: torch.Tensor | np.ndarray,
        gt: torch.Tensor | np.ndarray,
        hints: torch.Tensor | np.ndarray | None = None,
        confidence: torch.Tensor | np.ndarray | None = None,
    ) -> list[dict[str, float]]:
        """Add a batch ``[B, H, W]`` (or one image ``[H, W]``); return the per-image metrics.

        With ``confidence`` (same shape) the :data:`CONFIDENCE_HALVES` are added too."""
        pred_t = _as_tensor(pred, "pred")
        gt_t = _as_tensor(gt, "gt")
        hints_t = None if hints is None else _as_tensor(hints, "hints")
        conf_t = None if confidence is None else _as_tensor(confidence, "confidence")
        if pred_t.dim() == 2:
            pred_t, gt_t = pred_t[None], gt_t[None]
            hints_t = None if hints_t is None else hints_t[None]
            conf_t = None if conf_t is None else conf_t[None]
        if pred_t.dim() != 3 or pred_t.shape != gt_t.shape:
            raise ValueError(f"pred/gt: expected [B, H, W] of one shape, got {list(pred_t.shape)} and {list(gt_t.shape)}")
        if hints_t is not None and hints_t.shape != gt_t.shape:
            raise ValueError(f"hints: expected shape {list(gt_t.shape)}, got {list(hints_t.shape)}")
        if conf_t is not None and conf_t.shape != gt_t.shape:
            raise ValueError(f"confidence: expected shape {list(gt_t.shape)}, got {list(conf_t.shape)}")
        per_image = []
        for b in range(pred_t.shape[0]):
            hints_b = None if hints_t is None else hints_t[b]
            metrics = depth_metrics(pred_t[b], gt_t[b], hints_b)
            if metrics and conf_t is not None:
                metrics.update(confidence_halves(pred_t[b], conf_t[b], gt_t[b], hints_b))
            if not metrics:
                log.warning("an image without valid ground truth was skipped")
            else:
                self.images += 1
                for name, value in metrics.items():
                    self._sums[name] = self._sums.get(name, 0.0) + value
                    self._counts[name] = self._counts.get(name, 0) + 1
            per_image.append(metrics)
        return per_image

    def compute(self) -> dict[str, float]:
        """Mean of each metric over the images where it is defined, plus ``images``.

        A metric that no image defines is NaN.
        """
        out: dict[str, float] = {}
        for suffix in ("", NONHINT_SUFFIX):
            for name in METRIC_NAMES:
                key = name + suffix
                count = self._counts.get(key, 0)
                out[key] = self._sums[key] / count if count else math.nan
        for key in CONFIDENCE_HALVES:
            if self._counts.get(key):
                out[key] = self._sums[key] / self._counts[key]
        out["images"] = self.images
        return out


def format_table(metrics: Mapping[str, float], *, title: str | None = None) -> str:
    """A plain-text table: one row per metric, columns "all" and "non-hint"."""
    lines = [] if title is None else [title]
    lines.append(f"{'metric':<14}{'all':>12}{'non-hint':>12}")
    for name in METRIC_NAMES:
        row = f"{name:<14}"
        for key in (name, name + NONHINT_SUFFIX):
            value = metrics.get(key, math.nan)
            row += f"{value:>12.4f}"
        lines.append(row)
    for name in CONFIDENCE_HALVES:
        if name in metrics:
            lines.append(f"{name:<26}{metrics[name]:>12.4f}  (non-hint pixels, half of each image by confidence)")
    lines.append(f"{'images':<14}{int(metrics.get('images', 0)):>12d}")
    return "\n".join(lines)


def format_comparison(columns: Mapping[str, Mapping[str, float]], *, suffix: str = "") -> str:
    """A table with one column per named result (e.g. ``{"unguided": m0, "guided": m1}``)."""
    names = list(columns)
    lines = [f"{'metric':<22}" + "".join(f"{n:>14}" for n in names)]
    for name in METRIC_NAMES:
        key = name + suffix
        lines.append(f"{key:<22}" + "".join(f"{columns[n].get(key, math.nan):>14.4f}" for n in names))
    return "\n".join(lines)


def restart_random_draws(model: torch.nn.Module) -> None:
    """Restart, from its seed, the generator of every submodule of ``model`` that draws random
    samples at inference (PatchmatchNet's ``eval_init="random"``, as upstream): the depth of a
    batch then depends on its input alone, not on the batches before it."""
    for module in model.modules():
        reseed = getattr(module, "reseed", None)
        if callable(reseed):
            reseed()


def predict(
    model: torch.nn.Module,
    loader: Any,
    *,
    device: torch.device | str = "cpu",
    amp: bool = False,
    progress: bool = True,
    desc: str = "predict",
) -> Iterator[tuple[Mapping[str, Any], dict[str, torch.Tensor]]]:
    """Run ``model`` in eval mode on every batch of ``loader``, each from the start of the model's
    random draws (:func:`restart_random_draws`), so a batch's depth does not depend on the
    batches before it (an evaluation with ``--limit``, or split across processes, gives the same
    depth for the same sample).

    Yields:
        ``(batch, outputs)`` with the batch as loaded (on the CPU) and ``outputs["depth"]``,
        ``outputs["confidence"]`` ``[B, H, W]`` float32 on the CPU.
    """
    device = torch.device(device)
    model.eval()
    use_amp = amp and device.type == "cuda"
    with torch.inference_mode():
        for batch in track(loader, desc=desc, unit="batch", enabled=progress):
            restart_random_draws(model)
            with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=use_amp):
                outputs = model(to_device(batch, device))
            yield batch, {
                "depth": outputs["depth"].float().cpu(),
                "confidence": outputs["confidence"].float().cpu(),
            }


def save_prediction(save_dir: Path, scene: str, view: int | str, depth: torch.Tensor, confidence: torch.Tensor) -> None:
    """Write ``save_dir/scene/{depth_est,confidence}/NAME.pfm`` (atomic); ``NAME`` is ``view``, a
    frame's name, or a view id as ``{view:08d}``."""
    root = Path(save_dir) / scene
    name = view if isinstance(view, str) else f"{view:08d}"
    write_pfm(root / "depth_est" / f"{name}.pfm", depth.numpy().astype(np.float32))
    write_pfm(root / "confidence" / f"{name}.pfm", confidence.numpy().astype(np.float32))


def evaluate(
    model: torch.nn.Module,
    loader: Any,
    *,
    device: torch.device | str = "cpu",
    amp: bool = False,
    save_dir: str | Path | None = None,
    progress: bool = True,
) -> dict[str, float]:
    """Depth metrics of ``model`` on every sample of ``loader`` (per-image averages).

    The GT is ``batch["depth"]`` restricted to ``batch["mask"]``; hint pixels are those with
    ``batch["hints"][:, 0] > 0``. With ``save_dir`` the depth and confidence maps are written as
    PFM files (see :func:`save_prediction`).

    Returns:
        The dict of :meth:`DepthMetrics.compute`.
    """
    metrics = DepthMetrics()
    for batch, outputs in predict(model, loader, device=device, amp=amp, progress=progress, desc="eval"):
        gt = torch.where(batch["mask"].bool(), batch["depth"], torch.zeros_like(batch["depth"]))
        hints = batch["hints"][:, 0] if "hints" in batch else None
        depth = outputs["depth"]
        if depth.shape != gt.shape:
            raise ValueError(f"model output depth {list(depth.shape)} does not match the GT {list(gt.shape)}")
        metrics.update(depth, gt, hints, outputs["confidence"])
        if save_dir is not None:
            for b in range(depth.shape[0]):
                save_prediction(
                    Path(save_dir), str(batch["scene"][b]), int(batch["view_ids"][b][0]), depth[b], outputs["confidence"][b]
                )
    return metrics.compute()


def data_config_for_checkpoint(checkpoint: Mapping[str, Any], root: str | Path, **overrides: Any) -> Any:
    """The :class:`mvg.config.DataConfig` to evaluate a checkpoint on ``root``.

    Hint mode, density, views and seed default to the checkpoint's training values (as the
    authors' ``eval.py``); the layout defaults to ``mvsnet``; dataset ``options`` are not
    inherited (training crops rarely suit evaluation). ``overrides`` with value None are ignored.
    """
    saved = checkpoint.get("config")
    if saved is not None:
        base = from_dict(saved).data
        base = dataclasses.replace(base, layout="mvsnet", split=None, options={})
    else:
        guided = bool(checkpoint.get("model", {}).get("guided"))
        base = DataConfig(guidance="fmvg" if guided else "none")
    fields = {"root": str(root), **{k: v for k, v in overrides.items() if v is not None}}
    return dataclasses.replace(base, **fields)


def data_config_for_baseline(baseline: str, root: str | Path, **overrides: Any) -> Any:
    """The :class:`mvg.config.DataConfig` to evaluate the no-network ``baseline``
    (:mod:`mvg.baselines`) on ``root``.

    There is no checkpoint to inherit the hints from, so ``guidance`` (a hint mode other than
    ``"none"``: a baseline fills the hints) and ``density`` (``> 0``, unless ``hint_source="sfm"``,
    whose points are all used) must be given; everything else as
    :func:`data_config_for_checkpoint` without a saved config (``DataConfig`` defaults,
    ``overrides`` with value None ignored).
    """
    guidance, density = overrides.get("guidance"), overrides.get("density")
    modes = [mode for mode in GUIDANCE_MODES if mode != "none"]
    if guidance is None or guidance == "none":
        why = "there is no checkpoint to inherit it from" if guidance is None else "without hints it has nothing to fill"
        raise ValueError(
            f"guidance: the {baseline} baseline fills hints, so it needs a hint mode (--guidance one of {modes}), "
            f"got {'nothing' if guidance is None else repr(guidance)} ({why})"
        )
    if density is None and overrides.get("hint_source") != "sfm":
        raise ValueError(
            f"density: the {baseline} baseline needs the hint density (--density, a fraction in [0, 1]); "
            "there is no checkpoint to inherit it from"
        )
    if density == 0 and overrides.get("hint_source") != "sfm":
        raise ValueError(
            f"density: the {baseline} baseline fills the hints, and at density 0 there are none: every pixel "
            "would be unknown (zero depth); give a density > 0"
        )
    return data_config_for_checkpoint({}, root, **overrides)


__all__ = [
    "ABS_THRESHOLDS",
    "CONFIDENCE_HALVES",
    "METRIC_NAMES",
    "NONHINT_SUFFIX",
    "REL_THRESHOLDS",
    "DepthMetrics",
    "data_config_for_baseline",
    "confidence_halves",
    "data_config_for_checkpoint",
    "depth_metrics",
    "evaluate",
    "format_comparison",
    "format_table",
    "image_metrics",
    "predict",
    "restart_random_draws",
    "save_prediction",
]
