"""``mvg import-weights --format guided_mvs --guided``: the authors' guided networks, reproduced.

Each fixture ``tests/fixtures/upstream/guided_mvs_<network>.pt`` (made by ``make_guided_mvs.py``
from andreaconti/multi-view-guided-multi-view-stereo at the commit it records) holds the authors'
seeded network under the keys of their released Lightning files (``model.model.<key>``), a
1-sample 3-view 64x96 input with a 3 % hint map, and the network's eval-mode outputs with the
hints, without them, and under PyTorch <= 1.2's ``grid_sample`` default (the fixture's outputs are
under the authors' PyTorch 1.8 one; see ``mvg/weights/guided_mvs.py``).
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mvg.checkpoint import load_model
from mvg.errors import CheckpointError
from mvg.modulation import GuidanceConfig
from mvg.weights import build_imported, detect_formats, import_weights
from mvg.weights import guided_mvs as fmt
import weights_cases as cases

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FORMAT = "guided_mvs"
FIXTURES = Path(__file__).resolve().parent / "fixtures" / "upstream"
RTOL = 1e-4
#: The authors' stage names -> mvg's stage keys (per network).
STAGES = {
    "mvsnet": {"stage_0": "1"},
    "cas_mvsnet": {"stage_2": "4", "stage_1": "2", "stage_0": "1"},
    "ucsnet": {"stage_2": "4", "stage_1": "2", "stage_0": "1"},
    "d2hc_rmvsnet": {"stage_0": "1"},
    "patchmatchnet": {"stage_0": "1"},
}
#: PatchmatchNet's iterations: the authors' name -> (mvg iteration_depths key, index).
ITERATIONS = {
    "patchmatch_stage_3_iter0": ("8", 0),
    "patchmatch_stage_3_iter1": ("8", 1),
    "patchmatch_stage_2_iter0": ("4", 0),
    "patchmatch_stage_2_iter1": ("4", 1),
    "patchmatch_stage_1_iter0": ("2", 0),
}
VERIFIED = sorted(STAGES)


def load_fixture(network: str) -> dict:
    path = FIXTURES / f"guided_mvs_{network}.pt"
    if not path.is_file():
        pytest.skip(f"{path.name} is absent (make_guided_mvs.py writes it)")
    return torch.load(path, map_location="cpu", weights_only=True)


def released_checkpoint(fixture: dict, path: Path, state: dict | None = None) -> Path:
    """``state`` (default: the fixture's) as the authors' Lightning ``on_train_end`` saves it."""
    state = fixture["state_dict"] if state is None else state
    weights = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    torch.save({"global_step": 1000, "state_dict": weights}, path)
    return path


def mvg_batch(fixture: dict, *, hints: bool = True) -> dict:
    inputs = fixture["inputs"]
    batch = {k: inputs[k] for k in ("intrinsics", "cam_from_world", "depth_values", "depth_min", "depth_max")}
    batch["images"] = inputs["images_u8"].float() / 255.0
    batch["hints"] = inputs["hints"] if hints else torch.zeros_like(inputs["hints"])
    return batch


def relative_error(actual: torch.Tensor, expected: torch.Tensor) -> float:
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    return float((actual - expected).abs().max() / expected.abs().max().clamp_min(1e-12))


def run(model: torch.nn.Module, batch: dict, fixture: dict) -> dict:
    """Eval-mode outputs; PatchmatchNet's initial samples continue the RNG state the authors' run
    started from (theirs come from the global RNG)."""
    if model.name == "patchmatchnet":
        model.reseed(state=fixture["rng_state"])
    with torch.no_grad():
        return model.eval()(batch)


def check_outputs(network: str, outputs: dict, expected: dict, rtol: float = RTOL) -> None:
    for theirs, ours in STAGES[network].items():
        err = relative_error(outputs["stage_depths"][ours], expected[theirs])
        assert err < rtol, f"{network} stage {theirs} (mvg {ours}): max relative difference {err:.3g}"
    assert relative_error(outputs["depth"], expected["stage_0"]) < rtol
    for theirs, (key, index) in ITERATIONS.items() if network == "patchmatchnet" else ():
        err = relative_error(outputs["iteration_depths"][key][index], expected[theirs])
        assert err < rtol, f"{network} {theirs}: max relative difference {err:.3g}"
    conf = float((outputs["confidence"] - expected["confidence"]).abs().max())
    assert conf < rtol, f"{network} confidence: max abs difference {conf:.3g}"


@pytest.mark.parametrize("network", VERIFIED)
def test_fixture_is_meaningful(network):
    """The commit is recorded, the file is small, and the hints move the authors' depth."""
    fixture = load_fixture(network)
    assert fixture["upstream"]["commit"] == fmt.SOURCE["commit"] and fixture["network"] == network
    assert (FIXTURES / f"guided_mvs_{network}.pt").stat().st_size < 1_000_000
    assert all(k.startswith("model.model.") for k in fixture["state_dict"])
    density = float((fixture["inputs"]["hints"] > 0).float().mean())
    assert 0.02 < density < 0.04
    moved = (fixture["outputs"]["stage_0"] - fixture["outputs_unguided"]["stage_0"]).abs().max()
    assert float(moved) > 0.1


@pytest.mark.parametrize("network", VERIFIED)
def test_guided_import_reproduces_the_authors_network(network, tmp_path):
    """Through the whole import path, from a file laid out as the released checkpoints."""
    fixture = load_fixture(network)
    model = import_weights(released_checkpoint(fixture, tmp_path / "model.ckpt"), "guided_mvs", guided=True)
    assert model.name == network and model.guided
    assert model.guidance == GuidanceConfig.reference()
    guided = run(model, mvg_batch(fixture), fixture)
    check_outputs(network, guided, fixture["outputs"])
    # The modulation itself: what the hints change, mvg against the authors' (1 % of its size).
    unguided = run(model, mvg_batch(fixture, hints=False), fixture)
    check_outputs(network, unguided, fixture["outputs_unguided"])
    ours = guided["depth"] - unguided["depth"]
    theirs = fixture["outputs"]["stage_0"] - fixture["outputs_unguided"]["stage_0"]
    assert relative_error(ours, theirs) < 1e-2


#: The option that gives PyTorch <= 1.2's grid_sample default (align_corners=True) per network.
OTHER_GRID_SAMPLE = {"patchmatchnet": {"neighbor_align_corners": True}}


@pytest.mark.parametrize("network", VERIFIED)
def test_grid_sample_default_of_the_authors_environment(network):
    """The authors ran PyTorch 1.8: grid_sample(align_corners=False) under warps normalised for
    True. The import reproduces that (``warp_align_corners=False``; PatchmatchNet's neighbour grids:
    ``neighbor_align_corners=False``); the True setting reproduces PyTorch <= 1.2's outputs instead,
    which differ."""
    fixture = load_fixture(network)
    assert fixture["upstream"]["grid_sample_align_corners"] is False
    config = fmt.model_config(fixture["state_dict"])
    other = OTHER_GRID_SAMPLE.get(network, {"warp_align_corners": True})
    assert all(config[k] is not v for k, v in other.items())
    model = build_imported(fixture["state_dict"], "guided_mvs", guided=True, **other)
    outputs = run(model, mvg_batch(fixture), fixture)
    check_outputs(network, outputs, fixture["outputs_other_grid_sample"])
    assert relative_error(outputs["depth"], fixture["outputs"]["stage_0"]) > 10 * RTOL


@pytest.mark.parametrize("network", VERIFIED)
def test_detection_and_conversion(network):
    fixture = load_fixture(network)
    state = fixture["state_dict"]
    assert fmt.detect_network(state) == network
    assert fmt.model_name(state) == network
    assert "guided_mvs" in detect_formats(state)
    # A hub SimpleInterfaceNet's state dict (one "model." level) is read too.
    hub = {k[len("model.") :]: v for k, v in state.items()}
    assert fmt.detect_network(hub) == network
    # The bare network (no wrapper) is the upstream format's, not this one.
    bare = {k[len("model.model.") :]: v for k, v in state.items()}
    assert not fmt.matches(set(bare))


def test_regularisers_are_reordered_coarse_first():
    """The authors build CAS-MVSNet's regulariser list fine to coarse: their index 2 is the coarsest stage."""
    fixture = load_fixture("cas_mvsnet")
    state = fixture["state_dict"]
    converted = fmt.convert(state)
    theirs = state["model.model.cost_regularization.2.conv0.conv.weight"]
    assert theirs.shape[1] == 32  # the 1/4-resolution features
    assert torch.equal(converted["regularizers.0.conv0.0.weight"], theirs)


def test_mvsnet_cost_convolution_is_not_negated():
    """The authors regress softmax(-cost), as mvg: their last convolution is taken as is."""
    fixture = load_fixture("mvsnet")
    converted = fmt.convert(fixture["state_dict"])
    theirs = fixture["state_dict"]["model.model.cost_regularization.prob.weight"]
    assert torch.equal(converted["regularizer.prob.weight"], theirs)
    config = fmt.model_config(fixture["state_dict"])
    assert config["loss_stage"] == "1"


def test_settings_that_differ_from_the_upstream_formats():
    config = fmt.model_config(load_fixture("d2hc_rmvsnet")["state_dict"])
    assert config["image_normalization"] == "none" and config["depth_head"] == "soft_argmin"
    assert config["image_downsample"] == "bilinear"
    assert fmt.model_config(load_fixture("ucsnet")["state_dict"])["first_stage_range"] == "depth_values"
    config = fmt.model_config(load_fixture("patchmatchnet")["state_dict"])
    assert config["propagate_initial"] is False and config["neighbor_align_corners"] is False


def test_patchmatchnet_first_release_lacks_the_finest_propagation_convolution():
    state = load_fixture("patchmatchnet")["state_dict"]
    assert "model.model.patchmatch_1.propa_conv.weight" not in state
    assert not any(k.startswith("stages.2.prop_conv") for k in fmt.convert(state))


@pytest.mark.parametrize("network", VERIFIED)
def test_guided_mvs_file_given_as_another_format_names_guided_mvs(network):
    fixture = load_fixture(network)
    upstream = fmt.NETWORKS[network][1]
    with pytest.raises(CheckpointError, match=r"its keys look like format 'guided_mvs'"):
        build_imported(fixture["state_dict"], upstream)


def test_another_format_given_as_guided_mvs_names_it():
    fixture = load_fixture("mvsnet")
    bare = {k[len("model.model.") :]: v for k, v in fixture["state_dict"].items()}
    with pytest.raises(CheckpointError, match=r"not a 'guided_mvs' checkpoint.*look like format 'mvsnet_pytorch'"):
        build_imported(bare, "guided_mvs")


def test_missing_key_is_named():
    state = load_fixture("ucsnet")["state_dict"]
    deleted = "model.model.cost_regularization.1.conv0.bn.running_var"
    cases.assert_missing_key_named(state, FORMAT, deleted, "regularizers.1.conv0.1.running_var", guided=True)


def test_unknown_key_is_named():
    state = load_fixture("mvsnet")["state_dict"]
    added = {"model.model.cost_regularization.conv12.conv.weight": torch.zeros(8, 8, 3, 3, 3)}
    cases.assert_unknown_keys_named(state, FORMAT, added, ["cost_regularization.conv12.conv.weight"], guided=True)


def test_wrong_shape_is_named():
    state = load_fixture("cas_mvsnet")["state_dict"]
    cases.assert_wrong_shape_named(state, FORMAT, "model.model.feature.out1.weight", (32, 16, 1, 1), None, guided=True)


def test_several_wrappers_deep_is_refused():
    state = {f"model.{k}": v for k, v in load_fixture("d2hc_rmvsnet")["state_dict"].items()}
    assert not fmt.matches(set(state))
    assert "not a 'guided_mvs' checkpoint" in cases.import_error(state, FORMAT, guided=True)


def test_cli_writes_a_checkpoint_mvg_loads(tmp_path, capsys):
    fixture = load_fixture("cas_mvsnet")
    ckpt = released_checkpoint(fixture, tmp_path / "model.ckpt")
    out = tmp_path / "imported.pt"
    assert cases.cli_import(FORMAT, ckpt, out, "--guided") == 0
    assert "cas_mvsnet, guided" in capsys.readouterr().out
    model, checkpoint = load_model(out)
    assert checkpoint["extra"]["imported_from"]["source"]["commit"] == fmt.SOURCE["commit"]
    assert model.guidance == GuidanceConfig.reference()
    check_outputs("cas_mvsnet", run(model, mvg_batch(fixture), fixture), fixture["outputs"])


def test_cli_writes_nothing_on_error(tmp_path, capsys):
    fixture = load_fixture("d2hc_rmvsnet")
    state = dict(fixture["state_dict"])
    del state["model.model.gatenet.2.weight"]
    ckpt = released_checkpoint(fixture, tmp_path / "broken.ckpt", state)
    cases.assert_cli_writes_nothing(capsys, FORMAT, ckpt, "gate.out.weight", "--guided")


def test_warp_without_aligned_corners_reads_the_shifted_position():
    """``warp_to_reference(align_corners=False)`` under an identity warp reads source column ``u``
    at ``u W / (W - 1) - 1/2`` (rows likewise): linear in ``u`` for a ramp image."""
    from mvg.geometry import warp_to_reference

    height, width = 5, 9
    ramp = torch.arange(width, dtype=torch.float64).expand(1, 1, height, width).clone()
    intrinsics = torch.tensor([[[10.0, 0.0, 4.0], [0.0, 10.0, 2.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    pose = torch.eye(4, dtype=torch.float64)[None]
    depth = torch.tensor([[3.0]], dtype=torch.float64)
    aligned = warp_to_reference(ramp, intrinsics, pose, intrinsics, pose, depth)[0, 0, 0]
    shifted = warp_to_reference(ramp, intrinsics, pose, intrinsics, pose, depth, align_corners=False)[0, 0, 0]
    u = torch.arange(width, dtype=torch.float64)
    assert torch.allclose(aligned, u.expand(height, width), atol=1e-9)
    inside = (u > 0) & (u < width - 1)  # the first and last rows and columns read half outside (zeros)
    expected = u * width / (width - 1) - 0.5
    assert torch.allclose(shifted[1:-1, inside], expected[inside].expand(height - 2, -1), atol=1e-9)


def test_d2hc_bilinear_downsample_is_cv2_inter_linear():
    """``image_downsample="bilinear"``: each 1/4 pixel is the mean of the 2x2 pixels at
    ``4i+1, 4i+2`` (what cv2.resize(INTER_LINEAR) computes for a factor 4), not the box filter."""
    from mvg.models import build_model

    generator = torch.Generator().manual_seed(0)
    images = torch.rand(1, 2, 3, 16, 16, generator=generator)
    captured = []
    for mode in ("bilinear", "box"):
        model = build_model("d2hc_rmvsnet", image_downsample=mode).eval()
        handle = model.feature.register_forward_pre_hook(lambda m, args: captured.append(args[0]))
        batch = {
            "images": images,
            "intrinsics": torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]]).expand(1, 2, 3, 3),
            "cam_from_world": torch.eye(4).expand(1, 2, 4, 4).clone(),
            "depth_values": torch.linspace(2.0, 4.0, 4)[None],
            "depth_min": torch.tensor([2.0]),
            "depth_max": torch.tensor([4.0]),
        }
        batch["cam_from_world"][0, 1, 0, 3] = 0.1
        with torch.no_grad():
            model(batch)
        handle.remove()
    centre = images.flatten(0, 1)[..., 1::4, :][..., :, 1::4] + images.flatten(0, 1)[..., 2::4, :][..., :, 2::4]
    centre = centre + images.flatten(0, 1)[..., 1::4, :][..., :, 2::4] + images.flatten(0, 1)[..., 2::4, :][..., :, 1::4]
    assert torch.allclose(captured[0], centre / 4, atol=1e-6)
    assert not torch.allclose(captured[1], centre / 4, atol=1e-3)
