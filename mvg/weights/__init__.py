"""Import the published checkpoints of upstream networks as mvg checkpoints.

Each supported format is a module of this package that describes one upstream repository's
checkpoints: how to recognise its key names, which mvg network (and configuration) matches the
upstream model, and how its weights map onto mvg's. :func:`import_weights` reads the upstream file,
checks every key and shape, and returns the mvg network with the weights loaded;
:func:`write_imported` saves it as an ordinary mvg checkpoint (weights only), which ``mvg eval``,
``mvg reconstruct`` and ``mvg train --init`` accept.

A format module defines:

``MODEL``
    the mvg network name (``mvg.models.MODELS``).
``SOURCE``
    where the checkpoints come from (repository and the commit the conversion was verified at).
``matches(keys) -> bool``
    whether a set of (prefix-stripped) upstream keys looks like this format.
``model_config(state_dict) -> dict``
    the mvg ``Config`` fields that reproduce the upstream model (may read shapes).
``convert(state_dict) -> dict[str, Tensor]``
    the weights under mvg's key names (unmatched upstream keys are left out; the caller reports
    them).

Optional, for a format whose files hold one of several networks under its own wrapper:

``RAW_KEYS = True``
    ``matches``, ``model_config`` and ``convert`` see the keys as stored, not prefix-stripped (the
    format recognises its own wrapper, e.g. the ``model.model.`` of a Lightning module). A file
    that such a format matches is refused by the other formats, naming it.
``model_name(state_dict) -> str``
    the mvg network, when it depends on the file (instead of ``MODEL``).
``guidance(state_dict) -> GuidanceConfig``
    the guidance of a guided import when the caller gives none.

>>> from mvg.weights import import_weights  # doctest: +SKIP
>>> model = import_weights("params_000007.ckpt", "patchmatchnet")  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

from mvg.errors import CheckpointError

#: format name -> module under mvg.weights (a static table, imported on first use).
FORMATS: dict[str, str] = {
    "patchmatchnet": "patchmatchnet",
    "mvsnet_pytorch": "mvsnet_pytorch",
    "casmvsnet": "casmvsnet",
    "ucsnet": "ucsnet",
    "d2hc_rmvsnet": "d2hc_rmvsnet",
    "guided_mvs": "guided_mvs",
}


def format_module(name: str) -> ModuleType:
    """The module that handles format ``name``."""
    if name not in FORMATS:
        raise ValueError(f"format: unknown checkpoint format {name!r}; expected one of {sorted(FORMATS)}")
    return importlib.import_module(f"mvg.weights.{FORMATS[name]}")


def _available_formats() -> dict[str, ModuleType]:
    return {name: format_module(name) for name in FORMATS}


def _keys_seen_by(module: ModuleType, keys: Any) -> set[str]:
    """The keys a format's ``matches`` sees: as stored for a ``RAW_KEYS`` format, else prefix-stripped."""
    # lazy: torch (mvg.weights lists its formats without it)
    from mvg.weights.common import strip_prefixes

    if getattr(module, "RAW_KEYS", False):
        return set(keys)
    return set(strip_prefixes(dict.fromkeys(keys)))


def detect_formats(keys: Any) -> list[str]:
    """The formats whose key pattern ``keys`` (upstream names, as stored or prefix-stripped) matches."""
    key_list = list(keys)
    return [name for name, module in _available_formats().items() if module.matches(_keys_seen_by(module, key_list))]


def import_weights(
    path: str | Path,
    format: str,
    *,
    guided: bool = False,
    guidance: Any = None,
    trust_pickle: bool = False,
    **config: Any,
) -> Any:
    """Read an upstream checkpoint and return the matching mvg network with its weights.

    Args:
        path: the upstream checkpoint file (a torch pickle).
        format: one of :data:`FORMATS`.
        guided: build the guided variant (the upstream weights of an unguided network then start
            a guided one; the paper's guided checkpoints need it).
        guidance: a :class:`mvg.modulation.GuidanceConfig` or its dict, for a guided model.
        trust_pickle: read a file that holds arbitrary pickled objects (trusted sources only).
        **config: mvg ``Config`` fields that override the ones derived from the upstream model.

    Raises:
        CheckpointError: the file is not readable (empty, not a torch checkpoint, a damaged
            archive), a weight holds NaN or inf, or its keys or shapes do not fit the format
            (the message names them, and the format the keys look like if another).
    """
    # lazy: torch (mvg.weights lists its formats without it)
    from mvg.weights.common import read_upstream_state_dict

    module = format_module(format)
    state = read_upstream_state_dict(path, trust_pickle=trust_pickle)
    return build_imported(state, format, module=module, path=Path(path), guided=guided, guidance=guidance, **config)


def build_imported(
    state: Mapping[str, Any],
    format: str,
    *,
    module: ModuleType | None = None,
    path: Path | str = "checkpoint",
    guided: bool = False,
    guidance: Any = None,
    **config: Any,
) -> Any:
    """:func:`import_weights` on a state dict already read (keys as stored, or prefix-stripped)."""
    # lazy: torch (mvg.weights lists its formats without it)
    from mvg.models import build_model
    from mvg.weights.common import ConversionError, check_finite, load_converted, strip_prefixes

    module = module or format_module(format)
    check_finite(state, path)
    stored = state
    raw_keys = getattr(module, "RAW_KEYS", False)
    if not raw_keys:
        state = strip_prefixes(stored)
    if not module.matches(set(state)):
        others = [name for name in detect_formats(stored) if name != format]
        hint = f"; its keys look like format {others[0]!r}" if others else ""
        sample = sorted(state)[:3]
        raise CheckpointError(f"{path}: not a {format!r} checkpoint (keys such as {sample}){hint}")
    if not raw_keys:
        # A file that a format with its own wrapper recognises is that format's (same networks, other rules).
        specific = [
            name for name, other in _available_formats().items()
            if name != format and getattr(other, "RAW_KEYS", False) and other.matches(set(stored))
        ]  # fmt: skip
        if specific:
            raise CheckpointError(
                f"{path}: its keys look like format {specific[0]!r}, not {format!r} "
                f"(keys such as {sorted(stored)[:2]}); import it with format {specific[0]!r}"
            )
    try:
        model_config = {**module.model_config(state), **config}
        converted = module.convert(state)
        name = module.model_name(state) if hasattr(module, "model_name") else module.MODEL
        if guided and guidance is None and hasattr(module, "guidance"):
            guidance = module.guidance(state)
    except ConversionError as exc:
        raise CheckpointError(f"{path}: does not fit the {format!r} format: {exc}") from None
    model = build_model(name, guided=guided, guidance=guidance, **model_config)
    load_converted(model, converted, path=path, format=format)
    return model


def write_imported(model: Any, out: str | Path, *, source: str | Path, format: str) -> Path:
    """Save an imported network as a weights-only mvg checkpoint (atomically)."""
    # lazy: torch (mvg.weights lists its formats without it)
    from mvg.checkpoint import save_checkpoint

    module = format_module(format)
    extra = {"imported_from": {"file": str(source), "format": format, "source": module.SOURCE}}
    return save_checkpoint(out, model, extra=extra)


__all__ = ["FORMATS", "build_imported", "detect_formats", "format_module", "import_weights", "write_imported"]
