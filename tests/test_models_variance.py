"""MVSNet, CAS-MVSNet and UCSNet (guided and not) on a hand-built synthetic scene.

The scene: a slanted background plane (textured, with a uniform grey band on the right) and a
textured fronto-parallel square in front of it, optionally with a uniform grey box that only the
hints reveal and with per-view image noise, ray-cast into a reference camera and source cameras with
known poses, so the reference depth is known exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.utils.data import default_collate

from mvg.geometry import scale_intrinsics, warp_to_reference
from mvg.models import build_model, model_from_config
from mvg.models.cascade import StageOutput, upsample_detached
from mvg.models.common import uniform_hypotheses
from mvg.models.costvolume import CostRegNet, variance_volume
from mvg.models.ucsnet import stage_uncertainty
from mvg.modulation import GuidanceConfig, downsample_hints

NAMES = ("mvsnet", "cas_mvsnet", "ucsnet")

# One intra-op thread: faster for these tiny networks, and the short training runs of the
# overfitting tests then take the same float path whatever the machine's core count.
pytestmark = pytest.mark.usefixtures("one_torch_thread")
CASCADES = ("cas_mvsnet", "ucsnet")
DEPTH_MIN, DEPTH_MAX = 1.5, 4.0


# --------------------------------------------------------------------------- synthetic scene


def _texture(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Smooth random colour ``[..., 3]`` in [0, 1] of world points ``[..., 3]`` (sum of sinusoids)."""
    colour = np.full(points.shape[:-1] + (3,), 0.5)
    for _ in range(6):
        freq = rng.uniform(8.0, 40.0) * rng.normal(size=2) / np.sqrt(2)  # wavelengths ~0.15-0.8 units
        phase = rng.uniform(0, 2 * np.pi)
        amplitude = rng.uniform(0.04, 0.1, size=3)
        colour += amplitude * np.sin(points[..., 0:1] * freq[0] + points[..., 1:2] * freq[1] + phase)
    return np.clip(colour, 0.0, 1.0)


def _render(
    k: np.ndarray,
    cam_from_world: np.ndarray,
    height: int,
    width: int,
    seed: int,
    flat_from_x: float = 0.35,
    hidden_box: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the planes: ``(image [3, H, W], depth [H, W])``. The background is uniform grey at
    world ``x > flat_from_x``; ``hidden_box`` adds a uniform grey square in front of it, invisible
    in the images (only depth hints reveal it)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(k).T  # z = 1: t is the depth
    rot, trans = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -rot.T @ trans
    rays = rays_cam @ rot  # world directions (R^T r, row-wise)
    depth = np.full((height, width), np.inf)
    image = np.zeros((height, width, 3))
    planes = [  # (normal, offset, bounds on world x/y or None, texture seed, textureless beyond world x)
        (np.array([0.12, -0.08, 1.0]), 3.2, None, seed, flat_from_x),
        (np.array([0.0, 0.0, 1.0]), 2.2, (-0.45, 0.25, -0.35, 0.3), seed + 1, np.inf),
    ]
    if hidden_box:
        planes.append((np.array([0.0, 0.0, 1.0]), 2.6, (0.05, 0.75, -0.6, 0.3), seed + 2, -np.inf))
    for normal, offset, bounds, tex_seed, flat_from_x in planes:
        t = (offset - normal @ centre) / (rays @ normal)
        points = centre + t[..., None] * rays
        hit = (t > 0) & (t < depth)
        if bounds is not None:
            x0, x1, y0, y1 = bounds
            hit &= (points[..., 0] > x0) & (points[..., 0] < x1) & (points[..., 1] > y0) & (points[..., 1] < y1)
        depth = np.where(hit, t, depth)
        colour = _texture(points, np.random.default_rng(tex_seed))
        colour = np.where(points[..., 0:1] > flat_from_x, 0.5, colour)  # a textureless region
        image = np.where(hit[..., None], colour, image)
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return image.transpose(2, 0, 1), depth


def _pose(angle_y: float, trans: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(angle_y), np.sin(angle_y)
    out = np.eye(4)
    out[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    out[:3, 3] = trans
    return out


def make_sample(
    height: int = 64,
    width: int = 80,
    views: int = 3,
    num_depths: int = 48,
    seed: int = 0,
    hint_density: float = 0.0,
    flat_from_x: float = 0.35,
    hidden_box: bool = False,
    noise: float = 0.0,
    noise_seed: int | None = None,
    shift: tuple[float, float] = (0.0, 0.0),
) -> dict[str, Any]:
    """One uncollated sample in the layout of docs/architecture.md (see :func:`_render`).

    ``noise``: standard deviation of independent per-view Gaussian image noise (drawn with
    ``noise_seed``, default ``seed``), which makes the uniform regions ambiguous to match.
    ``shift``: ``(dx, dy)`` pixels added to every camera's principal point (a crop of the scene).
    """
    cx, cy = (width - 1) / 2 + shift[0], (height - 1) / 2 + shift[1]
    k = np.array([[1.0 * width, 0, cx], [0, 1.0 * width, cy], [0, 0, 1]])
    poses = [
        np.eye(4),
        _pose(0.04, (-0.35, 0.05, 0.0)),
        _pose(-0.05, (0.4, -0.08, 0.05)),
        _pose(0.0, (0.05, 0.35, 0.0)),
    ]
    images, depths = zip(*(_render(k, poses[i], height, width, seed, flat_from_x, hidden_box) for i in range(views)))
    rng = np.random.default_rng((seed if noise_seed is None else noise_seed) + 200)
    images = tuple(np.clip(image + noise * rng.normal(size=image.shape), 0.0, 1.0) for image in images)
    depth = torch.from_numpy(depths[0]).float()
    intrinsics = torch.from_numpy(np.stack([k] * views)).float()
    gen = torch.Generator().manual_seed(seed + 100)
    hints = torch.where(torch.rand(height, width, generator=gen) < hint_density, depth, torch.zeros(()))
    stages = {
        key: {
            "intrinsics": scale_intrinsics(intrinsics, 1.0 / int(key)),
            "depth": depth[:: int(key), :: int(key)].contiguous(),
            "mask": depth[:: int(key), :: int(key)] > 0,
        }
        for key in ("1", "2", "4", "8")
    }
    step = (DEPTH_MAX - DEPTH_MIN) / num_depths
    return {
        "images": torch.from_numpy(np.stack(images)).float(),
        "intrinsics": intrinsics,
        "cam_from_world": torch.from_numpy(np.stack(poses[:views])).float(),
        "depth": depth,
        "mask": depth > 0,
        "depth_values": DEPTH_MIN + step * torch.arange(num_depths, dtype=torch.float32),
        "depth_min": torch.tensor(DEPTH_MIN),
        "depth_max": torch.tensor(DEPTH_MAX),
        "hints": hints[None],
        "stages": stages,
        "view_ids": torch.arange(views),
        "scene": f"planes-{seed}",
    }


def make_batch(batch_size: int = 1, **kwargs: Any) -> dict[str, Any]:
    return default_collate([make_sample(seed=i, **kwargs) for i in range(batch_size)])


def build(name: str, seed: int = 0, **kwargs: Any):
    """A model whose initial weights depend only on ``seed`` (the global RNG is left untouched)."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return build_model(name, **kwargs)


def wrapped(name: str, network: torch.nn.Module, **options: Any):
    """The composite model ``name`` (a blend, a pipeline) around ``network``, its weights copied, in eval mode."""
    model = model_from_config({"name": name, "guided": True, "config": {"network": network.config_dict(), **options}})
    model.network.load_state_dict(network.state_dict())
    return model.eval()


def without_hints(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in batch.items() if k != "hints"}


def with_hints(batch: dict[str, Any], hints: torch.Tensor) -> dict[str, Any]:
    return {**batch, "hints": hints}


@pytest.fixture(scope="module")
def small_batch() -> dict[str, Any]:
    return make_batch(2, height=32, width=48, num_depths=16, hint_density=0.08)


def test_scene_depth_is_consistent_across_views() -> None:
    """The renderer's depth reprojects onto the source depth (so the scene's GT is right)."""
    sample = make_sample(views=2)
    k = sample["intrinsics"][0].double()
    depth = sample["depth"].double()
    src_pose = sample["cam_from_world"][1].double()
    v, u = torch.meshgrid(torch.arange(64.0), torch.arange(80.0), indexing="ij")
    points = depth[..., None] * torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(k).T
    src = points @ src_pose[:3, :3].T + src_pose[:3, 3]
    pix = src @ k.T
    su, sv = (pix[..., 0] / pix[..., 2]).round().long(), (pix[..., 1] / pix[..., 2]).round().long()
    inside = (su >= 0) & (su < 80) & (sv >= 0) & (sv < 64)
    _, src_depth = _render(k.numpy(), src_pose.numpy(), 64, 80, 0)
    reprojected = torch.from_numpy(src_depth)[sv[inside], su[inside]]
    close = (reprojected - src[..., 2][inside]).abs() < 0.05
    assert close.float().mean() > 0.9  # all but occlusion boundaries


# --------------------------------------------------------------------------- architecture


@pytest.mark.parametrize(("name", "thousands"), [("mvsnet", 338), ("cas_mvsnet", 934), ("ucsnet", 938)])
def test_parameter_counts_match_the_published_networks(name: str, thousands: int) -> None:
    """The authors' networks have 0.338M, 0.934M and 0.938M parameters (issue 4)."""
    count = sum(p.numel() for p in build_model(name).parameters())
    assert round(count / 1000) == thousands


def test_variance_volume_is_the_variance_of_the_warped_views() -> None:
    sample = make_batch(1, height=32, width=48)
    gen = torch.Generator().manual_seed(0)
    features = torch.rand(1, 3, 4, 8, 12, generator=gen, dtype=torch.float64)
    intrinsics = scale_intrinsics(sample["intrinsics"].double(), 0.25)
    poses = sample["cam_from_world"].double()
    planes = torch.linspace(DEPTH_MIN, DEPTH_MAX, 5, dtype=torch.float64)[None]
    stack = [features[:, 0].unsqueeze(2).expand(-1, -1, 5, -1, -1)] + [
        warp_to_reference(
            features[:, i], intrinsics[:, i], poses[:, i], intrinsics[:, 0], poses[:, 0], planes, ref_size=(8, 12)
        )
        for i in (1, 2)
    ]
    expected = torch.stack(stack).var(dim=0, unbiased=False)
    with torch.no_grad():  # the in-place path
        torch.testing.assert_close(variance_volume(features, intrinsics, poses, planes), expected)
    grad_features = features.clone().requires_grad_(True)
    out = variance_volume(grad_features, intrinsics, poses, planes)
    torch.testing.assert_close(out, expected)
    out.sum().backward()
    assert grad_features.grad is not None and torch.isfinite(grad_features.grad).all()


def test_cost_regularizer_pads_odd_sizes_and_crops_back() -> None:
    net = CostRegNet(4, 4).eval()
    volume = torch.rand(1, 4, 12, 5, 7)
    with torch.no_grad():
        cost = net(volume)
        padded = net(F.pad(volume, (0, 1, 0, 3, 0, 4), mode="replicate"))
    assert cost.shape == (1, 12, 5, 7)
    # Padding by hand to the next multiple of 8 gives the same values on the original voxels.
    torch.testing.assert_close(cost, padded[:, :12, :5, :7])


# --------------------------------------------------------------------------- forward / backward


@pytest.mark.parametrize("guided", [False, True])
@pytest.mark.parametrize("name", NAMES)
def test_forward_shapes_and_backward(name: str, guided: bool, small_batch: dict[str, Any]) -> None:
    model = build(name, guided=guided).train()
    out = model(small_batch)
    assert out["depth"].shape == (2, 32, 48)
    assert out["confidence"].shape == (2, 32, 48)
    assert ((out["confidence"] >= 0) & (out["confidence"] <= 1 + 1e-6)).all()
    expected_stages = {"4": (2, 8, 12), "2": (2, 16, 24), "1": (2, 32, 48)}
    if name == "mvsnet":
        del expected_stages["2"]
    assert {k: tuple(v.shape) for k, v in out["stage_depths"].items()} == expected_stages
    # Soft-argmin over the first sweep stays inside the swept range.
    coarse = out["stage_depths"]["4"]
    assert ((coarse >= DEPTH_MIN - 1e-4) & (coarse <= DEPTH_MAX)).all()
    loss, logs = model.loss(out, small_batch)
    assert torch.isfinite(loss) and logs["loss"] == pytest.approx(loss.item())
    loss.backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(bool(g.abs().sum() > 0) for g in grads if g is not None) > 0.9 * len(grads)


@pytest.mark.parametrize("name", NAMES)
def test_forward_at_64x80_with_the_default_configuration(name: str) -> None:
    batch = make_batch(1, hint_density=0.03)
    with torch.no_grad():
        out = build(name, guided=True).eval()(batch)
    assert out["depth"].shape == (1, 64, 80)
    assert torch.isfinite(out["depth"]).all() and torch.isfinite(out["confidence"]).all()


def test_float64_forward_keeps_the_dtype() -> None:
    batch = make_batch(1, height=32, width=48, num_depths=16, hint_density=0.05)
    batch = {k: (v.double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in batch.items()}
    for name in ("mvsnet", "cas_mvsnet"):
        model = build(name, guided=True).double().eval()
        with torch.no_grad():
            out = model(batch)
        assert out["depth"].dtype == torch.float64 and out["confidence"].dtype == torch.float64


# --------------------------------------------------------------------------- guidance


@pytest.mark.parametrize("name", NAMES)
def test_guided_equals_unguided_without_hints(name: str, small_batch: dict[str, Any]) -> None:
    unguided = build(name).eval()
    guided = build(name, seed=1, guided=True).eval()
    guided.load_state_dict(unguided.state_dict())
    with torch.no_grad():
        reference = unguided(small_batch)
        for batch in (with_hints(small_batch, torch.zeros_like(small_batch["hints"])), without_hints(small_batch)):
            out = guided(batch)
            assert torch.equal(out["depth"], reference["depth"])
            assert torch.equal(out["confidence"], reference["confidence"])
            for key, depth in reference["stage_depths"].items():
                assert torch.equal(out["stage_depths"][key], depth)


@pytest.mark.parametrize("name", NAMES)
def test_guided_output_changes_with_hints(name: str, small_batch: dict[str, Any]) -> None:
    # Train mode (batch statistics): an untrained network in eval mode is nearly constant.
    unguided = build(name).train()
    guided = build(name, guided=True).train()
    with torch.no_grad():
        plain = guided(with_hints(small_batch, torch.zeros_like(small_batch["hints"])))
        hinted = guided(small_batch)
        # The unguided network ignores hints.
        assert torch.equal(unguided(small_batch)["depth"], unguided(without_hints(small_batch))["depth"])
    assert not torch.equal(hinted["depth"], plain["depth"])
    assert not torch.equal(hinted["confidence"], plain["confidence"])


class LocalCost(torch.nn.Module):
    """A per-pixel stand-in for the 3-D U-Net: the channel-mean variance, normalised over hypotheses
    and sharpened, so that the regressed depth is (nearly) the winner-take-all of the volume."""

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        cost = volume.mean(dim=1)
        return cost / (cost.mean(dim=1, keepdim=True) + 1e-12) / 0.02


def _local(model):
    if hasattr(model, "regularizer"):
        model.regularizer = LocalCost()
    else:
        model.regularizers = torch.nn.ModuleList(LocalCost() for _ in model.regularizers)
    return model.eval()


@pytest.mark.parametrize("name", NAMES)
def test_hints_pull_the_winner_to_the_hint_and_leave_other_pixels_alone(name: str) -> None:
    """With a per-pixel cost, modulation makes the hypothesis nearest each hint win (the factor is
    ~0 there and >= 3.9 one interval away), and pixels without a hint are exactly unchanged."""
    batch = make_batch(1, height=32, width=48, num_depths=32, hint_density=0.05)
    model = _local(build(name, guided=True))
    with torch.no_grad():
        plain = model(with_hints(batch, torch.zeros_like(batch["hints"])))
        hinted = model(batch)
    coarse_hints = downsample_hints(batch["hints"], (8, 12), "sparse")[:, 0]
    has_hint = coarse_hints > 0
    coarse, coarse_plain = hinted["stage_depths"]["4"], plain["stage_depths"]["4"]
    assert torch.equal(coarse[~has_hint], coarse_plain[~has_hint])
    spacing = (DEPTH_MAX - DEPTH_MIN) / (32 if name == "mvsnet" else 47)
    coarse_error = (coarse - coarse_hints).abs()[has_hint]
    # Most winners are the hypothesis nearest the hint; a few pixels where the raw variance differs
    # by more than the factor's range (~10x) between hypotheses are not.
    assert coarse_error.median() < 0.6 * spacing
    assert (coarse_plain - coarse_hints).abs()[has_hint].median() > 5 * coarse_error.median()
    # At full resolution the depth lands nearer the hints than without them (less so for the
    # cascades: without spatial regularisation their later stages centre on noisy neighbours).
    fine_hints = batch["hints"][:, 0]
    on_hint = fine_hints > 0
    error = (hinted["depth"] - fine_hints).abs()[on_hint].median()
    assert error < 0.75 * (plain["depth"] - fine_hints).abs()[on_hint].median()


@pytest.mark.parametrize("name", CASCADES)
def test_guidance_reaches_only_the_selected_stages(name: str, small_batch: dict[str, Any]) -> None:
    unguided = build(name).train()  # batch statistics, see above
    with torch.no_grad():
        reference = unguided(small_batch)["stage_depths"]
        for stages, first_changed in (((3,), "1"), ((2,), "2"), ((1,), "4")):
            guided = build(name, guided=True, guidance=GuidanceConfig(stages=stages)).train()
            guided.load_state_dict(unguided.state_dict())
            out = guided(small_batch)["stage_depths"]
            order = ["4", "2", "1"]
            for key in order[: order.index(first_changed)]:
                assert torch.equal(out[key], reference[key]), (stages, key)
            assert not torch.equal(out[first_changed], reference[first_changed]), stages


def test_guidance_stage_out_of_range_is_an_error() -> None:
    with pytest.raises(ValueError, match="guidance.stages"):
        build_model("mvsnet", guided=True, guidance={"stages": [2]})
    with pytest.raises(ValueError, match="guidance.stages"):
        build_model("cas_mvsnet", guided=True, guidance=GuidanceConfig(stages=(4,)))


# --------------------------------------------------------------------------- hypotheses


def _previous(depth: torch.Tensor, hypotheses: torch.Tensor, probability: torch.Tensor) -> StageOutput:
    return StageOutput(depth, probability, hypotheses, torch.zeros_like(depth))


def test_cas_mvsnet_hypotheses() -> None:
    model = build_model("cas_mvsnet")
    depth_values = (DEPTH_MIN + 0.05 * torch.arange(48.0))[None]  # Δ = (d_last - d0) / 48
    delta = (depth_values[0, -1] - depth_values[0, 0]) / 48
    first, interval = model.stage_hypotheses(0, None, depth_values, (4, 5))
    assert first.shape == (1, 48, 4, 5)
    expected_first = torch.linspace(float(depth_values[0, 0]), float(depth_values[0, -1]), 48)
    torch.testing.assert_close(first[0, :, 2, 3], expected_first)
    torch.testing.assert_close(interval, (depth_values[:, -1] - depth_values[:, 0]) / 47)
    prev_depth = (2.0 + 0.1 * torch.arange(20.0).reshape(1, 4, 5)).requires_grad_(True)
    prev = _previous(prev_depth, first, torch.full_like(first, 1 / 48))
    second, interval2 = model.stage_hypotheses(1, prev, depth_values, (8, 10))
    assert second.shape == (1, 32, 8, 10) and not second.requires_grad
    centre = upsample_detached(prev_depth, (8, 10))
    half = 32 / 2 * 2.0 * delta  # D_2 / 2 * ratio_2 * Δ
    torch.testing.assert_close(second[:, 0], centre - half)
    torch.testing.assert_close(second[:, -1], centre + half)
    torch.testing.assert_close(second.diff(dim=1), torch.full((1, 31, 8, 10), float(2 * half / 31)))
    torch.testing.assert_close(interval2, torch.tensor([float(2 * half / 31)]))
    prev2 = _previous(second[:, 5], second, torch.ones_like(second))
    third, interval3 = model.stage_hypotheses(2, prev2, depth_values, (16, 20))
    torch.testing.assert_close(interval3, torch.tensor([float(2 * (8 / 2 * 1.0 * delta) / 7)]))
    assert third.shape == (1, 8, 16, 20)


def test_ucsnet_uncertainty_and_thin_volumes() -> None:
    model = build_model("ucsnet")
    depth_values = torch.linspace(DEPTH_MIN, DEPTH_MAX, 64)[None]
    # A two-point distribution: p = 1/2 at z = 2 and z = 3, so d = 2.5 and sigma = 0.5.
    hyps = torch.tensor([2.0, 3.0, 3.5])[None, :, None, None].expand(1, 3, 2, 2)
    prob = torch.tensor([0.5, 0.5, 0.0])[None, :, None, None].expand(1, 3, 2, 2)
    prev = _previous(torch.full((1, 2, 2), 2.5), hyps, prob)
    torch.testing.assert_close(stage_uncertainty(prev, 1.5), torch.full((1, 2, 2), 0.75))
    thin, interval = model.stage_hypotheses(1, prev, depth_values, (4, 4))
    assert thin.shape == (1, 32, 4, 4)
    torch.testing.assert_close(thin[:, 0], torch.full((1, 4, 4), 1.75))
    torch.testing.assert_close(thin[:, -1], torch.full((1, 4, 4), 3.25))
    torch.testing.assert_close(interval, torch.full((1, 1, 4, 4), 1.5 / 31))
    # Near the camera the range is clamped at depth 0; a saturated distribution keeps a floor width.
    near = _previous(torch.full((1, 2, 2), 0.3), hyps, prob)
    assert model.stage_hypotheses(1, near, depth_values, (2, 2))[0][:, 0].eq(0).all()
    one_hot = torch.tensor([1.0, 0.0, 0.0])[None, :, None, None].expand(1, 3, 2, 2)
    sharp = _previous(torch.full((1, 2, 2), 2.0), hyps, one_hot)
    _, sharp_interval = model.stage_hypotheses(2, sharp, depth_values, (2, 2))
    floor = 0.01 * (DEPTH_MAX - DEPTH_MIN) / 64
    torch.testing.assert_close(sharp_interval, torch.full((1, 1, 2, 2), 2 * floor / 7))


def test_stage_depths_are_detached_between_stages(small_batch: dict[str, Any]) -> None:
    for name in CASCADES:
        model = build(name).train()
        out = model(small_batch)
        out["stage_depths"]["1"].sum().backward()
        assert all(p.grad is None for p in model.regularizers[0].parameters()), name
        assert all(p.grad is None for p in model.regularizers[1].parameters()), name
        assert any(p.grad is not None for p in model.regularizers[2].parameters()), name


def test_mvsnet_num_depths_resamples_the_range(small_batch: dict[str, Any]) -> None:
    model = build_model("mvsnet", num_depths=24)
    planes = model.hypotheses(small_batch, small_batch["images"])
    torch.testing.assert_close(planes, uniform_hypotheses(small_batch["depth_min"], small_batch["depth_max"], 24))
    default = build_model("mvsnet").hypotheses(small_batch, small_batch["images"])
    torch.testing.assert_close(default, small_batch["depth_values"])


# --------------------------------------------------------------------------- loss


def _smooth_l1(pred: torch.Tensor, stage: dict[str, torch.Tensor]) -> torch.Tensor:
    mask = stage["mask"]
    diff = (pred[mask] - stage["depth"][mask]).abs()
    return torch.where(diff < 1, 0.5 * diff**2, diff - 0.5).mean()


@pytest.mark.parametrize("name", NAMES)
def test_loss_is_the_weighted_smooth_l1_on_valid_pixels(name: str, small_batch: dict[str, Any]) -> None:
    model = build(name).eval()
    batch = {**small_batch, "stages": {k: dict(v) for k, v in small_batch["stages"].items()}}
    batch["stages"]["1"]["mask"] = batch["stages"]["1"]["mask"].clone()
    batch["stages"]["1"]["mask"][:, :5] = False  # invalid GT is ignored
    with torch.no_grad():
        out = model(batch)
        loss, logs = model.loss(out, batch)
    weights = {"1": 1.0} if name == "mvsnet" else {"4": 0.5, "2": 1.0, "1": 2.0}
    expected = sum(w * _smooth_l1(out["stage_depths"][k], batch["stages"][k]) for k, w in weights.items())
    torch.testing.assert_close(loss, expected)
    quarter = build(name, loss_stage="4") if name == "mvsnet" else None
    if quarter is not None:
        quarter_loss, _ = quarter.loss(out, batch)
        torch.testing.assert_close(quarter_loss, _smooth_l1(out["stage_depths"]["4"], batch["stages"]["4"]))


# --------------------------------------------------------------------------- config and errors


@pytest.mark.parametrize("name", NAMES)
def test_config_round_trip(name: str) -> None:
    guidance = GuidanceConfig(c=0.01, c_units="range", stages=(1,))
    model = build_model(name, guided=True, guidance=guidance, reg_base_channels=model_reg_channels(name))
    config = model.config_dict()
    # As after a YAML/JSON round trip: tuples become lists.
    config = {**config, "config": {k: list(v) if isinstance(v, tuple) else v for k, v in config["config"].items()}}
    rebuilt = model_from_config(config)
    assert type(rebuilt) is type(model) and rebuilt.config == model.config and rebuilt.guidance == guidance
    rebuilt.load_state_dict(model.state_dict())


def model_reg_channels(name: str) -> Any:
    return 4 if name == "mvsnet" else (4, 4, 4)


def test_bad_configs_name_the_field() -> None:
    with pytest.raises(ValueError, match="num_depths"):
        build_model("cas_mvsnet", num_depths=(48, 32))
    with pytest.raises(ValueError, match="num_depths"):
        build_model("ucsnet", num_depths=(64, 1, 8))
    with pytest.raises(ValueError, match="lamb"):
        build_model("ucsnet", lamb=0.0)
    with pytest.raises(ValueError, match="interval_ratios"):
        build_model("cas_mvsnet", interval_ratios=(4, -2, 1))
    with pytest.raises(ValueError, match="loss_stage"):
        build_model("mvsnet", loss_stage="2")
    with pytest.raises(ValueError, match="unknown config keys"):
        build_model("mvsnet", ndepths=128)


@pytest.mark.parametrize("name", NAMES)
def test_bad_batches_are_rejected(name: str, small_batch: dict[str, Any]) -> None:
    model = build_model(name)
    odd = {**small_batch, "images": small_batch["images"][..., :30, :]}
    with pytest.raises(ValueError, match="divisible by 4"):
        model(odd)
    with pytest.raises(KeyError, match="depth_values"):
        model({k: v for k, v in small_batch.items() if k != "depth_values"})
    with pytest.raises(ValueError, match="hints"):
        build_model(name, guided=True)({**small_batch, "hints": small_batch["hints"][:, :, :8]})


# --------------------------------------------------------------------------- overfitting (slow)

OVERFIT_STEPS = 60
OVERFIT_SCENE = {"height": 48, "width": 64, "num_depths": 32, "flat_from_x": -0.1, "hidden_box": True, "noise": 0.03}


def _overfit_sample(step: int, shift: tuple[float, float], hints: bool) -> dict[str, Any]:
    batch = make_batch(1, hint_density=0.1, noise_seed=step, shift=shift, **OVERFIT_SCENE)
    return batch if hints else without_hints(batch)


def _overfit_error(model, hints: bool) -> float:
    """Train on one scene for a short run; mean absolute depth error on an unseen crop and noise."""
    shifts = np.random.default_rng(0).uniform(-12.0, 12.0, size=(OVERFIT_STEPS, 2))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    for step, (dx, dy) in enumerate(shifts):
        batch = _overfit_sample(step, (float(dx), float(dy)), hints)
        optimiser.zero_grad()
        loss, _ = model.loss(model(batch), batch)
        loss.backward()
        optimiser.step()
    test = _overfit_sample(10**6, (0.0, 0.0), hints)
    with torch.no_grad():  # batch statistics, as in training (running averages lag after a short run)
        depth = model(test)["depth"]
    return float((depth - test["depth"]).abs()[test["mask"]].mean())


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_guided_model_overfits_one_scene_better_with_gt_hints(name: str) -> None:
    """Short training on one scene, guided (GT hints, 10 %) vs unguided from the same weights.

    A network shown one fixed input memorises its depth map whatever the input (even pure noise:
    CNNs encode absolute position through padding), so every step renders the scene with a random
    principal-point shift (a crop) and fresh image noise, and the error is measured on an unseen
    shift and noise draw. Part of the scene is a uniform box in front of a uniform background:
    invisible in the images, it is only in the hints.
    """
    unguided = build(name)
    guided = build(name, seed=1, guided=True)
    guided.load_state_dict(unguided.state_dict())
    unguided_error = _overfit_error(unguided, hints=False)
    guided_error = _overfit_error(guided, hints=True)
    assert guided_error < 0.8 * unguided_error, (guided_error, unguided_error)
