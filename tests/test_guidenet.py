"""GuideNet (guided depth completion, the paper's Table 2 baseline): the guided convolution against
an explicit per-pixel loop, the network's contract, an overfit test on a hand-built plane scene,
checkpoint round trips and ``mvg train``/``mvg eval`` end to end."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mvg.models import build_model, model_from_config
from mvg.models.guidenet import GuidedConv, GuideNet, spatially_variant_depthwise_conv
from test_models_variance import DEPTH_MAX, DEPTH_MIN, build, make_batch

#: A cheap network for the tests (4 scales: H, W multiples of 8).
TINY = {"channels": (4, 8, 8, 8)}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _loop_reference(features: torch.Tensor, kernels: torch.Tensor, dilation: int) -> torch.Tensor:
    """``out[b,c,y,x] = sum_ij k[b,c,i*K+j,y,x] f[b,c,y+(i-K//2)d,x+(j-K//2)d]``, one pixel at a time."""
    b, c, h, w = features.shape
    size = math.isqrt(kernels.shape[2])
    out = torch.zeros_like(features)
    for n in range(b):
        for ch in range(c):
            for y in range(h):
                for x in range(w):
                    total = 0.0
                    for i in range(size):
                        for j in range(size):
                            yy, xx = y + (i - size // 2) * dilation, x + (j - size // 2) * dilation
                            if 0 <= yy < h and 0 <= xx < w:
                                total += float(kernels[n, ch, i * size + j, y, x] * features[n, ch, yy, xx])
                    out[n, ch, y, x] = total
    return out


@pytest.fixture(scope="module")
def tiny_batch() -> dict[str, Any]:
    """Two 32x40 plane scenes with 8% hints."""
    return make_batch(2, height=32, width=40, views=2, num_depths=8, hint_density=0.08)


# --------------------------------------------------------------------------- guided convolution


@pytest.mark.parametrize(("size", "dilation"), [(3, 1), (5, 1), (3, 2)])
def test_spatially_variant_conv_matches_a_per_pixel_loop(size: int, dilation: int) -> None:
    gen = torch.Generator().manual_seed(size * 10 + dilation)
    features = torch.randn(2, 3, 5, 6, generator=gen, dtype=torch.float64)
    kernels = torch.randn(2, 3, size * size, 5, 6, generator=gen, dtype=torch.float64)
    out = spatially_variant_depthwise_conv(features, kernels, dilation=dilation)
    torch.testing.assert_close(out, _loop_reference(features, kernels, dilation))


def test_spatially_constant_kernels_are_a_depthwise_conv2d() -> None:
    """The same kernel at every pixel is ``F.conv2d`` with ``groups = C`` (an independent reference)."""
    gen = torch.Generator().manual_seed(1)
    features = torch.randn(2, 4, 7, 9, generator=gen)
    weight = torch.randn(4, 1, 3, 3, generator=gen)
    kernels = weight.reshape(1, 4, 9, 1, 1).expand(2, 4, 9, 7, 9)
    expected = F.conv2d(features, weight, padding=1, groups=4)
    torch.testing.assert_close(spatially_variant_depthwise_conv(features, kernels), expected)


def test_one_hot_kernels_shift_each_pixel_by_its_own_offset() -> None:
    """A one-hot kernel at tap (i, j) reads pixel (y + i - 1, x + j - 1): a per-pixel shift."""
    features = torch.arange(20.0).reshape(1, 1, 4, 5)
    kernels = torch.zeros(1, 1, 9, 4, 5)
    kernels[0, 0, 5, :, :2] = 1.0  # tap (1, 2): right neighbour, left part of the image
    kernels[0, 0, 1, :, 2:] = 1.0  # tap (0, 1): upper neighbour, right part
    out = spatially_variant_depthwise_conv(features, kernels)[0, 0]
    expected = torch.zeros(4, 5)
    expected[:, :2] = features[0, 0, :, 1:3]
    expected[1:, 2:] = features[0, 0, :-1, 2:]  # the top row reads zero padding
    torch.testing.assert_close(out, expected)


def test_spatially_variant_conv_gradcheck() -> None:
    gen = torch.Generator().manual_seed(2)
    features = torch.randn(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    kernels = torch.randn(1, 2, 9, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(spatially_variant_depthwise_conv, (features, kernels))


@pytest.mark.parametrize(
    ("kernel_shape", "dtype", "error", "message"),
    [
        ((1, 2, 9, 4), torch.float32, ValueError, r"kernels: expected \[1, 2, K\*K, 4, 5\]"),
        ((1, 2, 9, 4, 6), torch.float32, ValueError, r"kernels: expected \[1, 2, K\*K, 4, 5\]"),
        ((1, 2, 4, 4, 5), torch.float32, ValueError, "K odd"),
        ((1, 2, 9, 4, 5), torch.float64, TypeError, "kernels: expected the dtype/device of features"),
    ],
)
def test_spatially_variant_conv_rejects_bad_kernels(kernel_shape, dtype, error, message) -> None:
    with pytest.raises(error, match=message):
        spatially_variant_depthwise_conv(torch.zeros(1, 2, 4, 5), torch.zeros(kernel_shape, dtype=dtype))


def test_guided_conv_is_the_factorised_kernel_composition() -> None:
    """``GuidedConv`` = ReLU(BN(cross-channel 1x1 (ReLU(BN(depthwise per-pixel KxK))))), with the
    kernels predicted from the guide: rebuilt here from its parts with ``F.conv2d`` per sample."""
    torch.manual_seed(0)  # parameter init only (the test's own draws use a generator)
    module = GuidedConv(3, 5).eval()
    gen = torch.Generator().manual_seed(3)
    for norm in (module.spatial_norm, module.channel_norm):  # non-trivial eval-mode statistics
        norm.running_mean.copy_(torch.randn(3, generator=gen))
        norm.running_var.copy_(torch.rand(3, generator=gen) + 0.5)
    features, guide = torch.randn(2, 3, 6, 7, generator=gen), torch.randn(2, 5, 6, 7, generator=gen)
    with torch.no_grad():
        out = module(features, guide)
        kernels = module.kernel_net(guide).reshape(2, 3, 9, 6, 7)
        spatial = F.relu(module.spatial_norm(spatially_variant_depthwise_conv(features, kernels)))
        mixing = module.channel_net(guide.mean(dim=(2, 3))).reshape(2, 3, 3)
        mixed = torch.cat([F.conv2d(spatial[n : n + 1], mixing[n, :, :, None, None]) for n in range(2)])
        expected = F.relu(module.channel_norm(mixed))
    torch.testing.assert_close(out, expected)
    with pytest.raises(ValueError, match=r"guide: expected \[2, 5, 6, 7\]"):
        module(features, guide[:, :4])


# --------------------------------------------------------------------------- the network


def test_parameter_count() -> None:
    """The default configuration is a ~0.88M-parameter network (a CPU-sized GuideNet)."""
    count = sum(p.numel() for p in build_model("guidenet").parameters())
    assert count == 878_610


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_shapes_dtypes_and_range(dtype: torch.dtype, tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", guided=True, **TINY).to(dtype).train()
    batch = {**tiny_batch, "images": tiny_batch["images"].to(dtype), "hints": tiny_batch["hints"].to(dtype)}
    out = model(batch)
    assert set(out["stage_depths"]) == {"1"} and out["stage_depths"]["1"] is out["depth"]
    for key in ("depth", "confidence"):
        assert out[key].shape == (2, 32, 40) and out[key].dtype == dtype, key
    assert ((out["depth"] >= DEPTH_MIN) & (out["depth"] <= DEPTH_MAX)).all()
    assert ((out["confidence"] >= 0) & (out["confidence"] <= 1)).all()
    loss, logs = model.loss(out, batch)
    assert loss.dtype == dtype and logs["loss"] == pytest.approx(loss.item())
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_depth_stays_in_range_for_extreme_logits(tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", **TINY).eval()
    with torch.no_grad():
        model.head.bias.copy_(torch.tensor([1e4, 0.0]))
        high = model(tiny_batch)["depth"]
        model.head.bias.copy_(torch.tensor([-1e4, 0.0]))
        low = model(tiny_batch)["depth"]
    torch.testing.assert_close(high, torch.full_like(high, DEPTH_MAX))
    torch.testing.assert_close(low, torch.full_like(low, DEPTH_MIN))


def test_loss_is_smooth_l1_plus_weighted_confidence_bce(tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", guided=True, confidence_weight=0.3, confidence_threshold=0.05, **TINY).train()
    out = model(tiny_batch)
    loss, logs = model.loss(out, tiny_batch)
    depth, gt, mask = out["depth"].detach(), tiny_batch["depth"], tiny_batch["mask"]
    diff = (depth - gt).abs()[mask]
    smooth_l1 = torch.where(diff < 1, 0.5 * diff**2, diff - 0.5).mean()
    correct = (diff < 0.05 * (DEPTH_MAX - DEPTH_MIN)).float()
    p = out["confidence"].detach()[mask].double()
    bce = -(correct * p.log() + (1 - correct) * (1 - p).log()).mean()
    assert logs["loss_depth"] == pytest.approx(float(smooth_l1), rel=1e-5)
    assert logs["loss_confidence"] == pytest.approx(float(bce), rel=1e-5)
    assert loss.item() == pytest.approx(float(smooth_l1 + 0.3 * bce), rel=1e-5)


def test_zero_hints_give_a_finite_image_only_prediction(tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", guided=True, **TINY).train()
    batch = {**tiny_batch, "hints": torch.zeros_like(tiny_batch["hints"])}
    out = model(batch)
    assert torch.isfinite(out["depth"]).all() and torch.isfinite(out["confidence"]).all()
    loss, _ = model.loss(out, batch)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # Non-finite or negative hint values are "no hint", exactly like zeros.
    model.eval()
    junk = torch.full_like(tiny_batch["hints"], float("nan"))
    junk[..., ::3] = -1.0
    junk[..., 1::3] = float("inf")
    with torch.no_grad():
        torch.testing.assert_close(model({**tiny_batch, "hints": junk})["depth"], model(batch)["depth"])


def test_unguided_ignores_hints_and_every_model_ignores_source_views(tiny_batch: dict[str, Any]) -> None:
    unguided = build("guidenet", guided=False, **TINY).eval()
    guided = build("guidenet", guided=True, **TINY).eval()
    no_hints = {**tiny_batch, "hints": torch.zeros_like(tiny_batch["hints"])}
    other_sources = {**tiny_batch, "images": tiny_batch["images"].clone()}
    sources = other_sources["images"][:, 1:]
    sources.copy_(torch.rand(sources.shape, generator=torch.Generator().manual_seed(4)))
    with torch.no_grad():
        torch.testing.assert_close(unguided(tiny_batch)["depth"], unguided(no_hints)["depth"])
        torch.testing.assert_close(guided(tiny_batch)["depth"], guided(other_sources)["depth"])
        assert not torch.allclose(guided(tiny_batch)["depth"], guided(no_hints)["depth"])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda b: {**b, "hints": b["hints"][:, :, :16]}, r"batch\['hints'\]: expected \[2, 1, 32, 40\]"),
        (lambda b: {**b, "hints": b["hints"][:, 0]}, r"batch\['hints'\]: expected \[2, 1, 32, 40\]"),
        (lambda b: {**b, "images": b["images"][:, :, :1]}, r"batch\['images'\]: expected \[B, V, 3, H, W\]"),
        (lambda b: {**b, "images": b["images"][..., :36]}, "expected H and W divisible by 8"),
        (lambda b: {**b, "depth_max": b["depth_min"]}, "expected 0 <= depth_min < depth_max"),
        (lambda b: {**b, "depth_max": torch.full_like(b["depth_max"], float("nan"))}, "expected 0 <= depth_min < depth_max"),
        (lambda b: {**b, "depth_min": -b["depth_min"]}, "expected 0 <= depth_min < depth_max"),
    ],
)
def test_bad_input_raises_a_clear_error(change, message, tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", guided=True, **TINY)
    with pytest.raises(ValueError, match=message):
        model(change(tiny_batch))


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"channels": ()}, "channels: expected a non-empty list"),
        ({"channels": (4, 0)}, "channels: expected a non-empty list"),
        ({"kernel_size": 4}, "kernel_size: expected an odd size"),
        ({"confidence_threshold": 0.0}, "confidence_threshold: expected a fraction"),
        ({"confidence_weight": -1.0}, "confidence_weight: expected >= 0"),
        ({"num_depths": 8}, r"guidenet: unknown config keys \['num_depths'\]"),
    ],
)
def test_bad_config_raises(config: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_model("guidenet", **config)


def test_overfit_one_sample_and_hints_help() -> None:
    """40 Adam steps on one 32x40 plane scene: with 5% hints the masked mean absolute depth error
    drops at least 4x (measured: ~6-10x), and ends below 0.6x that of the same network (same
    initial weights) fed all-zero hints (measured: 0.2-0.3x)."""
    batch = make_batch(1, height=32, width=40, views=2, num_depths=8, hint_density=0.05)
    zero_hints = {**batch, "hints": torch.zeros_like(batch["hints"])}

    def masked_mae(model: GuideNet, data: dict[str, Any]) -> float:
        with torch.no_grad():  # train-mode BatchNorm (batch statistics), as in the steps
            return float((model(data)["depth"] - data["depth"]).abs()[data["mask"]].mean())

    errors = {}
    for name, data in (("hints", batch), ("zeros", zero_hints)):
        model = build("guidenet", seed=0, guided=True, channels=(8, 8, 16, 16)).train()
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
        before = masked_mae(model, data)
        for _ in range(40):
            loss, _ = model.loss(model(data), data)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        errors[name] = (before, masked_mae(model, data))
    (before, after), (_, after_zeros) = errors["hints"], errors["zeros"]
    assert after < before / 4, errors
    assert after < 0.6 * after_zeros, errors


# --------------------------------------------------------------------------- round trips


def test_config_and_checkpoint_round_trip(tmp_path, tiny_batch: dict[str, Any]) -> None:
    from mvg.checkpoint import load_model, save_checkpoint

    model = build("guidenet", guided=True, kernel_size=5, confidence_weight=0.2, **TINY).eval()
    config = model.config_dict()
    assert config["name"] == "guidenet" and config["guided"] and config["config"]["channels"] == (4, 8, 8, 8)
    rebuilt = model_from_config(json.loads(json.dumps(config)))  # lists, as from YAML/JSON
    assert type(rebuilt) is GuideNet and rebuilt.config == model.config and rebuilt.guided
    path = save_checkpoint(tmp_path / "g.pt", model, step=1)
    loaded, _ = load_model(path, "cpu", model_name="guidenet")
    assert loaded.config == model.config and loaded.guided and not loaded.training
    with torch.no_grad():
        torch.testing.assert_close(loaded(tiny_batch)["depth"], model(tiny_batch)["depth"], rtol=0, atol=0)


def test_train_and_eval_through_the_cli(tmp_path, capsys) -> None:
    """``mvg train --model guidenet --guidance fmvg`` for 2 steps, then ``mvg eval`` on its checkpoint."""
    from mvg.checkpoint import load_checkpoint
    from mvg.cli import main
    from mvg.data.io import read_pfm
    from test_train import HEIGHT, VIEWS, WIDTH, make_tiny_scene

    scene = make_tiny_scene(tmp_path / "scene")
    config = tmp_path / "guidenet.yaml"
    config.write_text("model:\n  name: guidenet\n  options: " + json.dumps({"channels": list(TINY["channels"])}) + "\n")
    run = tmp_path / "run"
    argv = [
        "train", "--config", str(config), "--model", "guidenet", "--guidance", "fmvg", "--data", str(scene),
        "--views", str(VIEWS), "--density", "0.05", "--iters", "2", "--log-every", "1", "--device", "cpu",
        "--out", str(run),
    ]  # fmt: skip
    assert main(argv) == 0
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["step"] == 2 and ckpt["model"]["name"] == "guidenet" and ckpt["model"]["guided"]
    assert list(ckpt["model"]["config"]["channels"]) == list(TINY["channels"])
    capsys.readouterr()
    out_json, saved = tmp_path / "m.json", tmp_path / "pred"
    eval_argv = ["eval", "--ckpt", str(run / "last.pt"), "--data", str(scene), "--json", str(out_json)]
    assert main([*eval_argv, "--save", str(saved), "--device", "cpu"]) == 0
    assert "err_abs_1" in capsys.readouterr().out
    metrics = json.loads(out_json.read_text())
    assert metrics["images"] == VIEWS and all(math.isfinite(v) for v in metrics.values())
    for vid in range(VIEWS):
        depth = read_pfm(saved / scene.name / "depth_est" / f"{vid:08d}.pfm")
        confidence = read_pfm(saved / scene.name / "confidence" / f"{vid:08d}.pfm")
        assert depth.shape == confidence.shape == (HEIGHT, WIDTH)
        assert np.all(depth > 0) and np.all((confidence >= 0) & (confidence <= 1))
