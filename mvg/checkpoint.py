"""Checkpoints: atomic save, checked load, and rebuilding the model they hold.

A checkpoint is a ``torch.save`` dict, written to a temporary file and renamed onto its path
(:func:`mvg.fsutil.atomic_file`), so a crash during a save leaves the previous checkpoint intact.
It is loaded with ``weights_only=True`` (no arbitrary pickles), after :func:`check_archive` has
checked every member of its zip archive against its CRC, and holds:

========================  ==================================================================
``format``, ``version``   ``"mvg-checkpoint"``, :data:`VERSION`
``model``                 :meth:`mvg.models.MVSModel.config_dict` (name, guided, guidance,
                          config): what :func:`mvg.models.model_from_config` rebuilds
``state_dict``            the model weights (on the CPU)
``optimizer``             optimizer state, or None
``scaler``                AMP grad-scaler state, or None
``step``, ``epoch``       optimisation steps done; epoch of the next step
``config``                the :func:`mvg.config.to_dict` of the run, or None
``rng``                   ``{"torch": ByteTensor, "cuda": [ByteTensor, ...]}`` or None
``extra``                 anything else (plain data), or None
========================  ==================================================================
"""

from __future__ import annotations

import logging
import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from mvg.errors import CheckpointError
from mvg.fsutil import atomic_file
from mvg.models import model_from_config

log = logging.getLogger(__name__)

FORMAT = "mvg-checkpoint"
VERSION = 1
_REQUIRED = ("model", "state_dict", "step")


def _unwrap(model: torch.nn.Module) -> Any:
    """The network inside a DistributedDataParallel / DataParallel wrapper (an MVSModel, checked
    by its callers where it matters)."""
    return getattr(model, "module", model)


def rng_state() -> dict[str, Any]:
    """The torch RNG states (CPU and, when initialised, every CUDA device)."""
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any] | None) -> None:
    """Restore what :func:`rng_state` returned (CUDA states only where CUDA is available)."""
    if not state:
        return
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _cpu(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, Mapping):
        return {k: _cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_cpu(v) for v in value)
    return value


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    scaler: Any = None,
    step: int = 0,
    epoch: int = 0,
    config: Mapping[str, Any] | None = None,
    rng: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint of ``model`` (an :class:`mvg.models.MVSModel`, possibly DDP-wrapped).

    Returns:
        ``path``. The write is atomic: readers see the old file or the new one, never a part.
    """
    net = _unwrap(model)
    if not hasattr(net, "config_dict"):
        raise TypeError(f"model: expected an mvg.models.MVSModel (with config_dict()), got {type(net).__name__}")
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "model": net.config_dict(),
        "state_dict": _cpu(net.state_dict()),
        "optimizer": None if optimizer is None else _cpu(optimizer.state_dict()),
        "scaler": None if scaler is None else scaler.state_dict(),
        "step": int(step),
        "epoch": int(epoch),
        "config": None if config is None else dict(config),
        "rng": None if rng is None else _cpu(dict(rng)),
        "extra": None if extra is None else dict(extra),
    }
    path = Path(path)
    with atomic_file(path) as handle:  # a Python file: a full disk is the OSError that says so
        torch.save(payload, handle)
    log.debug("saved checkpoint %s (step %d)", path, step)
    return path


#: How the file of a PyTorch pickle from before PyTorch 1.6 (``_use_new_zipfile_serialization=False``)
#: begins: pickle protocol 2.
_LEGACY_START = b"\x80\x02"


def _first_bytes(data: bytes) -> str:
    return " ".join(f"{b:02x}" for b in data[:8])


def _text_start(data: bytes) -> str | None:
    """The first line of ``data`` when it reads as text (UTF-8 without NUL bytes), else None."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:  # a multi-byte character cut at the end of the sample
        if exc.start < len(data) - 3:
            return None
        text = data[: exc.start].decode("utf-8")
    if "\x00" in text or not text.strip():
        return None
    printable = sum(ch.isprintable() or ch in "\n\r\t" for ch in text)
    return text.strip().splitlines()[0][:40] if printable >= 0.95 * len(text) else None


def check_archive(path: str | Path) -> str:
    """Check that ``path`` is an intact PyTorch checkpoint file before it is unpickled.

    Returns:
        ``"zip"`` for the zip archive that ``torch.save`` writes (every member read and checked
        against its CRC), ``"legacy"`` for a pickle of the format before PyTorch 1.6 (which
        holds no checksums).

    Raises:
        CheckpointError: naming what the file is: missing, empty, not a torch checkpoint (a
            text file, or an unknown format), or a damaged archive (truncated, a damaged zip
            structure, or a member whose CRC fails, named).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    with open(path, "rb") as handle:
        start = handle.read(512)
    if not start:
        raise CheckpointError(f"{path}: empty file (0 bytes), not a checkpoint")
    if start.startswith(_LEGACY_START):
        return "legacy"
    is_zip = start.startswith(b"PK\x03\x04") or zipfile.is_zipfile(path)
    if not is_zip:
        line = _text_start(start)
        what = f"a text file beginning {line!r}" if line is not None else f"unknown format, first bytes {_first_bytes(start)}"
        raise CheckpointError(f"{path}: not a torch checkpoint ({what})")
    again = "the file is corrupt; copy or download it again"
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        size = path.stat().st_size
        raise CheckpointError(f"{path}: damaged archive ({size} bytes; truncated, or its zip directory is damaged: {exc}; {again})") from None
    with archive:
        for info in archive.infolist():
            try:
                with archive.open(info) as member:  # reading to the end checks the CRC
                    while member.read(1 << 20):
                        pass
            except (zipfile.BadZipFile, EOFError, OSError, ValueError, NotImplementedError) as exc:
                reason = "fails its CRC check" if "CRC" in str(exc) else f"cannot be read ({str(exc)[:1].lower()}{str(exc)[1:]})"
                raise CheckpointError(f"{path}: damaged archive: member {info.filename!r} {reason} ({again})") from None
    return "zip"


def load_checkpoint(
    path: str | Path, *, map_location: str | torch.device = "cpu", model_name: str | None = None
) -> dict[str, Any]:
    """Read and check a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the ``.pt`` file.
        map_location: where tensors are loaded.
        model_name: if given, the checkpoint must hold this network (e.g. ``"cas_mvsnet"``).

    Raises:
        CheckpointError: the file is missing, not a torch checkpoint, a damaged archive
            (:func:`check_archive`), not an mvg checkpoint, of a newer format version, or of
            another model.
    """
    path = Path(path)
    if check_archive(path) != "zip":  # what torch.save writes
        raise CheckpointError(f"{path}: not a readable checkpoint: saved in PyTorch's legacy format, not by mvg")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError, KeyError) as exc:
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip()
        if "weights only load failed" in text.lower():
            reason = "it holds Python objects beyond tensors and plain data"
        else:
            reason = text.splitlines()[0] if text else type(exc).__name__
        raise CheckpointError(f"{path}: not a readable checkpoint (not written by mvg?): {reason}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an mvg checkpoint (no format {FORMAT!r}; was it written by `mvg train`?)")
    version = payload.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r}; this mvg reads versions <= {VERSION}")
    missing = [key for key in _REQUIRED if key not in payload]
    if missing or not isinstance(payload["model"], dict) or "name" not in payload["model"]:
        raise CheckpointError(f"{path}: incomplete mvg checkpoint (missing {missing or ['model.name']})")
    if model_name is not None and payload["model"]["name"] != model_name:
        raise CheckpointError(
            f"{path}: checkpoint of model {payload['model']['name']!r}, expected {model_name!r}"
        )
    return payload


def restore_model(
    model: torch.nn.Module, checkpoint: Mapping[str, Any], *, path: str | Path = "checkpoint", allow_missing: bool = False
) -> list[str]:
    """Load the checkpoint's weights into ``model``, with a clear error on mismatch.

    Strict unless ``allow_missing``: then weights of ``model`` that the checkpoint lacks (e.g. a
    new hint branch) start as the model's ``initialise_new`` sets them (a guided regulariser
    copies the regulariser) or keep their values, and those left fresh are returned; weights the
    model lacks still fail.
    """
    net = _unwrap(model)
    spec = checkpoint["model"]
    if getattr(net, "name", None) != spec["name"]:
        raise CheckpointError(f"{path}: checkpoint of model {spec['name']!r}, but the model is {getattr(net, 'name', '?')!r}")
    try:
        result = net.load_state_dict(checkpoint["state_dict"], strict=False)
    except RuntimeError as exc:  # a tensor of another shape
        raise CheckpointError(f"{path}: weights do not fit this {spec['name']} configuration: {str(exc).splitlines()[-1].strip()}") from None
    if (result.missing_keys and not allow_missing) or result.unexpected_keys:
        raise CheckpointError(
            f"{path}: weights do not fit this {spec['name']} configuration "
            f"(missing {result.missing_keys[:3]}, unexpected {result.unexpected_keys[:3]})"
        )
    missing = list(result.missing_keys)
    return net.initialise_new(missing) if missing and hasattr(net, "initialise_new") else missing


def load_model(
    path: str | Path, device: str | torch.device = "cpu", *, model_name: str | None = None
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Rebuild the network stored in a checkpoint and load its weights.

    Returns:
        ``(model, checkpoint)`` with the model on ``device`` in eval mode.
    """
    checkpoint = load_checkpoint(path, model_name=model_name)
    try:
        model = model_from_config(checkpoint["model"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: cannot rebuild the model it holds: {exc}") from None
    restore_model(model, checkpoint, path=path)
    model.to(device).eval()
    return model, checkpoint


__all__ = [
    "FORMAT",
    "VERSION",
    "check_archive",
    "load_checkpoint",
    "load_model",
    "restore_model",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
]
