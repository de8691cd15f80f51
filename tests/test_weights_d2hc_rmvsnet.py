"""``mvg import-weights --format d2hc_rmvsnet``: the imported network reproduces upstream's.

The fixture (``tests/fixtures/upstream/d2hc_rmvsnet.pt``, made by ``make_d2hc_rmvsnet.py`` from
yhw-yhw/D2HC-RMVSNet at the commit it records) holds upstream's seeded real-width ``DrMVSNet``
state dict, a 2-sample 3-view 32x48 input in mvg's conventions, the inputs upstream's network got
(8x12 standardised images, projection matrices at 1/4) and its eval-mode outputs: the published
winner-take-all depth and confidence (``return_depth=True``) and the soft-argmin ones
(``return_depth=False, reg_loss=True``).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mvg.checkpoint import load_model
from mvg.models import build_model
from mvg.models.common import photometric_confidence, upsample_map
from mvg.models.d2hc_rmvsnet import downsample_images, standardize_images, winner_take_all
from mvg.weights import build_imported, format_module, import_weights
from mvg.weights import d2hc_rmvsnet as fmt
import weights_cases as cases
from weights_cases import mvg_batch, upstream_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FORMAT = "d2hc_rmvsnet"
FIXTURES = Path(__file__).resolve().parent / "fixtures" / "upstream"
FIXTURE = FIXTURES / "d2hc_rmvsnet.pt"
RTOL = 1e-4


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, map_location="cpu", weights_only=True)


def run_with_cost(model: torch.nn.Module, batch: dict) -> tuple[dict, torch.Tensor]:
    """The outputs and the regularised cost ``[B, D, h, w]`` (one recurrent step per slice)."""
    costs = []
    handle = model.regularizer.register_forward_hook(lambda m, i, o: costs.append(o[0]))
    try:
        with torch.no_grad():
            outputs = model(batch)
    finally:
        handle.remove()
    return outputs, torch.cat(costs, dim=1)


def assert_close_rel(actual: torch.Tensor, expected: torch.Tensor, rtol: float = RTOL) -> None:
    assert actual.shape == expected.shape
    scale = expected.abs().max().clamp_min(1e-12)
    err = float((actual - expected).abs().max() / scale)
    assert err < rtol, f"max relative difference {err:.3g} >= {rtol}"


def assert_same_planes(depth: torch.Tensor, expected: torch.Tensor, cost: torch.Tensor, planes: torch.Tensor) -> None:
    """Winner-take-all depths are the planes themselves: equal exactly wherever upstream's best
    plane is clear; where its two best costs are within the tolerance, either of them."""
    top = cost.topk(2, dim=1)
    clear = (top.values[:, 0] - top.values[:, 1]) > RTOL * float(cost.abs().max())
    assert float(clear.float().mean()) > 0.9
    assert torch.equal(depth[clear], expected[clear])
    runner_up = torch.gather(planes[:, :, None, None].expand_as(cost), 1, top.indices[:, 1:2]).squeeze(1)
    assert bool(((depth == expected) | (depth == runner_up))[~clear].all())


def check_winner_take_all(model: torch.nn.Module, fixture: dict) -> None:
    """mvg's stage "4" is upstream's output; mvg's full-resolution maps are its upsampling."""
    batch = mvg_batch(fixture)
    outputs, cost = run_with_cost(model.eval(), batch)
    expected = fixture["outputs"]["winner_take_all"]
    size = tuple(batch["images"].shape[-2:])
    assert_close_rel(cost, fixture["outputs"]["cost"])
    assert_same_planes(outputs["stage_depths"]["4"], expected["depth"], fixture["outputs"]["cost"], batch["depth_values"])
    assert_close_rel(outputs["depth"], upsample_map(expected["depth"], size), rtol=1e-6)
    assert torch.equal(outputs["stage_depths"]["1"], outputs["depth"])
    _, confidence = winner_take_all(cost, batch["depth_values"])
    assert_close_rel(confidence, expected["confidence"])
    assert_close_rel(outputs["confidence"], upsample_map(expected["confidence"], size))


def test_fixture_is_meaningful(fixture):
    """The fixture records its upstream commit; its depths use every plane, its confidences vary."""
    assert fixture["upstream"]["commit"] == fmt.SOURCE["commit"]
    assert fixture["upstream"]["config"]["return_depth"] is True
    assert FIXTURE.stat().st_size < 1_000_000
    wta, regression = fixture["outputs"]["winner_take_all"], fixture["outputs"]["soft_argmin"]
    values = fixture["inputs"]["depth_values"]
    assert torch.unique(wta["depth"]).numel() == values.shape[1]
    assert float(wta["confidence"].min()) < 0.2 < 0.5 < float(wta["confidence"].max()) < 0.999
    assert float(regression["depth"].std()) > 0.05 * float(values[0, -1] - values[0, 0])
    assert not any(k.startswith("module.") for k in fixture["state_dict"])


def test_standardised_input_is_upstream_input(fixture):
    """``image_normalization="per_image"`` on mvg's downsampled images is what upstream's network got."""
    images = mvg_batch(fixture)["images"]
    small = standardize_images(downsample_images(images.flatten(0, 1), 4)).unflatten(0, images.shape[:2])
    assert_close_rel(small, fixture["upstream_inputs"]["imgs"], rtol=1e-5)
    means = small.mean(dim=(-2, -1))
    assert float(means.abs().max()) < 1e-5
    assert_close_rel(small.var(dim=(-2, -1), unbiased=False), torch.ones_like(means), rtol=1e-5)


def test_import_reproduces_upstream_outputs(fixture, tmp_path):
    """From a file in upstream's checkpoint layout, through the whole import path."""
    ckpt = upstream_checkpoint(fixture, tmp_path / "model_000004.ckpt")
    model = import_weights(ckpt, "d2hc_rmvsnet")
    assert model.name == "d2hc_rmvsnet" and not model.guided
    assert model.config.image_normalization == "per_image"
    assert model.config.depth_head == "winner_take_all"
    assert model.config.num_depths is None
    check_winner_take_all(model, fixture)


def test_soft_argmin_head_reproduces_upstream_regression(fixture):
    """``depth_head="soft_argmin"`` is upstream's ``reg_loss`` output (expected depth, 4-plane confidence)."""
    model = build_imported(fixture["state_dict"], "d2hc_rmvsnet", depth_head="soft_argmin").eval()
    batch = mvg_batch(fixture)
    outputs, cost = run_with_cost(model, batch)
    expected = fixture["outputs"]["soft_argmin"]
    assert_close_rel(outputs["stage_depths"]["4"], expected["depth"])
    assert_close_rel(photometric_confidence(torch.softmax(cost, dim=1), 4), expected["confidence"])
    assert_close_rel(outputs["confidence"], upsample_map(expected["confidence"], tuple(batch["images"].shape[-2:])))


def test_winner_take_all_trains_on_the_soft_argmin_depth(fixture):
    """In training mode the winner-take-all model gives the differentiable soft-argmin depth (as
    upstream trains on the probability volume); the network has no batch norm, so it is upstream's."""
    model = build_imported(fixture["state_dict"], "d2hc_rmvsnet").train()
    with torch.no_grad():
        outputs = model(mvg_batch(fixture))
    assert_close_rel(outputs["stage_depths"]["4"], fixture["outputs"]["soft_argmin"]["depth"])


def test_mvg_defaults_are_not_upstream(fixture):
    """Without the options the imported weights give other depths (the options are needed)."""
    model = build_imported(
        fixture["state_dict"], "d2hc_rmvsnet", image_normalization="none", depth_head="soft_argmin"
    ).eval()
    with torch.no_grad():
        depth = model(mvg_batch(fixture))["stage_depths"]["4"]
    expected = fixture["outputs"]["soft_argmin"]["depth"]
    assert float((depth - expected).abs().max()) > 0.05


def test_guided_import_without_hints_is_upstream(fixture):
    model = build_imported(fixture["state_dict"], "d2hc_rmvsnet", guided=True)
    assert model.guided
    batch = mvg_batch(fixture)
    hints = torch.zeros(batch["images"].shape[0], 1, *batch["images"].shape[-2:])
    with torch.no_grad():
        outputs = model.eval()({**batch, "hints": hints})
    assert torch.equal(outputs["stage_depths"]["4"], fixture["outputs"]["winner_take_all"]["depth"])


def test_cli_writes_a_checkpoint_mvg_loads(fixture, tmp_path, capsys):
    ckpt = upstream_checkpoint(fixture, tmp_path / "model_000004.ckpt")
    out = tmp_path / "imported.pt"
    assert cases.cli_import(FORMAT, ckpt, out) == 0
    assert "d2hc_rmvsnet" in capsys.readouterr().out
    model, checkpoint = load_model(out)
    assert checkpoint["extra"]["imported_from"]["source"]["commit"] == fmt.SOURCE["commit"]
    assert checkpoint["model"]["config"]["depth_head"] == "winner_take_all"
    check_winner_take_all(model, fixture)


def test_missing_key_is_named(fixture):
    cases.assert_missing_key_named(fixture["state_dict"], FORMAT, "gatenet.1.stem.2.weight", "gate.residual.1.1.weight")


def test_unknown_key_is_named(fixture):
    """A sixth ConvLSTM cell (upstream's UNetPPConvLSTMV3 regulariser) fits nothing."""
    added = {"cost_regularization.cell_list.5.conv.weight": torch.zeros(32, 56, 3, 3)}
    cases.assert_unknown_keys_named(fixture["state_dict"], FORMAT, added)


def test_wrong_shape_is_named(fixture):
    state = fixture["state_dict"]
    cases.assert_wrong_shape_named(state, FORMAT, "feature.conv.weight", (32, 64, 3, 3), "feature.out.weight")


def test_batch_norm_variant_is_refused_with_the_reason(fixture):
    state = dict(fixture["state_dict"])
    state["feature.conv0_0.1.running_mean"] = torch.zeros(16)
    state["feature.conv0_0.1.running_var"] = torch.ones(16)
    message = cases.import_error(state, FORMAT)
    assert "feature.conv0_0.1.running_mean" in message and "gn=False" in message


def test_cli_writes_nothing_on_error(fixture, tmp_path, capsys):
    state = dict(fixture["state_dict"])
    del state["cost_regularization.conv_0.bias"]
    ckpt = upstream_checkpoint(fixture, tmp_path / "broken.ckpt", state)
    cases.assert_cli_writes_nothing(capsys, FORMAT, ckpt, "regularizer.cost.bias")


def test_not_this_format_is_refused(fixture):
    """Keys of a network without the gate and ConvLSTM cells are not taken for D2HC-RMVSNet's."""
    state = {k: v for k, v in fixture["state_dict"].items() if not k.startswith("gatenet.")}
    assert not fmt.matches(state)
    assert "not a 'd2hc_rmvsnet' checkpoint" in cases.import_error(state, FORMAT)


def test_other_format_names_this_one(fixture):
    """A D2HC-RMVSNet checkpoint imported as another format names 'd2hc_rmvsnet'."""
    state = dict(fixture["state_dict"])
    others = [name for name in cases.installed_formats(FORMAT) if not format_module(name).matches(set(state))]
    cases.assert_other_formats_name(state, FORMAT, others)


def test_other_formats_checkpoint_is_named(fixture):
    """Another format's fixture imported as d2hc_rmvsnet names the format its keys look like."""
    from mvg.weights.common import strip_prefixes

    tried = 0
    for name in cases.installed_formats(FORMAT):
        path = FIXTURES / f"{name}.pt"
        if not path.is_file():
            continue
        stored = torch.load(path, map_location="cpu", weights_only=True)
        if "state_dict" not in stored:
            continue  # key shapes only (the PatchmatchNet fixture; its weights are in ../shared)
        state = strip_prefixes(stored["state_dict"])
        if not format_module(name).matches(set(state)):
            continue  # that format's own fixture layout (not this test's concern)
        assert f"look like format '{name}'" in cases.import_error(state, FORMAT), name
        tried += 1
    if not tried:
        pytest.skip("no other format's fixture and module are present")


@pytest.mark.parametrize(("field", "value"), [("depth_head", "median"), ("image_normalization", "imagenet")])
def test_config_rejects_unknown_options(field, value):
    with pytest.raises(ValueError, match=field):
        build_model("d2hc_rmvsnet", **{field: value})
