"""`mvg import-weights --format casmvsnet`: alibaba/cascade-stereo's CasMVSNet against its own outputs.

The fixture ``tests/fixtures/upstream/casmvsnet.pt`` holds upstream's ``CascadeMVSNet`` with
seeded weights (regulariser width 2), a two-sample, three-view 64x96 input and upstream's outputs
on it (made by ``tests/fixtures/upstream/make_casmvsnet.py``; the upstream commit is recorded in
the file). The imported mvg network must give the same depths and confidence.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mvg.errors import CheckpointError
from mvg.geometry import scale_intrinsics
from mvg.models.cascade import STAGE_KEYS, base_interval
from mvg.weights import FORMATS, build_imported, detect_formats, format_module, import_weights
from mvg.weights import casmvsnet as fmt
import weights_cases as cases

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FIXTURE = Path(__file__).parent / "fixtures" / "upstream" / "casmvsnet.pt"
#: upstream stage name -> mvg stage key (both coarse to fine).
STAGES = dict(zip(("stage1", "stage2", "stage3"), STAGE_KEYS))


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, map_location="cpu", weights_only=True)


def mvg_batch(inputs: dict) -> dict:
    """mvg's batch from the fixture's inputs (images stored as uint8, upstream's /255)."""
    batch = {key: value for key, value in inputs.items() if key != "images_u8"}
    batch["images"] = inputs["images_u8"].float() / 255.0
    return batch


def run(model: torch.nn.Module, inputs: dict) -> dict:
    model.eval()
    with torch.no_grad():
        return model(mvg_batch(inputs))


def assert_matches_upstream(outputs: dict, expected: dict) -> None:
    torch.testing.assert_close(outputs["depth"], expected["depth"], rtol=1e-4, atol=0.0)
    for stage, key in STAGES.items():
        torch.testing.assert_close(outputs["stage_depths"][key], expected[f"{stage}_depth"], rtol=1e-4, atol=0.0)
    # Upstream's "photometric_confidence" is its last stage's, as is mvg's "confidence".
    torch.testing.assert_close(outputs["confidence"], expected["photometric_confidence"], rtol=0.0, atol=1e-4)


def upstream_file(tmp_path: Path, state: dict, name: str = "casmvsnet.ckpt") -> Path:
    """The state dict saved as upstream's train.py saves it."""
    path = tmp_path / name
    torch.save({"epoch": 15, "model": state, "optimizer": {}}, path)
    return path


def test_fixture_records_upstream_commit_and_is_discriminative(fixture):
    assert fixture["upstream"]["repo"] == "alibaba/cascade-stereo"
    assert fixture["upstream"]["commit"] == "2ae7da65515c82025383a0fbee8d6fe063dc7101"
    assert fixture["upstream"]["commit"] in fmt.SOURCE
    # Depths spread over the range [2, 6] (a near-uniform softmax would give ~4 everywhere).
    for stage in STAGES:
        depth = fixture["outputs"][f"{stage}_depth"]
        assert float(depth.std()) > 0.3 and float(depth.min()) < 3.0 and float(depth.max()) > 5.0


def test_upstream_cameras_are_mvg_stage_cameras(fixture):
    """The fixture's upstream proj_matrices (built as its datasets do) are mvg's stage cameras."""
    inputs = fixture["inputs"]
    for stage, key in STAGES.items():
        proj = fixture["proj_matrices"][stage]
        torch.testing.assert_close(proj[:, :, 0], inputs["cam_from_world"], rtol=0, atol=0)
        torch.testing.assert_close(
            proj[:, :, 1, :3, :3], scale_intrinsics(inputs["intrinsics"], 1.0 / int(key)), rtol=0, atol=0
        )
    # Upstream's depth_interval = (depth_values[-1] - depth_values[0]) / D is mvg's base interval.
    values = inputs["depth_values"]
    expected = (float(values[0, -1]) - float(values[0, 0])) / values.shape[1]
    assert base_interval(values).tolist() == pytest.approx([expected] * values.shape[0], rel=1e-6)


def test_model_config_from_shapes(fixture):
    config = fmt.model_config(fixture["state_dict"])
    assert config == {"feature_base_channels": 8, "reg_base_channels": (2, 2, 2)}
    model = build_imported(fixture["state_dict"], "casmvsnet")
    assert model.config.num_depths == tuple(fixture["upstream"]["config"]["ndepths"])
    ratios = fixture["upstream"]["config"]["depth_interals_ratio"]
    assert model.config.interval_ratios == tuple(float(r) for r in ratios)


def test_imported_network_reproduces_upstream_outputs(fixture):
    assert "casmvsnet" in detect_formats(fixture["state_dict"])
    model = build_imported(fixture["state_dict"], "casmvsnet")
    assert_matches_upstream(run(model, fixture["inputs"]), fixture["outputs"])


def test_prob_layer_is_negated(fixture):
    """Upstream's softmax(cost) is mvg's softmax(-cost): the bias-free last conv changes sign."""
    converted = fmt.convert(fixture["state_dict"])
    for stage in range(3):
        upstream = fixture["state_dict"][f"cost_regularization.{stage}.prob.weight"]
        assert torch.equal(converted[f"regularizers.{stage}.prob.weight"], -upstream)


def test_cli_writes_a_checkpoint_that_mvg_loads(fixture, tmp_path):
    from mvg.checkpoint import load_model

    # DataParallel prefixes are stripped too.
    state = {f"module.{key}": value for key, value in fixture["state_dict"].items()}
    out = tmp_path / "imported.pt"
    ckpt = upstream_file(tmp_path, state)
    assert cases.cli_import("casmvsnet", ckpt, out) == 0
    model, checkpoint = load_model(out)
    assert checkpoint["extra"]["imported_from"]["format"] == "casmvsnet"
    assert_matches_upstream(run(model, fixture["inputs"]), fixture["outputs"])


def test_import_weights_from_file(fixture, tmp_path):
    model = import_weights(upstream_file(tmp_path, fixture["state_dict"]), "casmvsnet")
    assert_matches_upstream(run(model, fixture["inputs"]), fixture["outputs"])


def test_missing_key_is_named(fixture):
    state = dict(fixture["state_dict"])
    del state["cost_regularization.1.conv4.bn.running_var"]
    with pytest.raises(CheckpointError, match=r"missing keys \['cost_regularization\.1\.conv4\.bn\.running_var'\]"):
        build_imported(state, "casmvsnet")


def test_unknown_key_is_named(fixture):
    state = dict(fixture["state_dict"])
    state["cost_regularization.1.conv8.conv.weight"] = torch.zeros(2, 2, 3, 3, 3)
    with pytest.raises(CheckpointError, match=r"unknown keys \['cost_regularization\.1\.conv8\.conv\.weight'\]"):
        build_imported(state, "casmvsnet")


def test_wrong_shape_is_named(fixture):
    state = dict(fixture["state_dict"])
    state["feature.out2.weight"] = torch.zeros(16, 32, 1, 1)
    expected = r"wrong shapes \[feature\.out2\.weight: checkpoint \[16, 32, 1, 1\], model \[16, 32, 3, 3\]"
    with pytest.raises(CheckpointError, match=expected):
        build_imported(state, "casmvsnet")


def test_refinement_network_keys_are_refused(fixture):
    state = dict(fixture["state_dict"])
    state["refine_network.conv1.conv.weight"] = torch.zeros(32, 4, 3, 3)
    with pytest.raises(CheckpointError, match=r"refinement network \['refine_network\.conv1\.conv\.weight'\]"):
        build_imported(state, "casmvsnet")


def test_other_checkpoint_is_not_casmvsnet(fixture):
    # An mvg network's own weights are not an upstream CasMVSNet checkpoint.
    from mvg.models import build_model

    state = build_model("cas_mvsnet").state_dict()
    with pytest.raises(CheckpointError, match=r"not a 'casmvsnet' checkpoint"):
        build_imported(state, "casmvsnet")


@pytest.mark.parametrize("other", sorted(set(FORMATS) - {"casmvsnet"}))
def test_casmvsnet_checkpoint_given_as_another_format_names_casmvsnet(fixture, other):
    if format_module(other).matches(set(fixture["state_dict"])):
        pytest.skip(f"format {other!r} accepts CasMVSNet's key pattern")
    with pytest.raises(CheckpointError, match=r"its keys look like format 'casmvsnet'"):
        build_imported(fixture["state_dict"], other)


def test_cli_writes_nothing_on_error(fixture, tmp_path, capsys):
    state = dict(fixture["state_dict"])
    del state["feature.inner2.bias"]
    cases.assert_cli_writes_nothing(capsys, "casmvsnet", upstream_file(tmp_path, state), "feature.inner2.bias")


def test_guided_import_without_hints_is_upstream(fixture):
    """``--guided`` starts a guided network from the weights; with no hint it is upstream's."""
    model = build_imported(fixture["state_dict"], "casmvsnet", guided=True)
    inputs = dict(fixture["inputs"])
    images = inputs["images_u8"]
    inputs["hints"] = torch.zeros(images.shape[0], 1, *images.shape[-2:])
    assert_matches_upstream(run(model, inputs), fixture["outputs"])


def test_pytorch_1_3_grid_sample_default_is_not_reproduced(fixture):
    """mvg samples as upstream's PyTorch 1.2 (align_corners=True); upstream's code under torch >= 1.3
    samples with align_corners=False and moves the fixture's depths by up to ~0.7 %."""
    outputs = run(build_imported(fixture["state_dict"], "casmvsnet"), fixture["inputs"])
    for stage, key in STAGES.items():
        modern = fixture["outputs_align_corners_false"][f"{stage}_depth"]
        relative = ((outputs["stage_depths"][key] - modern).abs() / modern).max()
        assert float(relative) > 1e-3
