"""xy-guo/MVSNet_pytorch checkpoints (``model_000014.ckpt``, ...) as mvg ``mvsnet`` networks.

Upstream saves ``torch.save({"epoch", "model": DataParallel state dict, "optimizer"})``; the
``module.`` prefix is stripped by :func:`mvg.weights.common.strip_prefixes`. Its network is mvg's
MVSNet at the default widths (8-16-32 features, an 8-channel 3-D U-Net), so the conversion is a
renaming plus two exact rewrites of the last 3-D convolution:

- upstream reads the regulariser's output as a *score*, ``softmax(cost)``; mvg reads it as a cost,
  ``softmax(-cost)``: the convolution's weights are negated (bit-exact);
- upstream's convolution has a bias, mvg's none: a bias adds one constant to every hypothesis of
  a pixel, which the softmax over hypotheses cancels, so it is dropped (its gradient is zero too).

``refine=True`` checkpoints (``refine_network.*``) are refused: at the verified commit upstream's
refinement cannot run (``MVSNet.forward`` concatenates the ``[B, 3, H, W]`` image with the
``[B, h, w]`` depth, ``RefineNet.forward`` takes two arguments but is given one and calls the
non-existent ``F.cat``), so there is no upstream behaviour to reproduce, and its ``train.py`` and
``eval.py`` build ``MVSNet(refine=False)``.

Upstream's network outputs depth and confidence at 1/4 resolution; mvg's ``stage_depths["4"]``
is that depth and ``depth``/``confidence`` are its bilinear x4 upsampling. Upstream's warp assumes
PyTorch 1.0.1's ``grid_sample`` (``align_corners=True``), which is mvg's warp.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from mvg.weights.common import COST_REG_ENCODER, ConversionError, negate_scores, rename_keys

MODEL = "mvsnet"
SOURCE = {"repo": "https://github.com/xy-guo/MVSNet_pytorch", "commit": "e0f2ae3d7cb2dd13807b775f2075682eaa7f1521"}

#: Keys every upstream MVSNet state dict has (and other formats' lack).
_SIGNATURE = (
    "feature.conv0.conv.weight",
    "feature.feature.weight",
    "cost_regularization.conv0.conv.weight",
    "cost_regularization.conv11.0.weight",
    "cost_regularization.prob.weight",
)
_BN = r"(weight|bias|running_mean|running_var|num_batches_tracked)"
#: Upstream's 3-D U-Net blocks -> mvg's CostRegNet modules.
_REG_BLOCKS = COST_REG_ENCODER
_REG_UP = {"conv7": "up3", "conv9": "up2", "conv11": "up1"}

RULES: list[tuple[str, str]] = [
    (r"feature\.conv([0-6])\.conv\.weight", r"feature.layers.\1.0.weight"),
    (rf"feature\.conv([0-6])\.bn\.{_BN}", r"feature.layers.\1.1.\2"),
    (r"feature\.feature\.(weight|bias)", r"feature.layers.7.\1"),
    *[(rf"cost_regularization\.{up}\.conv\.weight", f"regularizer.{mvg}.0.weight") for up, mvg in _REG_BLOCKS.items()],
    *[(rf"cost_regularization\.{up}\.bn\.{_BN}", rf"regularizer.{mvg}.1.\1") for up, mvg in _REG_BLOCKS.items()],
    *[(rf"cost_regularization\.{up}\.0\.weight", f"regularizer.{mvg}.0.weight") for up, mvg in _REG_UP.items()],
    *[(rf"cost_regularization\.{up}\.1\.{_BN}", rf"regularizer.{mvg}.1.\1") for up, mvg in _REG_UP.items()],
    (r"cost_regularization\.prob\.weight", "regularizer.prob.weight"),
]
#: Upstream keys without an mvg counterpart on purpose (see the module docstring).
IGNORE = (r"cost_regularization\.prob\.bias",)


def matches(keys: Any) -> bool:
    """Whether ``keys`` (prefix-stripped) are an upstream MVSNet_pytorch state dict's."""
    key_set = set(keys)
    return all(key in key_set for key in _SIGNATURE)


def model_config(state_dict: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """The mvg ``MVSNet.Config`` of upstream's network.

    Upstream's widths are fixed (8-16-32 features, 8-channel U-Net; any other shape is reported
    by the checked loading), it sweeps the batch's ``depth_values`` and trains with smooth L1 on
    the 1/4-resolution depth.
    """
    del state_dict  # upstream has no architecture options besides refine (refused in convert)
    return {"num_depths": None, "feature_base_channels": 8, "reg_base_channels": 8, "loss_stage": "4"}


def convert(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Upstream weights under mvg's names, the score convolution turned into a cost convolution.

    Raises:
        ConversionError: ``refine_network.*`` weights (no runnable upstream refinement), or keys
            that fit no rule (all named).
    """
    refine = sorted(key for key in state_dict if key.startswith("refine_network."))
    if refine:
        raise ConversionError(
            f"refinement weights {refine[:3]}{' ...' if len(refine) > 3 else ''} ({len(refine)} in all): "
            f"upstream's refine=True network cannot run at commit {SOURCE['commit'][:7]} (its forward fails "
            "before the refinement; its train.py and eval.py build MVSNet(refine=False)), so there is no "
            "upstream behaviour to import; remove the refine_network.* keys to import the rest"
        )
    return negate_scores(rename_keys(state_dict, RULES, ignore=IGNORE))


__all__ = ["IGNORE", "MODEL", "RULES", "SOURCE", "convert", "matches", "model_config"]
