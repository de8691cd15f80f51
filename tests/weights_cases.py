"""The error cases every ``mvg import-weights`` format is tested on, for the tests/test_weights_*.py.

Each format's test file calls these with its own fixture state, the key it breaks and the mvg or
upstream name the message must carry; what is specific to a format (its refusals, its regexes on
the whole message) stays in its file.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pytest
import torch

from mvg.cli import main as cli_main
from mvg.errors import CheckpointError
from mvg.weights import FORMATS, build_imported


def upstream_checkpoint(fixture: Mapping[str, Any], path: Path, state: Mapping[str, torch.Tensor] | None = None) -> Path:
    """Write ``state`` (default: the fixture's ``state_dict``) as the upstream training scripts save
    it: ``{"epoch", "model": DataParallel state dict (float32), "optimizer"}``."""
    state = fixture["state_dict"] if state is None else state
    model = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    torch.save({"epoch": 1, "model": model, "optimizer": {"state": {}, "param_groups": []}}, path)
    return path


def mvg_batch(fixture: Mapping[str, Any]) -> dict:
    """The fixture's ``inputs`` as an mvg batch (``images_u8`` / 255)."""
    inputs = fixture["inputs"]
    batch = {k: inputs[k] for k in ("intrinsics", "cam_from_world", "depth_values", "depth_min", "depth_max")}
    batch["images"] = inputs["images_u8"].float() / 255.0
    return batch


def import_error(state: Mapping[str, torch.Tensor], format: str, **options: Any) -> str:
    """The message of the :class:`CheckpointError` that importing ``state`` as ``format`` raises."""
    with pytest.raises(CheckpointError) as info:
        build_imported(state, format, **options)
    return str(info.value)


def assert_missing_key_named(
    state: Mapping[str, torch.Tensor], format: str, deleted: str, named: str, **options: Any
) -> None:
    """Without upstream key ``deleted`` the message says "missing" and names ``named``."""
    broken = dict(state)
    del broken[deleted]
    message = import_error(broken, format, **options)
    assert "missing" in message and named in message


def assert_unknown_keys_named(
    state: Mapping[str, torch.Tensor],
    format: str,
    added: Mapping[str, torch.Tensor],
    named: Iterable[str] | None = None,
    **options: Any,
) -> None:
    """With the upstream keys ``added`` the message says "unknown keys" and names each of ``named``
    (default: the ``added`` keys)."""
    message = import_error({**state, **added}, format, **options)
    assert "unknown keys" in message
    assert all(key in message for key in (added if named is None else named)), message


def assert_wrong_shape_named(
    state: Mapping[str, torch.Tensor],
    format: str,
    key: str,
    shape: tuple[int, ...],
    named: str | None,
    **options: Any,
) -> None:
    """With upstream ``key`` zeros of ``shape``, the message says "wrong shapes", names ``named``
    (the mvg key; None: not checked) and the shape."""
    message = import_error({**state, key: torch.zeros(shape)}, format, **options)
    assert "wrong shapes" in message and (named is None or named in message) and str(list(shape)) in message


def cli_import(format: str, ckpt: Path, out: Path, *flags: str) -> int:
    """``mvg import-weights --format FORMAT [FLAGS] --ckpt CKPT --out OUT``'s exit status."""
    return cli_main(["import-weights", "--format", format, *flags, "--ckpt", str(ckpt), "--out", str(out)])


def assert_cli_writes_nothing(capsys: Any, format: str, ckpt: Path, named: str, *flags: str) -> None:
    """The CLI fails on ``ckpt``, names ``named`` on stderr and leaves ``ckpt`` alone in its folder."""
    out = ckpt.parent / "imported.pt"
    assert cli_import(format, ckpt, out, *flags) != 0
    assert named in capsys.readouterr().err
    assert not out.exists()
    assert list(ckpt.parent.iterdir()) == [ckpt]


def installed_formats(exclude: str | None = None) -> list[str]:
    """The formats of :data:`mvg.weights.FORMATS`, less ``exclude``."""
    return [name for name in FORMATS if name != exclude]


def assert_other_formats_name(state: Mapping[str, torch.Tensor], this: str, others: list[str]) -> None:
    """``state`` (a ``this`` checkpoint) imported as each of ``others`` names ``this``."""
    if not others:
        pytest.skip("no other format module is installed to try")
    for name in others:
        assert f"look like format {this!r}" in import_error(state, name), name


__all__ = [
    "assert_cli_writes_nothing",
    "assert_missing_key_named",
    "assert_other_formats_name",
    "assert_unknown_keys_named",
    "assert_wrong_shape_named",
    "cli_import",
    "import_error",
    "installed_formats",
]
