"""The shipped recommended model (mvg/checkpoints/recommended.pt) on hand-built scenes.

Known answers: it is a hint pipeline around the upstream DTU PatchmatchNet
(``mvg/checkpoints/patchmatchnet-dtu.pt``: the same spec and weights), under 10 MB, evaluated with
fmvg hints and 4 views by default, its chooser trained (not the fresh one); without hints it is
exactly that network (to the bit); on a scene of planes (:func:`test_models_variance.make_sample`)
its depth off the hints is at least as good as the better of its two candidates alone (the
network's, the fill's) and its confident half errs less than the other; a hint moved far off its
plane does not reach its cleaned fill and costs at most 1 % of the pixels.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mvg.checkpoint import load_checkpoint, load_model
from mvg.evaluate import CONFIDENCE_HALVES, confidence_halves, depth_metrics
from mvg.models.pipeline import HintPipeline
from test_models_variance import make_batch, with_hints, without_hints

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CHECKPOINTS = Path(__file__).resolve().parents[1] / "mvg" / "checkpoints"
CHECKPOINT = CHECKPOINTS / "recommended.pt"


@pytest.fixture(scope="module")
def model() -> HintPipeline:
    model, _ = load_model(CHECKPOINT)
    return model.eval()


@pytest.fixture(scope="module")
def batch() -> dict:
    return make_batch(1, height=64, width=80, views=4, num_depths=32, hint_density=0.03)


def test_what_it_is() -> None:
    assert CHECKPOINT.stat().st_size < 10 * 2**20
    ckpt = load_checkpoint(CHECKPOINT)
    assert ckpt["model"]["name"] == "hint_pipeline"
    assert ckpt["model"]["config"]["fill"] == "bilateral"
    assert ckpt["model"]["config"]["candidates"] == ["network", "fill", "raw fill"]
    dtu = load_checkpoint(CHECKPOINTS / "patchmatchnet-dtu.pt")
    assert ckpt["model"]["config"]["network"] == dtu["model"]
    for key, value in dtu["state_dict"].items():
        assert torch.equal(ckpt["state_dict"][f"network.{key}"], value), key
    data = ckpt["config"]["data"]
    assert (data["guidance"], data["num_views"], data["root"]) == ("fmvg", 4, "")
    fresh = HintPipeline(HintPipeline.Config(network=dtu["model"]))
    assert not torch.equal(ckpt["state_dict"]["chooser.feature_std"], fresh.chooser.feature_std)  # trained


def test_without_hints_it_is_the_upstream_dtu_network(model: HintPipeline, batch: dict) -> None:
    dtu, _ = load_model(CHECKPOINTS / "patchmatchnet-dtu.pt")
    dtu.eval()
    with torch.no_grad():
        for inputs in (without_hints(batch), with_hints(batch, torch.zeros_like(batch["hints"]))):
            model.network.reseed()  # upstream's eval_init="random": the same draws for both
            ours = model(inputs)["depth"]
            dtu.reseed()
            theirs = dtu(inputs)["depth"]
            assert torch.equal(ours, theirs)


def _nonhint_error(depth: torch.Tensor, batch: dict, hints: torch.Tensor) -> float:
    return depth_metrics(depth, batch["depth"][0], hints[0, 0])["err_rel_0.02_nonhint"]


def test_planes_at_least_as_well_as_either_candidate(model: HintPipeline, batch: dict) -> None:
    hints = batch["hints"]
    with torch.no_grad():
        model.network.reseed()
        out = model(batch)
    ours = _nonhint_error(out["depth"][0], batch, hints)
    network = _nonhint_error(out["network_depth"][0], batch, hints)
    fill = _nonhint_error(out["fill"][0], batch, hints)
    assert ours <= min(network, fill) + 0.01, (ours, network, fill)
    halves = confidence_halves(out["depth"][0], out["confidence"][0], batch["depth"][0], hints[0, 0])
    assert halves[CONFIDENCE_HALVES[0]] <= halves[CONFIDENCE_HALVES[1]]


def test_a_hint_far_off_its_plane_barely_matters(model: HintPipeline, batch: dict) -> None:
    hints = batch["hints"]
    v, u = torch.nonzero(hints[0, 0] > 0)[len(torch.nonzero(hints[0, 0])) // 2]
    moved, removed = hints.clone(), hints.clone()
    moved[0, 0, v, u] *= 2.5  # dropped before the (cleaned) fill sees it
    removed[0, 0, v, u] = 0.0
    assert torch.equal(model.clean_hints(moved), model.clean_hints(removed))
    with torch.no_grad():
        model.network.reseed()
        with_moved = model(with_hints(batch, moved))
        model.network.reseed()
        without_it = model(with_hints(batch, removed))
    assert torch.equal(with_moved["fill"], without_it["fill"])
    error_moved = _nonhint_error(with_moved["depth"][0], batch, removed)
    assert error_moved <= _nonhint_error(without_it["depth"][0], batch, removed) + 0.01
