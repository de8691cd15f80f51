"""What every format shares: reading an upstream file, renaming keys, checked loading."""

from __future__ import annotations

import pickle
import re
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import torch

from mvg.checkpoint import check_archive
from mvg.errors import CheckpointError

#: Keys under which upstream training scripts nest the model's state dict.
_NESTING_KEYS = ("model", "state_dict", "model_state_dict", "net")
#: Prefixes that wrappers add to every key (DataParallel, DistributedDataParallel, Lightning).
_WRAPPER_PREFIXES = ("module.", "model.", "net.")


#: The encoder blocks of the MVSNet family's 3-D U-Net (``CostRegNet`` of MVSNet_pytorch, CasMVSNet and
#: UCSNet: ``conv0`` at full width, then two blocks per halving) -> mvg's ``CostRegNet`` modules.
COST_REG_ENCODER: dict[str, str] = {
    "conv0": "conv0",
    "conv1": "down1.0",
    "conv2": "down1.1",
    "conv3": "down2.0",
    "conv4": "down2.1",
    "conv5": "down3.0",
    "conv6": "down3.1",
}


class ConversionError(ValueError):
    """The upstream keys do not fit a format (the message names them)."""


def read_upstream_state_dict(path: str | Path, *, trust_pickle: bool = False) -> dict[str, torch.Tensor]:
    """The tensors of an upstream checkpoint file.

    Upstream scripts save ``torch.save({"epoch", "model", "optimizer"})`` or a bare state dict.
    The file is checked first (:func:`mvg.checkpoint.check_archive`: an empty file, one that is
    not a torch checkpoint and a damaged archive are refused, each named), then read with
    ``weights_only=True`` (tensors and plain data only); ``trust_pickle`` allows arbitrary pickled
    objects (only for files from a source you trust), and files in PyTorch's legacy format.

    Returns:
        ``{key: tensor}`` of the model weights, keys as stored (see :func:`strip_prefixes`).
    """
    path = Path(path)
    kind = check_archive(path)  # missing, empty, not a checkpoint, damaged: said before unpickling
    if kind == "legacy" and not trust_pickle:
        raise CheckpointError(
            f"{path}: saved in PyTorch's legacy format (before PyTorch 1.6), which cannot be read without "
            "unpickling arbitrary objects; if you trust its source, pass --trust-pickle (trust_pickle=True)"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except pickle.UnpicklingError as exc:
        if "weights only" in str(exc).lower() or "weights_only" in str(exc):
            raise CheckpointError(
                f"{path}: holds pickled Python objects beyond tensors; if you trust its source, "
                "pass --trust-pickle (trust_pickle=True)"
            ) from None
        raise CheckpointError(f"{path}: not a readable torch checkpoint: {str(exc).splitlines()[0]}") from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, KeyError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"{path}: not a readable torch checkpoint: {first}") from None
    return _state_dict_of(payload, path)


def check_finite(state: Mapping[str, Any], path: Path | str) -> None:
    """Raise :class:`CheckpointError` naming the first floating-point tensor of ``state`` that
    holds NaN or inf (and how many values), a damaged or diverged checkpoint."""
    for key, value in state.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            bad = ~torch.isfinite(value)
            if bool(bad.any()):
                count = int(bad.sum())
                kinds = [name for name, found in (("NaN", torch.isnan(value)), ("inf", torch.isinf(value))) if bool(found.any())]
                raise CheckpointError(
                    f"{path}: weight {key!r} holds {count} non-finite value{'s' if count > 1 else ''} "
                    f"({' and '.join(kinds)} among its {value.numel()}); the checkpoint is damaged or its training diverged"
                )


def _state_dict_of(payload: Any, path: Path) -> dict[str, torch.Tensor]:
    if isinstance(payload, Mapping) and payload.get("format") == "mvg-checkpoint":
        raise CheckpointError(f"{path}: already an mvg checkpoint; use it directly (mvg eval --ckpt)")
    for key in _NESTING_KEYS:
        if isinstance(payload, Mapping) and isinstance(payload.get(key), Mapping):
            payload = payload[key]
            break
    if not isinstance(payload, Mapping) or not payload:
        raise CheckpointError(f"{path}: no state dict found (expected a dict of tensors, or one under {list(_NESTING_KEYS)})")
    tensors = {str(k): v for k, v in payload.items() if isinstance(v, torch.Tensor)}
    if not tensors:
        raise CheckpointError(f"{path}: no tensors found in its state dict")
    return tensors


_Value = TypeVar("_Value")


def strip_prefixes(state: Mapping[str, _Value]) -> dict[str, _Value]:
    """Remove a wrapper prefix (``module.`` etc.) that every key carries."""
    out = dict(state)
    changed = True
    while changed and out:
        changed = False
        for prefix in _WRAPPER_PREFIXES:
            if all(key.startswith(prefix) for key in out):
                out = {key[len(prefix) :]: value for key, value in out.items()}
                changed = True
    return out


def rename_keys(
    state: Mapping[str, torch.Tensor],
    rules: Sequence[tuple[str, str]],
    *,
    ignore: Iterable[str] = (),
) -> dict[str, torch.Tensor]:
    """Rename upstream keys with the first matching rule.

    Args:
        state: upstream ``{key: tensor}``.
        rules: ``(pattern, replacement)`` pairs; ``pattern`` must match the whole key
            (:func:`re.fullmatch`), ``replacement`` may use ``\\1`` or a callable-free template.
        ignore: patterns of upstream keys that have no counterpart on purpose (e.g. training-only
            heads); they are dropped.

    Raises:
        ConversionError: keys that match no rule and no ignore pattern (all of them named).
    """
    compiled = [(re.compile(pattern), replacement) for pattern, replacement in rules]
    ignored = [re.compile(pattern) for pattern in ignore]
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in state.items():
        if any(p.fullmatch(key) for p in ignored):
            continue
        for pattern, replacement in compiled:
            match = pattern.fullmatch(key)
            if match:
                new = match.expand(replacement)
                if new in out:
                    raise ConversionError(f"upstream keys map twice onto {new!r} (second: {key!r})")
                out[new] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise ConversionError(f"unknown keys {_names(unknown)}")
    return out


def negate_scores(converted: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``converted`` with every bias-free last convolution ``*.prob.weight`` negated.

    Upstream regularisers that output a *score* (``softmax(score)``) become mvg's, which output a
    *cost* (``softmax(-cost)``): exact, every product and sum changes sign only.
    """
    return {key: (-value if key.endswith(".prob.weight") else value) for key, value in converted.items()}


def _names(keys: Sequence[str], limit: int = 6) -> str:
    keys = sorted(keys)
    shown = ", ".join(repr(k) for k in keys[:limit])
    return f"[{shown}{', ...' if len(keys) > limit else ''}] ({len(keys)} in all)"


def load_converted(
    model: torch.nn.Module,
    converted: Mapping[str, torch.Tensor],
    *,
    path: Path | str,
    format: str,
) -> None:
    """Load converted weights into ``model``, strictly.

    BatchNorm ``num_batches_tracked`` counters that old checkpoints lack start at zero (they
    only matter for a momentum of None). Any other missing key, unexpected key or shape mismatch
    raises a :class:`CheckpointError` naming them; the model is left unchanged then.
    """
    expected = model.state_dict()
    weights = dict(converted)
    for key, value in expected.items():
        if key.endswith("num_batches_tracked") and key not in weights:
            weights[key] = torch.zeros_like(value)
    missing = [k for k in expected if k not in weights]
    unexpected = [k for k in weights if k not in expected]
    shapes = [
        f"{k}: checkpoint {list(weights[k].shape)}, model {list(expected[k].shape)}"
        for k in expected
        if k in weights and tuple(weights[k].shape) != tuple(expected[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing weights {_names(missing)}")
    if unexpected:
        problems.append(f"weights the mvg network lacks {_names(unexpected)}")
    if shapes:
        problems.append(f"wrong shapes [{'; '.join(shapes[:4])}{'; ...' if len(shapes) > 4 else ''}] ({len(shapes)} in all)")
    if problems:
        raise CheckpointError(f"{path}: does not fit the {format!r} format: " + "; ".join(problems))
    model.load_state_dict({k: v.to(expected[k].dtype) for k, v in weights.items()}, strict=True)


__all__ = [
    "COST_REG_ENCODER",
    "ConversionError",
    "check_finite",
    "load_converted",
    "negate_scores",
    "read_upstream_state_dict",
    "rename_keys",
    "strip_prefixes",
]
