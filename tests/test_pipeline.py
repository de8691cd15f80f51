"""The hint pipeline (mvg.models.pipeline): clean hints, match, fill, choose per pixel.

Known answers: the prefix-sum box sums equal a brute-force sum over each clipped box; the choice
features take their hand-computed values on hand-built hints and depths (a network that equals its
hints agrees everywhere, one 10 % off nowhere; window densities count hints; the hint spread of a
constant is 0); a chooser biased to one candidate outputs that candidate's depth, and without hints
the network's whatever the chooser says; ``forward == finish(match)``; the loss is the binary
cross-entropy computed by hand; a saved pipeline loads to the same outputs.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from mvg.checkpoint import load_model, save_checkpoint
from mvg.fills import fill_hints, reject_outliers
from mvg.models import build_model
from mvg.models.common import box_area, box_sum
from mvg.models.pipeline import (
    CANDIDATES,
    FEATURES,
    WINDOWS,
    HintPipeline,
    choice_features,
    chooser_loss,
    right_labels,
)
from test_models_variance import build, make_batch, with_hints, without_hints, wrapped

pytestmark = pytest.mark.usefixtures("one_torch_thread")

OPTIONS = {"feature_base_channels": 4, "reg_base_channels": 4}


def _pipeline(network: torch.nn.Module, **options) -> HintPipeline:
    return wrapped("hint_pipeline", network, **options)


def _biased(model: HintPipeline, network_logit: float, fill_logit: float, raw_fill_logit: float = -8.0) -> HintPipeline:
    """``model`` with a chooser that outputs these logits (one per candidate) at every pixel."""
    last = model.chooser.layers[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([network_logit, fill_logit, raw_fill_logit]))
    return model


@pytest.fixture(scope="module")
def batch() -> dict:
    return make_batch(2, height=32, width=48, num_depths=16, hint_density=0.08)


@pytest.fixture(scope="module")
def network() -> torch.nn.Module:
    return build("mvsnet", seed=0, **OPTIONS).eval()


@pytest.mark.parametrize("window", [1, 3, 15, 63])
def test_box_sum_is_the_sum_over_each_clipped_box(window: int) -> None:
    x = torch.rand(2, 3, 13, 21, generator=torch.Generator().manual_seed(0))
    r = window // 2
    padded = F.pad(x, (r, r, r, r))
    brute = torch.zeros_like(x)
    for i in range(x.shape[-2]):
        for j in range(x.shape[-1]):
            brute[..., i, j] = padded[..., i : i + window, j : j + window].sum((-1, -2))
    torch.testing.assert_close(box_sum(x, window), brute, rtol=1e-6, atol=1e-5)
    area = box_area(13, 21, window, x)
    torch.testing.assert_close(area, box_sum(torch.ones(1, 1, 13, 21), window)[0, 0])
    with pytest.raises(ValueError, match="window: expected an odd"):
        box_sum(x, 4)


def _channel(features: torch.Tensor, name: str) -> torch.Tensor:
    return features[:, FEATURES.index(name)]


def _scene(offset: float = 1.0):
    """A 40x48 image, hints on a 4-pixel grid of depth 2, the network at ``2 * offset``, fill 2."""
    height, width = 40, 48
    image = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(1))
    hints = torch.zeros(1, 1, height, width)
    hints[..., ::4, ::4] = 2.0
    net = torch.full((1, height, width), 2.0 * offset)
    return image, hints, net, torch.full((1, height, width), 0.7), torch.full((1, height, width), 2.0)


def test_features_agree_where_the_network_meets_its_hints() -> None:
    features = choice_features(*_scene(1.0))
    assert features.shape == (1, len(FEATURES), 40, 48)
    for name in ("image_network_hint_agree", "image_network_fill_agree", "has_hints"):
        assert torch.all(_channel(features, name) == 1.0), name
    assert torch.allclose(_channel(features, "network_confidence"), torch.tensor(0.7))
    assert torch.all(_channel(features, "network_vs_fill") == 0.0)
    for window in WINDOWS:
        assert torch.all(_channel(features, f"hint_spread_{window}") == 0.0)  # constant hints
        assert torch.all(_channel(features, f"hint_offset_{window}") == 0.0)
    # 120 hints of 1920 pixels: the image density feature is 1 + log10(1/16) / 6
    assert float(_channel(features, "image_density")[0, 0, 0]) == pytest.approx(1 + math.log10(120 / 1920 + 1e-6) / 6, rel=1e-6)
    # the 15x15 window around (20, 24) holds rows 16, 20, 24 and columns 20, 24, 28: 9 hints
    assert float(_channel(features, "density_15")[0, 20, 24]) == pytest.approx(math.log1p(1000 * 9 / 225) / 7, rel=1e-5)


def test_features_disagree_where_the_network_is_off() -> None:
    features = choice_features(*_scene(1.1))  # network 10 % off the hints and the fill
    assert torch.all(_channel(features, "image_network_hint_agree") == 0.0)
    assert torch.all(_channel(features, "image_network_fill_agree") == 0.0)
    assert torch.allclose(_channel(features, "network_fill_gap"), torch.tensor(math.log(1.1) / 0.1))  # in 5 x 2 %
    assert torch.allclose(_channel(features, "network_vs_fill"), torch.tensor(4 * math.log(1.1)))
    # the hints sit below the network: log(2 / 2.2) per hint, shrunk by n / (n + 1), times 3
    n = 9.0  # hints in the 15x15 window around (20, 24)
    expected = 3 * n * math.log(1 / 1.1) / (n + 1)
    assert float(_channel(features, "hint_offset_15")[0, 20, 24]) == pytest.approx(expected, rel=1e-5)


def test_features_without_hints_are_neutral() -> None:
    image, hints, net, conf, fill = _scene(1.0)
    features = choice_features(image, torch.zeros_like(hints), net, conf, net)
    for name in FEATURES:
        if name not in ("network_confidence", "texture", "network_edge"):
            assert torch.all(_channel(features, name) == 0.0), name


def test_features_show_where_the_clean_up_dropped_hints() -> None:
    image, hints, net, conf, fill = _scene(1.0)
    raw = hints.clone()
    raw[0, 0, 20, 24] = 9.0  # an outlier, dropped: the cleaned hints lack it
    hints[0, 0, 20, 24] = 0.0
    raw_fill = fill.clone()
    raw_fill[0, 18:23, 22:27] = 2.0 * math.exp(0.05)
    features = choice_features(image, hints, net, conf, fill, raw, raw_fill)
    # one dropped hint in the 15x15 window around it; none 8 pixels further than the window reaches
    assert float(_channel(features, "dropped_15")[0, 20, 24]) == pytest.approx(math.log1p(1000 / 225) / 7, rel=1e-5)
    assert float(_channel(features, "dropped_15")[0, 20, 24 + 16]) == 0.0
    assert float(_channel(features, "fill_vs_raw_fill")[0, 20, 24]) == pytest.approx(-0.5, rel=1e-5)
    assert float(_channel(features, "fill_vs_raw_fill")[0, 0, 0]) == 0.0
    same = choice_features(image, hints, net, conf, fill)  # nothing dropped: raw = cleaned
    assert torch.all(_channel(same, "dropped_15") == 0.0) and torch.all(_channel(same, "fill_vs_raw_fill") == 0.0)


def test_features_check_their_shapes() -> None:
    image, hints, net, conf, fill = _scene()
    with pytest.raises(ValueError, match=r"hints: expected \[1, 1, 40, 48\]"):
        choice_features(image, hints[..., :-1], net, conf, fill)
    with pytest.raises(ValueError, match="fill_depth"):
        choice_features(image, hints, net, conf, fill[None])


@pytest.mark.parametrize("choose", ["network", "fill", "raw fill"])
def test_a_biased_chooser_outputs_its_candidate(batch: dict, network, choose: str) -> None:
    logits = [4.0 if c == choose else -4.0 for c in CANDIDATES]
    model = _biased(_pipeline(network), *logits)
    raw = batch["hints"].clone()
    ys, xs = (raw[0, 0] > 0).nonzero()[0]
    raw[0, 0, ys, xs] *= 5.0  # one outlier in the first sample, so the two fills differ there
    batch = with_hints(batch, raw)
    with torch.no_grad():
        out = model(batch)
        net = network(batch)
    cleaned = reject_outliers(raw)
    assert cleaned[0, 0, ys, xs] == 0
    fill, _ = fill_hints("bilateral", cleaned, images=batch["images"][:, 0])
    raw_fill, _ = fill_hints("bilateral", raw, images=batch["images"][:, 0])
    raw_fill = torch.where(((raw > 0) & ~(cleaned > 0)).flatten(1).any(1).view(-1, 1, 1, 1), raw_fill, fill)
    expected = {"network": net["depth"], "fill": fill[:, 0], "raw fill": raw_fill[:, 0]}[choose]
    torch.testing.assert_close(out["depth"], expected)
    torch.testing.assert_close(out["confidence"], torch.full_like(out["depth"], torch.sigmoid(torch.tensor(4.0)).item()))
    assert torch.all(out["choice"] == CANDIDATES.index(choose))
    torch.testing.assert_close(out["network_depth"], net["depth"])


def test_without_hints_it_is_the_network(batch: dict, network) -> None:
    model = _biased(_pipeline(network), -4.0, 4.0, 4.0)  # prefers the fills, which do not exist here
    with torch.no_grad():
        net = network(batch)["depth"]
        for inputs in (without_hints(batch), with_hints(batch, torch.zeros_like(batch["hints"]))):
            out = model(inputs)
            assert torch.equal(out["depth"], net)
            assert torch.all(out["choice"] == 0)
            torch.testing.assert_close(out["confidence"], torch.full_like(net, torch.sigmoid(torch.tensor(-4.0)).item()))


def test_one_sample_without_hints_in_a_batch(batch: dict, network) -> None:
    hints = batch["hints"].clone()
    hints[1] = 0.0
    model = _biased(_pipeline(network), -4.0, 4.0)
    with torch.no_grad():
        out = model(with_hints(batch, hints))
        net = network(batch)["depth"]
    assert torch.all(out["choice"][0] == 1) and torch.all(out["choice"][1] == 0)
    assert torch.equal(out["depth"][1], net[1])


@pytest.mark.parametrize("candidates", [["fill"], ["network"]])
def test_ablations_output_one_candidate(batch: dict, network, candidates: list[str]) -> None:
    model = _biased(_pipeline(network, candidates=candidates), 4.0 if candidates == ["fill"] else -4.0, 0.0, 6.0)
    with torch.no_grad():
        out = model(batch)
        net = network(batch)["depth"]
    if candidates == ["fill"]:
        torch.testing.assert_close(out["depth"], out["fill"])
        assert torch.all(out["choice"] == 1)
        assert torch.equal(model(without_hints(batch))["depth"], net)  # nothing to fill: the network
    else:
        assert torch.equal(out["depth"], net)


def test_forward_is_finish_after_match(batch: dict, network) -> None:
    model = _pipeline(network)
    with torch.no_grad():
        whole = model(batch)
        parts = model.finish(batch, model.match(batch))
    for key in ("depth", "confidence", "choice", "fill", "raw_fill"):
        assert torch.equal(whole[key], parts[key]), key


def test_outlier_hints_reach_the_cleaned_fill_not(batch: dict, network) -> None:
    model = _pipeline(network)
    hints = batch["hints"].clone()
    ys, xs = (hints[0, 0] > 0).nonzero()[0]
    hints[0, 0, ys, xs] *= 5.0  # one hint far off its surface
    cleaned = model.clean_hints(hints)
    assert cleaned[0, 0, ys, xs] == 0
    with torch.no_grad():
        out = model(with_hints(batch, hints))
    fill, _ = fill_hints("bilateral", cleaned, images=batch["images"][:, 0])
    torch.testing.assert_close(out["fill"], fill[:, 0])
    raw_fill, _ = fill_hints("bilateral", hints, images=batch["images"][:, 0])
    torch.testing.assert_close(out["raw_fill"][0], raw_fill[0, 0])  # the sample with the outlier
    torch.testing.assert_close(out["raw_fill"][1], out["fill"][1])  # nothing dropped: the same fill


def test_loss_is_the_binary_cross_entropy_by_hand() -> None:
    gt = torch.tensor([[[1.0, 2.0]]])
    network = torch.tensor([[[1.01, 2.5]]])  # right, wrong
    fill = torch.tensor([[[0.9, 2.02]]])  # wrong, right
    logits = torch.tensor([[[[2.0, -1.0]], [[0.5, 3.0]]]])  # [1, 2, 1, 2]: two candidates
    labels = right_labels([network, fill], gt)
    assert labels.tolist() == [[[[1.0, 0.0]], [[0.0, 1.0]]]]
    mask = torch.ones(1, 1, 2, dtype=torch.bool)

    def bce(z: float, y: float) -> float:
        p = 1 / (1 + math.exp(-z))
        return -(y * math.log(p) + (1 - y) * math.log(1 - p))

    terms = [bce(2.0, 1), bce(-1.0, 0), bce(0.5, 0), bce(3.0, 1)]
    got = chooser_loss(logits, [network, fill], gt, mask, torch.tensor([True]))
    assert float(got) == pytest.approx(sum(terms) / 4, rel=1e-6)
    without = chooser_loss(logits, [network, fill], gt, mask, torch.tensor([False]))  # the fill's terms drop out
    assert float(without) == pytest.approx(sum(terms[:2]) / 2, rel=1e-6)


def test_a_saved_pipeline_loads_to_the_same_outputs(tmp_path: Path, batch: dict, network) -> None:
    model = _pipeline(network)
    with torch.no_grad():
        for p in model.chooser.parameters():
            p.add_(0.1)
        model.chooser.set_standardisation(torch.rand(64, len(FEATURES), generator=torch.Generator().manual_seed(0)))
        path = save_checkpoint(tmp_path / "p.pt", model)
        loaded, _ = load_model(path)
        loaded.eval()
        assert torch.equal(loaded(batch)["depth"], model(batch)["depth"])
        assert torch.equal(loaded(batch)["confidence"], model(batch)["confidence"])


def test_config_errors_name_the_argument(network) -> None:
    spec = network.config_dict()
    cases = [
        ({"network": None}, "network: expected a model spec"),
        ({"network": {**spec, "name": "hint_pipeline"}}, "network: expected one of"),
        ({"network": spec, "fill": "bilateral_mvs"}, "fill: expected one of"),
        ({"network": spec, "fill": "nope"}, "fill: expected one of"),
        ({"network": spec, "hidden": 0}, "hidden: expected"),
        ({"network": spec, "candidates": []}, "candidates: expected"),
        ({"network": spec, "candidates": ["network", "oracle"]}, "candidates: expected"),
    ]
    for config, message in cases:
        with pytest.raises(ValueError, match=message):
            build_model("hint_pipeline", guided=True, **config)
    with pytest.raises(ValueError, match="is a guided model"):
        build_model("hint_pipeline", guided=False, network=spec)
