"""The guided-MVS authors' checkpoints (andreaconti/multi-view-guided-multi-view-stereo) as mvg networks.

The paper's released models (``trained_models.tar.gz``: one ``{id}.ckpt`` per network, hint mode
``not_guided``/``guided``/``mvguided``/``mvguided_filtered`` and density) are PyTorch Lightning
checkpoints ``{"global_step", "state_dict"}`` of an ``MVSModel`` whose ``model`` is a
``NetBuilder`` whose ``model`` is the network: every key is ``model.model.<network key>``
(``hubconf.py`` strips the first component and loads the rest into a ``SimpleInterfaceNet``, whose
state dict is ``model.<network key>``; both forms are read). The networks are the upstream ones
with the modulation added (no extra weights), so the network is recognised from its keys with the
per-network formats' ``matches`` and converted with their ``convert``/``model_config`` after the
authors' own changes are undone:

- ``mvsnet`` (xy-guo/MVSNet_pytorch + guidance): the authors' regression is ``softmax(-cost)``, as
  mvg's, so the score negation of :mod:`mvg.weights.mvsnet_pytorch` is undone; the loss is on the
  full-resolution depth (``loss_stage="1"``);
- ``cas_mvsnet`` (CasMVSNet) and ``ucsnet`` (UCSNet): the authors build the per-stage regularisers
  fine to coarse (``for i in [2, 1, 0]``), so their ``cost_regularization.{i}`` is upstream's
  ``cost_regularization.{2 - i}`` (coarsest stage: authors' index 2, upstream's 0); UCSNet's first
  stage spans the first to the last of the batch's ``depth_values`` (the authors' loaders give
  ``arange(depth_min, depth_max, interval)``), mvg's default ``first_stage_range="depth_values"``
  instead of the UCSNet format's ``"depth_range"``;
- ``d2hc_rmvsnet`` (D2HC-RMVSNet, ``FeatNet`` + ``UNetConvLSTM``, group norm): the authors feed
  ``[0, 1]`` images (no per-image standardisation) and regress the soft-argmin depth with MVSNet's
  confidence at train and test time (``return_depth=False``), so ``image_normalization="none"``
  and ``depth_head="soft_argmin"`` replace the D2HC format's upstream test-time settings; their
  loaders bring the images to 1/4 with ``cv2.resize(INTER_LINEAR)`` (``image_downsample=
  "bilinear"``; cv2 also rounds the result to 8 bits, which is not reproduced: at most half a grey
  level);
- ``patchmatchnet``: the authors' copy is PatchmatchNet's release of 2021-05-24 (FangjinhuaWang
  65ff2b4, before its refactoring), with the key names of :mod:`mvg.weights.patchmatchnet`'s
  release but no (unused) propagation convolution at the finest stage, and without propagating the
  random initial samples (``propagate_initial=False``); its neighbour grids ran with PyTorch 1.8's
  ``grid_sample(align_corners=False)``, which the PatchmatchNet format's
  ``neighbor_align_corners=False`` reproduces. The initial samples come from the global RNG
  upstream; an imported network draws them from its own generator
  (:meth:`~mvg.models.patchmatchnet.PatchmatchNet.reseed` continues any state).

A guided checkpoint needs ``guided=True`` (``--guided``; the keys do not tell): the modulation has
no weights. Its guidance is :meth:`mvg.modulation.GuidanceConfig.reference` (``k = 10``,
``c = 1`` raw depth unit, hints brought to each stage on the nearest lattice, every stage guided;
PatchmatchNet's first iteration of each stage only, mvg's default), what the authors' code
hard-codes in every network.

The authors' models ran under PyTorch 1.8 (``environment.yml``), whose ``grid_sample`` defaults to
``align_corners=False`` (their hub interface silences its warning), while their plane-sweep warps
(MVSNet, CAS-MVSNet, UCSNet, D2HC) normalise pixel coordinates for ``align_corners=True``: source
pixel ``u`` is read at ``u W/(W-1) - 1/2``. :func:`model_config` sets ``warp_align_corners=False``,
which reproduces that (mvg's default and the upstream formats' is the ``True`` warp; on the fixtures
the two differ by 3 % to 54 % of the depth).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from types import ModuleType
from typing import Any

import torch

from mvg.modulation import GuidanceConfig
from mvg.weights import format_module
from mvg.weights.common import ConversionError, negate_scores

SOURCE = {
    "repo": "https://github.com/andreaconti/multi-view-guided-multi-view-stereo",
    "commit": "63bc80548022d9ef003a9aca1f06fa8d1536270f",
    "checkpoints": "releases/download/v0.1.0/trained_models.tar.gz (PyTorch Lightning, keys model.model.<network>)",
}
#: The format's files are recognised by their own wrapper (``model.model.``), see mvg.weights.
RAW_KEYS = True

#: Authors' network name -> (mvg network, the per-network format module under mvg.weights).
NETWORKS: dict[str, tuple[str, str]] = {
    "mvsnet": ("mvsnet", "mvsnet_pytorch"),
    "cas_mvsnet": ("cas_mvsnet", "casmvsnet"),
    "ucsnet": ("ucsnet", "ucsnet"),
    "d2hc_rmvsnet": ("d2hc_rmvsnet", "d2hc_rmvsnet"),
    "patchmatchnet": ("patchmatchnet", "patchmatchnet"),
}
#: The wrappers around the network's keys: the Lightning MVSModel + NetBuilder of the released
#: files, and one level (a hub SimpleInterfaceNet, or a NetBuilder).
_WRAPPERS = ("model.model.", "model.")
#: DataParallel/DDP prefixes that may sit in front of the wrapper.
_PARALLEL = "module."
#: Per-stage regulariser lists that the authors build fine to coarse.
_REVERSED_STAGES = {"cas_mvsnet": r"cost_regularization\.([0-2])\.(.+)", "ucsnet": r"cost_regularization\.([0-2])\.(.+)"}
_NUM_STAGES = 3


def _format(network: str) -> ModuleType:
    return format_module(NETWORKS[network][1])


def network_state(state_dict: Mapping[str, Any]) -> dict[str, Any] | None:
    """The network's own ``{key: value}`` inside a file's keys, or None when they lack the wrapper.

    Every key must carry ``model.model.`` (the released Lightning files) or, failing that,
    ``model.`` (a hub ``SimpleInterfaceNet``'s state dict), optionally behind ``module.``.
    """
    keys = list(state_dict)
    if not keys:
        return None
    lead = _PARALLEL if all(k.startswith(_PARALLEL) for k in keys) else ""
    for wrapper in _WRAPPERS:
        prefix = lead + wrapper
        if all(k.startswith(prefix) for k in keys):
            inner = {k[len(prefix) :]: v for k, v in state_dict.items()}
            if any(k.startswith("model.") for k in inner):
                return None  # a deeper wrapper than the authors' code makes
            return inner
    return None


def detect_network(state_dict: Mapping[str, Any]) -> str:
    """Which of the authors' five networks a (wrapped) state dict holds.

    Raises:
        ConversionError: the keys lack the authors' wrapper, or fit none or several networks.
    """
    inner = network_state(state_dict)
    if inner is None:
        sample = sorted(state_dict)[:2]
        raise ConversionError(
            f"keys such as {sample} lack the authors' wrapper: expected every key to start with "
            f"{' or '.join(repr(w) for w in _WRAPPERS)}"
        )
    keys = set(inner)
    found = [name for name in NETWORKS if _format(name).matches(keys)]
    if len(found) != 1:
        what = "none" if not found else f"several ({found})"
        raise ConversionError(
            f"the network's keys (such as {sorted(keys)[:3]}) fit {what} of the authors' networks {sorted(NETWORKS)}"
        )
    return found[0]


def matches(keys: Any) -> bool:
    """Whether ``keys`` (as stored) are one of the authors' networks under their wrapper."""
    try:
        detect_network(dict.fromkeys(keys))
    except ConversionError:
        return False
    return True


def _upstream_layout(network: str, inner: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The network's keys as the upstream repository names them (regulariser lists re-ordered)."""
    if network == "patchmatchnet":
        return _patchmatchnet_layout(inner)
    pattern = _REVERSED_STAGES.get(network)
    if pattern is None:
        return dict(inner)
    compiled = re.compile(pattern)
    out = {}
    for key, value in inner.items():
        match = compiled.fullmatch(key)
        out[f"cost_regularization.{_NUM_STAGES - 1 - int(match[1])}.{match[2]}" if match else key] = value
    return out


def _patchmatchnet_layout(inner: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """PatchmatchNet's first release (the authors' copy) builds no propagation convolution for a
    stage without propagation neighbours; the verified release builds a 1-channel one that it never
    uses, from which :func:`mvg.weights.patchmatchnet.model_config` reads "no neighbours". That
    convolution is added here as zeros (its conversion drops it again)."""
    out = dict(inner)
    for stage in (1, 2, 3):
        key, ref = f"patchmatch_{stage}.propa_conv.weight", f"patchmatch_{stage}.eval_conv.weight"
        if key not in out and ref in out and out[ref].dim() == 4:
            out[key] = out[ref].new_zeros(1, *out[ref].shape[1:])
    return out


def _unwrapped(state_dict: Mapping[str, torch.Tensor]) -> tuple[str, dict[str, torch.Tensor]]:
    network = detect_network(state_dict)
    inner = network_state(state_dict)
    assert inner is not None  # detect_network checked it
    return network, _upstream_layout(network, inner)


def model_name(state_dict: Mapping[str, torch.Tensor]) -> str:
    """The mvg network of the file."""
    return NETWORKS[detect_network(state_dict)][0]


def model_config(state_dict: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """The mvg ``Config`` fields of the authors' network: the per-network format's, with the
    authors' changes (see the module docstring)."""
    network, state = _unwrapped(state_dict)
    config = dict(_format(network).model_config(state))
    if network != "patchmatchnet":  # PatchmatchNet's warp passes align_corners=True itself
        config["warp_align_corners"] = False  # PyTorch 1.8's grid_sample default, see the module
    if network == "mvsnet":
        config["loss_stage"] = "1"  # the authors' mvsnet_loss: smooth L1 on the x4-upsampled depth
    elif network == "ucsnet":
        # The authors' loaders pass arange(dmin, dmax, interval) (D values, the last dmax - interval)
        # and their UCSNet spans its first to its last value (upstream's test set passes [min, max]).
        config["first_stage_range"] = "depth_values"
    elif network == "d2hc_rmvsnet":
        config.update(image_normalization="none", depth_head="soft_argmin", image_downsample="bilinear")
    elif network == "patchmatchnet":
        # The first release does not propagate the random initial samples (stage 1/8, iteration 1).
        config["propagate_initial"] = False
    return config


def convert(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The weights under mvg's names, through the per-network format's conversion."""
    network, state = _unwrapped(state_dict)
    converted = dict(_format(network).convert(state))
    if network == "mvsnet":
        # MVSNet_pytorch's softmax(score) is negated by its format; the authors' is softmax(-cost).
        converted = negate_scores(converted)
    return converted


def guidance(state_dict: Mapping[str, torch.Tensor]) -> Any:
    """The authors' modulation (the same hard-coded constants in every network)."""
    del state_dict
    return GuidanceConfig.reference()


__all__ = [
    "NETWORKS",
    "RAW_KEYS",
    "SOURCE",
    "convert",
    "detect_network",
    "guidance",
    "matches",
    "model_config",
    "model_name",
    "network_state",
]
