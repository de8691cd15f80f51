"""``mvg import-weights --format mvsnet_pytorch``: the imported network reproduces upstream's.

The fixture (``tests/fixtures/upstream/mvsnet_pytorch.pt``, made by ``make_mvsnet_pytorch.py``
from xy-guo/MVSNet_pytorch at the commit it records) holds upstream's seeded real-width state dict
(``module.`` keys), a 3-view 64x64 input in mvg's conventions and upstream's eval-mode outputs.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mvg.checkpoint import load_model, restore_model
from mvg.models import build_model
from mvg.models.common import upsample_map
from mvg.models.costvolume import regress_depth
from mvg.weights import build_imported, format_module, import_weights
from mvg.weights import mvsnet_pytorch as fmt
from mvg.weights.common import strip_prefixes
import weights_cases as cases
from weights_cases import mvg_batch, upstream_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FORMAT = "mvsnet_pytorch"
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "upstream" / "mvsnet_pytorch.pt"
RTOL = 1e-4


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, map_location="cpu", weights_only=True)


def run_with_cost(model: torch.nn.Module, batch: dict) -> tuple[dict, torch.Tensor]:
    """The outputs and the regularised cost ``[B, D, h, w]``."""
    costs = []
    handle = model.regularizer.register_forward_hook(lambda m, i, o: costs.append(o))
    try:
        with torch.no_grad():
            outputs = model.eval()(batch)
    finally:
        handle.remove()
    return outputs, costs[0]


def assert_close_rel(actual: torch.Tensor, expected: torch.Tensor, rtol: float = RTOL) -> None:
    scale = expected.abs().max().clamp_min(1e-12)
    err = float((actual - expected).abs().max() / scale)
    assert err < rtol, f"max relative difference {err:.3g} >= {rtol}"


def check_outputs(model: torch.nn.Module, fixture: dict) -> None:
    batch = mvg_batch(fixture)
    outputs, cost = run_with_cost(model, batch)
    depth = fixture["outputs"]["depth"]
    confidence = fixture["outputs"]["photometric_confidence"]
    # Upstream's depth is at 1/4 resolution: mvg's stage "4"; mvg's "depth" is its x4 upsampling.
    assert outputs["stage_depths"]["4"].shape == depth.shape
    assert_close_rel(outputs["stage_depths"]["4"], depth)
    assert_close_rel(outputs["depth"], upsample_map(depth, tuple(batch["images"].shape[-2:])))
    assert_close_rel(outputs["stage_depths"]["1"], outputs["depth"], rtol=1e-7)
    # Confidence at 1/4 (recomputed from the regularised cost, as forward does) and upsampled.
    quarter = regress_depth(cost, batch["depth_values"]).confidence
    assert_close_rel(quarter, confidence)
    assert_close_rel(outputs["confidence"], upsample_map(confidence, tuple(batch["images"].shape[-2:])))


def test_fixture_is_meaningful(fixture):
    """The fixture records its upstream commit and its outputs are neither flat nor one-hot."""
    assert fixture["upstream"]["commit"] == fmt.SOURCE["commit"]
    assert FIXTURE.stat().st_size < 1_000_000
    depth, confidence = fixture["outputs"]["depth"], fixture["outputs"]["photometric_confidence"]
    values = fixture["inputs"]["depth_values"]
    assert float(depth.std()) > 0.1 * float(values[0, -1] - values[0, 0])
    assert float(confidence.min()) < 0.5 < float(confidence.max()) < 0.999
    assert all(k.startswith("module.") for k in fixture["state_dict"])


def test_import_reproduces_upstream_outputs(fixture, tmp_path):
    """From a file in upstream's checkpoint layout, through the whole import path."""
    ckpt = upstream_checkpoint(fixture, tmp_path / "model_000014.ckpt")
    model = import_weights(ckpt, "mvsnet_pytorch")
    assert model.name == "mvsnet" and not model.guided
    assert model.config.loss_stage == "4" and model.config.num_depths is None
    check_outputs(model, fixture)


def test_conversion_rewrites_the_last_convolution_exactly(fixture):
    """Negated weights, dropped bias: the cost is minus upstream's score up to one constant per
    pixel, which is what the softmax cancels."""
    state = strip_prefixes(fixture["state_dict"])
    converted = fmt.convert(state)
    assert torch.equal(converted["regularizer.prob.weight"], -state["cost_regularization.prob.weight"])
    assert float(state["cost_regularization.prob.bias"].abs().max()) > 0
    assert not any("prob.bias" in k for k in converted)
    assert len(converted) == len(state) - 1


def test_guided_import_without_hints_is_upstream(fixture):
    model = build_imported(strip_prefixes(fixture["state_dict"]), "mvsnet_pytorch", guided=True)
    assert model.guided
    check_outputs(model, fixture)


def test_cli_writes_a_checkpoint_mvg_loads(fixture, tmp_path, capsys):
    ckpt = upstream_checkpoint(fixture, tmp_path / "model_000014.ckpt")
    out = tmp_path / "imported.pt"
    assert cases.cli_import(FORMAT, ckpt, out) == 0
    assert "mvsnet" in capsys.readouterr().out
    model, checkpoint = load_model(out)
    assert checkpoint["extra"]["imported_from"]["source"]["commit"] == fmt.SOURCE["commit"]
    check_outputs(model, fixture)
    # What `mvg train --init` does with it for MVSNet's no-hint-safe guided options: without hints
    # the hint branch adds zero and the guided regulariser (a copy of the imported one) is skipped.
    for options in ({"hint_branch": 8}, {"guided_regularizer": True, "guided_features": True}):
        guided = build_model("mvsnet", guided=True, **{**checkpoint["model"]["config"], **options})
        fresh = restore_model(guided, checkpoint, path=out, allow_missing=True)
        assert all(k.startswith("hint_branch.") for k in fresh), fresh
        check_outputs(guided, fixture)


def test_missing_key_is_named(fixture):
    state = strip_prefixes(fixture["state_dict"])
    deleted, named = "cost_regularization.conv4.bn.running_var", "regularizer.down2.1.1.running_var"
    cases.assert_missing_key_named(state, FORMAT, deleted, named)


def test_unknown_key_is_named(fixture):
    state = strip_prefixes(fixture["state_dict"])
    cases.assert_unknown_keys_named(state, FORMAT, {"cost_regularization.conv12.conv.weight": torch.zeros(8, 8, 3, 3, 3)})


def test_wrong_shape_is_named(fixture):
    state = strip_prefixes(fixture["state_dict"])
    cases.assert_wrong_shape_named(state, FORMAT, "feature.conv5.conv.weight", (32, 16, 3, 3), "feature.layers.5.0.weight")


def test_refine_checkpoint_is_refused_with_the_reason(fixture):
    """refine=True cannot run upstream (the fixture records its error), so there is nothing to import."""
    assert fixture["refine"]["error"], "upstream's refine=True ran: the format must support it"
    state = strip_prefixes(fixture["state_dict"])
    state.update({k: torch.zeros(shape) for k, shape in fixture["refine"]["shapes"].items()})
    assert fmt.matches(state)
    message = cases.import_error(state, FORMAT)
    assert "refine_network.conv1.bn.bias" in message and "refine=True" in message


def test_cli_writes_nothing_on_error(fixture, tmp_path, capsys):
    state = dict(fixture["state_dict"])
    del state["module.feature.conv0.bn.weight"]
    ckpt = upstream_checkpoint(fixture, tmp_path / "broken.ckpt", state)
    cases.assert_cli_writes_nothing(capsys, FORMAT, ckpt, "feature.layers.0.1.weight")


def test_not_this_format_is_refused(fixture):
    """Keys of another network (a cascade's) are not taken for MVSNet_pytorch's."""
    state = {f"stage1.{k}": v for k, v in strip_prefixes(fixture["state_dict"]).items()}
    assert not fmt.matches(state)
    assert "not a 'mvsnet_pytorch' checkpoint" in cases.import_error(state, FORMAT)


def test_other_format_names_this_one(fixture):
    """An MVSNet_pytorch checkpoint imported as another format names 'mvsnet_pytorch'."""
    state = strip_prefixes(fixture["state_dict"])
    # Formats that share these key names (none should) are not asked.
    others = [name for name in cases.installed_formats(FORMAT) if not format_module(name).matches(set(state))]
    cases.assert_other_formats_name(state, FORMAT, others)
