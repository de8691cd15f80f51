"""The hint branch (mvg.models.hintbranch) and adapter training on a frozen unguided network.

Known answers: the hint volume against the Gaussian written out, exact zeros (and so the
unguided network, to the bit) without hints, and a frozen-backbone training run whose frozen
weights and running statistics end exactly as initialised.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from mvg.config import ModelConfig
from mvg.models import build_model
from mvg.models.hintbranch import HintBranch
from mvg.modulation import hint_volume
from test_models_variance import make_batch, with_hints
from test_train import TINY_OPTIONS, make_tiny_scene, tiny_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_hint_volume_is_the_gaussian_at_hint_pixels_and_zero_elsewhere() -> None:
    hints = torch.tensor([[[[2.0, 0.0], [float("nan"), 3.5]]]])  # [1, 1, 2, 2]; NaN is no hint
    planes = torch.tensor([1.5, 2.0, 3.0, 3.5]).view(1, 4, 1, 1)
    got = hint_volume(planes, torch.nan_to_num(hints), width=0.5)
    assert got.shape == (1, 4, 2, 2)
    for d, z in enumerate([1.5, 2.0, 3.0, 3.5]):
        assert got[0, d, 0, 0].item() == pytest.approx(math.exp(-((z - 2.0) ** 2) / (2 * 0.25)), rel=1e-6)
        assert got[0, d, 1, 1].item() == pytest.approx(math.exp(-((z - 3.5) ** 2) / (2 * 0.25)), rel=1e-6)
        assert got[0, d, 0, 1].item() == 0.0 and got[0, d, 1, 0].item() == 0.0
    assert torch.count_nonzero(hint_volume(planes, torch.zeros(1, 1, 2, 2), width=0.5)) == 0
    with pytest.raises(ValueError, match=r"hints: expected \[B, 1, h, w\]"):
        hint_volume(planes, torch.zeros(1, 2, 2), width=0.5)


def test_a_branch_maps_no_hints_to_exact_zero_whatever_its_weights() -> None:
    branch = HintBranch(4)
    assert torch.count_nonzero(branch(torch.rand(2, 6, 5, 7))) == 0  # the last layer starts at zero
    with torch.no_grad():
        for p in branch.parameters():
            p.normal_()
    assert torch.count_nonzero(branch(torch.zeros(2, 6, 5, 7))) == 0
    assert torch.count_nonzero(branch(torch.rand(2, 6, 5, 7))) > 0
    assert sum(p.numel() for p in branch.parameters()) == 27 * (4 + 2 * 16 + 4)
    with pytest.raises(ValueError, match="hint_volume: expected"):
        branch(torch.zeros(1, 2, 6, 5, 7))
    with pytest.raises(ValueError, match="channels"):
        HintBranch(0)


def _perturbed(model: torch.nn.Module) -> torch.nn.Module:
    with torch.random.fork_rng():
        torch.manual_seed(1)
        with torch.no_grad():
            for p in model.hint_branch.parameters():
                p.normal_(0, 0.5)
    return model.eval()


def test_mvsnet_with_a_branch_is_the_plain_guided_network_without_hints() -> None:
    batch = make_batch(1, height=32, width=48, num_depths=16, hint_density=0.08)
    options = {"feature_base_channels": 4, "reg_base_channels": 4}
    with torch.random.fork_rng():
        torch.manual_seed(0)
        plain = build_model("mvsnet", guided=True, **options).eval()
    branched = _perturbed(build_model("mvsnet", guided=True, hint_branch=4, **options))
    branched.load_state_dict(plain.state_dict(), strict=False)
    empty = with_hints(batch, torch.zeros_like(batch["hints"]))
    with torch.no_grad():
        assert torch.equal(branched(empty)["depth"], plain(empty)["depth"])
        assert not torch.allclose(branched(batch)["depth"], plain(batch)["depth"])
    with pytest.raises(ValueError, match="hint_branch: needs a guided model"):
        build_model("mvsnet", guided=False, hint_branch=4)
    with pytest.raises(ValueError, match="hint_branch: expected"):
        build_model("mvsnet", guided=True, hint_branch=-1)


def test_a_branch_trained_on_a_frozen_unguided_network_leaves_it_exactly_as_it_was(tmp_path) -> None:
    from mvg.checkpoint import load_checkpoint
    from mvg.train import train

    scene = make_tiny_scene(tmp_path / "scene")
    base = train(tiny_config(scene, tmp_path / "base", guidance="none", iters=2), progress=False)
    cfg = tiny_config(scene, tmp_path / "adapter", iters=3, freeze=("feature", "regularizer"))
    cfg = dataclasses.replace(cfg, model=ModelConfig(name="mvsnet", options={**TINY_OPTIONS, "hint_branch": 4}))
    adapter = train(cfg, init=base.checkpoint, progress=False)
    before, after = load_checkpoint(base.checkpoint)["state_dict"], load_checkpoint(adapter.checkpoint)["state_dict"]
    for key, value in before.items():  # weights and BatchNorm running statistics
        assert torch.equal(after[key], value), key
    branch = {k: v for k, v in after.items() if k.startswith("hint_branch.")}
    assert branch and any(torch.count_nonzero(v) for k, v in branch.items() if k.endswith("3.weight"))
    # Only the branch is optimised.
    state = load_checkpoint(adapter.checkpoint)["optimizer"]["state"]
    assert len(state) == len(branch)


def test_bad_freeze_settings_name_the_setting(tmp_path) -> None:
    from mvg.config import TrainConfig
    from mvg.train import train

    scene = make_tiny_scene(tmp_path / "scene")
    with pytest.raises(ValueError, match=r"train.freeze: 'backbone' is not a submodule of MVSNet; expected some of \['feature', 'regularizer'\]"):
        train(tiny_config(scene, tmp_path / "a", freeze=("backbone",)), progress=False)
    with pytest.raises(ValueError, match="leaves no weights to train"):
        train(tiny_config(scene, tmp_path / "b", freeze=("feature", "regularizer")), progress=False)
    with pytest.raises(ValueError, match="freeze: expected submodule names"):
        TrainConfig(freeze=("",))


# --- the guided regulariser: R(V) + R'(V_g) - R'(V) ----------------------------------------------

REG_OPTIONS = {"feature_base_channels": 4, "reg_base_channels": 4}


def _copied_from(plain: torch.nn.Module, features: bool) -> torch.nn.Module:
    """A guided-regulariser MVSNet (with guided features if ``features``) initialised from
    ``plain``'s checkpoint the way ``--init`` does."""
    from mvg.checkpoint import restore_model

    model = build_model("mvsnet", guided=True, guided_regularizer=True, guided_features=features, **REG_OPTIONS)
    checkpoint = {"model": {"name": "mvsnet"}, "state_dict": plain.state_dict()}
    assert restore_model(model, checkpoint, allow_missing=True) == []  # nothing left fresh
    pairs = [("regularizer", "guided_regularizer")] + ([("feature", "guided_feature")] if features else [])
    for source, copy in pairs:
        for key, value in getattr(model, source).state_dict().items():
            assert torch.equal(getattr(model, copy).state_dict()[key], value), key
    return model.eval()


def _plain_and_copied(features: bool, perturb: float = 0.0) -> tuple[dict, torch.nn.Module, torch.nn.Module]:
    """A batch with hints, a seeded guided MVSNet and the guided-regulariser one initialised from
    it, its copies' weights moved by ``perturb`` standard deviations."""
    batch = make_batch(2, height=32, width=48, num_depths=16, hint_density=0.08)
    with torch.random.fork_rng():
        torch.manual_seed(0)
        plain = build_model("mvsnet", guided=True, **REG_OPTIONS).eval()
        model = _copied_from(plain, features)
        copies = [model.guided_regularizer] + ([model.guided_feature] if features else [])
        with torch.no_grad():
            for p in (p for copy in copies for p in copy.parameters()):
                p.add_(torch.randn_like(p) * perturb)
    return batch, plain, model


@pytest.mark.parametrize("features", [False, True], ids=["regularizer", "features"])
def test_a_guided_regularizer_starts_as_the_unguided_network_fed_the_modulated_volume(features) -> None:
    batch, plain, model = _plain_and_copied(features)
    with torch.no_grad():
        # R(V) + R(V_g) - R(V) = R(V_g) up to rounding.
        torch.testing.assert_close(model(batch)["depth"], plain(batch)["depth"], rtol=1e-4, atol=1e-4)
        empty = with_hints(batch, torch.zeros_like(batch["hints"]))
        assert torch.equal(model(empty)["depth"], plain(empty)["depth"])


@pytest.mark.parametrize("features", [False, True], ids=["regularizer", "features"])
def test_a_guided_regularizer_is_the_unguided_network_to_the_bit_for_samples_without_hints(features) -> None:
    batch, plain, model = _plain_and_copied(features, perturb=0.3)
    mixed = batch["hints"].clone()
    mixed[1] = 0.0  # sample 1 has no hint, sample 0 has its hints
    mixed_batch = with_hints(batch, mixed)
    for mode in ("eval", "train"):  # in train mode BatchNorm mixes the samples: the mask must hold
        model.train(mode == "train")
        plain.train(mode == "train")
        with torch.no_grad():
            got, want = model(mixed_batch)["depth"], plain(with_hints(batch, torch.zeros_like(mixed)))["depth"]
            assert torch.equal(got[1], want[1]), mode
            assert not torch.allclose(got[0], want[0]), mode
    with pytest.raises(ValueError, match="guided_regularizer: needs a guided model"):
        build_model("mvsnet", guided=False, guided_regularizer=True)
    with pytest.raises(ValueError, match="guided_features: needs guided_regularizer"):
        build_model("mvsnet", guided=True, guided_features=True)


def test_a_guided_regularizer_trained_on_a_frozen_unguided_network_leaves_it_exactly_as_it_was(tmp_path) -> None:
    from mvg.checkpoint import load_checkpoint
    from mvg.train import train

    scene = make_tiny_scene(tmp_path / "scene")
    base = train(tiny_config(scene, tmp_path / "base", guidance="none", iters=2), progress=False)
    cfg = tiny_config(scene, tmp_path / "copy", iters=3, freeze=("feature", "regularizer"))
    cfg = dataclasses.replace(cfg, model=ModelConfig(name="mvsnet", options={**TINY_OPTIONS, "guided_regularizer": True}))
    trained = train(cfg, init=base.checkpoint, progress=False)
    before, after = load_checkpoint(base.checkpoint)["state_dict"], load_checkpoint(trained.checkpoint)["state_dict"]
    for key, value in before.items():
        assert torch.equal(after[key], value), key
    # The copy started as the regulariser and has moved away from it.
    moved = [k for k, v in before.items() if k.startswith("regularizer.") and v.is_floating_point()
             and not torch.equal(after["guided_" + k], v)]  # fmt: skip
    assert moved
    assert len(load_checkpoint(trained.checkpoint)["optimizer"]["state"]) == len(
        [p for p in load_checkpoint(base.checkpoint)["state_dict"] if p.startswith("regularizer.") and "running" not in p
         and "num_batches" not in p]
    )  # fmt: skip
