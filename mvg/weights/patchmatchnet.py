"""FangjinhuaWang/PatchmatchNet checkpoints (``params_000007.ckpt``) as mvg ``patchmatchnet`` networks.

Upstream saves ``torch.save({"epoch", "model": DataParallel state dict, "optimizer"})``; the
``module.`` prefix is stripped by :func:`mvg.weights.common.strip_prefixes`. Upstream numbers its
PatchMatch stages fine to coarse (``patchmatch_1`` = 1/2 resolution, ``patchmatch_3`` = 1/8); mvg's
``stages.0`` is the coarsest, so ``patchmatch_{s}`` becomes ``stages.{3 - s}`` and every per-stage
list is reversed. The layers are mvg's one for one, except for weights upstream builds but never
uses, which are dropped:

- ``patchmatch_{1,2}.evaluation.pixel_wise_net``: upstream estimates the pixel-wise view weights
  once, at the first iteration of its coarsest stage (mvg's ``stages.0.view_weight_net``), and
  reuses them at the finer stages;
- ``patchmatch_1.propa_conv`` (``max(2 * 0, 1) = 1`` output channel): the finest stage does not
  propagate (generally: a stage's ``propa_conv`` is dropped when the mvg stage never propagates).

:func:`model_config` sets the PatchmatchNet options that reproduce upstream's computation
(``propagate_initial``, ``neighbor_align_corners=False``, ``eval_init="random"``,
``confidence_upsample="nearest"``, ``pose_inverse="general"``; see :class:`mvg.models.patchmatchnet.PatchmatchNet.Config`) and
upstream's evaluation defaults (``eval.py``/``eval.sh``). Upstream draws its initial samples from
the global RNG even in eval mode; mvg draws the same distribution from the model's own generator
(:meth:`~mvg.models.patchmatchnet.PatchmatchNet.reseed` can continue any generator state, which is
how an upstream run is reproduced to the hypothesis).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from mvg.models.patchmatchnet import PatchmatchNet
from mvg.weights.common import ConversionError, rename_keys

MODEL = "patchmatchnet"
SOURCE = {"repo": "https://github.com/FangjinhuaWang/PatchmatchNet", "commit": "974abc0033a109fe4cbba70cb5c222d7f47ba2c9"}

#: Upstream stage number (1 = finest) -> mvg stage index (0 = coarsest).
_STAGE_INDEX = {1: 2, 2: 1, 3: 0}
#: Keys every upstream PatchmatchNet state dict has (and other formats' lack).
_SIGNATURE = (
    "feature.output1.weight",
    "feature.inner1.weight",
    "patchmatch_3.evaluation.pixel_wise_net.conv0.conv.weight",
    "patchmatch_1.eval_conv.weight",
    "upsample_net.deconv.weight",
)
#: Upstream's evaluation defaults (its lists fine to coarse), as mvg Config fields (coarse to fine).
EVAL_DEFAULTS: dict[str, Any] = {
    "interval_scale": (0.025, 0.0125, 0.005),  # upstream [0.005, 0.0125, 0.025]
    "propagation_range": (2, 4, 6),  # upstream [6, 4, 2]
    "iterations": (2, 2, 1),  # upstream [1, 2, 2]
    "num_samples": (16, 8, 8),  # upstream [8, 8, 16]
    "init_samples": 48,  # hard-coded in upstream's DepthInitialization
}
#: The options under which mvg's PatchmatchNet computes what upstream's code computes.
UPSTREAM_OPTIONS: dict[str, Any] = {
    "propagate_initial": True,
    "neighbor_align_corners": False,
    "eval_init": "random",
    "confidence_upsample": "nearest",
    "pose_inverse": "general",
}

_BN = r"(weight|bias|running_mean|running_var|num_batches_tracked)"
#: Upstream FeatureNet's ConvBnReLU blocks -> mvg FeaturePyramid modules.
_FEATURE_BLOCKS = {
    0: "level1.0", 1: "level1.1",
    2: "level2.0", 3: "level2.1", 4: "level2.2",
    5: "level4.0", 6: "level4.1", 7: "level4.2",
    8: "level8.0", 9: "level8.1", 10: "level8.2",
}  # fmt: skip
_FEATURE_CONVS = {"output1": "out8", "inner1": "lateral4", "inner2": "lateral2", "output2": "out4", "output3": "out2"}
#: Upstream Refinement's ConvBnReLU blocks -> mvg Refinement modules.
_REFINE_BLOCKS = {"conv0": "image_conv", "conv1": "depth_convs.0", "conv2": "depth_convs.1", "conv3": "fuse"}
#: Upstream's 1x1x1 nets (two ConvBnReLU3D and a last convolution) -> mvg PointwiseNet modules.
_POINTWISE = {
    r"evaluation\.similarity_net": ("similarity_net", "similarity"),
    r"feature_weight_net": ("feature_weight_net", "similarity"),
    r"evaluation\.pixel_wise_net": ("view_weight_net", "conv2"),
}


def _rules() -> list[tuple[str, str]]:
    rules: list[tuple[str, str]] = []
    for index, mvg in _FEATURE_BLOCKS.items():
        rules += [(rf"feature\.conv{index}\.conv\.weight", f"feature.{mvg}.0.weight")]
        rules += [(rf"feature\.conv{index}\.bn\.{_BN}", rf"feature.{mvg}.1.\1")]
    rules += [(rf"feature\.{up}\.(weight|bias)", rf"feature.{mvg}.\1") for up, mvg in _FEATURE_CONVS.items()]
    for stage, index in _STAGE_INDEX.items():
        prefix, out = rf"patchmatch_{stage}\.", f"stages.{index}."
        rules += [(rf"{prefix}eval_conv\.(weight|bias)", rf"{out}eval_conv.\1")]
        rules += [(rf"{prefix}propa_conv\.(weight|bias)", rf"{out}prop_conv.\1")]
        for up, (mvg, last) in _POINTWISE.items():
            for block in (0, 1):
                rules += [(rf"{prefix}{up}\.conv{block}\.conv\.weight", f"{out}{mvg}.body.{block}.0.weight")]
                rules += [(rf"{prefix}{up}\.conv{block}\.bn\.{_BN}", rf"{out}{mvg}.body.{block}.1.\1")]
            rules += [(rf"{prefix}{up}\.{last}\.(weight|bias)", rf"{out}{mvg}.body.2.\1")]
    for up, mvg in _REFINE_BLOCKS.items():
        rules += [(rf"upsample_net\.{up}\.conv\.weight", f"refinement.{mvg}.0.weight")]
        rules += [(rf"upsample_net\.{up}\.bn\.{_BN}", rf"refinement.{mvg}.1.\1")]
    rules += [
        (r"upsample_net\.deconv\.weight", "refinement.depth_convs.2.0.weight"),
        (rf"upsample_net\.bn\.{_BN}", r"refinement.depth_convs.2.1.\1"),
        (r"upsample_net\.res\.weight", "refinement.residual.weight"),
    ]
    return rules


RULES: list[tuple[str, str]] = _rules()
#: Upstream keys without an mvg counterpart on purpose: the finer stages' unused view-weight nets.
IGNORE = (r"patchmatch_[12]\.evaluation\.pixel_wise_net\..*",)


def matches(keys: Any) -> bool:
    """Whether ``keys`` (prefix-stripped) are an upstream PatchmatchNet state dict's."""
    key_set = set(keys)
    return all(key in key_set for key in _SIGNATURE)


def _out_channels(state_dict: Mapping[str, torch.Tensor], key: str) -> int:
    if key not in state_dict:
        raise ConversionError(f"missing key {key!r}")
    weight = state_dict[key]
    if weight.dim() != 4:
        raise ConversionError(f"{key!r}: expected a [out, in, 3, 3] convolution weight, got shape {list(weight.shape)}")
    return int(weight.shape[0])


def model_config(state_dict: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """The mvg ``PatchmatchNet.Config`` of upstream's network, coarse to fine.

    Neighbour counts and correlation groups come from the shapes (``eval_conv`` has
    ``2 * evaluate_neighbors`` outputs, ``propa_conv`` ``max(2 * propagate_neighbors, 1)``, the
    similarity net ``groups`` inputs); the rest, which no weight records, are upstream's
    evaluation defaults (:data:`EVAL_DEFAULTS`), plus :data:`UPSTREAM_OPTIONS`.

    Raises:
        ConversionError: a key that the shapes are read from is missing or not a convolution.
    """
    evaluate, propagate, groups = [], [], []
    for stage in (3, 2, 1):  # coarse to fine
        evaluate.append(_out_channels(state_dict, f"patchmatch_{stage}.eval_conv.weight") // 2)
        propagate.append(_out_channels(state_dict, f"patchmatch_{stage}.propa_conv.weight") // 2)
        key = f"patchmatch_{stage}.evaluation.similarity_net.conv0.conv.weight"
        if key not in state_dict or state_dict[key].dim() != 5:
            raise ConversionError(f"missing key {key!r} (a [16, groups, 1, 1, 1] convolution weight)")
        groups.append(int(state_dict[key].shape[1]))
    return {
        **EVAL_DEFAULTS,
        "propagate_neighbors": tuple(propagate),
        "evaluate_neighbors": tuple(evaluate),
        "groups": tuple(groups),
        **UPSTREAM_OPTIONS,
    }


def convert(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Upstream weights under mvg's names (unused upstream weights dropped, see the module docstring).

    Raises:
        ConversionError: keys that fit no rule (all named).
    """
    try:
        config = PatchmatchNet.Config(**model_config(state_dict))
    except ValueError as exc:
        raise ConversionError(f"its shapes give no valid PatchmatchNet configuration: {exc}") from None
    unused = tuple(
        rf"patchmatch_{stage}\.propa_conv\.(weight|bias)"
        for stage, index in _STAGE_INDEX.items()
        if not config.propagating(index)
    )
    return rename_keys(state_dict, RULES, ignore=IGNORE + unused)


__all__ = ["EVAL_DEFAULTS", "IGNORE", "MODEL", "RULES", "SOURCE", "UPSTREAM_OPTIONS", "convert", "matches", "model_config"]
