"""CasMVSNet checkpoints of alibaba/cascade-stereo (``CasMVSNet/``, Gu et al., CVPR 2020).

Upstream's ``train.py`` saves ``{"epoch", "model": CascadeMVSNet.state_dict(), "optimizer"}``
(the published ``casmvsnet.ckpt`` is one). The network maps onto mvg's ``cas_mvsnet``:

============================================  =============================================
upstream (``CascadeMVSNet``)                  mvg (``CasMVSNet``)
============================================  =============================================
``feature.conv0`` / ``conv1`` / ``conv2``     ``feature.enc1`` / ``enc2`` / ``enc4``
``feature.out1`` / ``out2`` / ``out3``        ``feature.out4`` / ``out2`` / ``out1``
``feature.inner1`` / ``inner2``               ``feature.lateral2`` / ``lateral1``
``cost_regularization.{s}.conv0``             ``regularizers.{s}.conv0``
``...conv1``, ``conv2`` / ``conv3``,          ``...down1.0``, ``down1.1`` / ``down2.0``,
``conv4`` / ``conv5``, ``conv6``              ``down2.1`` / ``down3.0``, ``down3.1``
``...conv7`` / ``conv9`` / ``conv11``         ``...up3`` / ``up2`` / ``up1``
``...prob`` (negated)                         ``...prob``
============================================  =============================================

A block's ``.conv.weight`` / ``.bn.*`` become ``.0.weight`` / ``.1.*``. Upstream turns its
regulariser's output into probabilities with ``softmax(cost)``, mvg with ``softmax(-cost)``: the
bias-free last convolution ``prob`` is negated, which gives the same probabilities exactly.
Stages are ``"stage1"`` (1/4) to ``"stage3"`` (full resolution), coarse to fine like mvg's.

The checkpoint holds no hypothesis settings; the upstream defaults (``--ndepths 48,32,8
--depth_inter_r 4,2,1``, those of the published model) are mvg's defaults, and a model trained
with others needs them passed (``import_weights(..., num_depths=..., interval_ratios=...)``).
The channel widths come from the shapes. No other option is needed: upstream centres a stage's
hypotheses on the previous depth upsampled to full resolution and resampled to the stage
(bilinear, then trilinear), mvg on the previous depth upsampled to the stage directly; the two are
the same map (equal in float64, within one float32 ulp).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import torch

from mvg.weights.common import COST_REG_ENCODER, ConversionError, negate_scores, rename_keys

MODEL = "cas_mvsnet"
SOURCE = "https://github.com/alibaba/cascade-stereo (CasMVSNet/) at 2ae7da65515c82025383a0fbee8d6fe063dc7101"

#: Conv-BN-ReLU blocks of upstream's FeatureNet (FPN) -> mvg's FeaturePyramid.
_FEATURE_BLOCKS = {
    "conv0.0": "enc1.0",
    "conv0.1": "enc1.1",
    "conv1.0": "enc2.0",
    "conv1.1": "enc2.1",
    "conv1.2": "enc2.2",
    "conv2.0": "enc4.0",
    "conv2.1": "enc4.1",
    "conv2.2": "enc4.2",
}
#: Plain convolutions of the FPN: upstream -> (mvg, has a bias).
_FEATURE_CONVS = {
    "out1": ("out4", False),
    "inner1": ("lateral2", True),
    "inner2": ("lateral1", True),
    "out2": ("out2", False),
    "out3": ("out1", False),
}
#: Conv-BN-ReLU blocks of upstream's CostRegNet -> mvg's CostRegNet.
_REG_BLOCKS = {
    **COST_REG_ENCODER,
    "conv7": "up3",
    "conv9": "up2",
    "conv11": "up1",
}
_BN_FIELDS = ("weight", "bias", "running_mean", "running_var")
_NUM_STAGES = 3


def _rules() -> list[tuple[str, str]]:
    rules: list[tuple[str, str]] = []
    for up, mine in _FEATURE_BLOCKS.items():
        rules.append((rf"feature\.{re.escape(up)}\.conv\.weight", f"feature.{mine}.0.weight"))
        rules.append((rf"feature\.{re.escape(up)}\.bn\.(\w+)", rf"feature.{mine}.1.\1"))
    for up, (mine, _) in _FEATURE_CONVS.items():
        rules.append((rf"feature\.{up}\.(weight|bias)", rf"feature.{mine}.\1"))
    for up, mine in _REG_BLOCKS.items():
        rules.append((rf"cost_regularization\.(\d)\.{up}\.conv\.weight", rf"regularizers.\1.{mine}.0.weight"))
        rules.append((rf"cost_regularization\.(\d)\.{up}\.bn\.(\w+)", rf"regularizers.\1.{mine}.1.\2"))
    rules.append((r"cost_regularization\.(\d)\.prob\.weight", r"regularizers.\1.prob.weight"))
    return rules


RULES = _rules()


def expected_keys() -> list[str]:
    """Every upstream key the conversion needs (BatchNorm ``num_batches_tracked`` is optional)."""
    keys = []
    for up in _FEATURE_BLOCKS:
        keys += [f"feature.{up}.conv.weight"] + [f"feature.{up}.bn.{f}" for f in _BN_FIELDS]
    for up, (_, bias) in _FEATURE_CONVS.items():
        keys += [f"feature.{up}.weight"] + ([f"feature.{up}.bias"] if bias else [])
    for stage in range(_NUM_STAGES):
        for up in _REG_BLOCKS:
            prefix = f"cost_regularization.{stage}.{up}"
            keys += [f"{prefix}.conv.weight"] + [f"{prefix}.bn.{f}" for f in _BN_FIELDS]
        keys.append(f"cost_regularization.{stage}.prob.weight")
    return keys


def matches(keys: Any) -> bool:
    """CascadeMVSNet's FPN feature net plus per-stage regularisers ``cost_regularization.{s}``."""
    keys = set(keys)
    return (
        "feature.inner1.weight" in keys
        and "feature.out1.weight" in keys
        and any(re.match(r"cost_regularization\.\d\.conv0\.", k) for k in keys)
    )


def _shape(state: Mapping[str, torch.Tensor], key: str, dims: int) -> torch.Size:
    if key not in state:
        raise ConversionError(f"missing keys ['{key}'] (needed for the network's widths)")
    shape = state[key].shape
    if len(shape) != dims:
        raise ConversionError(f"{key!r}: expected a {dims}-D weight, got shape {list(shape)}")
    return shape


def model_config(state: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """mvg ``cas_mvsnet`` fields: the widths, from the shapes.

    ``feature_base_channels`` is ``feature.conv0.0``'s output width (upstream fixes it at 8);
    ``reg_base_channels`` are the stages' ``cost_regularization.{s}.conv0`` widths
    (``--cr_base_chs``). ``num_depths`` and ``interval_ratios`` keep mvg's defaults, which are
    upstream's (48, 32, 8) and (4, 2, 1).
    """
    feature = _shape(state, "feature.conv0.0.conv.weight", 4)[0]
    reg = tuple(int(_shape(state, f"cost_regularization.{s}.conv0.conv.weight", 5)[0]) for s in range(_NUM_STAGES))
    return {"feature_base_channels": int(feature), "reg_base_channels": reg}


def convert(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Upstream weights under mvg's names (``prob`` negated: upstream's softmax has no minus)."""
    refine = sorted(k for k in state if k.startswith("refine_network."))
    if refine:
        raise ConversionError(
            f"keys of upstream's refinement network {refine[:3]} ({len(refine)} in all): mvg's CAS-MVSNet has no "
            "refinement (upstream trains and evaluates with refine=False)"
        )
    shared = sorted(k for k in state if re.match(r"cost_regularization\.[a-z]", k))
    if shared:
        raise ConversionError(
            f"keys of one shared regulariser {shared[:3]} ({len(shared)} in all): mvg's CAS-MVSNet has one per stage "
            "(upstream's share_cr=False)"
        )
    unet = sorted(k for k in state if k.startswith("feature.deconv"))
    if unet:
        raise ConversionError(
            f"keys of upstream's U-Net feature decoder {unet[:3]} ({len(unet)} in all): mvg's CAS-MVSNet uses the "
            "FPN decoder (upstream's arch_mode='fpn')"
        )
    missing = [k for k in expected_keys() if k not in state]
    if missing:
        shown = ", ".join(repr(k) for k in missing[:6])
        raise ConversionError(f"missing keys [{shown}{', ...' if len(missing) > 6 else ''}] ({len(missing)} in all)")
    return negate_scores(rename_keys(state, RULES))


__all__ = ["MODEL", "RULES", "SOURCE", "convert", "expected_keys", "matches", "model_config"]
