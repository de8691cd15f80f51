"""GuideNet-style guided depth completion (Tang et al., "Learning Guided Convolutional Network for
Depth Completion", IEEE TIP 2020), the depth-completion baseline of the paper's Table 2.

It completes the batch's sparse ``hints`` (the same aggregated hints the guided MVS networks get)
from ONE RGB image, the reference view ``images[:, 0]``; the source views and cameras are ignored.

Two encoder-decoder branches, scaled down for CPU training (4 scales, ``channels`` per scale):

* the **image branch** encodes the RGB image to 1/``2^(n-1)`` and decodes it back to full
  resolution with additive skips; its decoder features at every scale are the *guidance*;
* the **depth branch** encodes ``[hints / depth_max, valid mask]``; at every scale its features
  ``x`` become ``x + GuidedConv(x, guidance)`` before the next downsampling, and a decoder with
  additive skips brings them back to full resolution;
* a head predicts a depth logit and a confidence logit:
  ``depth = depth_min + (depth_max - depth_min) sigmoid(logit)`` (inside ``[depth_min, depth_max]``
  by construction, with a gradient everywhere; clamped against rounding) and
  ``confidence = sigmoid(logit)``.

**Prior output** (opt-in, ``Config.output = "prior"``; the default ``"range"`` is the network
above, unchanged, so its runs and checkpoints reproduce). A 2 % error of a near depth is a tiny
fraction of ``[depth_min, depth_max]``, which the range sigmoid hardly resolves. With
``"prior"`` the network predicts a bounded relative residual over a dense fill of the hints:

* ``prior = plane_fill(hints)`` (:func:`mvg.fills.plane_fill`: Gaussian-weighted local plane fits,
  push-pull where no hint is near, computed without gradients in the input's dtype and device),
  clamped to ``[depth_min, depth_max]``;
* ``depth = prior exp(residual_scale tanh(logit))`` (a log-depth residual within
  ``+-residual_scale``), clamped to the depth range;
* the depth branch reads ``[hints / depth_max, valid mask, prior / depth_max]``;
* the depth half of the head starts at zero (weights and bias), so a new network outputs exactly
  the prior; the confidence half is initialised and trained as in ``"range"``;
* a sample without any hint (or an unguided model) has no prior: it keeps the range
  parametrisation, whose value at logit 0 (the zero-initialised start) is the mid-range depth
  ``(depth_min + depth_max) / 2``, which is also what the prior channel carries there.

Train it with ``depth_loss="log_l1"`` (L1 on the log depth): with the default smooth L1 (nearly L2
at metre-scale depths) the network drifts away from a prior that was already within 2 % at most
pixels (docs/RESULTS.md, Table 2).

**Guided convolution** (:class:`GuidedConv`, GuideNet's factorisation): the guidance features
predict, per pixel, one ``K x K`` kernel per channel (a spatially-variant depthwise convolution,
:func:`spatially_variant_depthwise_conv`), followed by a cross-channel ``1 x 1`` kernel predicted
per sample from the globally average-pooled guidance. GuideNet predicts the kernels from the
concatenation of image and depth features; here they come from the image features alone, so the
module is a pure image-to-depth guidance and an all-zero hint map gives an image-only prediction.

**Confidence** is trained to predict whether the pixel's depth error is within
``confidence_threshold (depth_max - depth_min)`` (binary cross-entropy against that indicator,
computed on the detached depth, so the confidence term never changes the depth), i.e. it is the
network's estimate of the probability of a "good" pixel, comparable in meaning to MVSNet's
photometric confidence (probability mass within a few hypotheses).

**Guidance.** ``guided=True`` feeds the batch's hints; ``guided=False`` feeds zeros (an image-only
network). The modulation settings of :class:`mvg.modulation.GuidanceConfig` (``k``, ``c``...) do not
apply to this network; it has a single guidable stage (index 1).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mvg.fills import PLANE, plane_fill
from mvg.models.base import MVSModel, check_batch
from mvg.models.common import masked_log_l1, stage_loss
from mvg.models.layers import ConvBnReLU
from mvg.modulation import GuidanceConfig

#: The depth parametrisations of :class:`GuideNet.Config` ``output``.
OUTPUTS: tuple[str, ...] = ("range", "prior")
#: The depth losses of :class:`GuideNet.Config` ``depth_loss``.
DEPTH_LOSSES: tuple[str, ...] = ("smooth_l1", "log_l1")


def spatially_variant_depthwise_conv(
    features: torch.Tensor, kernels: torch.Tensor, *, dilation: int = 1
) -> torch.Tensor:
    """A depthwise convolution whose ``K x K`` kernel differs at every pixel (zero padding, "same").

    ``out[b, c, y, x] = sum_{i, j} kernels[b, c, i K + j, y, x]
    * features[b, c, y + (i - K // 2) dilation, x + (j - K // 2) dilation]`` (cross-correlation
    order, as ``nn.Conv2d``; features outside the image are 0).

    Args:
        features: ``[B, C, H, W]``.
        kernels: ``[B, C, K*K, H, W]`` (``K`` odd), same dtype and device as ``features``.
        dilation: spacing of the kernel taps, in pixels.

    Returns:
        ``[B, C, H, W]``.
    """
    if features.dim() != 4:
        raise ValueError(f"features: expected [B, C, H, W], got {list(features.shape)}")
    b, c, h, w = features.shape
    if kernels.dim() != 5 or (kernels.shape[0], kernels.shape[1], kernels.shape[3], kernels.shape[4]) != (b, c, h, w):
        raise ValueError(f"kernels: expected [{b}, {c}, K*K, {h}, {w}], got {list(kernels.shape)}")
    taps = kernels.shape[2]
    size = math.isqrt(taps)
    if size * size != taps or size % 2 == 0:
        raise ValueError(f"kernels: expected K*K taps with K odd in dim 2, got {taps}")
    if kernels.dtype != features.dtype or kernels.device != features.device:
        raise TypeError(
            f"kernels: expected the dtype/device of features ({features.dtype}, {features.device}), "
            f"got ({kernels.dtype}, {kernels.device})"
        )
    if dilation < 1:
        raise ValueError(f"dilation: expected >= 1, got {dilation}")
    patches = F.unfold(features, size, dilation=dilation, padding=dilation * (size // 2))  # [B, C*K*K, H*W]
    return (patches.view(b, c, taps, h, w) * kernels).sum(dim=2)


class GuidedConv(nn.Module):
    """GuideNet's guided convolution: guidance-predicted depthwise KxK (per pixel) then 1x1 (per sample).

    Args:
        channels: channels ``C`` of the guided (depth) features, in and out.
        guide_channels: channels ``G`` of the guidance (image) features.
        kernel_size: ``K`` of the spatially-variant kernels (odd).

    Shapes: ``features [B, C, h, w]``, ``guide [B, G, h, w] -> [B, C, h, w]``.
    """

    def __init__(self, channels: int, guide_channels: int, kernel_size: int = 3) -> None:
        super().__init__()
        if channels < 1 or guide_channels < 1:
            raise ValueError(f"channels, guide_channels: expected >= 1, got {channels}, {guide_channels}")
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size: expected an odd size >= 1, got {kernel_size}")
        self.channels, self.guide_channels, self.kernel_size = channels, guide_channels, kernel_size
        self.kernel_net = nn.Sequential(
            ConvBnReLU(guide_channels, guide_channels),
            nn.Conv2d(guide_channels, channels * kernel_size**2, 1),
        )
        self.channel_net = nn.Linear(guide_channels, channels * channels)
        self.spatial_norm = nn.BatchNorm2d(channels)
        self.channel_norm = nn.BatchNorm2d(channels)

    def forward(self, features: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:  # noqa: D102
        if features.dim() != 4 or features.shape[1] != self.channels:
            raise ValueError(f"features: expected [B, {self.channels}, h, w], got {list(features.shape)}")
        b, c, h, w = features.shape
        if tuple(guide.shape) != (b, self.guide_channels, h, w):
            raise ValueError(f"guide: expected [{b}, {self.guide_channels}, {h}, {w}], got {list(guide.shape)}")
        kernels = self.kernel_net(guide).unflatten(1, (c, self.kernel_size**2))  # [B, C, K*K, h, w]
        x = F.relu(self.spatial_norm(spatially_variant_depthwise_conv(features, kernels)))
        mixing = self.channel_net(guide.mean(dim=(2, 3))).view(b, c, c)  # [B, C_out, C_in]
        return F.relu(self.channel_norm(torch.einsum("boc,bchw->bohw", mixing, x)))


class _Decoder(nn.Module):
    """U-Net decoder with additive skips: per scale, a transposed conv (x2) + skip, then a conv.

    Args:
        channels: channels per scale, full resolution first; scale ``s`` is at ``1/2^s``.

    Shapes: ``skips [[B, channels[s], H/2^s, W/2^s] for s] ->`` the decoded maps, same shapes
    (the coarsest one is ``skips[-1]`` itself).
    """

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        self.up = nn.ModuleList(
            ConvBnReLU(channels[s + 1], channels[s], stride=2, transpose=True) for s in range(len(channels) - 1)
        )
        self.fuse = nn.ModuleList(ConvBnReLU(channels[s], channels[s]) for s in range(len(channels) - 1))

    def forward(self, skips: list[torch.Tensor]) -> list[torch.Tensor]:  # noqa: D102
        x = skips[-1]
        decoded = [x]
        for s in reversed(range(len(self.up))):
            x = self.fuse[s](self.up[s](x) + skips[s])
            decoded.append(x)
        return decoded[::-1]


class ImageBranch(nn.Module):
    """The RGB encoder-decoder whose decoder features guide the depth branch.

    Args:
        channels: channels per scale, full resolution first; two convs per encoder scale
            (the first one strided below full resolution).

    Shapes: ``[B, 3, H, W] -> [[B, channels[s], H/2^s, W/2^s] for s]`` (decoder features).
    """

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        self.encoder = nn.ModuleList(
            nn.Sequential(
                ConvBnReLU(3 if s == 0 else channels[s - 1], ch, stride=1 if s == 0 else 2), ConvBnReLU(ch, ch)
            )
            for s, ch in enumerate(channels)
        )
        self.decoder = _Decoder(channels)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:  # noqa: D102
        skips = []
        x = image
        for block in self.encoder:
            x = block(x)
            skips.append(x)
        return self.decoder(skips)


class GuidedDepthBranch(nn.Module):
    """The depth encoder-decoder, guided at every encoder scale by the image decoder's features.

    Args:
        channels: channels per scale (as the image branch's).
        kernel_size: ``K`` of the guided convolutions.
        in_channels: channels ``I`` of the sparse input (2: normalised depth, validity; 3 with the
            normalised prior).

    Shapes: ``sparse [B, I, H, W]``, ``guides [[B, channels[s], H/2^s, W/2^s] for s] ->
    [B, channels[0], H, W]``.
    """

    def __init__(self, channels: tuple[int, ...], kernel_size: int = 3, in_channels: int = 2) -> None:
        super().__init__()
        self.encoder = nn.ModuleList(
            ConvBnReLU(in_channels if s == 0 else channels[s - 1], ch, stride=1 if s == 0 else 2)
            for s, ch in enumerate(channels)
        )
        self.guided = nn.ModuleList(GuidedConv(ch, ch, kernel_size) for ch in channels)
        self.decoder = _Decoder(channels)

    def forward(self, sparse: torch.Tensor, guides: list[torch.Tensor]) -> torch.Tensor:  # noqa: D102
        if len(guides) != len(self.encoder):
            raise ValueError(f"guides: expected {len(self.encoder)} feature maps (one per scale), got {len(guides)}")
        skips = []
        x = sparse
        for down, guided, guide in zip(self.encoder, self.guided, guides):
            x = down(x)
            x = x + guided(x, guide)
            skips.append(x)
        return self.decoder(skips)[0]


class GuideNet(MVSModel):
    """Guided depth completion from the reference image and the hints (see the module docstring)."""

    name: ClassVar[str] = "guidenet"
    num_stages: ClassVar[int] = 1

    @dataclass(frozen=True)
    class Config:
        """Architecture and loss.

        Attributes:
            channels: channels per scale, full resolution first (4 scales: H and W must be
                multiples of 8). The default gives 878,610 parameters.
            kernel_size: ``K`` of the spatially-variant depthwise kernels.
            confidence_threshold: a pixel counts as correct for the confidence target when its
                depth error is below this fraction of ``depth_max - depth_min``.
            confidence_weight: weight of the confidence's binary cross-entropy in the loss.
            output: the depth parametrisation: ``"range"`` (the default, a sigmoid over
                ``[depth_min, depth_max]``) or ``"prior"`` (a bounded relative residual over the
                hints' dense :func:`mvg.fills.plane_fill`, which is also fed to the depth branch; see the
                module docstring).
            residual_scale: ``s`` of ``"prior"``: the depth is ``prior exp(s tanh(logit))``, within
                a factor ``exp(+-s)`` of the prior.
            prior_sigma: ``sigma_factor`` of :func:`mvg.fills.plane_fill` (``"prior"`` only).
            depth_loss: ``"smooth_l1"`` (the default: smooth L1 on the depth, in scene units) or
                ``"log_l1"`` (L1 on the log depth: a relative error, whose gradient does not fade
                for the small errors that decide the relative-threshold metrics).
        """

        channels: tuple[int, ...] = (16, 32, 48, 64)
        kernel_size: int = 3
        confidence_threshold: float = 0.02
        confidence_weight: float = 0.1
        output: str = "range"
        residual_scale: float = 0.5
        prior_sigma: float = PLANE.sigma_factor
        depth_loss: str = "smooth_l1"

        def __post_init__(self) -> None:
            channels = tuple(int(c) for c in self.channels)
            if not channels or any(c < 1 for c in channels):
                raise ValueError(f"channels: expected a non-empty list of positive counts, got {self.channels!r}")
            object.__setattr__(self, "channels", channels)
            if self.kernel_size < 1 or self.kernel_size % 2 == 0:
                raise ValueError(f"kernel_size: expected an odd size >= 1, got {self.kernel_size}")
            if not (0.0 < self.confidence_threshold < 1.0):
                raise ValueError(
                    f"confidence_threshold: expected a fraction in (0, 1), got {self.confidence_threshold}"
                )
            if not (self.confidence_weight >= 0.0):
                raise ValueError(f"confidence_weight: expected >= 0, got {self.confidence_weight}")
            if self.output not in OUTPUTS:
                raise ValueError(f"output: expected one of {list(OUTPUTS)}, got {self.output!r}")
            if not (self.residual_scale > 0.0):
                raise ValueError(f"residual_scale: expected > 0, got {self.residual_scale}")
            if not (self.prior_sigma > 0.0):
                raise ValueError(f"prior_sigma: expected > 0, got {self.prior_sigma}")
            if self.depth_loss not in DEPTH_LOSSES:
                raise ValueError(f"depth_loss: expected one of {list(DEPTH_LOSSES)}, got {self.depth_loss!r}")

    def __init__(self, config: Config, *, guided: bool = False, guidance: GuidanceConfig | None = None) -> None:
        super().__init__(config, guided=guided, guidance=guidance)
        channels = config.channels
        self.multiple_of = 2 ** (len(channels) - 1)
        self.image_branch = ImageBranch(channels)
        prior = config.output == "prior"
        self.depth_branch = GuidedDepthBranch(channels, config.kernel_size, in_channels=3 if prior else 2)
        self.head = nn.Conv2d(channels[0], 2, 3, padding=1)  # depth logit, confidence logit
        assert self.head.bias is not None  # built with a bias
        if prior:  # the depth logit starts at 0 everywhere: the output starts as the prior
            with torch.no_grad():
                self.head.weight[0].zero_()
                self.head.bias[0].zero_()

    def _hint_map(self, batch: Mapping[str, Any], like: torch.Tensor) -> torch.Tensor:
        """``[B, 1, H, W]``: the usable hints (0 where none; all 0 when the model is not guided or
        the batch has no hints). ``like``: ``[B, 3, H, W]``."""
        hints = self.hints(batch)
        return like.new_zeros((like.shape[0], 1, *like.shape[2:])) if hints is None else hints

    def prior(self, batch: Mapping[str, Any], like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(prior [B, H, W], has_hints [B] bool)``: :func:`mvg.fills.plane_fill` of the batch's hints,
        clamped to ``[depth_min, depth_max]``; ``(depth_min + depth_max) / 2`` (the range
        parametrisation's value at logit 0) in a sample without hints. ``like``: ``[B, 3, H, W]``."""
        prior, has_hints = plane_fill(self._hint_map(batch, like), sigma_factor=self.config.prior_sigma)
        depth_min = batch["depth_min"].to(like)[:, None, None]
        depth_max = batch["depth_max"].to(like)[:, None, None]
        mid = depth_min + (depth_max - depth_min) * 0.5
        prior = torch.minimum(torch.maximum(prior[:, 0], depth_min), depth_max)
        return torch.where(has_hints[:, None, None], prior, mid), has_hints

    def sparse_input(
        self, batch: Mapping[str, Any], like: torch.Tensor, prior: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``[B, 2, H, W]``: hints divided by ``depth_max`` (0 where none) and their validity mask;
        zeros when the model is not guided or the batch has no hints; with ``prior [B, H, W]``,
        ``[B, 3, H, W]``, the prior divided by ``depth_max`` appended. ``like``: ``[B, 3, H, W]``."""
        hints = self._hint_map(batch, like)
        depth_max = batch["depth_max"].to(like)[:, None, None, None]
        valid = (hints > 0).to(like)
        channels = [hints / depth_max, valid]
        if prior is not None:
            channels.append(prior[:, None] / depth_max)
        return torch.cat(channels, dim=1)

    def _depth(
        self,
        logit: torch.Tensor,
        depth_min: torch.Tensor,
        depth_max: torch.Tensor,
        prior: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> torch.Tensor:
        """``[B, H, W]`` depth from the ``[B, H, W]`` depth logit: ``depth_min + (depth_max -
        depth_min) sigmoid(logit)``, or with ``prior`` (``(prior [B, H, W], has_hints [B])``)
        ``prior exp(s tanh(logit))`` in the samples with hints; clamped to the depth range."""
        depth = depth_min + (depth_max - depth_min) * torch.sigmoid(logit)
        if prior is not None:
            dense, has_hints = prior
            residual = dense * torch.exp(self.config.residual_scale * torch.tanh(logit))
            depth = torch.where(has_hints[:, None, None], residual, depth)
        return torch.minimum(torch.maximum(depth, depth_min), depth_max)

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.base.MVSModel`; ``stage_depths`` has the one key ``"1"``."""
        check_batch(batch, multiple_of=self.multiple_of)
        image = batch["images"][:, 0]
        depth_min = batch["depth_min"].to(image)[:, None, None]
        depth_max = batch["depth_max"].to(image)[:, None, None]
        # Negated comparisons, so that NaN is refused too.
        if bool((~(depth_max > depth_min)).any()) or bool((~(depth_min >= 0)).any()):
            raise ValueError("batch['depth_min'], batch['depth_max']: expected 0 <= depth_min < depth_max per sample")
        prior = self.prior(batch, image) if self.config.output == "prior" else None
        guides = self.image_branch(image)
        features = self.depth_branch(self.sparse_input(batch, image, None if prior is None else prior[0]), guides)
        logits = self.head(features)
        depth = self._depth(logits[:, 0], depth_min, depth_max, prior)
        confidence = torch.sigmoid(logits[:, 1])
        out = {
            "depth": depth,
            "confidence": confidence,
            "confidence_logit": logits[:, 1],
            "stage_depths": {"1": depth},
        }
        if prior is not None:
            out["prior"] = prior[0]
        return out

    def depth_loss(
        self, outputs: Mapping[str, Any], batch: Mapping[str, Any]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """``(loss, logs)`` of the depth alone: smooth L1 (:func:`mvg.models.common.stage_loss`) or,
        with ``depth_loss="log_l1"``, the mean ``|log depth - log gt|`` over valid full-resolution GT
        (0 with a gradient path when none is valid); the same log keys either way."""
        if self.config.depth_loss == "smooth_l1":
            return stage_loss(outputs["stage_depths"], batch["stages"], {"1": 1.0})
        depth = outputs["stage_depths"]["1"]
        loss = masked_log_l1(depth, batch["stages"]["1"]["depth"], batch["stages"]["1"]["mask"])
        value = float(loss.detach())
        return loss, {"loss_stage1": value, "loss": value}

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """:meth:`depth_loss` on valid full-resolution GT, plus ``confidence_weight`` times the
        confidence's binary cross-entropy against ``|depth - gt| < confidence_threshold (depth_max -
        depth_min)`` (on valid GT; the depth is detached there)."""
        depth_loss, logs = self.depth_loss(outputs, batch)
        if self.config.confidence_weight == 0:
            return depth_loss, logs
        depth = outputs["depth"].detach()
        target = batch["stages"]["1"]["depth"].to(depth)
        mask = batch["stages"]["1"]["mask"].to(depth.device).bool()
        depth_range = (batch["depth_max"] - batch["depth_min"]).to(depth)[:, None, None]
        tolerance = self.config.confidence_threshold * depth_range
        correct = ((depth - target).abs() < tolerance).to(depth)
        logit = outputs["confidence_logit"].to(depth.dtype)  # float16 under autocast; depth is float32
        if bool(mask.any()):
            bce = F.binary_cross_entropy_with_logits(logit[mask], correct[mask])
        else:
            bce = logit.sum() * 0.0
        total = depth_loss + self.config.confidence_weight * bce
        logs["loss_depth"] = logs["loss"]
        logs["loss_confidence"] = float(bce.detach())
        logs["loss"] = float(total.detach())
        return total, logs


__all__ = [
    "DEPTH_LOSSES",
    "OUTPUTS",
    "GuideNet",
    "GuidedConv",
    "GuidedDepthBranch",
    "ImageBranch",
    "spatially_variant_depthwise_conv",
]
