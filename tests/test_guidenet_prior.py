"""GuideNet's opt-in ``output="prior"`` parametrisation: the dense hint prior (:func:`plane_fill`,
:func:`push_pull_fill`, :func:`local_plane_fill`) on hand-built hint maps with known answers, and
the network that predicts a bounded relative residual over it (exactly the prior at
initialisation; the default ``"range"`` output unchanged)."""

from __future__ import annotations

from typing import Any

import pytest
import torch

from mvg.models import build_model, model_from_config
from mvg.fills import local_plane_fill, plane_fill, push_pull_fill
from mvg.models.guidenet import GuideNet
from test_models_variance import DEPTH_MAX, DEPTH_MIN, build, make_batch

#: A cheap network for the tests (4 scales: H, W multiples of 8).
TINY = {"channels": (4, 8, 8, 8)}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def random_mask(shape: tuple[int, ...], density: float, seed: int) -> torch.Tensor:
    """A bool mask with about ``density`` true pixels (from its own generator)."""
    return torch.rand(shape, generator=torch.Generator().manual_seed(seed)) < density


def plane(height: int, width: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``[1, 1, H, W]`` depths of a slanted plane, 2 + 0.03 x + 0.02 y (from 2 to about 3.8)."""
    y, x = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    return (2.0 + 0.03 * x + 0.02 * y)[None, None]


@pytest.fixture(scope="module")
def tiny_batch() -> dict[str, Any]:
    """Two 32x40 plane scenes with 8% hints."""
    return make_batch(2, height=32, width=40, views=2, num_depths=8, hint_density=0.08)


# --------------------------------------------------------------------------- the prior


@pytest.mark.parametrize("density", [0.002, 0.03, 0.3])
def test_constant_hints_fill_to_the_constant(density: float) -> None:
    mask = random_mask((2, 1, 24, 32), density, seed=1)
    mask[:, :, 5, 7] = True  # at least one hint per sample
    hints = torch.where(mask, torch.tensor(3.25), torch.tensor(0.0))
    prior, has_hints = plane_fill(hints)
    assert has_hints.tolist() == [True, True]
    torch.testing.assert_close(prior, torch.full_like(prior, 3.25), rtol=1e-6, atol=0)
    torch.testing.assert_close(push_pull_fill(hints, mask), torch.full_like(prior, 3.25), rtol=1e-6, atol=0)


def test_a_planes_hints_fill_to_the_plane() -> None:
    """Local plane fits reproduce a plane (up to the small slope ridge) from 5 % hints; the
    zeroth-order push-pull fill alone is much further off (a reference of the scale of errors)."""
    depth = plane(32, 40)
    mask = random_mask(depth.shape, 0.05, seed=2)
    hints = torch.where(mask, depth, torch.zeros_like(depth))
    prior, _ = plane_fill(hints)
    error = (prior - depth).abs()[0, 0]
    # Measured: mean 0.0035 (0.17 at worst, in a corner that only one or two hints reach), at most
    # 0.012 away from the border (depths 2-3.8); push-pull: mean 0.032.
    assert float(error.mean()) < 5e-3 and float(error[4:-4, 4:-4].max()) < 0.02, error
    coarse = (push_pull_fill(hints, mask) - depth).abs()
    assert float(coarse.mean()) > 5 * float(error.mean())
    # Inside the window's reach, the fit is the plane itself (far tighter than the tolerance above).
    fill, support = local_plane_fill(hints, mask, sigma=4.0, ridge=0.0)
    torch.testing.assert_close(fill[support], depth[support], rtol=1e-9, atol=1e-9)


def test_prior_keeps_hints_and_stays_within_their_range() -> None:
    gen = torch.Generator().manual_seed(3)
    hints = torch.rand(2, 1, 16, 24, generator=gen, dtype=torch.float64) * 4 + 1
    mask = random_mask(hints.shape, 0.1, seed=4)
    hints = torch.where(mask, hints, torch.zeros_like(hints))
    prior, _ = plane_fill(hints)
    assert torch.equal(prior[mask], hints[mask])
    for b in range(2):
        sample = hints[b][mask[b]]
        assert float(prior[b].min()) >= float(sample.min()) and float(prior[b].max()) <= float(sample.max())


def test_empty_and_invalid_hints() -> None:
    """No hint in a sample: a zero prior and ``has_hints`` false (the others are unaffected);
    NaN, inf and values <= 0 are not hints."""
    depth = plane(16, 24, torch.float32).expand(3, 1, 16, 24).clone()
    mask = random_mask(depth.shape, 0.1, seed=5)
    hints = torch.where(mask, depth, torch.zeros_like(depth))
    hints[1] = 0.0
    alone, _ = plane_fill(hints[:1])
    prior, has_hints = plane_fill(hints)
    assert has_hints.tolist() == [True, False, True]
    assert torch.equal(prior[1], torch.zeros_like(prior[1]))
    assert torch.equal(prior[0], alone[0])
    junk = hints.clone()
    pick = torch.randint(0, 3, hints.shape, generator=torch.Generator().manual_seed(9))
    junk[~mask] = torch.tensor([float("nan"), float("inf"), -1.0])[pick[~mask]]
    assert torch.equal(plane_fill(junk)[0], prior)


def test_prior_dtype_device_and_no_gradient() -> None:
    depth = plane(16, 24, torch.float64).requires_grad_(True)
    mask = random_mask(depth.shape, 0.1, seed=6)
    hints = torch.where(mask, depth, torch.zeros_like(depth))
    prior, has_hints = plane_fill(hints)
    assert prior.dtype == torch.float64 and prior.device == hints.device and not prior.requires_grad
    assert has_hints.dtype == torch.bool and has_hints.device == hints.device
    prior32, _ = plane_fill(hints.detach().float())
    assert prior32.dtype == torch.float32
    # float32 agrees with float64 up to the conditioning of the few near-collinear local fits
    # (measured: 0.2 % at worst and 1.4e-4 on average; 29 of 384 pixels differ by more than 1e-4,
    # near the border, where one hint dominates the Gaussian weights).
    difference = (prior32.double() - prior).abs()
    assert float(difference.max()) < 0.01 * float(prior.max()) and float(difference.mean()) < 5e-4


@pytest.mark.parametrize(
    ("hints", "kwargs", "error", "message"),
    [
        (torch.zeros(1, 16, 24), {}, ValueError, r"hints: expected \[B, 1, H, W\]"),
        (torch.zeros(1, 2, 16, 24), {}, ValueError, r"hints: expected \[B, 1, H, W\]"),
        (torch.zeros(1, 1, 16, 24, dtype=torch.int64), {}, TypeError, "floating-point"),
        (torch.zeros(1, 1, 16, 24), {"sigma_factor": 0.0}, ValueError, "sigma_factor: expected > 0"),
    ],
)
def test_prior_rejects_bad_input(hints, kwargs, error, message) -> None:
    with pytest.raises(error, match=message):
        plane_fill(hints, **kwargs)


# --------------------------------------------------------------------------- the network


def _no_hints_in_sample_1(batch: dict[str, Any]) -> dict[str, Any]:
    hints = batch["hints"].clone()
    hints[1] = 0.0
    return {**batch, "hints": hints}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_zero_initialised_model_outputs_exactly_the_prior(dtype: torch.dtype, tiny_batch: dict[str, Any]) -> None:
    """At initialisation the depth is the clamped prior, bit for bit, and the mid-range depth in a
    sample without hints; train-mode and float64 included."""
    model = build("guidenet", guided=True, output="prior", **TINY).to(dtype).train()
    batch = _no_hints_in_sample_1(
        {**tiny_batch, "images": tiny_batch["images"].to(dtype), "hints": tiny_batch["hints"].to(dtype)}
    )
    out = model(batch)
    prior, _ = plane_fill(batch["hints"])
    expected = prior[0, 0].clamp(DEPTH_MIN, DEPTH_MAX)
    assert out["depth"].dtype == dtype and out["prior"].dtype == dtype
    assert torch.equal(out["depth"], out["prior"])
    assert torch.equal(out["depth"][0], expected)
    mid = torch.tensor(DEPTH_MIN, dtype=dtype) + (torch.tensor(DEPTH_MAX, dtype=dtype) - DEPTH_MIN) * 0.5
    assert torch.equal(out["depth"][1], torch.full_like(out["depth"][1], float(mid)))
    assert not torch.equal(out["confidence"], torch.full_like(out["confidence"], 0.5))  # not zeroed
    loss, logs = model.loss(out, batch)
    assert loss.dtype == dtype and torch.isfinite(loss)


def test_prior_output_is_a_bounded_relative_residual(tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", guided=True, output="prior", residual_scale=0.25, **TINY).eval()
    with torch.no_grad():
        prior = model(tiny_batch)["prior"]
        model.head.bias.copy_(torch.tensor([1e4, 0.0]))
        high = model(tiny_batch)["depth"]
        model.head.bias.copy_(torch.tensor([-1e4, 0.0]))
        low = model(tiny_batch)["depth"]
    factor = torch.exp(torch.tensor(0.25))
    torch.testing.assert_close(high, (prior * factor).clamp(DEPTH_MIN, DEPTH_MAX))
    torch.testing.assert_close(low, (prior / factor).clamp(DEPTH_MIN, DEPTH_MAX))


def test_gradients_flow_through_the_prior_output(tiny_batch: dict[str, Any]) -> None:
    """At the zero start the depth loss reaches the head's depth weights; once they are not zero it
    reaches every weight of the depth and image branches."""
    model = build("guidenet", guided=True, output="prior", confidence_weight=0.0, **TINY).train()
    loss, _ = model.loss(model(tiny_batch), tiny_batch)
    loss.backward()
    assert float(model.head.weight.grad[0].abs().sum()) > 0
    with torch.no_grad():
        model.head.weight[0].normal_(0.0, 0.1, generator=torch.Generator().manual_seed(7))
    model.zero_grad()
    loss, _ = model.loss(model(tiny_batch), tiny_batch)
    loss.backward()
    for name in ("depth_branch.encoder.0", "image_branch.encoder.0"):
        grads = [p.grad for n, p in model.named_parameters() if n.startswith(name)]
        assert grads and all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads), name


def test_the_prior_feeds_the_depth_branch(tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", guided=True, output="prior", **TINY).eval()
    image = tiny_batch["images"][:, 0]
    prior, _ = model.prior(tiny_batch, image)
    sparse = model.sparse_input(tiny_batch, image, prior)
    assert sparse.shape == (2, 3, 32, 40) and model.depth_branch.encoder[0][0].in_channels == 3
    torch.testing.assert_close(sparse[:, 2], prior / DEPTH_MAX)


def test_the_range_output_is_unchanged(tiny_batch: dict[str, Any]) -> None:
    """The default is ``output="range"``: the same weights (same seed), the same parameter count, and
    the sigmoid over the depth range, recomputed here from the network's parts."""
    default = build("guidenet", guided=True, **TINY).eval()
    explicit = build("guidenet", guided=True, output="range", **TINY).eval()
    assert default.config.output == "range" and default.config == explicit.config
    assert all(torch.equal(a, b) for a, b in zip(default.state_dict().values(), explicit.state_dict().values()))
    assert sum(p.numel() for p in build_model("guidenet").parameters()) == 878_610
    image = tiny_batch["images"][:, 0]
    with torch.no_grad():
        out = default(tiny_batch)
        features = default.depth_branch(default.sparse_input(tiny_batch, image), default.image_branch(image))
        logits = default.head(features)
    expected = DEPTH_MIN + (DEPTH_MAX - DEPTH_MIN) * torch.sigmoid(logits[:, 0])
    torch.testing.assert_close(out["depth"], expected.clamp(DEPTH_MIN, DEPTH_MAX), rtol=0, atol=0)
    assert "prior" not in out
    # An old checkpoint's config (without the new keys) is the range output.
    config = default.config_dict()
    for key in ("output", "residual_scale", "prior_sigma"):
        del config["config"][key]
    rebuilt = model_from_config(config)
    assert type(rebuilt) is GuideNet and rebuilt.config == default.config


def test_unguided_prior_model_is_a_range_model_at_mid_range(tiny_batch: dict[str, Any]) -> None:
    model = build("guidenet", guided=False, output="prior", **TINY).eval()
    with torch.no_grad():
        out = model(tiny_batch)
    torch.testing.assert_close(out["depth"], torch.full_like(out["depth"], (DEPTH_MIN + DEPTH_MAX) / 2))


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"output": "log"}, r"output: expected one of \['range', 'prior'\]"),
        ({"residual_scale": 0.0}, "residual_scale: expected > 0"),
        ({"prior_sigma": -1.0}, "prior_sigma: expected > 0"),
    ],
)
def test_bad_prior_config_raises(config: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_model("guidenet", **config)


def test_prior_model_checkpoint_round_trip(tmp_path, tiny_batch: dict[str, Any]) -> None:
    from mvg.checkpoint import load_model, save_checkpoint

    model = build("guidenet", guided=True, output="prior", residual_scale=0.3, **TINY).eval()
    with torch.no_grad():
        model.head.weight[0].normal_(0.0, 0.1, generator=torch.Generator().manual_seed(8))
    path = save_checkpoint(tmp_path / "p.pt", model, step=1)
    loaded, _ = load_model(path, "cpu", model_name="guidenet")
    assert loaded.config == model.config
    with torch.no_grad():
        torch.testing.assert_close(loaded(tiny_batch)["depth"], model(tiny_batch)["depth"], rtol=0, atol=0)


def test_log_l1_depth_loss(tiny_batch: dict[str, Any]) -> None:
    """``depth_loss="log_l1"``: the mean ``|log depth - log gt|`` over valid GT (the confidence term
    unchanged), zero with a gradient path when no GT pixel is valid."""
    model = build("guidenet", guided=True, output="prior", depth_loss="log_l1", confidence_weight=0.0, **TINY).train()
    out = model(tiny_batch)
    loss, logs = model.loss(out, tiny_batch)
    depth, gt, mask = out["depth"].detach(), tiny_batch["depth"], tiny_batch["mask"]
    expected = (depth.log() - gt.log()).abs()[mask].mean()
    assert loss.item() == pytest.approx(float(expected), rel=1e-5) and logs["loss"] == pytest.approx(loss.item())
    loss.backward()
    assert float(model.head.weight.grad[0].abs().sum()) > 0
    stages = {"1": {"depth": tiny_batch["stages"]["1"]["depth"], "mask": torch.zeros_like(mask)}}
    empty, _ = model.loss(model(tiny_batch), {**tiny_batch, "stages": stages})
    assert empty.item() == 0.0 and empty.requires_grad
    with pytest.raises(ValueError, match=r"depth_loss: expected one of \['smooth_l1', 'log_l1'\]"):
        build_model("guidenet", depth_loss="l2")
