"""Checkpoints: round trip, clear errors, and atomicity under a kill during the save."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import pytest
import torch

from mvg.checkpoint import load_checkpoint, load_model, restore_model, rng_state, save_checkpoint, set_rng_state
from mvg.errors import CheckpointError
from mvg.models import build_model
from mvg.modulation import GuidanceConfig

REPO_ROOT = Path(__file__).resolve().parents[1]
TINY = {"num_depths": 4, "feature_base_channels": 2, "reg_base_channels": 2}


def _tiny(guided: bool = False, seed: int = 0, **overrides):
    torch.manual_seed(seed)
    return build_model("mvsnet", guided=guided, guidance=GuidanceConfig(k=5.0, c=2.0, stages=(1,)), **{**TINY, **overrides})


def test_round_trip_rebuilds_the_same_model(tmp_path):
    model = _tiny(guided=True)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    path = save_checkpoint(
        tmp_path / "a.pt", model, optimizer=optimizer, step=7, epoch=2, config={"train": {"lr": 1e-3}}, rng=rng_state()
    )
    loaded, ckpt = load_model(path, "cpu")
    assert type(loaded) is type(model) and not loaded.training
    assert loaded.guided and loaded.guidance == GuidanceConfig(k=5.0, c=2.0, stages=(1,))
    assert loaded.config == model.config
    for (k1, v1), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k1 == k2 and torch.equal(v1, v2)
    assert ckpt["step"] == 7 and ckpt["epoch"] == 2 and ckpt["config"] == {"train": {"lr": 1e-3}}
    assert ckpt["optimizer"]["param_groups"][0]["lr"] == 1e-3


def test_rng_state_round_trip():
    state = rng_state()
    a = torch.rand(5)
    set_rng_state(state)
    assert torch.equal(torch.rand(5), a)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", r"empty file \(0 bytes\)"),
        (b"garbage" * 100, r"not a torch checkpoint \(a text file beginning 'garbagegarbage"),
        (bytes(range(256)) * 4, r"not a torch checkpoint \(unknown format, first bytes 00 01 02 03"),
    ],
)
def test_corrupt_file(tmp_path, content, message):
    path = tmp_path / "bad.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=f"{re.escape(str(path))}: {message}"):
        load_checkpoint(path)


def test_a_bit_flipped_inside_a_tensor_is_refused_naming_the_member(tmp_path):
    """torch.load reads a zip member whose bytes changed without a word; its CRC does not match."""
    path = save_checkpoint(tmp_path / "a.pt", _tiny())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(next(n for n in archive.namelist() if n.endswith("/data/0")))
    data = bytearray(path.read_bytes())
    name_len, extra_len = (int.from_bytes(data[info.header_offset + i : info.header_offset + i + 2], "little") for i in (26, 28))
    data[info.header_offset + 30 + name_len + extra_len + info.file_size // 2] ^= 0x01
    path.write_bytes(bytes(data))
    torch.load(path, weights_only=True)  # no complaint from torch
    with pytest.raises(CheckpointError, match=re.escape(f"{path}: damaged archive: member {info.filename!r} fails its CRC check")):
        load_checkpoint(path)


def test_truncated_file(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", _tiny())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=str(path.name)):
        load_checkpoint(path)


def test_foreign_torch_file(tmp_path):
    path = tmp_path / "lightning.ckpt"
    torch.save({"global_step": 3, "state_dict": _tiny().state_dict()}, path)
    with pytest.raises(CheckpointError, match="not an mvg checkpoint"):
        load_checkpoint(path)


class _Opaque:
    """An arbitrary Python object: a weights-only load must refuse it."""


def test_file_with_arbitrary_objects(tmp_path):
    path = tmp_path / "pickled.pt"
    torch.save({"format": "mvg-checkpoint", "thing": _Opaque()}, path)
    with pytest.raises(CheckpointError, match="holds Python objects beyond tensors"):
        load_checkpoint(path)


def test_checkpoint_of_another_model(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", _tiny())
    with pytest.raises(CheckpointError, match="'mvsnet', expected 'cas_mvsnet'"):
        load_model(path, "cpu", model_name="cas_mvsnet")
    with pytest.raises(CheckpointError, match="do not fit"):
        restore_model(_tiny(feature_base_channels=3), load_checkpoint(path), path=path)


_KILLED_SAVE = textwrap.dedent(
    """
    import io, os, signal, sys, torch
    from mvg.checkpoint import save_checkpoint
    from mvg.models import build_model
    torch.manual_seed(0)
    model = build_model("mvsnet", num_depths=4, feature_base_channels=2, reg_base_channels=2)
    path = sys.argv[1]
    save_checkpoint(path, model, step=1)          # the previous, complete checkpoint
    real_save = torch.save
    def dying_save(obj, f, *args, **kwargs):      # write half of the bytes, then die hard
        buf = io.BytesIO()
        real_save(obj, buf, *args, **kwargs)
        handle = open(f, "wb") if isinstance(f, (str, os.PathLike)) else f
        handle.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        handle.flush()
        os.fsync(handle.fileno())
        os.kill(os.getpid(), signal.SIGKILL)
    torch.save = dying_save
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    save_checkpoint(path, model, step=2)
    """
)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def test_kill_during_save_leaves_previous_checkpoint(tmp_path):
    path = tmp_path / "last.pt"
    proc = subprocess.run([sys.executable, "-c", _KILLED_SAVE, str(path)], env=_env(), capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    # the half-written temporary is there, next to an intact previous checkpoint
    leftovers = [p for p in tmp_path.iterdir() if p.name != "last.pt"]
    assert len(leftovers) == 1 and leftovers[0].stat().st_size > 0
    assert leftovers[0].name.startswith(".last.pt.mvg-tmp-")  # what mvg train removes when it restarts
    ckpt = load_checkpoint(path)
    assert ckpt["step"] == 1
    model, _ = load_model(path)
    reference = _tiny(seed=0)
    for v1, v2 in zip(model.state_dict().values(), reference.state_dict().values()):
        assert torch.equal(v1, v2)


_SAVE_LOOP = textwrap.dedent(
    """
    import sys, torch
    from mvg.checkpoint import save_checkpoint
    from mvg.models import build_model
    model = build_model("mvsnet", num_depths=4, feature_base_channels=2, reg_base_channels=2)
    big = {"ballast": torch.zeros(4_000_000)}  # 16 MB, so that a kill often lands inside a write
    step = 0
    while True:
        step += 1
        save_checkpoint(sys.argv[1], model, step=step, extra=big)
        print(step, flush=True)
    """
)


def test_kill_at_a_random_moment_of_repeated_saves(tmp_path):
    path = tmp_path / "last.pt"
    with subprocess.Popen([sys.executable, "-c", _SAVE_LOOP, str(path)], env=_env(), stdout=subprocess.PIPE) as proc:
        try:
            assert proc.stdout is not None
            first = proc.stdout.readline()  # one complete checkpoint exists
            assert first.strip() == b"1"
            time.sleep(0.7)
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
    assert load_checkpoint(path)["step"] >= 1


SHIPPED = sorted((REPO_ROOT / "checkpoints").glob("*.pt")) + sorted((REPO_ROOT / "mvg" / "checkpoints").glob("*.pt"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_shipped_checkpoint_loads_and_predicts_a_depth_map(path, one_torch_thread):
    from test_models_variance import make_batch

    model, checkpoint = load_model(path)
    stem = path.stem.split("-")
    fallback = model.name == "fallback"  # a guided and an unguided network (mvg fallback)
    imported = (checkpoint.get("extra") or {}).get("imported_from") is not None  # <model>-<dataset>.pt
    if stem[0] != "recommended":  # <model>-<hints>[-variant].pt (recommended.pt: test_recommended.py)
        assert (model.guided_net.name if fallback else model.name) == stem[0]
        assert imported or model.guided == (stem[1] != "none")
    batch = make_batch(1, height=64, width=96, num_depths=16, hint_density=0.03)
    with torch.no_grad():
        depth = model(batch)["depth"]
        if fallback:
            empty = {**batch, "hints": torch.zeros_like(batch["hints"])}
            assert torch.equal(model(empty)["depth"], model.unguided_net(empty)["depth"])
            assert torch.equal(depth, model.guided_net(batch)["depth"])
    assert depth.shape == (1, 64, 96) and bool(torch.isfinite(depth).all())
    # Cascade stages sweep around their coarser estimate, unclamped as the authors trained them, so
    # a pixel may leave the batch's range on this random scene; the map as a whole may not.
    low, high = float(batch["depth_min"][0]), float(batch["depth_max"][0])
    assert low <= float(depth.median()) <= high
