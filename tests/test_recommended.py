"""The shipped recommended model (mvg/checkpoints/recommended.pt) on hand-built scenes.

Known answers: it is a hint blend (bilateral prior guided by the network's depth) around a guided
PatchmatchNet with the upstream DTU PatchmatchNet for samples without hints, under 10 MB, evaluated with fmvg hints and 4 views by default; without
hints it is exactly ``mvg/checkpoints/patchmatchnet-dtu.pt`` (to the bit); on a scene of
planes (:func:`test_models_variance.make_sample`) its depth off the hints is at least as good as
the hints' own linear interpolation, and a hint moved far off its plane does not change it.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mvg.fills import interpolate_hints
from mvg.checkpoint import load_checkpoint, load_model
from mvg.evaluate import depth_metrics
from mvg.models.blend import HintBlend
from test_models_variance import make_batch, with_hints, without_hints

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CHECKPOINTS = Path(__file__).resolve().parents[1] / "mvg" / "checkpoints"
CHECKPOINT = CHECKPOINTS / "recommended.pt"


@pytest.fixture(scope="module")
def model() -> HintBlend:
    model, _ = load_model(CHECKPOINT)
    return model.eval()


@pytest.fixture(scope="module")
def batch() -> dict:
    return make_batch(1, height=64, width=80, views=4, num_depths=32, hint_density=0.03)


def test_what_it_is() -> None:
    assert CHECKPOINT.stat().st_size < 10 * 2**20
    ckpt = load_checkpoint(CHECKPOINT)
    assert ckpt["model"]["name"] == "hint_blend"
    assert ckpt["model"]["config"]["prior"] == "bilateral_mvs"
    network = ckpt["model"]["config"]["network"]
    assert network["name"] == "fallback"
    guided, unguided = network["config"]["guided_model"], network["config"]["unguided_model"]
    assert (guided["name"], guided["guided"]) == ("patchmatchnet", True)
    assert unguided == load_checkpoint(CHECKPOINTS / "patchmatchnet-dtu.pt")["model"]
    data = ckpt["config"]["data"]
    assert (data["guidance"], data["num_views"], data["root"]) == ("fmvg", 4, "")


def test_without_hints_it_is_the_upstream_dtu_network(model: HintBlend, batch: dict) -> None:
    dtu, _ = load_model(CHECKPOINTS / "patchmatchnet-dtu.pt")
    dtu.eval()
    with torch.no_grad():
        for inputs in (without_hints(batch), with_hints(batch, torch.zeros_like(batch["hints"]))):
            model.network.unguided_net.reseed()  # upstream's eval_init="random": the same draws for both
            ours = model(inputs)["depth"]
            dtu.reseed()
            theirs = dtu(inputs)["depth"]
            assert torch.equal(ours, theirs)


def _nonhint_error(depth: torch.Tensor, batch: dict, hints: torch.Tensor) -> float:
    return depth_metrics(depth, batch["depth"][0], hints[0, 0])["err_rel_0.02_nonhint"]


def test_planes_at_least_as_well_as_interpolation(model: HintBlend, batch: dict) -> None:
    hints = batch["hints"]
    with torch.no_grad():
        model.network.guided_net.reseed()
        ours = model(batch)["depth"][0]
    interpolated = torch.from_numpy(interpolate_hints(hints[0, 0].numpy()))
    assert _nonhint_error(ours, batch, hints) <= _nonhint_error(interpolated, batch, hints) + 1e-6
    v, u = torch.nonzero(hints[0, 0] > 0)[len(torch.nonzero(hints[0, 0])) // 2]
    moved, removed = hints.clone(), hints.clone()
    moved[0, 0, v, u] *= 2.5  # a hint far off its plane: dropped before the network and the prior
    removed[0, 0, v, u] = 0.0
    assert torch.equal(model.clean_hints(moved), model.clean_hints(removed))
    with torch.no_grad():
        model.network.guided_net.reseed()
        with_moved = model(with_hints(batch, moved))["depth"]
        model.network.guided_net.reseed()
        without_it = model(with_hints(batch, removed))["depth"]
    assert torch.equal(with_moved, without_it)
