"""``mvg import-weights --format ucsnet``: the imported network reproduces upstream UCSNet's outputs.

The fixture (``tests/fixtures/upstream/ucsnet.pt``, made by ``make_ucsnet.py`` from
touristCheng/UCSNet at the commit it records) holds upstream's seeded state dict at reduced width
(its constructor's ``feat_ext_ch=4, base_chs=[3, 2, 2]``, ``stage_configs=[16, 8, 8]``), a 3-view
64x96 mvg batch, upstream's eval-mode outputs on that batch mapped as its test set maps a sample,
and a probe of upstream's stage regression and thin volume on chosen scores (one-hot pixels, a
range clamped at depth 0).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from mvg.checkpoint import load_model
from mvg.models import build_model
from mvg.models.cascade import StageOutput
from mvg.models.costvolume import regress_depth
from mvg.weights import build_imported, format_module, import_weights
from mvg.weights import ucsnet as fmt
import weights_cases as cases

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FORMAT = "ucsnet"
FIXTURE = Path(__file__).resolve().parent / "fixtures" / "upstream" / "ucsnet.pt"
#: Upstream stage names -> mvg stage keys (both coarse to fine).
STAGES = {"stage1": "4", "stage2": "2", "stage3": "1"}
#: Elementwise relative tolerance of depths; the measured worst is 5e-5 (stage 3, float32 rounding
#: through three stages), the median 2e-6.
DEPTH_RTOL = 1e-4
#: Absolute tolerance of the confidence (a probability mass in [0, 1]); measured worst 1.7e-4.
CONFIDENCE_ATOL = 5e-4


@pytest.fixture(scope="module")
def fixture() -> dict[str, Any]:
    return torch.load(FIXTURE, map_location="cpu", weights_only=True)


def num_depths(fixture: dict[str, Any]) -> tuple[int, ...]:
    """The fixture's hypotheses per stage (not in a state dict: upstream's ``--net_configs``)."""
    return tuple(fixture["upstream_config"]["stage_configs"])


def upstream_checkpoint(fixture: dict[str, Any], path: Path, state: dict[str, torch.Tensor] | None = None) -> Path:
    """Write ``state`` (default: the fixture's) as upstream's train.py saves it."""
    state = fixture["state_dict"] if state is None else state
    torch.save({"epoch": 7, "model": state, "optimizer": {"state": {}, "param_groups": []}}, path)
    return path


def run(model: torch.nn.Module, fixture: dict[str, Any]) -> dict[str, Any]:
    with torch.no_grad():
        return model.eval()(fixture["batch"])


def max_relative(actual: torch.Tensor, expected: torch.Tensor) -> float:
    return float(((actual - expected).abs() / expected.abs()).max())


def check_outputs(model: torch.nn.Module, fixture: dict[str, Any]) -> None:
    outputs = run(model, fixture)
    expected = fixture["outputs"]
    for stage, key in STAGES.items():
        depth = outputs["stage_depths"][key]
        assert depth.shape == expected[stage]["depth"].shape, stage
        err = max_relative(depth, expected[stage]["depth"])
        assert err < DEPTH_RTOL, f"{stage}: max relative depth difference {err:.3g}"
    assert max_relative(outputs["depth"], expected["stage3"]["depth"]) < DEPTH_RTOL
    confidence_err = float((outputs["confidence"] - expected["stage3"]["confidence"]).abs().max())
    assert confidence_err < CONFIDENCE_ATOL, f"max confidence difference {confidence_err:.3g}"


def test_fixture_is_meaningful(fixture):
    """Commit recorded, small, and the outputs are neither flat nor saturated: the thin volumes
    have width and the confidence spans a range."""
    assert fixture["upstream"]["commit"] == fmt.SOURCE["commit"]
    assert FIXTURE.stat().st_size < 1_000_000
    batch = fixture["batch"]
    span = float(batch["depth_max"] - batch["depth_min"])
    for stage in STAGES:
        out = fixture["outputs"][stage]
        assert float(out["depth"].std()) > 0.05 * span, stage
        assert 0.0 < float(out["variance"].median()) < span, stage
        assert 0.2 < float(out["confidence"].mean()) < 0.9 and float(out["confidence"].std()) > 0.1, stage
    # Upstream's depth_values are the batch's [depth_min, depth_max] (its MVSTestSet's [min, max]).
    expected = torch.stack([batch["depth_min"], batch["depth_max"]], dim=1)
    assert torch.equal(fixture["upstream_depth_values"], expected)


def test_import_reproduces_upstream_outputs(fixture, tmp_path):
    """From a file in upstream's checkpoint layout through the whole import path: final depth,
    every stage's depth and the confidence."""
    ckpt = upstream_checkpoint(fixture, tmp_path / "model_000007.ckpt")
    model = import_weights(ckpt, "ucsnet", num_depths=num_depths(fixture))
    assert model.name == "ucsnet" and not model.guided
    config = model.config
    assert config.feature_base_channels == 4 and config.reg_base_channels == (3, 2, 2)
    assert config.min_uncertainty == 0.0 and config.first_stage_range == "depth_range" and config.lamb == 1.5
    check_outputs(model, fixture)


def test_default_hypotheses_do_not_reproduce_upstream(fixture):
    """mvg's default stage 1 (the ends of ``depth_values``) is not upstream's ``[min, max]``: the
    option is what makes the import exact."""
    model = build_imported(
        fixture["state_dict"], "ucsnet", num_depths=num_depths(fixture), first_stage_range="depth_values"
    )
    outputs = run(model, fixture)
    assert max_relative(outputs["stage_depths"]["4"], fixture["outputs"]["stage1"]["depth"]) > 1e-3


def test_thin_volume_matches_upstream_also_when_saturated(fixture):
    """Stage regression and the next thin volume on upstream's probe: with ``min_uncertainty=0``
    one-hot pixels get upstream's zero-width volume and near depth 0 the range is clamped as
    upstream clamps it; mvg's default floor widens exactly the saturated pixels."""
    probe = fixture["thin_volume_probe"]
    model = build_model("ucsnet", num_depths=(8, 8, 8), min_uncertainty=0.0, first_stage_range="depth_range")
    depth_values = probe["depth_values"]
    size = tuple(probe["scores"].shape[-2:])
    hypotheses, _ = model.stage_hypotheses(0, None, depth_values, size)
    torch.testing.assert_close(hypotheses, probe["hypotheses"], rtol=1e-6, atol=1e-6)
    result = regress_depth(-probe["scores"], hypotheses)  # upstream's scores are minus mvg's cost
    torch.testing.assert_close(result.depth, probe["depth"], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(result.confidence, probe["confidence"], rtol=1e-6, atol=1e-6)
    previous = StageOutput(result.depth, result.probability, hypotheses, result.confidence)
    next_size = tuple(probe["next_hypotheses"].shape[-2:])
    thin, _ = model.stage_hypotheses(1, previous, depth_values, next_size)
    torch.testing.assert_close(thin, probe["next_hypotheses"], rtol=1e-6, atol=1e-6)
    zero_width = probe["next_hypotheses"][:, -1, 0, 0] - probe["next_hypotheses"][:, 0, 0, 0]
    assert float(zero_width.abs().max()) < 1e-6
    assert float(probe["next_hypotheses"][0, 0].min()) < 1e-6  # a range clamped at depth 0
    floored = build_model("ucsnet", num_depths=(8, 8, 8), first_stage_range="depth_range")
    widened, _ = floored.stage_hypotheses(1, previous, depth_values, next_size)
    assert float((widened[:, -1, 0, 0] - widened[:, 0, 0, 0]).abs().min()) > 1e-4


def test_conversion_negates_the_score_convolution_exactly(fixture):
    state = fixture["state_dict"]
    converted = fmt.convert(state)
    assert len(converted) == len(state)
    for stage in range(3):
        upstream = state[f"cost_regularization.{stage}.prob.weight"]
        assert torch.equal(converted[f"regularizers.{stage}.prob.weight"], -upstream)
    assert torch.equal(converted["feature.up2.up.0.weight"], state["feature_extraction.deconv1.deconv.conv.weight"])
    assert torch.equal(converted["feature.out4.weight"], state["feature_extraction.out1.weight"])
    running_var = state["cost_regularization.2.conv6.bn.running_var"]
    assert torch.equal(converted["regularizers.2.down3.1.1.running_var"], running_var)


def test_model_config_follows_upstream_test_defaults(fixture):
    config = fmt.model_config(fixture["state_dict"])
    assert config["num_depths"] == (64, 32, 8) and config["lamb"] == 1.5
    assert config["feature_base_channels"] == 4 and config["reg_base_channels"] == (3, 2, 2)


def test_guided_import_without_hints_is_upstream(fixture):
    model = build_imported(fixture["state_dict"], "ucsnet", guided=True, num_depths=num_depths(fixture))
    assert model.guided
    check_outputs(model, fixture)


def test_cli_writes_a_checkpoint_mvg_loads(fixture, tmp_path, capsys):
    """The CLI uses upstream's test.py defaults (64, 32, 8 hypotheses); the written checkpoint
    loads with its config, and at the fixture's hypotheses it reproduces upstream."""
    ckpt = upstream_checkpoint(fixture, tmp_path / "model_000007.ckpt")
    out = tmp_path / "imported.pt"
    assert cases.cli_import(FORMAT, ckpt, out) == 0
    assert "ucsnet" in capsys.readouterr().out
    model, checkpoint = load_model(out)
    assert checkpoint["extra"]["imported_from"]["source"]["commit"] == fmt.SOURCE["commit"]
    assert model.config.num_depths == (64, 32, 8) and model.config.first_stage_range == "depth_range"
    rebuilt = build_model("ucsnet", **{**model.config_dict()["config"], "num_depths": num_depths(fixture)})
    rebuilt.load_state_dict(model.state_dict())
    check_outputs(rebuilt, fixture)


def test_missing_key_is_named(fixture):
    deleted, named = "cost_regularization.1.conv3.bn.running_var", "regularizers.1.down2.0.1.running_var"
    cases.assert_missing_key_named(fixture["state_dict"], FORMAT, deleted, named)


def test_missing_width_key_is_named(fixture):
    state = dict(fixture["state_dict"])
    del state["cost_regularization.2.conv0.conv.weight"]
    message = cases.import_error(state, FORMAT)
    assert "missing key" in message and "cost_regularization.2.conv0.conv.weight" in message


def test_unknown_key_is_named(fixture):
    added = {
        "cost_regularization.0.deconv10.conv.weight": torch.zeros(2, 2, 3, 3, 3),
        "refine_network.conv1.weight": torch.zeros(4, 4, 3, 3),
    }
    cases.assert_unknown_keys_named(fixture["state_dict"], FORMAT, added)


def test_wrong_shape_is_named(fixture):
    state = fixture["state_dict"]
    cases.assert_wrong_shape_named(state, FORMAT, "feature_extraction.out2.weight", (8, 6, 1, 1), "feature.out2.weight")


def test_cli_writes_nothing_on_error(fixture, tmp_path, capsys):
    state = dict(fixture["state_dict"])
    del state["feature_extraction.deconv2.conv.bn.weight"]
    ckpt = upstream_checkpoint(fixture, tmp_path / "broken.ckpt", state)
    cases.assert_cli_writes_nothing(capsys, FORMAT, ckpt, "feature.up1.fuse.1.weight")


def test_other_networks_keys_are_refused():
    """CasMVSNet (``feature.`` FPN) and MVSNet (one unindexed regulariser) are not UCSNet."""
    cas = {
        "feature.inner1.weight": torch.zeros(1),
        "feature.out1.weight": torch.zeros(1),
        "cost_regularization.0.conv0.conv.weight": torch.zeros(1),
    }
    mvsnet = {"feature.conv0.conv.weight": torch.zeros(1), "cost_regularization.conv0.conv.weight": torch.zeros(1)}
    for state in (cas, mvsnet):
        assert not fmt.matches(set(state))
        assert "not a 'ucsnet' checkpoint" in cases.import_error(state, FORMAT)


def test_other_format_names_this_one(fixture):
    """A UCSNet checkpoint imported as another format names 'ucsnet'."""
    state = dict(fixture["state_dict"])
    others = [name for name in cases.installed_formats(FORMAT) if not format_module(name).matches(set(state))]
    cases.assert_other_formats_name(state, FORMAT, others)


def test_bad_options_name_the_field():
    with pytest.raises(ValueError, match="min_uncertainty"):
        build_model("ucsnet", min_uncertainty=-0.1)
    with pytest.raises(ValueError, match="first_stage_range"):
        build_model("ucsnet", first_stage_range="depth_min")
