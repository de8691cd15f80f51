"""D2HC-RMVSNet checkpoints of the authors' repository (yhw-yhw/D2HC-RMVSNet).

The published DTU model (``eval_dtu.sh``) is ``DrMVSNet(fea_net="FeatNet",
cost_net="UNetConvLSTM", gn=True)`` evaluated with ``return_depth=True``; its checkpoints are
``torch.save({"epoch", "model", "optimizer"})`` with the bare network's state dict under ``model``
(keys ``feature.*``, ``gatenet.*``, ``cost_regularization.*``).

Upstream versus mvg (``mvg.models.d2hc_rmvsnet``), and the ``Config`` fields that give upstream's
outputs:

- the network sees images standardised per image and channel by upstream's data loaders
  (``image_normalization="per_image"``);
- at test time upstream keeps the most probable hypothesis (a running arg-max over the slices)
  and reports its probability as the confidence (``depth_head="winner_take_all"``);
- upstream's network runs at the resolution it is fed (its loaders resize the images) with
  projection matrices at that resolution; mvg downsamples by 4 itself and puts the cameras at 1/4,
  so upstream's output is mvg's stage ``"4"`` (mvg also upsamples it to the input size).

The layers, their order, group norms and the ConvLSTM gate order are the same; only the names
differ. The batch-norm variant (``gn=False``) and the other recurrent regularisers
(``UNetConvLSTMV4``, ``UNetPPConvLSTMV3``...) have no mvg counterpart.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch

from mvg.weights.common import ConversionError, rename_keys

MODEL = "d2hc_rmvsnet"
SOURCE = {
    "repo": "https://github.com/yhw-yhw/D2HC-RMVSNet",
    "commit": "46004c9ecb053e4540f3d2ed9583812d99190a5f",
    "model": "models/drmvsnet.py:DrMVSNet(fea_net='FeatNet', cost_net='UNetConvLSTM', gn=True, return_depth=True)",
}

_FEATURE = {
    "conv0_0": "stem.0",
    "conv0_1": "stem.1",
    "conv0_2": "stem.2",
    "conv0_3": "branch1",
    "conv1_1": "branch3.0",
    "conv1_2": "branch3.1",
    "conv2_1": "branch4.0",
    "conv2_2": "branch4.1",
}

#: ``(upstream pattern, mvg name)``, each pattern matched against the whole key.
RULES: tuple[tuple[str, str], ...] = (
    *((rf"feature\.{up}\.([01])\.(weight|bias)", rf"feature.{mvg}.\1.\2") for up, mvg in _FEATURE.items()),
    (r"feature\.conv\.(weight|bias)", r"feature.out.\1"),
    (r"gatenet\.0\.([01])\.(weight|bias)", r"gate.inner.\1.\2"),
    (r"gatenet\.1\.stem\.0\.([01])\.(weight|bias)", r"gate.residual.0.\1.\2"),
    (r"gatenet\.1\.stem\.1\.(weight|bias)", r"gate.residual.1.0.\1"),
    (r"gatenet\.1\.stem\.2\.(weight|bias)", r"gate.residual.1.1.\1"),
    (r"gatenet\.2\.(weight|bias)", r"gate.out.\1"),
    (r"cost_regularization\.cell_list\.([0-4])\.conv\.(weight|bias)", r"regularizer.cells.\1.conv.\2"),
    (r"cost_regularization\.deconv_0\.conv\.(weight|bias)", r"regularizer.up2.0.\1"),
    (r"cost_regularization\.deconv_0\.gn\.(weight|bias)", r"regularizer.up2.1.\1"),
    (r"cost_regularization\.deconv_1\.conv\.(weight|bias)", r"regularizer.up1.0.\1"),
    (r"cost_regularization\.deconv_1\.gn\.(weight|bias)", r"regularizer.up1.1.\1"),
    (r"cost_regularization\.conv_0\.(weight|bias)", r"regularizer.cost.\1"),
)

#: Key prefixes only this format has (the gated aggregation and the ConvLSTM cells).
_SIGNATURE = ("gatenet.", "cost_regularization.cell_list.")


def matches(keys: Iterable[str]) -> bool:
    """Whether upstream keys look like a D2HC-RMVSNet ``DrMVSNet`` state dict."""
    keys = list(keys)
    return all(any(key.startswith(prefix) for key in keys) for prefix in _SIGNATURE)


def model_config(state_dict: Mapping[str, torch.Tensor]) -> dict[str, object]:
    """mvg ``Config`` fields of the published model: standardised input, winner-take-all depth.

    Raises:
        ConversionError: the checkpoint is upstream's batch-norm variant (``gn=False``).
    """
    batch_norm = sorted(key for key in state_dict if key.endswith(("running_mean", "running_var")))
    if batch_norm:
        raise ConversionError(
            f"batch-norm statistics {batch_norm[:3]} ({len(batch_norm)} in all): this is upstream's "
            "gn=False variant; only the group-norm model (gn=True, the published one) has an mvg counterpart"
        )
    return {"image_normalization": "per_image", "depth_head": "winner_take_all"}


def convert(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The weights under mvg's names (raises :class:`ConversionError` naming unknown keys)."""
    return rename_keys(state_dict, RULES)


__all__ = ["MODEL", "RULES", "SOURCE", "convert", "matches", "model_config"]
