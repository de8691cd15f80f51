"""Checkpoints of UCSNet's authors' code (``touristCheng/UCSNet``, ``networks/ucsnet.py``).

The upstream network is mvg's :class:`mvg.models.ucsnet.UCSNet` block for block: the U-Net feature
extractor (``FeatExtNet``: ``conv0``/``conv1``/``conv2`` encoder, ``deconv1``/``deconv2`` decoder,
``out1``/``out2``/``out3`` heads, coarse to fine) and one 3-D U-Net per stage
(``cost_regularization.{0,1,2}``, coarse to fine as in mvg). The conversion renames the keys and
differs from a rename in one place: upstream reads its regulariser's output as a *score*
(``softmax(score)``), mvg as a *cost* (``softmax(-cost)``), and the last convolution has no bias, so
its weight is negated (exact: every product and sum changes sign only).

What the weights do not say comes from upstream's ``test.py`` defaults: ``--net_configs 64,32,8``
hypotheses per stage and ``--lamb 1.5``. Two mvg options reproduce the upstream forward pass
(:class:`mvg.models.ucsnet.UCSNet.Config`): ``min_uncertainty=0`` (upstream has no floor under the
thin volume's half-width) and ``first_stage_range="depth_range"`` (upstream's test set passes
``[depth_min, depth_max]`` as ``depth_values``, and stage 1 spans them inclusive).

Verified against the upstream code (seeded random weights, ``tests/test_weights_ucsnet.py``):
final depth, every stage's depth and the confidence agree to float32 rounding.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import torch

from mvg.weights.common import COST_REG_ENCODER, ConversionError, negate_scores, rename_keys

MODEL = "ucsnet"
SOURCE = {"repo": "https://github.com/touristCheng/UCSNet", "commit": "a1361810f47b420941a1e7b32e24f37c305f0953"}

#: Upstream stage order (stage1 = 1/4 resolution) equals mvg's regulariser order.
_NUM_STAGES = 3
_BN = r"(weight|bias|running_mean|running_var|num_batches_tracked)"
#: FeatExtNet encoder blocks -> mvg FeaturePyramid encoder blocks.
_ENCODER = {"conv0": "enc1", "conv1": "enc2", "conv2": "enc4"}
#: FeatExtNet 1x1 heads (coarse to fine) -> mvg heads (by downscale factor).
_HEADS = {"out1": "out4", "out2": "out2", "out3": "out1"}
#: FeatExtNet decoder blocks -> mvg U-Net decoder steps.
_DECODER = {"deconv1": "up2", "deconv2": "up1"}
#: CostRegNet blocks -> mvg CostRegNet blocks (``conv`` = convolution, ``bn`` = BatchNorm).
_REGULARIZER = {
    **COST_REG_ENCODER,
    "deconv7": "up3",
    "deconv8": "up2",
    "deconv9": "up1",
}


def _rules() -> list[tuple[str, str]]:
    rules: list[tuple[str, str]] = []
    for up, mvg in _ENCODER.items():
        rules.append((rf"feature_extraction\.{up}\.(\d+)\.conv\.weight", rf"feature.{mvg}.\1.0.weight"))
        rules.append((rf"feature_extraction\.{up}\.(\d+)\.bn\.{_BN}", rf"feature.{mvg}.\1.1.\2"))
    for up, mvg in _HEADS.items():
        rules.append((rf"feature_extraction\.{up}\.weight", f"feature.{mvg}.weight"))
    for up, mvg in _DECODER.items():
        for part, mvg_part in (("deconv", "up"), ("conv", "fuse")):
            rules.append((rf"feature_extraction\.{up}\.{part}\.conv\.weight", f"feature.{mvg}.{mvg_part}.0.weight"))
            rules.append((rf"feature_extraction\.{up}\.{part}\.bn\.{_BN}", rf"feature.{mvg}.{mvg_part}.1.\1"))
    stage = rf"cost_regularization\.([0-{_NUM_STAGES - 1}])"
    for up, mvg in _REGULARIZER.items():
        rules.append((rf"{stage}\.{up}\.conv\.weight", rf"regularizers.\1.{mvg}.0.weight"))
        rules.append((rf"{stage}\.{up}\.bn\.{_BN}", rf"regularizers.\1.{mvg}.1.\2"))
    rules.append((rf"{stage}\.prob\.weight", r"regularizers.\1.prob.weight"))
    return rules


_RULES = _rules()
_STAGE_KEY = re.compile(r"cost_regularization\.\d+\..+")


def matches(keys: Any) -> bool:
    """UCSNet keys: a ``feature_extraction.`` network and per-stage ``cost_regularization.N.`` ones
    (CasMVSNet names its feature net ``feature.``; MVSNet has one unindexed regulariser)."""
    keys = set(keys)
    return any(k.startswith("feature_extraction.") for k in keys) and any(_STAGE_KEY.fullmatch(k) for k in keys)


def _width(state: Mapping[str, torch.Tensor], key: str, dims: int) -> int:
    """Output channels of convolution ``key`` (a ``dims``-D weight)."""
    if key not in state:
        raise ConversionError(f"missing key {key!r} (it sets the network's width)")
    shape = tuple(state[key].shape)
    if len(shape) != dims + 2:
        raise ConversionError(f"{key!r}: expected a {dims}-D convolution weight, got shape {list(shape)}")
    return int(shape[0])


def model_config(state: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """mvg ``UCSNet.Config`` fields of the upstream model: widths from the shapes, the rest from
    upstream's ``test.py`` defaults and forward pass (see the module docstring)."""
    return {
        "num_depths": (64, 32, 8),
        "lamb": 1.5,
        "min_uncertainty": 0.0,
        "first_stage_range": "depth_range",
        "feature_base_channels": _width(state, "feature_extraction.conv0.0.conv.weight", 2),
        "reg_base_channels": tuple(
            _width(state, f"cost_regularization.{i}.conv0.conv.weight", 3) for i in range(_NUM_STAGES)
        ),
        "stage_loss_weights": (0.5, 1.0, 2.0),
    }


def convert(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The weights under mvg's names; each stage's ``prob`` weight negated (score -> cost)."""
    return negate_scores(rename_keys(state, _RULES))


__all__ = ["MODEL", "SOURCE", "convert", "matches", "model_config"]
