"""A guided MVS network and the dense prior of its own hints, blended per pixel by a learned weight.

Dense exact hints make depth mostly a completion problem: on indoor RGB-D frames the hints' dense
prior (:func:`mvg.models.guidenet.hint_prior`, local plane fits) is already better than any MVS
network trained here, and an MVS network earns its place where the prior is weak: far from every
hint, across depth edges, when the hints are sparse or wrong. :class:`HintBlend` holds one trained
MVS network (``network``, guided or not) and a small head that sees the reference image, the two
depths, the network's confidence and the local hint density, and outputs per pixel

    log depth = w * log prior + (1 - w) * log mvs + r,    w = sigmoid(a),  r = residual_scale * tanh(b),

so it can take the prior where it is reliable, the network where it is not, and correct both a
little. A sample without hints gets the network's outputs untouched (``w = 0, r = 0``): with the
network's own no-hint behaviour, the blend is exactly that network then.

Build one around a trained checkpoint with :func:`blend_from_checkpoint` (``mvg blend`` on the
command line) and train the head with the network frozen: ``mvg train --model hint_blend --init
BLEND.pt --set "train.freeze=[network]" ...``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mvg.models.base import MVSModel, check_batch, wrapper_run_config
from mvg.models.common import masked_log_l1
from mvg.models.layers import ConvBnReLU
from mvg.modulation import GuidanceConfig

#: Windows (pixels) of the local hint-density features.
_DENSITY_WINDOWS = (15, 63)
#: Dilations of the head's 3x3 convolutions (receptive field 63 px).
_DILATIONS = (1, 2, 4, 8, 16)


def hint_density(valid: torch.Tensor, windows: tuple[int, ...] = _DENSITY_WINDOWS) -> torch.Tensor:
    """Local fraction of hint pixels in square windows, ``log1p(1000 x)`` (about 0-4.6).

    Args:
        valid: ``[B, 1, H, W]`` bool hint mask.

    Returns:
        ``[B, len(windows), H, W]`` in ``valid``'s device, float32.
    """
    mask = valid.float()
    maps = [F.avg_pool2d(mask, k, stride=1, padding=k // 2, count_include_pad=False) for k in windows]
    return torch.log1p(1000.0 * torch.cat(maps, dim=1))


class BlendHead(nn.Module):
    """``[B, C, H, W]`` features -> ``[B, 2, H, W]`` (blend logit, residual logit), full resolution."""

    def __init__(self, in_channels: int, width: int, blend_bias: float) -> None:
        super().__init__()
        layers: list[nn.Module] = [ConvBnReLU(in_channels, width)]
        layers += [ConvBnReLU(width, width, dilation=d) for d in _DILATIONS[1:]]
        self.body = nn.Sequential(*layers)
        self.out = nn.Conv2d(width, 2, 3, padding=1)
        nn.init.zeros_(self.out.weight)  # starts as the fixed blend w = sigmoid(blend_bias), r = 0
        with torch.no_grad():
            self.out.bias.copy_(torch.tensor([blend_bias, 0.0]))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(features))


class HintBlend(MVSModel):
    """A trained MVS network blended with its hints' prior (see the module docs)."""

    name: ClassVar[str] = "hint_blend"
    num_stages: ClassVar[int] = 1

    @dataclasses.dataclass(frozen=True)
    class Config:
        """Attributes:
        network: the MVS network, as a :meth:`MVSModel.config_dict` spec (guided or not).
        width: channels of the head.
        blend_bias: the head's initial blend logit (2: ``w = 0.88``, mostly the prior).
        residual_scale: bound of the log-depth residual ``r`` (0.1: about +-10 %).
        prior_sigma: the prior's window scale (``hint_prior``'s ``sigma_factor``).
        """

        network: Mapping[str, Any] | None = None
        width: int = 16
        blend_bias: float = 2.0
        residual_scale: float = 0.1
        prior_sigma: float = 0.4

        def __post_init__(self) -> None:
            if not isinstance(self.network, Mapping) or not isinstance(self.network.get("name"), str):
                raise ValueError(
                    "network: expected a model spec (a mapping with 'name', 'guided', 'guidance', 'config'; "
                    f"`mvg blend --network CKPT` builds one), got {self.network!r}"
                )
            if self.network["name"] in (HintBlend.name, "fallback"):
                raise ValueError(f"network: expected an MVS network, got {self.network['name']!r}")
            if self.width < 1:
                raise ValueError(f"width: expected >= 1, got {self.width}")
            if not self.residual_scale >= 0:
                raise ValueError(f"residual_scale: expected >= 0, got {self.residual_scale}")
            if not self.prior_sigma > 0:
                raise ValueError(f"prior_sigma: expected > 0, got {self.prior_sigma}")
            object.__setattr__(self, "network", dict(self.network))

    def __init__(self, config: Config, *, guided: bool = True, guidance: GuidanceConfig | None = None) -> None:
        from mvg.models import model_from_config

        if not guided:
            raise ValueError("hint_blend: is a guided model (build it with guided=True)")
        super().__init__(config, guided=True)
        self.network = model_from_config(config.network)
        self.config = dataclasses.replace(config, network=self.network.config_dict())
        self.guidance = self.network.guidance  # the hints' modulation is the network's own
        # image (3), log prior - log mvs, mvs confidence, hint mask, densities
        self.head = BlendHead(3 + 1 + 1 + 1 + len(_DENSITY_WINDOWS), config.width, config.blend_bias)

    def forward(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """See :class:`mvg.models.base.MVSModel`; adds ``prior [B,H,W]`` and ``blend [B,H,W]`` (w)."""
        from mvg.models.guidenet import hint_prior

        b, _, height, width = check_batch(batch)
        outputs = dict(self.network(batch))
        hints = self.hints(batch)
        if hints is None:
            return outputs
        prior, has_hints = hint_prior(hints, sigma_factor=self.config.prior_sigma)
        if not bool(has_hints.any()):
            return outputs
        mvs, confidence = outputs["depth"], outputs["confidence"]
        tiny = torch.finfo(mvs.dtype).tiny
        log_mvs = mvs.clamp_min(tiny).log()
        log_prior = torch.where(has_hints.view(b, 1, 1), prior[:, 0].clamp_min(tiny).log(), log_mvs)
        valid = hints > 0
        image = batch["images"][:, 0].to(mvs.dtype)
        features = torch.cat(
            [
                image - 0.5,
                (log_prior - log_mvs).clamp(-1.0, 1.0).unsqueeze(1),
                confidence.to(mvs.dtype).unsqueeze(1),
                valid.to(mvs.dtype),
                hint_density(valid).to(mvs.dtype),
            ],
            dim=1,
        )
        logits = self.head(features)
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
        assert tuple(depth.shape) == (b, height, width)
        return outputs

    def loss(self, outputs: Mapping[str, Any], batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """L1 on the log depth over valid full-resolution GT (train the head with the network frozen)."""
        stages = batch.get("stages")
        if stages is None or "1" not in stages:
            raise KeyError("batch: missing key 'stages'['1'] (full-resolution ground truth, see docs/architecture.md)")
        loss = masked_log_l1(outputs["depth"], stages["1"]["depth"], stages["1"]["mask"])
        value = float(loss.detach())
        return loss, {"loss_log_l1": value, "loss": value}


def blend_from_checkpoint(path: str | Path, **options: Any) -> tuple[HintBlend, dict[str, Any]]:
    """A :class:`HintBlend` around the network of checkpoint ``path`` (its weights loaded, the head
    fresh), and that checkpoint. ``options``: other :class:`HintBlend.Config` fields."""
    from mvg.checkpoint import load_checkpoint, restore_model

    ckpt = load_checkpoint(path)
    model = HintBlend(HintBlend.Config(network=ckpt["model"], **options))
    restore_model(model.network, ckpt, path=path)
    return model, ckpt


def blend_run_config(network_run: Mapping[str, Any] | None, model: HintBlend, out: str | Path) -> dict[str, Any] | None:
    """The training config of ``model`` (:func:`mvg.models.base.wrapper_run_config`): the network's
    run with the blend as the model and the network frozen."""
    return wrapper_run_config(network_run, model, out, freeze=["network"])


__all__ = ["BlendHead", "HintBlend", "blend_from_checkpoint", "blend_run_config", "hint_density"]
