"""A guided MVS network and the dense prior of its own hints, blended per pixel by a learned head.

Dense exact hints make depth mostly a completion problem: on indoor RGB-D frames the hints' dense
prior (:func:`mvg.fills.plane_fill`, local plane fits) is already better than any MVS
network trained here, and an MVS network earns its place where the prior is weak: far from every
hint, across depth edges, when the hints are sparse or wrong. :class:`HintBlend` holds one trained
MVS network (``network``, guided or not) and does, per sample:

1. drops the hints that disagree with their neighbours (:func:`mvg.hints.reject_outlier_hints`,
   ``reject_outliers``): sensor outliers would otherwise spread through both the prior and the
   network's modulation;
2. runs the network on the cleaned hints and computes their prior (``prior``: local plane fits;
   ``bilateral``, plane fits weighted by colour similarity in the reference image; or
   ``bilateral_mvs``, weighted also by similarity in the network's depth, which the recommended
   model uses: there the network tells the prior where depth edges are);
3. a small U-Net head sees the reference image, the two depths, the network's confidence, the hint
   mask with its local densities, the dropped hints, and the prior's bend away from a smooth fill,
   and outputs per pixel

       log depth = w * log prior + (1 - w) * log mvs + r,    w = sigmoid(a),  r = residual_scale * tanh(b),

   so it can take the prior where it is reliable, the network where it is not, and correct both
   (at depth edges, between scan lines, where the hints are sparse). The untrained head is the prior
   (``blend_bias`` 6: ``w = 0.998``, ``r = 0``).

A sample without hints gets the network's outputs untouched (``w = 0, r = 0``): with the network's
own no-hint behaviour, the blend is exactly that network then.

Build one around a trained checkpoint with :func:`mvg.compose.blend_from_checkpoint` (``mvg blend``
on the command line) and train the head with the network frozen: ``mvg train --model hint_blend
--init BLEND.pt --set "train.freeze=[network]" ...``, or faster on cached network outputs
(``experiments/recommended.py``, through :meth:`HintBlend.blend`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mvg.fills import PLANE, fill_hints, push_pull_fill, reject_outliers
from mvg.models.base import MVSModel, check_batch
from mvg.models.common import box_area, box_sum, masked_log_l1
from mvg.models.fallback import HintFallback
from mvg.models.layers import ConvBnReLU
from mvg.models.networks import NETWORKS, wrap_network
from mvg.modulation import GuidanceConfig

#: The fills of :data:`mvg.fills.FILLS` that :attr:`HintBlend.Config.prior` takes.
BLEND_FILLS: tuple[str, ...] = ("plane", "bilateral", "bilateral_mvs")
#: What :class:`HintBlend` may wrap: a network, or a fallback of two.
_INNER: dict[str, type[MVSModel]] = {**NETWORKS, HintFallback.name: HintFallback}

#: Windows (pixels) of the local hint-density features.
_DENSITY_WINDOWS = (15, 63)
#: Number of input feature channels of the head (see :meth:`HintBlend.features`).
_FEATURES = 3 + 5 + len(_DENSITY_WINDOWS)


def hint_density(valid: torch.Tensor, windows: tuple[int, ...] = _DENSITY_WINDOWS) -> torch.Tensor:
    """Local fraction of hint pixels in square windows, ``log1p(1000 x)`` (about 0-4.6).

    Args:
        valid: ``[B, 1, H, W]`` bool hint mask.

    Returns:
        ``[B, len(windows), H, W]`` in ``valid``'s device, float32.
    """
    maps = [window_fraction(valid, k) for k in windows]
    return torch.log1p(1000.0 * torch.cat(maps, dim=1))


def window_fraction(valid: torch.Tensor, window: int) -> torch.Tensor:
    """Fraction of ``True`` pixels of ``valid [B,1,H,W]`` in the ``window x window`` box around each
    pixel (clipped to the image), float32: ``avg_pool2d(valid, window, stride=1, padding=window // 2,
    count_include_pad=False)`` to the bit, from integer prefix sums (count and size are exact
    integers, so one correctly rounded division), in O(1) per pixel instead of O(window^2)."""
    sums = box_sum(valid.to(torch.int32), window)
    return sums.float() / box_area(valid.shape[-2], valid.shape[-1], window, sums).float()


class BlendHead(nn.Module):
    """``[B, C, H, W]`` features -> ``[B, 2, H, W]`` (blend logit, residual logit), full resolution.

    A small U-Net: ``levels`` stride-2 encoder steps (channels ``width * (1, 2, 3, 4, 4, ...)``,
    two conv-GroupNorm-ReLU blocks each; GroupNorm, so a sample's output does not depend on the
    batch), bilinear upsampling with skip connections back to full resolution, and a zero-initialised
    output convolution whose bias is ``(blend_bias, 0)``. Any input size (no stride multiple needed).
    """

    def __init__(self, in_channels: int, width: int, blend_bias: float, levels: int = 4) -> None:
        super().__init__()
        channels = [width * min(i + 1, 4) if i else width for i in range(levels + 1)]

        def block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
            return nn.Sequential(
                ConvBnReLU(c_in, c_out, stride=stride, norm="group", groups=4),
                ConvBnReLU(c_out, c_out, norm="group", groups=4),
            )

        self.down = nn.ModuleList(
            [block(in_channels, channels[0])] + [block(channels[i - 1], channels[i], 2) for i in range(1, levels + 1)]
        )
        self.up = nn.ModuleList([block(channels[i + 1] + channels[i], channels[i]) for i in range(levels)])
        self.out = nn.Conv2d(width, 2, 3, padding=1)
        nn.init.zeros_(self.out.weight)  # starts as the fixed blend w = sigmoid(blend_bias), r = 0
        assert self.out.bias is not None  # built with a bias
        with torch.no_grad():
            self.out.bias.copy_(torch.tensor([blend_bias, 0.0]))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        skips = []
        x = features
        for down in self.down:
            x = down(x)
            skips.append(x)
        x = skips.pop()
        for up in reversed(self.up):
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = up(torch.cat([x, skip], dim=1))
        return self.out(x)


class HintBlend(MVSModel):
    """A trained MVS network blended with its hints' prior (see the module docs)."""

    name: ClassVar[str] = "hint_blend"
    num_stages: ClassVar[int] = 1

    @dataclasses.dataclass(frozen=True)
    class Config:
        """Attributes:
        network: the MVS network, as a :meth:`MVSModel.config_dict` spec (guided or not), or a
            :class:`mvg.models.fallback.HintFallback` (a guided network, and an unguided one for the
            samples without hints).
        width: base channels of the head's U-Net.
        levels: stride-2 levels of the head's U-Net (receptive field about ``2**levels * 10`` px).
        blend_bias: the head's initial blend logit (6: ``w = 0.998``, the prior).
        residual_scale: bound of the log-depth residual ``r`` (0.2: about +-20 %).
        prior: the hints' dense prior, a fill of :data:`mvg.fills.FILLS`: ``"plane"``, local plane
            fits (:func:`mvg.fills.plane_fill`), or ``"bilateral"``, plane fits to each pixel's
            nearest hints weighted by distance and colour similarity in the reference image
            (:func:`mvg.fills.bilateral_batch_fill`: sharper across colour edges when hints are
            sparse; CPU), or ``"bilateral_mvs"``, the same also weighted by how close the MVS
            network's depth at the hint is to its depth at the pixel (relative changes only, so a
            network wrong in scale still shows where a foreground ends;
            :data:`mvg.fills.BILATERAL_MVS`).
        prior_sigma: the ``"plane"`` prior's window scale (``plane_fill``'s ``sigma_factor``).
        reject_outliers: drop hints that disagree with their neighbours
            (:func:`mvg.fills.reject_outliers`) before the network and the prior see them.
        loss_scale: the training loss (:func:`mvg.models.common.masked_log_l1`): 0, L1 on log
            depth; > 0, its robust form at that relative scale (0.02: a smooth count of the
            pixels ``err_rel_0.02`` counts).
        """

        network: Mapping[str, Any] | None = None
        width: int = 16
        levels: int = 4
        blend_bias: float = 6.0
        residual_scale: float = 0.2
        prior: str = "plane"
        prior_sigma: float = PLANE.sigma_factor
        reject_outliers: bool = True
        loss_scale: float = 0.02

        def __post_init__(self) -> None:
            if not isinstance(self.network, Mapping) or not isinstance(self.network.get("name"), str):
                raise ValueError(
                    "network: expected a model spec (a mapping with 'name', 'guided', 'guidance', 'config'; "
                    f"`mvg blend --network CKPT` builds one), got {self.network!r}"
                )
            if self.network["name"] == HintBlend.name:
                raise ValueError(f"network: expected an MVS network or a fallback, got {self.network['name']!r}")
            if self.width < 4 or self.width % 4:
                raise ValueError(f"width: expected a multiple of 4 (GroupNorm groups), got {self.width}")
            if not 1 <= self.levels <= 8:
                raise ValueError(f"levels: expected 1..8, got {self.levels}")
            if not self.residual_scale >= 0:
                raise ValueError(f"residual_scale: expected >= 0, got {self.residual_scale}")
            if self.prior not in BLEND_FILLS:
                raise ValueError(f"prior: expected one of {list(BLEND_FILLS)}, got {self.prior!r}")
            if not self.prior_sigma > 0:
                raise ValueError(f"prior_sigma: expected > 0, got {self.prior_sigma}")
            if not self.loss_scale >= 0:
                raise ValueError(f"loss_scale: expected >= 0, got {self.loss_scale}")
            object.__setattr__(self, "network", dict(self.network))

    def __init__(self, config: Config, *, guided: bool = True, guidance: GuidanceConfig | None = None) -> None:
        super().__init__(config, guided=True)
        self.network = wrap_network(self, _INNER, guided)
        self.guidance = self.network.guidance  # the hints' modulation is the network's own
        self.head = BlendHead(_FEATURES, config.width, config.blend_bias, config.levels)

    def clean_hints(self, hints: torch.Tensor) -> torch.Tensor:
        """``[B,1,H,W]`` hints with the outliers dropped (``reject_outliers``; else as they are)."""
        if not self.config.reject_outliers:
            return hints
        return reject_outliers(hints)

    @staticmethod
    def features(
        image: torch.Tensor, log_prior: torch.Tensor, log_mvs: torch.Tensor, confidence: torch.Tensor,
        hints: torch.Tensor, raw_hints: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        """The head's input ``[B, _FEATURES, H, W]``: the reference image ``[B,3,H,W]`` (0-1), the log
        prior and log MVS depth ``[B,H,W]`` (as their clamped difference), the MVS confidence
        ``[B,H,W]``, the (cleaned) hint mask and its local densities, the hints dropped as outliers
        (``raw_hints`` ``[B,1,H,W]`` against ``hints``), and the prior's offset from its hints'
        zeroth-order push-pull fill (where it bends away from the smooth fill: edges, slopes)."""
        valid = hints > 0
        dtype = log_mvs.dtype
        tiny = torch.finfo(dtype).tiny
        smooth = push_pull_fill(hints, valid)[:, 0].clamp_min(tiny).log()
        return torch.cat(
            [
                image - 0.5,
                (log_prior - log_mvs).clamp(-1.0, 1.0).unsqueeze(1),
                confidence.to(dtype).unsqueeze(1),
                valid.to(dtype),
                ((raw_hints > 0) & ~valid).to(dtype),
                (log_prior - smooth).clamp(-1.0, 1.0).unsqueeze(1),
                hint_density(valid).to(dtype),
            ],
            dim=1,
        )

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.base.MVSModel`; adds ``prior [B,H,W]`` and ``blend [B,H,W]`` (w)."""
        check_batch(batch)
        raw_hints = self.hints(batch)
        if raw_hints is None:
            return dict(self.network(batch))
        hints = self.clean_hints(raw_hints)
        outputs = self.network({**batch, "hints": hints})
        return self.blend(batch["images"][:, 0], raw_hints, hints, outputs)

    def blend(
        self, image: torch.Tensor, raw_hints: torch.Tensor, hints: torch.Tensor, outputs: Mapping[str, Any]
    ) -> dict[str, Any]:
        """The head's step of :meth:`forward`, given the network's ``outputs`` on the cleaned hints.

        Args:
            image: ``[B,3,H,W]`` reference image (0-1).
            raw_hints: ``[B,1,H,W]`` the batch's hints; ``hints``: the same after :meth:`clean_hints`.
            outputs: the network's outputs (``depth``, ``confidence`` ``[B,H,W]``...).

        Returns:
            ``outputs`` with ``depth``/``confidence``/``stage_depths["1"]`` blended and ``prior``,
            ``blend`` added; a sample without hints keeps the network's outputs.
        """
        outputs = dict(outputs)
        mvs, confidence = outputs["depth"], outputs["confidence"]
        b, height, width = mvs.shape
        for name, value, channels in (("image", image, 3), ("raw_hints", raw_hints, 1), ("hints", hints, 1)):
            if tuple(value.shape) != (b, channels, height, width):
                raise ValueError(f"{name}: expected {[b, channels, height, width]}, got {list(value.shape)}")
        prior, has_hints = self.fill(image, hints, mvs)
        if not bool(has_hints.any()):
            return outputs
        tiny = torch.finfo(mvs.dtype).tiny
        log_mvs = mvs.clamp_min(tiny).log()
        log_prior = torch.where(has_hints.view(b, 1, 1), prior[:, 0].clamp_min(tiny).log(), log_mvs)
        logits = self.head(self.features(image.to(mvs.dtype), log_prior, log_mvs, confidence, hints, raw_hints))
        weight = torch.sigmoid(logits[:, 0]) * has_hints.view(b, 1, 1).to(mvs.dtype)
        residual = self.config.residual_scale * torch.tanh(logits[:, 1]) * has_hints.view(b, 1, 1).to(mvs.dtype)
        depth = torch.exp(weight * log_prior + (1.0 - weight) * log_mvs + residual)
        depth = torch.where(has_hints.view(b, 1, 1), depth, mvs)  # exactly the network without hints
        outputs.update(
            depth=depth,
            confidence=torch.where(has_hints.view(b, 1, 1), weight + (1.0 - weight) * confidence, confidence),
            prior=prior[:, 0],
            blend=weight,
            stage_depths={**outputs.get("stage_depths", {}), "1": depth},
        )
        return outputs

    def fill(
        self, image: torch.Tensor, hints: torch.Tensor, mvs: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The hints' dense fill (the fill ``prior`` of :data:`mvg.fills.FILLS`): ``image``
        ``[B,3,H,W]`` (0-1), ``hints`` ``[B,1,H,W]``, the network's depth ``mvs`` ``[B,H,W]`` (needed
        by ``"bilateral_mvs"``) -> ``(fill [B,1,H,W], has_hints [B] bool)``."""
        if self.config.prior == "bilateral_mvs" and mvs is None:
            raise ValueError("mvs: the 'bilateral_mvs' prior needs the network's [B, H, W] depth")
        settings = {"sigma_factor": self.config.prior_sigma} if self.config.prior == "plane" else {}
        return fill_hints(self.config.prior, hints, images=image, guide=mvs, **settings)

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """:meth:`depth_loss` over valid full-resolution GT (train the head with the network frozen)."""
        stages = batch.get("stages")
        if stages is None or "1" not in stages:
            raise KeyError("batch: missing key 'stages'['1'] (full-resolution ground truth, see docs/architecture.md)")
        loss = self.depth_loss(outputs["depth"], stages["1"]["depth"], stages["1"]["mask"])
        value = float(loss.detach())
        return loss, {"loss_log_l1" if self.config.loss_scale == 0 else "loss_log_robust": value, "loss": value}

    def depth_loss(self, depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The training loss of ``depth`` ``[B,H,W]`` against ``gt`` where ``mask`` (``loss_scale``)."""
        return masked_log_l1(depth, gt, mask, scale=self.config.loss_scale)


__all__ = ["BLEND_FILLS", "BlendHead", "HintBlend", "hint_density", "window_fraction"]
