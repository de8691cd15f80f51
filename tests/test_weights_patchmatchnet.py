"""``mvg import-weights --format patchmatchnet``: FangjinhuaWang/PatchmatchNet's published weights.

The reference test reads ``../shared/upstream/patchmatchnet`` (the authors' DTU checkpoint and the
outputs upstream's code computes with it at commit 974abc0, see its PROVENANCE.md) and skips when it
is absent. The other tests use ``tests/fixtures/upstream/patchmatchnet.pt`` (upstream's key shapes and
the RNG state its reference run started from; ``make_patchmatchnet.py`` regenerates it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import SHARED_DATA
from mvg.weights import build_imported, format_module, import_weights
from mvg.weights import patchmatchnet as fmt
import weights_cases as cases

FORMAT = "patchmatchnet"
FIXTURE = Path(__file__).parent / "fixtures" / "upstream" / "patchmatchnet.pt"
#: ../shared/upstream/patchmatchnet (moves with MVG_SHARED_DATA, which names ../shared/data).
UPSTREAM = SHARED_DATA.parent / "upstream" / "patchmatchnet"
#: Upstream's intermediate depths (its stage 3 = 1/8 = mvg "8") -> mvg (iteration_depths key, index).
STAGE_DEPTHS = {
    "stage3_iter0": ("8", 0),
    "stage3_iter1": ("8", 1),
    "stage2_iter0": ("4", 0),
    "stage2_iter1": ("4", 1),
    "stage1_iter0": ("2", 0),
}
#: The acceptance: within 0.1 % relative on at least 99 % of the pixels.
RELATIVE, FRACTION = 1e-3, 0.99

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def fixture() -> dict:
    return torch.load(FIXTURE, weights_only=True)


def synthetic_state(fixture: dict, seed: int = 0) -> dict[str, torch.Tensor]:
    """An upstream state dict (prefix-stripped) with upstream's keys and shapes and seeded values."""
    generator = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in fixture["shapes"].items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.zeros(shape, dtype=torch.long)
        else:
            value = torch.randn(shape, generator=generator)
            state[key] = value.abs() + 0.5 if key.endswith("running_var") else value
    return state


def upstream_file(path: Path, state: dict[str, torch.Tensor]) -> Path:
    """What upstream's train.py saves: a DataParallel state dict under "model"."""
    torch.save({"epoch": 7, "model": {f"module.{k}": v for k, v in state.items()}, "optimizer": {}}, path)
    return path


# --- against upstream's own outputs -------------------------------------------------------------


def _reference_material() -> tuple[Path, Path]:
    ckpt, outputs = UPSTREAM / "params_000007.ckpt", UPSTREAM / "reference_outputs.npz"
    if not (ckpt.is_file() and outputs.is_file()):
        pytest.skip(f"upstream PatchmatchNet checkpoint and reference outputs not found in {UPSTREAM} (set MVG_SHARED_DATA)")
    return ckpt, outputs


def reference_batch(reference: np.lib.npyio.NpzFile, prefix: str) -> dict[str, torch.Tensor]:
    """An mvg batch (docs/architecture.md) of one reference sample; PatchmatchNet reads no depth_values."""
    depth_min, depth_max = float(reference[f"{prefix}/depth_min"]), float(reference[f"{prefix}/depth_max"])
    return {
        "images": torch.from_numpy(reference[f"{prefix}/images_uint8"].astype(np.float32) / 255.0)[None],
        "intrinsics": torch.from_numpy(reference[f"{prefix}/intrinsics"])[None],
        "cam_from_world": torch.from_numpy(reference[f"{prefix}/cam_from_world"])[None],
        "depth_min": torch.tensor([depth_min]),
        "depth_max": torch.tensor([depth_max]),
        "depth_values": torch.linspace(depth_min, depth_max, 8)[None],
    }


def fraction_within(pred: torch.Tensor, target: np.ndarray, relative: float = RELATIVE) -> float:
    """Fraction of pixels where ``pred`` is within ``relative`` of ``target``."""
    target_t = torch.from_numpy(target).to(torch.float64)
    return float(((pred.to(torch.float64) - target_t).abs() <= relative * target_t.abs()).double().mean())


def test_imported_weights_reproduce_upstream_on_dtu_and_hololens(fixture):
    ckpt, outputs = _reference_material()
    reference = np.load(outputs)
    model = import_weights(ckpt, "patchmatchnet").eval()
    # Upstream drew its initial samples from the global RNG, continued from this state, for scan 24
    # and then the HoloLens frame; the model's generator continues the same stream.
    model.reseed(state=fixture["rng_state"])
    for prefix in ("scan24", "hololens"):
        with torch.no_grad():
            out = model(reference_batch(reference, prefix))
        assert out["depth"].shape[1:] == reference[f"{prefix}/depth"].shape
        assert fraction_within(out["depth"][0], reference[f"{prefix}/depth"]) >= FRACTION, prefix
        assert torch.equal(out["stage_depths"]["1"], out["depth"])  # upstream's stage0_iter0 = its depth
        assert fraction_within(out["stage_depths"]["1"][0], reference[f"{prefix}/stage0_iter0"]) >= FRACTION
        assert sorted((k, len(v)) for k, v in out["iteration_depths"].items()) == [("2", 1), ("4", 2), ("8", 2)]
        for name, (key, index) in STAGE_DEPTHS.items():
            fraction = fraction_within(out["iteration_depths"][key][index][0], reference[f"{prefix}/{name}"])
            assert fraction >= FRACTION, f"{prefix}/{name}: {fraction:.4f} of the pixels within 0.1 %"
        # The same confidence (the probability of 4 hypotheses around the expected index, nearest
        # upsampling); where the expected index sits at an integer the two round differently.
        fraction = fraction_within(out["confidence"][0], reference[f"{prefix}/confidence"])
        assert fraction >= FRACTION, f"{prefix}/confidence: {fraction:.4f} of the pixels within 0.1 %"


# --- the conversion ---------------------------------------------------------------------------


def test_fixture_is_upstreams_key_list(fixture):
    assert fixture["upstream_commit"] == fmt.SOURCE["commit"]
    assert len(fixture["shapes"]) == 242  # PROVENANCE.md: 242 tensors, 223,882 values
    assert sum(int(np.prod(s)) for s in fixture["shapes"].values()) == 223_882
    assert fixture["rng_state"].dtype == torch.uint8 and fixture["rng_state"].numel() == 5056


def test_config_is_upstreams_evaluation_setup(fixture):
    model = build_imported(synthetic_state(fixture), "patchmatchnet")
    config = model.config
    # upstream's lists run fine to coarse: [0.005, 0.0125, 0.025], [6, 4, 2], [1, 2, 2], [8, 8, 16],
    # [0, 8, 16], [9, 9, 9]; G = [4, 8, 8]; 48 initial samples
    assert config.interval_scale == (0.025, 0.0125, 0.005)
    assert config.propagation_range == (2, 4, 6)
    assert config.iterations == (2, 2, 1)
    assert config.num_samples == (16, 8, 8)
    assert config.propagate_neighbors == (16, 8, 0)
    assert config.evaluate_neighbors == (9, 9, 9)
    assert config.groups == (8, 8, 4)
    assert config.init_samples == 48
    assert config.propagate_initial and not config.neighbor_align_corners
    assert config.eval_init == "random" and config.confidence_upsample == "nearest"
    assert not model.guided


def test_every_weight_lands_on_its_mvg_counterpart(fixture):
    state = synthetic_state(fixture)
    loaded = build_imported(state, "patchmatchnet").state_dict()
    pairs = {
        "feature.conv0.conv.weight": "feature.level1.0.0.weight",
        "feature.conv10.bn.running_var": "feature.level8.2.1.running_var",
        "feature.inner2.bias": "feature.lateral2.bias",
        "feature.output3.weight": "feature.out2.weight",
        "patchmatch_3.propa_conv.weight": "stages.0.prop_conv.weight",
        "patchmatch_2.propa_conv.bias": "stages.1.prop_conv.bias",
        "patchmatch_1.eval_conv.weight": "stages.2.eval_conv.weight",
        "patchmatch_3.evaluation.pixel_wise_net.conv2.weight": "stages.0.view_weight_net.body.2.weight",
        "patchmatch_3.evaluation.pixel_wise_net.conv1.bn.running_mean": "stages.0.view_weight_net.body.1.1.running_mean",
        "patchmatch_1.evaluation.similarity_net.conv0.bn.weight": "stages.2.similarity_net.body.0.1.weight",
        "patchmatch_2.evaluation.similarity_net.similarity.bias": "stages.1.similarity_net.body.2.bias",
        "patchmatch_2.feature_weight_net.conv1.conv.weight": "stages.1.feature_weight_net.body.1.0.weight",
        "upsample_net.conv0.conv.weight": "refinement.image_conv.0.weight",
        "upsample_net.conv2.bn.bias": "refinement.depth_convs.1.1.bias",
        "upsample_net.deconv.weight": "refinement.depth_convs.2.0.weight",
        "upsample_net.bn.running_var": "refinement.depth_convs.2.1.running_var",
        "upsample_net.conv3.conv.weight": "refinement.fuse.0.weight",
        "upsample_net.res.weight": "refinement.residual.weight",
    }
    for upstream, mvg in pairs.items():
        assert torch.equal(loaded[mvg], state[upstream]), upstream
    # Unused upstream weights are dropped: the finer stages' view-weight nets, the finest stage's
    # 1-channel propa_conv; every other value is imported.
    dropped = ("patchmatch_1.evaluation.pixel_wise_net.", "patchmatch_2.evaluation.pixel_wise_net.", "patchmatch_1.propa_conv.")
    unused = [k for k in state if k.startswith(dropped)]
    assert len(unused) == 2 * 14 + 2
    assert sum(v.numel() for v in loaded.values()) == sum(v.numel() for k, v in state.items() if k not in unused)
    imported = sorted(v.flatten()[0].item() for k, v in state.items() if k not in unused and v.is_floating_point())
    assert imported == sorted(v.flatten()[0].item() for v in loaded.values() if v.is_floating_point())


def test_cli_writes_a_checkpoint_that_eval_and_train_init_build(fixture, tmp_path, capsys):
    """The written checkpoint keeps the upstream-exact options; a guided run from it keeps them too."""
    import dataclasses

    from mvg.checkpoint import load_checkpoint, load_model, restore_model
    from mvg.config import DataConfig, ExperimentConfig, ModelConfig
    from mvg.train import build_network, with_init_options

    state = synthetic_state(fixture)
    ckpt, out = upstream_file(tmp_path / "params.ckpt", state), tmp_path / "pmn.pt"
    assert cases.cli_import(FORMAT, ckpt, out) == 0
    assert "patchmatchnet" in capsys.readouterr().out
    model, checkpoint = load_model(out)  # what `mvg eval --ckpt` does
    assert checkpoint["optimizer"] is None and checkpoint["extra"]["imported_from"]["source"] == fmt.SOURCE
    assert torch.equal(model.state_dict()["refinement.residual.weight"], state["upsample_net.res.weight"])
    for name, value in fmt.UPSTREAM_OPTIONS.items():
        assert getattr(model.config, name) == value

    # `mvg train --init pmn.pt --model patchmatchnet --guidance fmvg`: the options carry over.
    config = ExperimentConfig(model=ModelConfig(name="patchmatchnet"), data=DataConfig(root="x", guidance="fmvg"))
    carried = with_init_options(config, load_checkpoint(out))
    guided = build_network(carried)
    assert guided.guided and guided.config == model.config
    assert restore_model(guided, checkpoint, path=out, allow_missing=True) == []  # no weight starts fresh
    # ... unless the run sets them.
    chosen = dataclasses.replace(config, model=ModelConfig(name="patchmatchnet", options={"eval_init": "centre"}))
    assert build_network(with_init_options(chosen, checkpoint)).config.eval_init == "centre"
    assert build_network(with_init_options(chosen, checkpoint)).config.propagate_initial


# --- the upstream-exact options on their own ---------------------------------------------------


def test_general_pose_inverse_is_the_rigid_one_for_rigid_poses_and_upstreams_otherwise():
    from mvg.geometry import relative_pose
    from mvg.models.patchmatchnet import _poses_from_reference
    from test_models_variance import make_batch

    batch = make_batch(1, height=64, width=96, num_depths=8)
    poses = batch["cam_from_world"].double()
    relative = _poses_from_reference(poses)
    assert torch.equal(relative[:, 0], torch.eye(4, dtype=torch.float64).expand(1, 4, 4))
    assert torch.allclose(relative @ poses[:, :1], poses, atol=1e-12)  # src_from_ref @ ref = src
    # A reference rotation scaled by 1 + 1e-5 (not orthonormal): upstream's general inverse undoes it.
    skewed = poses.clone()
    skewed[:, 0, :3, :3] *= 1.0 + 1e-5
    relative = _poses_from_reference(skewed)
    assert torch.allclose(relative[:, 1:] @ skewed[:, :1], skewed[:, 1:], atol=1e-12)
    rigid = relative_pose(skewed[:, 1], skewed[:, 0])  # what the warp does with pose_inverse="rigid"
    assert not torch.allclose(rigid @ skewed[:, 0], skewed[:, 1], atol=1e-7)


def test_random_eval_init_follows_the_given_generator_state():
    from test_models_variance import build, make_batch

    batch = make_batch(1, height=64, width=96, num_depths=8)
    state = torch.Generator().manual_seed(5).get_state()
    outputs = []
    for eval_init in ("random", "random", "centre"):
        model = build("patchmatchnet", eval_init=eval_init).eval()
        model.reseed(state=state)
        with torch.no_grad():
            outputs.append(model(batch)["iteration_depths"]["8"][0])
    assert torch.equal(outputs[0], outputs[1])  # the same state, the same samples
    assert not torch.allclose(outputs[0], outputs[2])  # centres are not a random draw


# --- errors ----------------------------------------------------------------------------------


def test_missing_key_is_named(fixture):
    deleted = "patchmatch_2.feature_weight_net.conv1.bn.running_var"
    named = "stages.1.feature_weight_net.body.1.1.running_var"
    cases.assert_missing_key_named(synthetic_state(fixture), FORMAT, deleted, named)


def test_missing_shape_source_key_is_named(fixture):
    state = synthetic_state(fixture)
    del state["patchmatch_2.propa_conv.weight"]
    assert "missing key 'patchmatch_2.propa_conv.weight'" in cases.import_error(state, FORMAT)


def test_unknown_key_is_named(fixture):
    added = {"patchmatch_3.evaluation.extra_net.weight": torch.zeros(1)}
    cases.assert_unknown_keys_named(synthetic_state(fixture), FORMAT, added)


def test_wrong_shape_is_named(fixture):
    state = synthetic_state(fixture)
    cases.assert_wrong_shape_named(state, FORMAT, "feature.conv6.conv.weight", (32, 32, 5, 5), "feature.level4.1.0.weight")


def test_cli_writes_nothing_on_error(fixture, tmp_path, capsys):
    state = synthetic_state(fixture)
    del state["upsample_net.bn.weight"]
    ckpt = upstream_file(tmp_path / "broken.ckpt", state)
    cases.assert_cli_writes_nothing(capsys, FORMAT, ckpt, "refinement.depth_convs.2.1.weight")


def test_not_a_patchmatchnet_state_dict_is_refused(fixture):
    from mvg.models import build_model

    own = build_model("patchmatchnet").state_dict()  # mvg's own key names are not upstream's
    assert not fmt.matches(set(own))
    assert "not a 'patchmatchnet' checkpoint" in cases.import_error(own, FORMAT)
    # An MVSNet_pytorch (xy-guo) state dict: its keys, not PatchmatchNet's.
    mvsnet_keys = ("feature.conv0.conv.weight", "feature.feature.weight", "cost_regularization.conv0.conv.weight")
    mvsnet = {k: torch.zeros(1) for k in (*mvsnet_keys, "cost_regularization.conv11.0.weight", "cost_regularization.prob.weight")}
    message = cases.import_error(mvsnet, FORMAT)
    assert "not a 'patchmatchnet' checkpoint" in message
    if "mvsnet_pytorch" in cases.installed_formats():
        assert "look like format 'mvsnet_pytorch'" in message


def test_other_format_names_this_one(fixture):
    """A PatchmatchNet checkpoint imported as another format names 'patchmatchnet'."""
    others = cases.installed_formats(FORMAT)
    state = synthetic_state(fixture)
    for name in others:
        assert not format_module(name).matches(set(state)), name
    cases.assert_other_formats_name(state, FORMAT, others)
