"""Guided depth as one explicit pipeline: clean the hints, match, fill, choose per pixel.

An MVS network and a no-network fill of the hints fail in different places. The network (here
the DTU-trained PatchmatchNet, unguided) is right where the views match: texture, small
baselines, no occlusion; it is wrong on blank walls, out of its training domain, and wherever it
is confidently mistaken. The fill (:data:`mvg.fills.FILLS`: plane fits to the nearest hints,
weighted by colour similarity) is right near hints and on smooth surfaces, and wrong far from
every hint and across depth edges. :class:`HintPipeline` runs both and chooses per pixel:

1. **clean hints** (:func:`mvg.fills.reject_outliers`): drop hints that disagree with their
   neighbours, so sensor outliers do not spread through the fill;
2. **match**: the network on the batch (with the cleaned hints if it is a guided network);
3. **fill**: the cleaned hints filled densely (``fill``), and where the clean-up dropped any, the
   hints as they came too (``raw fill``): near a dropped hint one of the two is right, and which
   one depends on whether it was an outlier or a true depth the clean-up mistook for one;
4. **choose**: a small per-pixel classifier (:class:`Chooser`) reads features that say where
   each candidate can be trusted (:func:`choice_features`): the network's own confidence, how
   well the network agrees with the hints around the pixel and over the whole image (the hints,
   present at every density above 0, show where the matching fails), how far the pixel is from
   its hints, how much the hints vary there, image texture, depth edges, where hints were dropped
   and how far that moved the fill. It predicts, for each
   candidate, the probability that its depth is within 2 % of the truth; the pipeline outputs the
   candidate with the higher probability and that probability as its confidence.

Without hints there is nothing to fill: the output is the network's depth, and the confidence is
the chooser's probability for it (it still ranks the network's errors).

The chooser is trained on cached network outputs (``experiments/recommended.py``) with the
network frozen; :meth:`HintPipeline.loss` is its training loss, so ``mvg train --model
hint_pipeline --set "train.freeze=[network]"`` trains it too. Build one around a network
checkpoint with :func:`mvg.compose.pipeline_from_checkpoint`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mvg.fills import FILLS, fill_hints, reject_outliers
from mvg.models.base import MVSModel, check_batch
from mvg.models.common import box_area, box_sum
from mvg.models.networks import NETWORKS, wrap_network
from mvg.modulation import GuidanceConfig

#: The candidates the chooser picks from, in the order of its outputs.
CANDIDATES: tuple[str, ...] = ("network", "fill", "raw fill")
#: Relative error under which a candidate's depth counts as right (the ``err_rel_0.02`` metric).
RIGHT_WITHIN = 0.02
#: Windows (pixels, odd) of the local hint features.
WINDOWS: tuple[int, ...] = (15, 63, 255)
#: Names of the chooser's input features, in channel order (see :func:`choice_features`).
FEATURES: tuple[str, ...] = (
    "network_confidence",
    "network_vs_fill",
    "network_fill_gap",
    "image_network_fill_agree",
    "image_network_hint_agree",
    "image_density",
    *(f"density_{w}" for w in WINDOWS),
    *(f"network_hint_agree_{w}" for w in WINDOWS),
    *(f"hint_offset_{w}" for w in WINDOWS),
    *(f"hint_spread_{w}" for w in WINDOWS),
    "texture",
    "network_edge",
    "fill_edge",
    "has_hints",
    *(f"dropped_{w}" for w in WINDOWS[:-1]),
    "fill_vs_raw_fill",
)


def _gradient(x: torch.Tensor) -> torch.Tensor:
    """``|d/dx| + |d/dy|`` of ``x`` ``[B, 1, H, W]`` by central differences (replicated border)."""
    padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
    dx = padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]
    dy = padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]
    return 0.5 * (dx.abs() + dy.abs())


def _box_mean(x: torch.Tensor, window: int) -> torch.Tensor:
    return box_sum(x, window) / box_area(x.shape[-2], x.shape[-1], window, x)


def choice_features(
    image: torch.Tensor,
    hints: torch.Tensor,
    network_depth: torch.Tensor,
    network_confidence: torch.Tensor,
    fill_depth: torch.Tensor,
    raw_hints: torch.Tensor | None = None,
    raw_fill_depth: torch.Tensor | None = None,
) -> torch.Tensor:
    """The chooser's input, one channel per name of :data:`FEATURES`, each about 0-1 in scale.

    Args:
        image: ``[B, 3, H, W]`` reference image, 0-1.
        hints: ``[B, 1, H, W]`` cleaned hints (0 = none).
        network_depth, network_confidence: ``[B, H, W]`` the network's outputs.
        fill_depth: ``[B, H, W]`` the fill of ``hints`` (any positive value where a sample has none).
        raw_hints, raw_fill_depth: the hints before the clean-up ``[B, 1, H, W]`` and their fill
            ``[B, H, W]`` (None: the same as ``hints`` and ``fill_depth``, nothing was dropped).

    Returns:
        ``[B, len(FEATURES), H, W]`` in ``network_depth``'s dtype.
    """
    b, height, width = network_depth.shape
    dtype = network_depth.dtype
    for name, value, shape in (
        ("image", image, (b, 3, height, width)),
        ("hints", hints, (b, 1, height, width)),
        ("network_confidence", network_confidence, (b, height, width)),
        ("fill_depth", fill_depth, (b, height, width)),
        ("raw_hints", hints if raw_hints is None else raw_hints, (b, 1, height, width)),
        ("raw_fill_depth", fill_depth if raw_fill_depth is None else raw_fill_depth, (b, height, width)),
    ):
        if tuple(value.shape) != shape:
            raise ValueError(f"{name}: expected {list(shape)}, got {list(value.shape)}")
    tiny = torch.finfo(dtype).tiny
    valid = (hints > 0).to(dtype)
    count = valid.flatten(1).sum(1).view(b, 1, 1, 1)
    has = (count > 0).to(dtype)
    log_net = network_depth.clamp_min(tiny).log().unsqueeze(1)
    log_fill = fill_depth.clamp_min(tiny).log().unsqueeze(1)
    log_hint = torch.where(valid > 0, hints.to(dtype).clamp_min(tiny).log(), torch.zeros_like(log_net))
    # centred on the image's mean log hint, so the local spreads below do not cancel digits
    centred = (log_hint - (log_hint.flatten(1).sum(1) / count.flatten().clamp_min(1)).view(b, 1, 1, 1)) * valid
    gap = (log_net - log_fill) * has
    hint_gap = (log_hint - log_net) * valid
    agree = (hint_gap.abs() < RIGHT_WITHIN).to(dtype) * valid

    def image_mean(x: torch.Tensor, weight: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        return ((x * weight).flatten(1).sum(1).view(b, 1, 1, 1) / count.clamp_min(1)).expand(b, 1, height, width)

    ones = torch.ones_like(log_net)
    image_agree = image_mean(agree, ones, count)
    channels = [
        network_confidence.to(dtype).unsqueeze(1),
        (4.0 * gap).clamp(-1.0, 1.0),
        (gap.abs() / (5 * RIGHT_WITHIN)).clamp(max=1.0),
        image_mean((gap.abs() < RIGHT_WITHIN).to(dtype), ones, torch.full_like(count, height * width)) * has,
        image_agree,
        (1.0 + torch.log10(count / (height * width) + 1e-6) / 6.0).expand(b, 1, height, width) * has,
    ]
    dropped = torch.zeros_like(valid) if raw_hints is None else ((raw_hints > 0).to(dtype) - valid).clamp_min(0.0)
    # one box sum per window for every windowed quantity (channels are summed independently)
    windowed = torch.cat([valid, agree, hint_gap.clamp(-0.3, 0.3), centred, centred * centred, dropped], dim=1)
    densities, agreements, offsets, spreads, drops = [], [], [], [], []
    for window in WINDOWS:
        n, agreeing, offset, first, second, dropped_sum = box_sum(windowed, window).split(1, dim=1)
        area = box_area(height, width, window, valid)
        densities.append(torch.log1p(1000.0 * n / area) / 7.0)
        # Shrunk towards the image's own value where a window holds few hints.
        agreements.append((agreeing + image_agree) / (n + 1.0))
        offsets.append((3.0 * offset / (n + 1.0)).clamp(-1.0, 1.0))
        mean = first / n.clamp_min(1.0)
        spread = (second / n.clamp_min(1.0) - mean * mean).clamp_min(0.0).sqrt() * (n > 1).to(dtype)
        spreads.append((10.0 * spread).clamp(max=1.0))
        drops.append(torch.log1p(1000.0 * dropped_sum / area) / 7.0)
    gray = image.to(dtype).mean(1, keepdim=True)
    channels += densities + agreements + offsets + spreads
    channels += [
        (10.0 * _box_mean(_gradient(gray), 7)).clamp(max=1.0),
        (10.0 * _box_mean(_gradient(log_net), 5)).clamp(max=1.0),
        (10.0 * _box_mean(_gradient(log_fill), 5) * has).clamp(max=1.0),
        has.expand(b, 1, height, width),
    ]
    channels += drops[: len(WINDOWS) - 1]
    raw_fill = fill_depth if raw_fill_depth is None else raw_fill_depth
    channels.append((10.0 * (log_fill - raw_fill.clamp_min(tiny).log().unsqueeze(1)) * has).clamp(-1.0, 1.0))
    return torch.cat(channels, dim=1)


class Chooser(nn.Module):
    """Per-pixel MLP: ``[B, F, H, W]`` features -> ``[B, K, H, W]`` logits, one per candidate, of
    the probability that the candidate's depth is right (within :data:`RIGHT_WITHIN`).

    The features are standardised by the stored ``feature_mean``/``feature_std`` (set from the
    training pixels by :meth:`set_standardisation`)."""

    feature_mean: torch.Tensor
    feature_std: torch.Tensor

    def __init__(self, features: int, candidates: int, hidden: int) -> None:
        super().__init__()
        self.register_buffer("feature_mean", torch.zeros(features))
        self.register_buffer("feature_std", torch.ones(features))
        self.layers = nn.Sequential(
            nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, candidates)
        )

    def set_standardisation(self, rows: torch.Tensor) -> None:
        """Standardise features by the mean and spread of ``rows`` ``[N, F]`` (training pixels)."""
        with torch.no_grad():
            self.feature_mean.copy_(rows.mean(0))
            self.feature_std.copy_(rows.std(0).clamp_min(1e-3))

    def rows(self, rows: torch.Tensor) -> torch.Tensor:
        """``[N, F]`` feature rows -> ``[N, K]`` logits."""
        mean, std = self.feature_mean.to(rows.dtype), self.feature_std.to(rows.dtype)
        return self.layers((rows - mean) / std)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        b, f, h, w = features.shape
        logits = self.rows(features.permute(0, 2, 3, 1).reshape(-1, f))
        return logits.view(b, h, w, -1).permute(0, 3, 1, 2)


class HintPipeline(MVSModel):
    """Clean hints, match, fill, choose per pixel (see the module docs)."""

    name: ClassVar[str] = "hint_pipeline"
    num_stages: ClassVar[int] = 1

    @dataclasses.dataclass(frozen=True)
    class Config:
        """Attributes:
        network: the MVS network, a :meth:`MVSModel.config_dict` spec (guided or not).
        fill: the hints' dense fill, a name of :data:`mvg.fills.FILLS` that reads the image at
            most (``"bilateral"``: plane fits weighted by distance and colour similarity).
        reject_outliers: drop hints that disagree with their neighbours before the rest sees them.
        hidden: width of the chooser's two hidden layers.
        candidates: the candidates the output may take, a non-empty subset of :data:`CANDIDATES`
            (``("fill", "raw fill")``: the fills only, an ablation; ``("network",)``: the network only).
        """

        network: Mapping[str, Any] | None = None
        fill: str = "bilateral"
        reject_outliers: bool = True
        hidden: int = 32
        candidates: Sequence[str] = CANDIDATES

        def __post_init__(self) -> None:
            if not isinstance(self.network, Mapping) or not isinstance(self.network.get("name"), str):
                raise ValueError(
                    "network: expected a model spec (a mapping with 'name', 'guided', 'guidance', 'config'; "
                    f"mvg.compose.pipeline_from_checkpoint builds one), got {self.network!r}"
                )
            if self.network["name"] not in NETWORKS:
                raise ValueError(f"network: expected one of {sorted(NETWORKS)}, got {self.network['name']!r}")
            if self.fill not in FILLS or FILLS[self.fill].guide:
                usable = [name for name, fill in FILLS.items() if not fill.guide]
                raise ValueError(f"fill: expected one of {usable}, got {self.fill!r}")
            if isinstance(self.hidden, bool) or not isinstance(self.hidden, int) or not 1 <= self.hidden <= 1024:
                raise ValueError(f"hidden: expected 1..1024 units, got {self.hidden!r}")
            candidates = tuple(self.candidates)
            if not candidates or len(set(candidates)) != len(candidates) or set(candidates) - set(CANDIDATES):
                raise ValueError(f"candidates: expected a non-empty subset of {list(CANDIDATES)}, got {list(candidates)}")
            object.__setattr__(self, "network", dict(self.network))
            object.__setattr__(self, "candidates", [c for c in CANDIDATES if c in candidates])

    def __init__(self, config: Config, *, guided: bool = True, guidance: GuidanceConfig | None = None) -> None:
        super().__init__(config, guided=True)
        self.network = wrap_network(self, NETWORKS, guided)
        self.guidance = self.network.guidance or GuidanceConfig()
        self.chooser = Chooser(len(FEATURES), len(CANDIDATES), config.hidden)

    def clean_hints(self, hints: torch.Tensor) -> torch.Tensor:
        """``[B,1,H,W]`` hints with the outliers dropped (``reject_outliers``; else as they are)."""
        return reject_outliers(hints) if self.config.reject_outliers else hints

    def batch_hints(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """The batch's ``[B,1,H,W]`` hints, cleaned; zeros where it has none."""
        b, _, h, w = check_batch(batch)
        hints = self.hints(batch)
        if hints is None:
            return batch["images"].new_zeros(b, 1, h, w)
        return self.clean_hints(hints)

    def match(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """Step 2: the network's outputs on ``batch`` (a guided network gets the cleaned hints; an
        unguided one ignores them, so its outputs may be computed once and reused for every hint
        condition of the same views: :meth:`finish`)."""
        if self.network.guided:
            return dict(self.network({**batch, "hints": self.batch_hints(batch)}))
        return dict(self.network(batch))

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.base.MVSModel`; adds ``candidates [B,K,H,W]`` (each candidate's
        depth, in the order of :data:`CANDIDATES`), the same as ``network_depth``, ``fill`` and
        ``raw_fill`` ``[B,H,W]``, ``choice [B,H,W]`` (index into :data:`CANDIDATES`) and the
        chooser's ``logits [B,K,H,W]`` and ``has_hints [B]`` (bool: a sample with at least one
        cleaned hint)."""
        return self.finish(batch, self.match(batch))

    def finish(self, batch: Mapping[str, Any], matched: Mapping[str, Any]) -> dict[str, Any]:
        """Steps 1, 3 and 4 given the network's outputs ``matched`` (:meth:`match` of the same
        views): ``forward(batch) == finish(batch, match(batch))``."""
        b, _, height, width = check_batch(batch)
        outputs = dict(matched)
        net_depth, net_confidence = outputs["depth"], outputs["confidence"]
        if tuple(net_depth.shape) != (b, height, width):
            raise ValueError(f"matched['depth']: expected {[b, height, width]}, got {list(net_depth.shape)}")
        depths, features, has_hints = self.prepare(batch, net_depth, net_confidence)
        logits = self.chooser(features)
        allowed = torch.stack([self._allowed(c, has_hints) for c in CANDIDATES], dim=1).view(b, -1, 1, 1)
        if not bool(allowed.any(1).all()):  # fill only, and a sample without hints: nothing to output
            allowed = allowed | (torch.arange(len(CANDIDATES), device=allowed.device) == 0).view(1, -1, 1, 1)
        masked = logits.masked_fill(~allowed, -math.inf)
        best, choice = masked.max(1)
        depth = depths.gather(1, choice.unsqueeze(1)).squeeze(1)
        outputs.update(
            depth=depth,
            confidence=torch.sigmoid(best),
            network_depth=net_depth,
            fill=depths[:, 1],
            raw_fill=depths[:, 2],
            candidates=depths,
            choice=choice,
            logits=logits,
            has_hints=has_hints,
            stage_depths={**outputs.get("stage_depths", {}), "1": depth},
        )
        return outputs

    def prepare(
        self, batch: Mapping[str, Any], network_depth: torch.Tensor, network_confidence: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Steps 1 and 3 and the chooser's input, given the network's ``[B, H, W]`` outputs.

        Returns:
            ``(depths [B,K,H,W], features [B,F,H,W], has_hints [B] bool)``: the candidates' depths in
            the order of :data:`CANDIDATES` (a fill is the network's depth for a sample without
            hints; the raw fill is the fill for a sample whose clean-up dropped nothing).
        """
        b, _, height, width = check_batch(batch)
        dtype = network_depth.dtype
        image = batch["images"][:, 0].to(dtype)
        raw = self.hints(batch)
        raw = image.new_zeros(b, 1, height, width) if raw is None else raw.to(dtype)
        hints = self.clean_hints(raw).to(dtype)
        has_hints = (hints > 0).flatten(1).any(1)
        fill, raw_fill = self.fills(image, raw, hints, network_depth)
        features = choice_features(image, hints, network_depth, network_confidence, fill, raw, raw_fill)
        return torch.stack([network_depth, fill, raw_fill], dim=1), features, has_hints

    def fills(
        self, image: torch.Tensor, raw: torch.Tensor, hints: torch.Tensor, network_depth: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Step 3: ``(fill, raw fill)`` ``[B,H,W]`` of the cleaned ``hints`` and of the ``raw`` ones
        (``[B,1,H,W]``; ``image`` ``[B,3,H,W]``); the raw fill is computed only for the samples whose
        clean-up dropped a hint (else it is the fill), and both are ``network_depth`` for a sample
        without hints."""
        has_hints = (hints > 0).flatten(1).any(1)
        if not bool(has_hints.any()):
            return network_depth, network_depth
        fill = self._fill(image, hints, has_hints, network_depth)
        dropped = ((raw > 0) & ~(hints > 0)).flatten(1).any(1)
        raw_fill = self._fill(image, raw, has_hints & dropped, fill) if bool(dropped.any()) else fill
        return fill, raw_fill

    def _fill(self, image: torch.Tensor, hints: torch.Tensor, which: torch.Tensor, otherwise: torch.Tensor) -> torch.Tensor:
        """``[B,H,W]``: the fill of ``hints`` for the samples ``which`` ``[B]``, ``otherwise`` elsewhere."""
        filled, _ = fill_hints(self.config.fill, hints, images=image)
        return torch.where(which.view(-1, 1, 1), filled[:, 0].to(otherwise.dtype), otherwise)

    def _allowed(self, candidate: str, has_hints: torch.Tensor) -> torch.Tensor:
        """``[B]`` bool: whether ``candidate`` may be output for each sample."""
        if candidate not in self.config.candidates:
            return torch.zeros_like(has_hints)
        return torch.ones_like(has_hints) if candidate == "network" else has_hints

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """The chooser's loss: binary cross-entropy of each candidate's logit against whether its
        depth is right (within :data:`RIGHT_WITHIN` of the full-resolution GT), over valid GT (the
        fills' only where a sample has hints). Train it with the network frozen."""
        stages = batch.get("stages")
        if stages is None or "1" not in stages:
            raise KeyError("batch: missing key 'stages'['1'] (full-resolution ground truth, see docs/architecture.md)")
        gt, mask = stages["1"]["depth"], stages["1"]["mask"].bool()
        loss = chooser_loss(outputs["logits"], list(outputs["candidates"].unbind(1)), gt, mask, outputs["has_hints"])
        return loss, {"loss_choice": float(loss.detach()), "loss": float(loss.detach())}


def right_labels(candidates: Sequence[torch.Tensor], gt: torch.Tensor) -> torch.Tensor:
    """``[B, K, H, W]`` float: whether each candidate depth ``[B, H, W]`` is within
    :data:`RIGHT_WITHIN` of ``gt`` ``[B, H, W]`` (relative error)."""
    return torch.stack([((c - gt).abs() <= RIGHT_WITHIN * gt.abs()).to(gt.dtype) for c in candidates], dim=1)


def chooser_loss(
    logits: torch.Tensor, candidates: Sequence[torch.Tensor], gt: torch.Tensor, mask: torch.Tensor, has_hints: torch.Tensor
) -> torch.Tensor:
    """Mean binary cross-entropy of ``logits`` ``[B, K, H, W]`` against :func:`right_labels`, over
    the pixels of ``mask`` ``[B, H, W]``; the fills' terms (all but the first candidate's) only for
    the samples ``has_hints`` ``[B]``."""
    labels = right_labels(candidates, gt)
    weight = mask.unsqueeze(1).expand_as(labels).to(logits.dtype).clone()
    weight[:, 1:] *= has_hints.view(-1, 1, 1, 1).to(logits.dtype)
    terms = F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), reduction="none")
    return (terms * weight).sum() / weight.sum().clamp_min(1.0)


__all__ = [
    "CANDIDATES",
    "FEATURES",
    "RIGHT_WITHIN",
    "WINDOWS",
    "Chooser",
    "HintPipeline",
    "choice_features",
    "chooser_loss",
    "right_labels",
]
