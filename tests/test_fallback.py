"""The hint fallback (mvg.models.fallback): a guided network for the samples with hints, an unguided
one for the others, to the bit; built from two checkpoints by ``mvg fallback``.

Known answers: in a mixed batch every sample's outputs equal those of the network it belongs to run
on that sample alone; a resumed fallback run trains the guided network and leaves the unguided one
exactly as loaded.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from mvg.checkpoint import load_checkpoint, load_model, save_checkpoint
from mvg.cli import main
from mvg.config import from_dict, to_dict
from mvg.models import build_model, model_from_config
from mvg.models.fallback import HintFallback, merge_samples, select_samples
from test_models_variance import build, make_batch, with_hints
from test_train import TINY_OPTIONS, make_tiny_scene, tiny_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")

OPTIONS = {"feature_base_channels": 4, "reg_base_channels": 4}


def _fallback(guided: torch.nn.Module, unguided: torch.nn.Module) -> HintFallback:
    model = model_from_config(
        {"name": "fallback", "guided": True, "config": {"guided_model": guided.config_dict(), "unguided_model": unguided.config_dict()}}
    )
    model.guided_net.load_state_dict(guided.state_dict())
    model.unguided_net.load_state_dict(unguided.state_dict())
    return model.eval()


def test_select_and_merge_are_inverse_on_nested_batches() -> None:
    batch = {"x": torch.arange(12.0).view(3, 4), "nested": {"y": torch.arange(3)}, "names": ["a", "b", "c"], "k": 7}
    index = torch.tensor([2, 0])
    part = select_samples(batch, index, 3)
    assert part["x"].tolist() == [[8, 9, 10, 11], [0, 1, 2, 3]] and part["nested"]["y"].tolist() == [2, 0]
    assert part["names"] == ["c", "a"] and part["k"] == 7
    rest = select_samples(batch, torch.tensor([1]), 3)
    merged = merge_samples([(index, {"x": part["x"], "nested": part["nested"]}), (torch.tensor([1]), {"x": rest["x"], "nested": rest["nested"]})], 3)
    assert torch.equal(merged["x"], batch["x"]) and torch.equal(merged["nested"]["y"], batch["nested"]["y"])
    with pytest.raises(ValueError, match="do not merge"):
        merge_samples([(torch.tensor([0]), torch.zeros(1, 2)), (torch.tensor([1]), torch.zeros(1, 3))], 2)


def test_each_sample_of_a_mixed_batch_gets_its_own_network_to_the_bit() -> None:
    batch = make_batch(3, height=32, width=48, num_depths=16, hint_density=0.08)
    hints = batch["hints"].clone()
    hints[1] = 0.0  # sample 1 has no hints
    hints[2, 0, 0, 0] = float("nan")  # not a hint, and the sample keeps its others
    batch = with_hints(batch, hints)
    guided = build("mvsnet", seed=0, guided=True, **OPTIONS).eval()
    unguided = build("mvsnet", seed=1, **OPTIONS).eval()
    model = _fallback(guided, unguided)
    with torch.no_grad():
        got = model(batch)
        # Each network runs once on its own samples (a batch of 2 and one of 1: torch need not
        # give a sample the same bits in batches of different sizes, so the reference batches
        # are the same), and every sample gets its network's outputs.
        for index, net in (([0, 2], guided), ([1], unguided)):
            alone = net(select_samples(batch, torch.tensor(index), 3))
            for k, b in enumerate(index):
                assert torch.equal(got["depth"][b], alone["depth"][k])
                assert torch.equal(got["confidence"][b], alone["confidence"][k])
                assert torch.equal(got["stage_depths"]["4"][b], alone["stage_depths"]["4"][k])
        # The other network's outputs differ: the routing is seen.
        assert not torch.equal(got["depth"][1], guided(select_samples(batch, torch.tensor([1]), 3))["depth"][0])
        # Batches of one kind go to one network whole.
        assert torch.equal(model(with_hints(batch, torch.zeros_like(hints)))["depth"], unguided(with_hints(batch, torch.zeros_like(hints)))["depth"])
        no_key = {k: v for k, v in batch.items() if k != "hints"}
        assert torch.equal(model(no_key)["depth"], unguided(no_key)["depth"])
    assert model.has_hints(batch).tolist() == [True, False, True]
    assert model.guidance == guided.guidance


def test_the_two_networks_must_match_their_roles() -> None:
    guided = build_model("mvsnet", guided=True, **OPTIONS).config_dict()
    unguided = build_model("mvsnet", **OPTIONS).config_dict()
    other = build_model("cas_mvsnet").config_dict()
    with pytest.raises(ValueError, match="guided_model: expected a guided network"):
        HintFallback.Config(guided_model=unguided, unguided_model=unguided)
    with pytest.raises(ValueError, match="unguided_model: expected an unguided network"):
        HintFallback.Config(guided_model=guided, unguided_model=guided)
    with pytest.raises(ValueError, match="expected the same network"):
        HintFallback.Config(guided_model=guided, unguided_model=other)
    with pytest.raises(ValueError, match="guided_model: expected a model spec"):
        HintFallback.Config(guided_model="mvsnet", unguided_model=unguided)
    with pytest.raises(ValueError, match="mvg fallback` builds one"):
        build_model("fallback", guided=True)
    # The guided network's guidance is the fallback's, whatever stages it guides.
    staged = build_model("cas_mvsnet", guided=True, guidance={"stages": [2, 3]}).config_dict()
    cascade = HintFallback(HintFallback.Config(guided_model=staged, unguided_model=other))
    assert cascade.guidance.stages == (2, 3) and cascade.guidance == cascade.guided_net.guidance
    with pytest.raises(ValueError, match="is a guided model"):
        HintFallback(HintFallback.Config(guided_model=guided, unguided_model=unguided), guided=False)


def _saved(net: torch.nn.Module, path: Path, scene: Path, guidance: str) -> Path:
    return save_checkpoint(path, net, config=to_dict(tiny_config(scene, path.parent / "run", guidance=guidance)))


def test_cli_combines_checkpoints_and_a_resumed_run_trains_only_the_guided_network(tmp_path: Path, capsys) -> None:
    from mvg.train import train

    scene = make_tiny_scene(tmp_path / "scene")
    guided = _saved(build("mvsnet", seed=0, guided=True, **TINY_OPTIONS), tmp_path / "g.pt", scene, "fmvg")
    unguided = _saved(build("mvsnet", seed=1, **TINY_OPTIONS), tmp_path / "u.pt", scene, "none")
    out = tmp_path / "fallback.pt"
    assert main(["fallback", "--guided", str(guided), "--unguided", str(unguided), "--out", str(out)]) == 0
    assert "guided where a sample has hints" in capsys.readouterr().out
    model, ckpt = load_model(out)
    assert isinstance(model, HintFallback) and ckpt["config"]["train"]["freeze"] == ["unguided_net"]
    assert ckpt["config"]["data"]["guidance"] == "fmvg"
    for part, source in ((model.guided_net, guided), (model.unguided_net, unguided)):
        loaded = load_checkpoint(source)["state_dict"]
        assert all(torch.equal(part.state_dict()[k], v) for k, v in loaded.items())
    # Swapped roles fail with a message naming the checkpoint.
    assert main(["fallback", "--guided", str(unguided), "--unguided", str(guided), "--out", str(tmp_path / "x.pt")]) == 2
    assert "expected a guided network" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()

    # Weights only: not resumed (a clear error), but its config fine-tunes the guided half from it.
    assert main(["train", "--resume", str(out)]) == 2
    assert "weights only" in capsys.readouterr().err
    assert ckpt["config"]["train"]["out"] == str(tmp_path / "fallback")  # not the guided run's folder
    config = from_dict(ckpt["config"])
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, iters=2))
    result = train(config, init=out)
    tuned = load_checkpoint(result.checkpoint)["state_dict"]
    before = load_checkpoint(out)["state_dict"]
    unguided_keys = [k for k in before if k.startswith("unguided_net.")]
    guided_keys = [k for k in before if k.startswith("guided_net.") and before[k].is_floating_point()]
    assert unguided_keys and all(torch.equal(tuned[k], before[k]) for k in unguided_keys)
    assert any(not torch.equal(tuned[k], before[k]) for k in guided_keys)
