"""Faults: failed writes, damaged or misdirected inputs, and a training run killed mid-write.

- Every command that writes (``import-weights``, ``train``, ``eval --json``, ``reconstruct``,
  ``synth``) on a full disk, a read-only file system, a parent that is a file or an output that is
  a directory ends in one line naming the path and the cause, exit status 3, the previous file
  intact and no temporary file left. The faults are injected where the atomic writes open their
  temporary file (:func:`mvg.fsutil._open_temp`); a real file-size limit (``ulimit -f``, the
  kernel's EFBIG) runs in a subprocess.
- ``mvg import-weights`` refuses an output that is its input (by name, ``./``, ``..``, a symlink
  or a hard link) before reading anything, and damaged upstream files (a bit flipped inside a
  tensor of the zip archive, a damaged header or directory, a truncated, empty, text or random
  file, NaN or inf weights), each named for what it is.
- ``mvg train`` killed with SIGKILL while it writes its checkpoint (hooked to the write, and at a
  random moment) leaves the previous checkpoint intact, and the restarted run (``--resume`` or a
  fresh start in the same folder) removes the temporary file the kill left, and nothing else.
"""

from __future__ import annotations

import errno
import os
import random
import re
import resource
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path
from typing import Any

import pytest
import torch

import mvg
from mvg import fsutil
from mvg.checkpoint import load_checkpoint
from mvg.cli import main
from mvg.errors import EXIT_IO, WriteError
from mvg.weights import import_weights

pytestmark = pytest.mark.usefixtures("one_torch_thread")

UPSTREAM_FIXTURE = Path(__file__).resolve().parent / "fixtures" / "upstream" / "mvsnet_pytorch.pt"
FORMAT = "mvsnet_pytorch"
LOG_LINE = re.compile(r"^[DIWE] mvg[\w.]*: ")
RUN_FILES = {"config.yaml", "last.pt", "metrics.csv"}
TINY_TRAIN = [
    "--model", "mvsnet", "--guidance", "fmvg", "--views", "3", "--density", "0.05", "--device", "cpu",
    "--workers", "0", "--set", "model.options.num_depths=8", "--set", "model.options.feature_base_channels=4",
    "--set", "model.options.reg_base_channels=4", "--log-every", "1",
]  # fmt: skip


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from mvg.data.synth import generate_scene, write_scene

    return write_scene(generate_scene(0, num_views=3, height=64, width=96), tmp_path_factory.mktemp("data") / "scene")


@pytest.fixture(scope="module")
def upstream(tmp_path_factory) -> Path:
    """An upstream MVSNet_pytorch checkpoint as its training script saves it (a zip archive)."""
    fixture = torch.load(UPSTREAM_FIXTURE, weights_only=True)
    path = tmp_path_factory.mktemp("upstream") / "model_000014.ckpt"
    torch.save({"epoch": 14, "model": fixture["state_dict"], "optimizer": {}}, path)
    return path


def _error_line(capsys: Any) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line and not LOG_LINE.match(line)]
    assert len(lines) == 1, lines
    return lines[0]


def _leftovers(root: Path) -> list[Path]:
    """Temporary files of atomic writes anywhere under ``root`` (this build's names, and the
    ``.NAME.XXXX.tmp`` of earlier builds)."""
    return [p for p in root.rglob("*") if fsutil.is_stale_temp(p) or p.name.endswith(".tmp")]


# --- faults injected where a write opens its temporary file -------------------------------------


class _FillingDisk:
    """A temporary file on a disk with ``room`` bytes left: the bytes that fit are written, then
    the write fails with ENOSPC (what a full disk does)."""

    def __init__(self, handle: Any, room: int) -> None:
        self.handle, self.room = handle, room

    def write(self, data: Any) -> int:
        data = bytes(data)
        fits = max(0, min(len(data), self.room))
        self.handle.write(data[:fits])
        self.room -= fits
        if fits < len(data):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return len(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.handle, name)

    def __enter__(self) -> _FillingDisk:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.handle.close()


def full_disk(monkeypatch: Any, *, room: int = 100, only: str | None = None) -> None:
    """Writes of files (named ``only``, or all) fail with ENOSPC after ``room`` bytes."""
    real = fsutil._open_temp

    def open_temp(target: Path) -> tuple[Path, Any]:
        tmp, handle = real(target)
        return (tmp, handle) if only not in (None, target.name) else (tmp, _FillingDisk(handle, room))

    monkeypatch.setattr(fsutil, "_open_temp", open_temp)


def failing_create(monkeypatch: Any, code: int) -> None:
    """Creating any file fails with ``code`` (a read-only file system: EROFS; EACCES; EDQUOT ...)."""

    def open_temp(target: Path) -> tuple[Path, Any]:
        raise OSError(code, os.strerror(code), str(target))

    monkeypatch.setattr(fsutil, "_open_temp", open_temp)


@pytest.mark.parametrize(
    ("code", "cause"),
    [
        (errno.EROFS, "read-only file system"),
        (errno.EACCES, "permission denied"),
        (errno.EDQUOT, "disk quota exceeded"),
        (errno.EFBIG, "file too large (the file-size limit, ulimit -f)"),
        (errno.EIO, "input/output error"),
    ],
)
def test_each_cause_is_named_once_and_the_old_file_stays(tmp_path, monkeypatch, code, cause):
    path = tmp_path / "out.bin"
    path.write_bytes(b"previous")
    failing_create(monkeypatch, code)
    with pytest.raises(WriteError) as info:
        fsutil.atomic_write_bytes(path, b"new")
    assert str(info.value) == f"{path}: cannot write: {cause}"
    assert info.value.errno == code and isinstance(info.value, OSError)
    assert path.read_bytes() == b"previous" and sorted(tmp_path.iterdir()) == [path]


def test_a_disk_that_fills_mid_write_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "out.bin"
    path.write_bytes(b"previous")
    full_disk(monkeypatch, room=1000)
    with pytest.raises(WriteError, match=re.escape(f"{path}: cannot write: no space left on device")):
        fsutil.atomic_write_bytes(path, b"x" * 5000)
    assert path.read_bytes() == b"previous" and sorted(tmp_path.iterdir()) == [path]


def test_a_checkpoint_on_a_full_disk_is_the_same_one_line_error(tmp_path, monkeypatch):
    """torch.save writing to a path reports a full disk as ``RuntimeError: basic_ios::clear``;
    through the Python file of the atomic write it is the OSError, mapped like any other."""
    from mvg.checkpoint import save_checkpoint
    from mvg.models import build_model

    model = build_model("mvsnet", num_depths=4, feature_base_channels=2, reg_base_channels=2)
    path = save_checkpoint(tmp_path / "last.pt", model, step=1)
    before = path.read_bytes()
    full_disk(monkeypatch, room=20_000)
    with pytest.raises(WriteError, match=re.escape(f"{path}: cannot write: no space left on device")):
        save_checkpoint(path, model, step=2)
    assert path.read_bytes() == before and sorted(tmp_path.iterdir()) == [path]


def test_a_parent_that_is_a_file_and_an_output_that_is_a_directory(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(WriteError, match=re.escape(f"{blocker / 'sub' / 'out.txt'}: cannot write: {blocker} is a file, not a directory")):
        fsutil.atomic_write_text(blocker / "sub" / "out.txt", "y")
    (tmp_path / "folder").mkdir()
    with pytest.raises(WriteError, match=re.escape(f"{tmp_path / 'folder'}: cannot write: is a directory")):
        fsutil.atomic_write_text(tmp_path / "folder", "y")
    assert blocker.read_text() == "x" and not _leftovers(tmp_path)


def test_temporary_files_have_a_recognisable_name(tmp_path):
    path = tmp_path / "last.pt"
    with fsutil.atomic_file(path) as handle:
        handle.write(b"data")
        (tmp,) = [p for p in tmp_path.iterdir()]
        assert tmp.name.startswith(".last.pt.mvg-tmp-") and fsutil.is_stale_temp(tmp)
    assert sorted(tmp_path.iterdir()) == [path] and path.read_bytes() == b"data"


def test_remove_stale_temps_removes_only_that_pattern_only_in_that_folder(tmp_path):
    stale = [tmp_path / ".last.pt.mvg-tmp-a1b2_c3", tmp_path / ".metrics.csv.mvg-tmp-zz"]
    kept = [
        tmp_path / "last.pt", tmp_path / ".last.pt.x8k2.tmp", tmp_path / "notes.mvg-tmp-1",
        tmp_path / ".last.pt.mvg-tmp-", tmp_path / "sub" / ".a.pt.mvg-tmp-q",
    ]  # fmt: skip
    (tmp_path / "sub").mkdir()
    for path in stale + kept:
        path.write_bytes(b"x")
    (tmp_path / ".run.mvg-tmp-dir").mkdir()  # a folder of that name is not a temporary file
    assert fsutil.remove_stale_temps(tmp_path) == sorted(stale)
    assert all(p.exists() for p in kept) and (tmp_path / ".run.mvg-tmp-dir").is_dir()
    assert fsutil.remove_stale_temps(tmp_path / "missing") == []


# --- every command that writes ------------------------------------------------------------------


def _argv(command: str, out: Path, scene: Path, upstream: Path) -> list[str]:
    return {
        "import-weights": ["import-weights", "--format", FORMAT, "--ckpt", str(upstream), "--out", str(out)],
        "train": ["train", *TINY_TRAIN, "--data", str(scene), "--iters", "1", "--out", str(out)],
        "eval": ["eval", "--baseline", "interpolation", "--guidance", "fmvg", "--density", "0.05",
                 "--data", str(scene), "--limit", "1", "--json", str(out)],
        "reconstruct": ["reconstruct", "--scene", str(scene), "--baseline", "interpolation", "--guidance", "fmvg",
                        "--density", "0.05", "--views", "3", "--out", str(out)],
        "synth": ["synth", "--views", "2", "--height", "32", "--width", "48", "--out", str(out)],
    }[command]  # fmt: skip


#: Commands whose output is a file (the others write a folder).
FILE_OUTPUTS = {"import-weights": "imported.pt", "eval": "metrics.json"}
COMMANDS = ["import-weights", "train", "eval", "reconstruct", "synth"]


@pytest.mark.parametrize("fault", ["full disk", "read-only", "parent is a file", "output is a directory or file"])
@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_that_writes_says_what_failed_in_one_line(command, fault, scene, upstream, tmp_path, monkeypatch, capsys):
    leaf = FILE_OUTPUTS.get(command, "out")
    out = tmp_path / leaf
    named, cause = out, None
    if fault == "full disk":
        full_disk(monkeypatch)
        cause = "no space left on device"
    elif fault == "read-only":
        failing_create(monkeypatch, errno.EROFS)
        cause = "read-only file system"
    elif fault == "parent is a file":
        (tmp_path / "file").write_text("x")
        out = named = tmp_path / "file" / leaf
        cause = f"{tmp_path / 'file'} is a file, not a directory"
    elif command in FILE_OUTPUTS:
        out.mkdir()
        cause = "is a directory, not a file"
    else:
        out.write_text("x")
        cause = f"{out} is a file, not a directory"
    if command in FILE_OUTPUTS and fault in ("full disk", "read-only"):
        out.write_bytes(b"previous\n")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main(_argv(command, out, scene, upstream)) == EXIT_IO
    line = _error_line(capsys)
    assert line.startswith(f"mvg {command}: error: ") and line.endswith(f": cannot write: {cause}"), line
    assert str(named) in line, line
    assert not _leftovers(tmp_path)
    assert all(p.read_bytes() == content for p, content in before.items())  # nothing was overwritten


def test_a_full_disk_while_resuming_keeps_the_last_checkpoint(scene, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    assert main(["train", *TINY_TRAIN, "--data", str(scene), "--iters", "1", "--out", str(out)]) == 0
    before = (out / "last.pt").read_bytes()
    full_disk(monkeypatch, room=50_000, only="last.pt")
    capsys.readouterr()
    assert main(["train", "--resume", str(out / "last.pt"), "--iters", "2"]) == EXIT_IO
    assert _error_line(capsys) == f"mvg train: error: {out / 'last.pt'}: cannot write: no space left on device"
    assert (out / "last.pt").read_bytes() == before and {p.name for p in out.iterdir()} == RUN_FILES


def _child_env() -> dict[str, str]:
    """The environment of a subprocess that imports the mvg under test."""
    root = str(Path(mvg.__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])), "OMP_NUM_THREADS": "1"}


def test_a_real_file_size_limit_is_the_same_one_line_error(upstream, tmp_path):
    """``ulimit -f`` (the kernel's EFBIG, what a full disk does for any writer): torch.save to a
    path reported it as ``RuntimeError: basic_ios::clear: iostream error`` with a traceback."""
    out = tmp_path / "imported.pt"

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    proc = subprocess.run(
        [sys.executable, "-m", "mvg", "import-weights", "--format", FORMAT, "--ckpt", str(upstream), "--out", str(out)],
        env=_child_env(), capture_output=True, text=True, timeout=300, preexec_fn=limit,
    )  # fmt: skip
    assert proc.returncode == EXIT_IO, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line and not LOG_LINE.match(line)]
    assert lines == [f"mvg import-weights: error: {out}: cannot write: file too large (the file-size limit, ulimit -f)"]
    assert sorted(tmp_path.iterdir()) == []


# --- import-weights: its own input as the output ------------------------------------------------


@pytest.mark.parametrize("variant", ["identical", "dot", "dotdot", "symlinked output", "symlinked input", "hard link"])
def test_import_weights_refuses_to_overwrite_its_input(variant, upstream, tmp_path, monkeypatch, capsys):
    original = upstream.read_bytes()
    ckpt = tmp_path / "upstream.ckpt"
    ckpt.write_bytes(original)
    out: Path | str = ckpt
    if variant == "dot":
        monkeypatch.chdir(tmp_path)
        ckpt, out = Path("upstream.ckpt"), "./upstream.ckpt"
    elif variant == "dotdot":
        (tmp_path / "sub").mkdir()
        out = tmp_path / "sub" / ".." / "upstream.ckpt"
    elif variant == "symlinked output":
        out = tmp_path / "link.pt"
        out.symlink_to(ckpt)
    elif variant == "symlinked input":
        link = tmp_path / "link.ckpt"
        link.symlink_to(ckpt)
        ckpt = link
    elif variant == "hard link":
        out = tmp_path / "hard.pt"
        os.link(ckpt, out)
    capsys.readouterr()
    assert main(["import-weights", "--format", FORMAT, "--ckpt", str(ckpt), "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert line.startswith("mvg import-weights: error: --out: ") and "is the same file as --ckpt" in line, line
    assert (tmp_path / "upstream.ckpt").read_bytes() == original and not _leftovers(tmp_path)


# --- import-weights: damaged upstream files -----------------------------------------------------


def _member_data(path: Path, member: str) -> tuple[int, int]:
    """Offset and size of a stored zip member's bytes in ``path``."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(member)
    raw = path.read_bytes()
    name_len = int.from_bytes(raw[info.header_offset + 26 : info.header_offset + 28], "little")
    extra_len = int.from_bytes(raw[info.header_offset + 28 : info.header_offset + 30], "little")
    return info.header_offset + 30 + name_len + extra_len, info.file_size


def _damage(upstream: Path, tmp_path: Path, kind: str) -> tuple[Path, str]:
    """A copy of ``upstream`` damaged as ``kind``; and the pattern its refusal must match."""
    data = bytearray(upstream.read_bytes())
    path = tmp_path / "damaged.ckpt"
    with zipfile.ZipFile(upstream) as archive:
        members = archive.namelist()
    tensor = next(m for m in members if m.endswith("/data/0"))
    if kind == "bit flipped in a tensor":
        offset, size = _member_data(upstream, tensor)
        data[offset + size // 2] ^= 0x04
        expected = f"damaged archive: member {tensor!r} fails its CRC check"
    elif kind == "damaged local header":
        offset = zipfile.ZipFile(upstream).getinfo(tensor).header_offset
        data[offset : offset + 4] = b"PK\x00\x00"
        expected = f"damaged archive: member {tensor!r} cannot be read"
    elif kind == "damaged central directory":
        data[-22:] = bytes(22)
        expected = "damaged archive"
    elif kind == "truncated":
        del data[len(data) // 2 :]
        expected = "damaged archive"
    elif kind == "empty":
        data = bytearray()
        expected = r"empty file \(0 bytes\)"
    elif kind == "text":
        data = bytearray(b"epoch: 14\nlr: 0.001\n" * 30)
        expected = r"not a torch checkpoint \(a text file beginning 'epoch: 14'\)"
    else:  # random bytes
        data = bytearray(random.Random(30).randbytes(4096))
        expected = r"not a torch checkpoint \(unknown format"
    path.write_bytes(bytes(data))
    return path, expected


@pytest.mark.parametrize(
    "kind",
    ["bit flipped in a tensor", "damaged local header", "damaged central directory", "truncated", "empty", "text", "random bytes"],
)
def test_a_damaged_upstream_file_is_named_for_what_it_is(kind, upstream, tmp_path, capsys):
    path, expected = _damage(upstream, tmp_path, kind)
    out = tmp_path / "imported.pt"
    capsys.readouterr()
    assert main(["import-weights", "--format", FORMAT, "--ckpt", str(path), "--out", str(out)]) == 2
    line = _error_line(capsys)
    assert re.search(expected, line) and str(path) in line, line
    assert "trust-pickle" not in line  # only for a file that really holds other objects
    assert not out.exists()


def test_the_flipped_bit_imports_silently_without_the_check(upstream, tmp_path, monkeypatch):
    """What the CRC check catches: torch reads the damaged member without a word, and the network
    gets one weight that differs from the clean import."""
    path, _ = _damage(upstream, tmp_path, "bit flipped in a tensor")
    monkeypatch.setattr("mvg.weights.common.check_archive", lambda path: "zip")
    damaged, clean = import_weights(path, FORMAT).state_dict(), import_weights(upstream, FORMAT).state_dict()
    differing = [key for key in clean if not torch.equal(clean[key], damaged[key])]
    assert len(differing) == 1
    assert int((clean[differing[0]] != damaged[differing[0]]).sum()) == 1


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_naming_the_tensor(value, tmp_path, capsys):
    fixture = torch.load(UPSTREAM_FIXTURE, weights_only=True)
    state = dict(fixture["state_dict"])
    key = "module.feature.conv2.conv.weight"
    state[key] = state[key].clone()
    state[key].view(-1)[[3, 7]] = value
    path = tmp_path / "diverged.ckpt"
    torch.save({"epoch": 1, "model": state}, path)
    capsys.readouterr()
    assert main(["import-weights", "--format", FORMAT, "--ckpt", str(path), "--out", str(tmp_path / "o.pt")]) == 2
    kind = "NaN" if value != value else "inf"
    assert _error_line(capsys) == (
        f"mvg import-weights: error: {path}: weight {key!r} holds 2 non-finite values ({kind} among its "
        f"{state[key].numel()}); the checkpoint is damaged or its training diverged"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["diverged.ckpt"]


def test_trust_pickle_is_suggested_for_pickled_objects_and_the_legacy_format(upstream, tmp_path, capsys):
    import argparse

    payload = torch.load(upstream, weights_only=True)
    pickled = tmp_path / "with_args.ckpt"
    torch.save({**payload, "args": argparse.Namespace(lr=1e-3)}, pickled)
    legacy = tmp_path / "legacy.ckpt"
    torch.save(payload, legacy, _use_new_zipfile_serialization=False)
    for path, says in ((pickled, "holds pickled Python objects beyond tensors"), (legacy, "saved in PyTorch's legacy format")):
        capsys.readouterr()
        assert main(["import-weights", "--format", FORMAT, "--ckpt", str(path), "--out", str(tmp_path / "o.pt")]) == 2
        line = _error_line(capsys)
        assert says in line and "pass --trust-pickle" in line, line
    assert main(["import-weights", "--format", FORMAT, "--trust-pickle", "--ckpt", str(legacy), "--out", str(tmp_path / "o.pt")]) == 0


# --- mvg train killed with SIGKILL while it writes its checkpoint --------------------------------

_TRAIN_KILLED_IN_SAVE = textwrap.dedent(
    """
    import io, os, signal, sys, torch
    from mvg.cli import main
    real_save, saves = torch.save, []
    def dying_save(obj, f, *args, **kwargs):  # checkpoint number KILL_AT: half of its bytes, then SIGKILL
        saves.append(1)
        if len(saves) < int(os.environ["KILL_AT"]):
            return real_save(obj, f, *args, **kwargs)
        buf = io.BytesIO()
        real_save(obj, buf, *args, **kwargs)
        handle = open(f, "wb") if isinstance(f, (str, os.PathLike)) else f
        handle.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        handle.flush()
        os.kill(os.getpid(), signal.SIGKILL)
    torch.save = dying_save
    sys.exit(main(sys.argv[1:]))
    """
)


def _train_argv(scene: Path, out: Path, iters: int) -> list[str]:
    return ["train", *TINY_TRAIN, "--data", str(scene), "--iters", str(iters), "--checkpoint-every", "1", "--out", str(out)]


def _killed_in_save(scene: Path, out: Path, kill_at: int) -> None:
    """``mvg train`` in a subprocess, killed halfway through writing checkpoint ``kill_at``."""
    proc = subprocess.run(
        [sys.executable, "-c", _TRAIN_KILLED_IN_SAVE, *_train_argv(scene, out, 5)],
        env={**_child_env(), "KILL_AT": str(kill_at)}, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]


def test_a_kill_during_the_checkpoint_write_then_resume(scene, tmp_path):
    out = tmp_path / "run"
    _killed_in_save(scene, out, kill_at=3)
    (stale,) = [p for p in out.iterdir() if p.name not in RUN_FILES]
    assert fsutil.is_stale_temp(stale) and stale.name.startswith(".last.pt.") and stale.stat().st_size > 0
    assert load_checkpoint(out / "last.pt")["step"] == 2  # the last complete checkpoint, intact
    assert main(["train", "--resume", str(out / "last.pt"), "--iters", "3"]) == 0
    assert {p.name for p in out.iterdir()} == RUN_FILES
    assert load_checkpoint(out / "last.pt")["step"] == 3


def test_a_fresh_start_in_the_folder_removes_only_the_stale_temporary(scene, tmp_path):
    out = tmp_path / "run"
    _killed_in_save(scene, out, kill_at=1)  # killed in its first checkpoint: nothing to resume
    assert not (out / "last.pt").exists() and len(_leftovers(out)) == 1
    (out / "notes.txt").write_text("mine")
    (out / ".draft.tmp").write_text("mine too")
    assert main(_train_argv(scene, out, 1)) == 0
    assert {p.name for p in out.iterdir()} == RUN_FILES | {"notes.txt", ".draft.tmp"}
    assert load_checkpoint(out / "last.pt")["step"] == 1


@pytest.mark.parametrize("seed", [0, 1])
def test_a_kill_at_a_random_moment_then_resume(seed, scene, tmp_path):
    """SIGKILL at a random moment of a run that checkpoints every step (often inside a write)."""
    out = tmp_path / "run"
    with subprocess.Popen(
        [sys.executable, "-m", "mvg", *_train_argv(scene, out, 1000)],
        env=_child_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    ) as proc:  # fmt: skip
        try:
            deadline = time.monotonic() + 240
            while not (out / "last.pt").exists() and time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.05)
            time.sleep(random.Random(seed).uniform(0.0, 1.5))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=60)
    step = load_checkpoint(out / "last.pt")["step"]  # whatever the moment, the checkpoint is whole
    assert step >= 1
    assert main(["train", "--resume", str(out / "last.pt"), "--iters", str(step + 1)]) == 0
    assert {p.name for p in out.iterdir()} == RUN_FILES
    assert load_checkpoint(out / "last.pt")["step"] == step + 1
