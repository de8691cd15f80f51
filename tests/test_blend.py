"""The hint blend (mvg.models.blend): a trained network blended per pixel with its hints' prior.

Known answers: without hints every output is the network's own, to the bit (alone or in a mixed
batch); the untrained head is the fixed blend ``exp(w log prior + (1 - w) log mvs)`` with
``w = sigmoid(blend_bias)``; on a plane the prior is exact, so a head that takes the prior gives the
plane, also when outliers were added to its hints (they are dropped first); training with the network frozen changes the head only.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from mvg.checkpoint import load_checkpoint, load_model, save_checkpoint
from mvg.cli import main
from mvg.config import from_dict, to_dict
from mvg.models import build_model
from mvg.models.blend import HintBlend, hint_density, window_fraction
from mvg.models.fallback import select_samples
from mvg.fills import plane_fill
from test_models_variance import build, make_batch, with_hints, wrapped
from test_train import TINY_OPTIONS, make_tiny_scene, tiny_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")

OPTIONS = {"feature_base_channels": 4, "reg_base_channels": 4}


def _blend(network: torch.nn.Module, **options) -> HintBlend:
    return wrapped("hint_blend", network, **options)


def _mixed_batch() -> dict:
    """Three samples; the middle one without hints."""
    batch = make_batch(3, height=32, width=48, num_depths=16, hint_density=0.08)
    hints = batch["hints"].clone()
    hints[1] = 0.0
    return with_hints(batch, hints)


def test_without_hints_it_is_the_network_to_the_bit() -> None:
    batch = _mixed_batch()
    hints = batch["hints"]
    net = build("mvsnet", seed=0, guided=True, **OPTIONS).eval()
    model = _blend(net)
    with torch.no_grad():
        got = model(batch)
        alone = net(select_samples(batch, torch.tensor([1]), 3))
        assert torch.equal(got["depth"][1], alone["depth"][0])
        assert torch.equal(got["confidence"][1], alone["confidence"][0])
        empty = with_hints(batch, torch.zeros_like(hints))
        assert torch.equal(model(empty)["depth"], net(empty)["depth"])
        no_key = {k: v for k, v in batch.items() if k != "hints"}
        assert torch.equal(model(no_key)["depth"], net(no_key)["depth"])
    assert model.guidance == net.guidance


def test_around_a_fallback_samples_without_hints_get_the_unguided_network() -> None:
    from mvg.models.fallback import HintFallback

    batch = _mixed_batch()
    guided = build("mvsnet", seed=0, guided=True, **OPTIONS).eval()
    unguided = build("mvsnet", seed=1, guided=False, **OPTIONS).eval()
    config = HintFallback.Config(guided_model=guided.config_dict(), unguided_model=unguided.config_dict())
    fallback = HintFallback(config)
    fallback.guided_net.load_state_dict(guided.state_dict())
    fallback.unguided_net.load_state_dict(unguided.state_dict())
    model = _blend(fallback.eval())
    with torch.no_grad():
        got = model(batch)
        alone = unguided(select_samples(batch, torch.tensor([1]), 3))
        assert torch.equal(got["depth"][1], alone["depth"][0])
        # With hints: the guided network's depth, blended with the prior (w = sigmoid(6)).
        index = torch.tensor([0, 2])
        clean = model.clean_hints(model.hints(batch))
        net = guided(select_samples({**batch, "hints": clean}, index, 3))["depth"]
        prior = plane_fill(clean[index])[0][:, 0]
        w = torch.sigmoid(torch.tensor(6.0))
        want = torch.exp(w * prior.log() + (1 - w) * net.log())
        torch.testing.assert_close(got["depth"][index], want, rtol=1e-4, atol=0)
    assert model.guidance == guided.guidance


@pytest.mark.parametrize("kind", ["plane", "bilateral", "bilateral_mvs"])
def test_the_untrained_head_is_the_fixed_log_blend(kind: str) -> None:
    from mvg.fills import BILATERAL_MVS, bilateral_batch_fill

    batch = make_batch(2, height=32, width=48, num_depths=16, hint_density=0.08)
    net = build("mvsnet", seed=0, guided=True, **OPTIONS).eval()
    model = _blend(net, blend_bias=1.5, reject_outliers=False, prior=kind)
    with torch.no_grad():
        got = model(batch)
        mvs = net(batch)["depth"]
    if kind == "plane":
        prior = plane_fill(batch["hints"])[0][:, 0]
    elif kind == "bilateral":
        prior = bilateral_batch_fill(batch["hints"], batch["images"][:, 0])[0][:, 0]
    else:  # the network's depth guides the prior
        prior = bilateral_batch_fill(batch["hints"], batch["images"][:, 0], guide=mvs, **BILATERAL_MVS)[0][:, 0]
        assert not torch.equal(prior, bilateral_batch_fill(batch["hints"], batch["images"][:, 0], **BILATERAL_MVS)[0][:, 0])
    w = 1.0 / (1.0 + math.exp(-1.5))
    expected = torch.exp(w * prior.log() + (1 - w) * mvs.log())
    torch.testing.assert_close(got["depth"], expected, rtol=1e-5, atol=0)
    torch.testing.assert_close(got["blend"], torch.full_like(mvs, w))
    torch.testing.assert_close(got["prior"], prior)


def test_a_head_that_takes_the_prior_gives_the_plane() -> None:
    """On a fronto-parallel plane the prior is exact; a head biased to w = 1 returns the plane."""
    batch = make_batch(1, height=32, width=48, num_depths=16, hint_density=0.0)
    hints = torch.zeros(1, 1, 32, 48)
    hints[0, 0, ::4, ::4] = 3.25
    batch = with_hints(batch, hints)
    model = _blend(build("mvsnet", seed=0, guided=True, **OPTIONS).eval(), blend_bias=30.0)
    with torch.no_grad():
        depth = model(batch)["depth"]
    torch.testing.assert_close(depth, torch.full_like(depth, 3.25), rtol=1e-6, atol=0)


def test_outlier_hints_reach_neither_the_network_nor_the_prior() -> None:
    """A plane's hints with a few moved far off it: cleaned, the blend is the plane again (and the
    network saw the clean hints); without the cleaning the outliers show in the prior."""
    batch = make_batch(1, height=32, width=48, num_depths=16, hint_density=0.0)
    plane = torch.zeros(1, 1, 32, 48)
    plane[0, 0, ::3, ::3] = 3.25
    corrupted = plane.clone()
    corrupted[0, 0, 10, 13], corrupted[0, 0, 22, 31] = 6.0, 1.5  # off the grid
    net = build("mvsnet", seed=0, guided=True, **OPTIONS).eval()
    model = _blend(net, blend_bias=30.0)
    with torch.no_grad():
        cleaned = model(with_hints(batch, corrupted))
        assert torch.equal(model.clean_hints(corrupted), plane)
        assert torch.equal(cleaned["depth"], torch.full_like(cleaned["depth"], 3.25))
        raw = _blend(net, blend_bias=30.0, reject_outliers=False)(with_hints(batch, corrupted))
        seen = []
        model.network.register_forward_pre_hook(lambda module, args: seen.append(args[0]["hints"].clone()))
        model(with_hints(batch, corrupted))
    assert float((raw["depth"] - 3.25).abs().max()) > 1.0
    assert len(seen) == 1 and torch.equal(seen[0], plane)  # the network was given the clean hints


def test_blend_checks_its_inputs() -> None:
    net = build("mvsnet", seed=0, guided=True, **OPTIONS).eval()
    model = _blend(net)
    outputs = {"depth": torch.ones(1, 8, 8), "confidence": torch.ones(1, 8, 8)}
    hints = torch.zeros(1, 1, 8, 8)
    with pytest.raises(ValueError, match=r"image: expected \[1, 3, 8, 8\]"):
        model.blend(torch.zeros(1, 3, 8, 9), hints, hints, outputs)
    with pytest.raises(ValueError, match=r"hints: expected \[1, 1, 8, 8\]"):
        model.blend(torch.zeros(1, 3, 8, 8), hints, hints[:, :, :4], outputs)
    assert model.blend(torch.zeros(1, 3, 8, 8), hints, hints, outputs)["depth"] is outputs["depth"]  # no hints


def test_hint_density_counts_hints_in_windows() -> None:
    valid = torch.zeros(1, 1, 31, 31, dtype=torch.bool)
    valid[0, 0, 15, 15] = True
    density = hint_density(valid, (15,))
    # The centre window holds 1 of 225 pixels; a corner window (8x8 of it inside) holds none.
    assert float(density[0, 0, 15, 15]) == pytest.approx(math.log1p(1000 / 225))
    assert float(density[0, 0, 0, 0]) == 0.0


@pytest.mark.parametrize(("shape", "window"), [((2, 1, 37, 53), 15), ((1, 1, 40, 70), 63), ((1, 1, 9, 12), 63), ((1, 1, 5, 6), 1)])
def test_window_fraction_is_avg_pool_to_the_bit(shape, window) -> None:
    """The prefix-sum box against torch's own pooling (the independent reference), borders and
    images smaller than the window included."""
    valid = torch.rand(shape, generator=torch.Generator().manual_seed(window)) < 0.3
    expected = F.avg_pool2d(valid.float(), window, stride=1, padding=window // 2, count_include_pad=False)
    assert torch.equal(window_fraction(valid, window), expected)
    with pytest.raises(ValueError, match="window: expected an odd number"):
        window_fraction(valid, 4)


def test_config_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="network: expected a model spec"):
        build_model("hint_blend", guided=True)
    blend_like = {"name": "hint_blend", "guided": True, "config": {}}
    with pytest.raises(ValueError, match="expected an MVS network or a fallback"):
        HintBlend.Config(network=blend_like)
    spec = build_model("mvsnet", guided=True, **OPTIONS).config_dict()
    with pytest.raises(ValueError, match=r"prior: expected one of \['plane', 'bilateral', 'bilateral_mvs'\], got 'cubic'"):
        HintBlend.Config(network=spec, prior="cubic")
    with pytest.raises(ValueError, match="residual_scale"):
        HintBlend.Config(network=spec, residual_scale=-1.0)
    with pytest.raises(ValueError, match="width: expected a multiple of 4"):
        HintBlend.Config(network=spec, width=6)
    with pytest.raises(ValueError, match="levels: expected 1..8"):
        HintBlend.Config(network=spec, levels=0)
    with pytest.raises(ValueError, match="is a guided model"):
        HintBlend(HintBlend.Config(network=spec), guided=False)


def test_cli_wraps_a_checkpoint_and_training_changes_the_head_only(tmp_path: Path, capsys) -> None:
    from mvg.train import train

    scene = make_tiny_scene(tmp_path / "scene")
    net = build("mvsnet", seed=0, guided=True, **TINY_OPTIONS)
    source = save_checkpoint(tmp_path / "net.pt", net, config=to_dict(tiny_config(scene, tmp_path / "run")))
    out = tmp_path / "blend.pt"
    assert main(["blend", "--network", str(source), "--out", str(out), "--width", "4"]) == 0
    assert "head untrained" in capsys.readouterr().out
    model, ckpt = load_model(out)
    assert isinstance(model, HintBlend) and ckpt["config"]["train"]["freeze"] == ["network"]
    loaded = load_checkpoint(source)["state_dict"]
    assert all(torch.equal(model.network.state_dict()[k], v) for k, v in loaded.items())
    assert main(["blend", "--network", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "x.pt")]) == 2
    assert not (tmp_path / "x.pt").exists()

    config = from_dict(ckpt["config"])
    config = dataclasses.replace(config, train=dataclasses.replace(config.train, iters=2))
    result = train(config, init=out)
    tuned = load_checkpoint(result.checkpoint)["state_dict"]
    before = load_checkpoint(out)["state_dict"]
    network_keys = [k for k in before if k.startswith("network.")]
    head_keys = [k for k in before if k.startswith("head.") and before[k].is_floating_point()]
    assert network_keys and all(torch.equal(tuned[k], before[k]) for k in network_keys)
    assert any(not torch.equal(tuned[k], before[k]) for k in head_keys)


def test_depth_losses_have_their_known_values() -> None:
    """L1 and robust log-depth losses on hand-set ratios: a pixel off by exactly the scale
    contributes 1/2, an exact one 0, one far off nearly 1; invalid pixels do not count."""
    from mvg.models.common import masked_log_l1

    gt = torch.full((1, 1, 4), 2.0)
    pred = gt * torch.tensor([1.0, math.exp(0.02), math.exp(-2.0), 7.0]).view(1, 1, 4)
    mask = torch.tensor([[[True, True, True, False]]])
    assert float(masked_log_l1(pred, gt, mask)) == pytest.approx((0 + 0.02 + 2.0) / 3, rel=1e-5)
    robust = float(masked_log_l1(pred, gt, mask, scale=0.02))
    assert robust == pytest.approx((0 + 0.5 + 4.0 / (4.0 + 0.0004)) / 3, rel=1e-5)
    with pytest.raises(ValueError, match="scale: expected >= 0"):
        masked_log_l1(pred, gt, mask, scale=-1.0)
    spec = build_model("mvsnet", guided=True, **OPTIONS).config_dict()
    with pytest.raises(ValueError, match="loss_scale"):
        HintBlend.Config(network=spec, loss_scale=-0.1)
