"""Every network (the five MVS networks and GuideNet) runs on a device it was not written for, with
no tensor made on a fixed device.

No GPU is needed: PyTorch's ``meta`` device computes shapes only, and an operation that mixes a
``meta`` tensor with a CPU tensor (one created without ``device=``, say) raises, as mixing a CUDA
tensor with a CPU one does. The networks' input checks read values (``bool(...)``), which a meta
tensor has none of; here a shim answers False ("nothing is wrong") and the test checks that these
are the only values read. (The losses pick valid pixels by value, so training backpropagates a
sum of every output instead.)"""

from __future__ import annotations

import traceback
from pathlib import Path
from typing import Any

import pytest
import torch

import mvg
from mvg.device import to_device
from test_models_variance import build, make_batch

META = torch.device("meta")
NETWORKS = ("mvsnet", "cas_mvsnet", "ucsnet", "d2hc_rmvsnet", "patchmatchnet", "guidenet")
#: The package's folder, wherever it is installed (a checkout's own folder may be called mvg too).
PACKAGE = Path(mvg.__file__).resolve().parent


def package_file(filename: str) -> str | None:
    """``filename`` relative to the package folder, ``models/x.py``; None when it is not the package's."""
    path = Path(filename).resolve()
    return path.relative_to(PACKAGE).as_posix() if path.is_relative_to(PACKAGE) else None


@pytest.fixture
def value_reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """``bool()`` of a meta tensor answers False; the ``file:function`` of each such read is listed
    (the innermost frame of the package's own code, a path relative to the package folder)."""
    reads: list[str] = []
    plain = torch.Tensor.__bool__

    def read(self: torch.Tensor) -> bool:
        if self.device.type != "meta":
            return plain(self)
        frames = [(package_file(f.filename), f.name) for f in traceback.extract_stack()]
        path, function = [(p, n) for p, n in frames if p is not None][-1]
        reads.append(f"{path}:{function}")
        return False

    monkeypatch.setattr(torch.Tensor, "__bool__", read)
    return reads


def _backward(model: torch.nn.Module, batch: dict[str, Any], name: str) -> dict[str, torch.device]:
    """Backpropagate the sum of every output of ``model`` on ``batch``; ``{parameter name: its
    gradient's device}`` for the parameters that received one. PatchmatchNet trains on random
    samples, and torch has no random generator on meta, so it runs in evaluation mode (centred
    samples, its default at inference)."""
    out = (model.eval() if name == "patchmatchnet" else model.train())(batch)
    outputs = [out["depth"], out["confidence"], *out["stage_depths"].values()]
    sum(o.sum() for o in outputs).backward()
    return {n: p.grad.device for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("guided", [False, True], ids=["unguided", "guided"])
@pytest.mark.parametrize("name", NETWORKS)
def test_training_and_inference_stay_on_the_batch_device(name: str, guided: bool, value_reads: list[str]) -> None:
    batch = make_batch(1, height=32, width=48, num_depths=16, hint_density=0.08)
    # The same parameters receive gradients as on the CPU, and theirs are on meta.
    cpu = _backward(build(name, guided=guided), batch, name)
    model = build(name, guided=guided).to(META)
    batch = to_device(batch, META)
    on_meta = _backward(model, batch, name)
    assert on_meta.keys() == cpu.keys() and len(cpu) > 0.9 * len(list(model.parameters()))
    assert all(device == META for device in on_meta.values())
    with torch.no_grad():
        out = model.eval()(batch)
    assert out["depth"].shape == out["confidence"].shape == (1, 32, 48)
    assert out["depth"].device == META and out["confidence"].device == META
    # The reads are the input checks (depth range, hypotheses) and nothing per pixel.
    checks = {"models/patchmatchnet.py:forward", "models/d2hc_rmvsnet.py:_hypotheses", "models/guidenet.py:forward"}
    assert set(value_reads) <= checks, value_reads
