"""PatchmatchNet and D2HC-RMVSNet: shapes, gradients, guidance placement and values, the guided
initialisation, determinism, and a short overfit run (slow).

The test scene is built by hand: a textured slanted plane ``z = z0 + slope * x`` seen by a reference
camera at the origin and source cameras translated around it (same orientation), rendered by
intersecting each pixel's ray with the plane and sampling the texture at the world point, so the
reference depth is exact.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mvg.models import build_model, model_from_config
from mvg.models import d2hc_rmvsnet as d2hc
from mvg.models import patchmatchnet as pm
from mvg.modulation import GuidanceConfig

NAMES = ("patchmatchnet", "d2hc_rmvsnet")


# --------------------------------------------------------------------------------------------
# The hand-built scene
# --------------------------------------------------------------------------------------------


def plane_batch(
    height: int = 64,
    width: int = 80,
    num_views: int = 3,
    *,
    num_depths: int = 32,
    z0: float = 4.0,
    slope: float = 0.3,
    step: float = 0.0,
    depth_range: tuple[float, float] = (2.0, 6.0),
    baseline: float = 0.5,
    flat_band: tuple[float, float] | None = None,
    seed: int = 0,
    batch: int = 1,
) -> dict:
    """A collated batch of the slanted textured plane (all samples identical).

    ``step > 0`` adds a second plane, ``step`` nearer and differently textured, covering world
    ``x < 0`` (a depth discontinuity with occlusions). ``flat_band = (x0, x1)`` makes the surfaces
    uniformly grey for world ``x0 <= x <= x1``: a textureless strip where matching alone cannot
    find the depth.
    """
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    texture = F.interpolate(torch.rand(1, 3, 16, 16, generator=gen, dtype=f64), size=(128, 128), mode="bicubic", align_corners=True)
    texture = texture + 0.5 * F.interpolate(torch.rand(1, 3, 48, 48, generator=gen, dtype=f64), size=(128, 128), mode="bilinear", align_corners=True)
    texture = (texture - texture.min()) / (texture.max() - texture.min())
    focal = 0.9 * width
    intrinsics = torch.tensor([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], dtype=f64)
    normal = torch.tensor([-slope, 0.0, 1.0], dtype=f64)  # plane: normal . X = offset (reference frame = world)
    # (offset, x limit, texture shift) of each plane; the front one only exists for x < 0.
    planes = [(z0, math.inf, 0.0)] + ([(z0 - step, 0.0, 0.37)] if step > 0 else [])
    v, u = torch.meshgrid(torch.arange(height, dtype=f64), torch.arange(width, dtype=f64), indexing="ij")
    rays = torch.linalg.inv(intrinsics) @ torch.stack([u.flatten(), v.flatten(), torch.ones_like(u.flatten())])
    images, cam_from_world = [], []
    depth = torch.zeros(height, width, dtype=f64)
    for view in range(num_views):
        if view == 0:
            centre = torch.zeros(3, dtype=f64)
        else:
            angle = 2 * math.pi * (view - 1) / (num_views - 1)
            centre = baseline * torch.tensor([math.cos(angle), math.sin(angle), 0.0], dtype=f64)
        # Camera rotation = identity, so each ray has z = 1 and its parameter t is the depth.
        t = torch.full((height * width,), math.inf, dtype=f64)
        shift = torch.zeros(height * width, dtype=f64)
        for offset, x_limit, tex_shift in planes:
            hit = (offset - normal @ centre) / (normal @ rays)
            inside = (hit > 0) & ((centre[0] + hit * rays[0]) < x_limit) & (hit < t)
            t = torch.where(inside, hit, t)
            shift = torch.where(inside, torch.full_like(shift, tex_shift), shift)
        points = centre[:, None] + t * rays
        grid = torch.stack([points[0] / 3.0 + shift, points[1] / 3.0], dim=-1).view(1, height, width, 2)
        image = F.grid_sample(texture, grid, mode="bilinear", padding_mode="reflection", align_corners=True)[0]
        if flat_band is not None:
            flat = ((points[0] >= flat_band[0]) & (points[0] <= flat_band[1])).view(1, height, width)
            image = torch.where(flat, torch.full_like(image, 0.5), image)
        images.append(image)
        pose = torch.eye(4, dtype=f64)
        pose[:3, 3] = -centre
        cam_from_world.append(pose)
        if view == 0:
            depth = t.view(height, width)
    dmin, dmax = depth_range
    f32 = torch.float32
    sample = {
        "images": torch.stack(images).to(f32),
        "intrinsics": intrinsics.expand(num_views, 3, 3).to(f32).clone(),
        "cam_from_world": torch.stack(cam_from_world).to(f32),
        "depth": depth.to(f32),
        "mask": depth > 0,
        "depth_values": dmin + torch.arange(num_depths, dtype=f32) * ((dmax - dmin) / num_depths),
        "depth_min": torch.tensor(dmin, dtype=f32),
        "depth_max": torch.tensor(dmax, dtype=f32),
        "hints": torch.zeros(1, height, width, dtype=f32),
    }
    stages = {}
    for factor in (1, 2, 4, 8):
        k = intrinsics.clone()
        k[:2] /= factor
        d = depth[::factor, ::factor].to(f32)
        stages[str(factor)] = {"intrinsics": k.expand(num_views, 3, 3).to(f32).clone(), "depth": d, "mask": d > 0}
    sample["stages"] = stages
    return torch.utils.data.default_collate([sample] * batch)


def with_hints(batch: dict, density: float, *, seed: int = 1, lattice: int = 1) -> dict:
    """A copy of ``batch`` whose hints are the GT depth at a random ``density`` of the pixels
    (restricted to the ``(lattice i, lattice j)`` pixels when ``lattice > 1``)."""
    gen = torch.Generator().manual_seed(seed)
    depth = batch["depth"][:, None]
    keep = torch.rand(depth.shape, generator=gen) < density
    if lattice > 1:
        on_lattice = torch.zeros_like(keep)
        on_lattice[..., ::lattice, ::lattice] = True
        keep &= on_lattice
    out = dict(batch)
    out["hints"] = torch.where(keep, depth, torch.zeros_like(depth))
    return out


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene() -> dict:
    return plane_batch()


def twins(name: str, guidance: GuidanceConfig | None = None, **config) -> tuple[torch.nn.Module, torch.nn.Module]:
    """An unguided and a guided model with the same weights, in eval mode."""
    torch.manual_seed(0)
    unguided = build_model(name, guided=False, **{k: v for k, v in config.items() if k not in ("guided_init",)})
    guided = build_model(name, guided=True, guidance=guidance, **config)
    guided.load_state_dict(unguided.state_dict())
    return unguided.eval(), guided.eval()


def outputs_equal(a: dict, b: dict) -> bool:
    keys = ("depth", "confidence")
    same = all(torch.equal(a[k], b[k]) for k in keys)
    return same and all(torch.equal(a["stage_depths"][k], b["stage_depths"][k]) for k in a["stage_depths"])


def test_hand_built_scene_is_photo_consistent_at_its_depth() -> None:
    # The scene's depth and cameras agree with the project's warp: warping a source image with the
    # GT depth reproduces the reference image (up to resampling), a 10 % wrong depth does not.
    from mvg.geometry import warp_to_reference

    batch = plane_batch(slope=0.3, step=0.8)
    for view in (1, 2):
        errors = []
        for scale in (1.0, 1.1):
            warped = warp_to_reference(
                batch["images"][:, view], batch["intrinsics"][:, view], batch["cam_from_world"][:, view],
                batch["intrinsics"][:, 0], batch["cam_from_world"][:, 0], batch["depth"][:, None] * scale,
            )[:, :, 0]
            errors.append(float((warped - batch["images"][:, 0]).abs()[..., 8:-8, 8:-8].median()))
        assert errors[0] < 0.005 and errors[1] > 10 * errors[0], errors


# --------------------------------------------------------------------------------------------
# Registry, config, parameters
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "params"), [("patchmatchnet", 221_925), ("d2hc_rmvsnet", 198_706)])
def test_parameter_count_matches_the_authors_networks(name: str, params: int) -> None:
    # The authors' networks have 0.222 M and 0.199 M parameters (the same layers, counted).
    model = build_model(name)
    assert sum(p.numel() for p in model.parameters()) == params


@pytest.mark.parametrize("name", NAMES)
def test_config_roundtrip(name: str) -> None:
    model = build_model(name, guided=True, guidance={"k": 5.0, "c_units": "depth"})
    rebuilt = model_from_config(model.config_dict())
    assert rebuilt.config == model.config and rebuilt.guidance == model.guidance and rebuilt.guided
    assert set(rebuilt.state_dict()) == set(model.state_dict())


def test_patchmatch_config_lists_and_errors() -> None:
    model = build_model("patchmatchnet", iterations=[1, 1, 1], num_samples=[4, 4, 4])  # lists, as from YAML
    assert model.config.iterations == (1, 1, 1)
    with pytest.raises(ValueError, match="iterations"):
        build_model("patchmatchnet", iterations=(2, 2))
    with pytest.raises(ValueError, match="propagate_neighbors"):
        build_model("patchmatchnet", propagate_neighbors=(16, 8, 5))
    with pytest.raises(ValueError, match="groups"):
        build_model("patchmatchnet", groups=(8, 8, 3))
    with pytest.raises(ValueError, match="guided_init"):
        build_model("patchmatchnet", guided_init=True)  # unguided model
    with pytest.raises(ValueError, match="guided_init"):
        build_model("patchmatchnet", guided=True, guidance={"stages": [2, 3]}, guided_init=True)
    with pytest.raises(ValueError, match="guided_init_samples"):
        build_model("patchmatchnet", guided_init_samples=48)
    with pytest.raises(ValueError, match="unknown config keys"):
        build_model("patchmatchnet", num_depths=128)
    with pytest.raises(ValueError, match="guidance.stages"):
        build_model("patchmatchnet", guided=True, guidance={"stages": [4]})


def test_d2hc_config_errors() -> None:
    with pytest.raises(ValueError, match="num_depths"):
        build_model("d2hc_rmvsnet", num_depths=1)
    with pytest.raises(ValueError, match="guidance.stages"):
        build_model("d2hc_rmvsnet", guided=True, guidance={"stages": [2]})


@pytest.mark.parametrize(("name", "size"), [("patchmatchnet", (60, 80)), ("d2hc_rmvsnet", (56, 80))])
def test_bad_image_size_is_rejected(name: str, size: tuple[int, int]) -> None:
    batch = plane_batch(*size)
    with pytest.raises(ValueError, match="divisible"):
        build_model(name).eval()(batch)


def test_bad_depth_range_is_rejected(scene: dict) -> None:
    batch = dict(scene)
    batch["depth_min"] = torch.tensor([0.0])
    with pytest.raises(ValueError, match="depth_min"):
        build_model("patchmatchnet").eval()(batch)


# --------------------------------------------------------------------------------------------
# Forward / backward
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_forward_backward_shapes_and_gradients(name: str) -> None:
    batch = with_hints(plane_batch(batch=2, num_depths=8), 0.1)
    torch.manual_seed(0)
    model = build_model(name, guided=True).train()
    out = model(batch)
    assert out["depth"].shape == (2, 64, 80) and out["confidence"].shape == (2, 64, 80)
    expected = {"8": (8, 10), "4": (16, 20), "2": (32, 40), "1": (64, 80)} if name == "patchmatchnet" else {"4": (16, 20), "1": (64, 80)}
    assert {k: tuple(v.shape[1:]) for k, v in out["stage_depths"].items()} == expected
    assert torch.equal(out["stage_depths"]["1"], out["depth"])
    assert ((out["confidence"] >= 0) & (out["confidence"] <= 1 + 1e-6)).all()
    # Regressed depths stay in the hypothesis range (PatchmatchNet's untrained refinement residual
    # is unbounded, so its full-resolution depth is only checked for being finite).
    regressed = out["stage_depths"]["2" if name == "patchmatchnet" else "4"]
    assert ((regressed >= 2.0 - 1e-5) & (regressed <= 6.0 + 1e-5)).all()
    assert torch.isfinite(out["depth"]).all()
    loss, logs = model.loss(out, batch)
    assert loss.dim() == 0 and math.isfinite(logs["loss"]) and logs["loss"] > 0
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values()), [n for n, g in grads.items() if g is None]
    assert sum(bool(g.abs().sum() > 0) for g in grads.values()) >= 0.9 * len(grads)


def test_patchmatch_loss_sums_every_iteration(scene: dict) -> None:
    model = build_model("patchmatchnet").eval()
    with torch.no_grad():
        out = model(scene)
        _, logs = model.loss(out, scene)
    # Iterations (2, 2, 1) plus the refined depth: 6 terms, and the total is their sum.
    terms = {k: v for k, v in logs.items() if k != "loss"}
    assert sorted(terms) == sorted(
        ["loss_stage8_iter1", "loss_stage8_iter2", "loss_stage4_iter1", "loss_stage4_iter2", "loss_stage2_iter1", "loss_refined"]
    )
    assert logs["loss"] == pytest.approx(sum(terms.values()), rel=1e-6)
    assert [len(v) for v in out["iteration_depths"].values()] == [2, 2, 1]


def test_d2hc_checkpointed_slices_give_the_same_gradients() -> None:
    scene = with_hints(plane_batch(num_depths=8), 0.1)
    torch.manual_seed(0)
    plain = build_model("d2hc_rmvsnet", guided=True, checkpoint_slices=False).train()
    light = build_model("d2hc_rmvsnet", guided=True, checkpoint_slices=True).train()
    light.load_state_dict(plain.state_dict())
    losses = []
    for model in (plain, light):
        loss, _ = model.loss(model(scene), scene)
        loss.backward()
        losses.append(loss.detach())
    assert torch.equal(losses[0], losses[1])
    for (name, a), (_, b) in zip(plain.named_parameters(), light.named_parameters()):
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-5, atol=1e-8, msg=name)


def test_d2hc_uses_num_depths_override(scene: dict) -> None:
    model = build_model("d2hc_rmvsnet", num_depths=8).eval()
    seen = []
    model.regularizer.register_forward_hook(lambda *_: seen.append(1))
    with torch.no_grad():
        model(scene)
    assert len(seen) == 8  # one recurrent step per hypothesis plane


# --------------------------------------------------------------------------------------------
# Guidance
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "config"),
    [
        ("patchmatchnet", {}),
        ("patchmatchnet", {"guide_all_iterations": True, "guided_init": True}),
        ("d2hc_rmvsnet", {}),
    ],
)
def test_guided_equals_unguided_without_hints(scene: dict, name: str, config: dict) -> None:
    unguided, guided = twins(name, **config)
    no_hints = dict(scene)
    del no_hints["hints"]
    with torch.no_grad():
        reference = unguided(scene)
        assert outputs_equal(reference, guided(scene))  # all-zero hints
        assert outputs_equal(reference, guided(no_hints))  # no hints key


@pytest.mark.parametrize(
    ("name", "config"),
    [("patchmatchnet", {}), ("patchmatchnet", {"guided_init": True}), ("d2hc_rmvsnet", {})],
)
def test_guided_output_changes_with_hints(scene: dict, name: str, config: dict) -> None:
    unguided, guided = twins(name, **config)
    hinted = with_hints(scene, 0.05)
    with torch.no_grad():
        assert not torch.allclose(unguided(hinted)["depth"], guided(hinted)["depth"])
        # The unguided model ignores hints.
        assert outputs_equal(unguided(hinted), unguided(scene))


def _capture_inputs(module: torch.nn.Module) -> list[torch.Tensor]:
    captured: list[torch.Tensor] = []
    module.register_forward_pre_hook(lambda _m, args: captured.append(args[0].detach().clone()))
    return captured


def test_d2hc_modulates_each_slice_before_the_recurrent_unit(scene: dict) -> None:
    # Hints on the 1/4 lattice only, so that the stage's hint map is known exactly.
    hinted = with_hints(scene, 0.5, lattice=4)
    unguided, guided = twins("d2hc_rmvsnet", guidance=GuidanceConfig(k=10.0, c=1.0, c_units="interval"))
    plain, modulated = _capture_inputs(unguided.regularizer), _capture_inputs(guided.regularizer)
    with torch.no_grad():
        unguided(hinted)
        guided(hinted)
    stage_hints = hinted["hints"][..., ::4, ::4]  # [B, 1, 16, 20]
    valid = (stage_hints > 0).double()
    planes = hinted["depth_values"][0].double()
    interval = (planes[-1] - planes[0]) / (len(planes) - 1)
    assert len(plain) == len(modulated) == len(planes)
    for d, (a, b) in enumerate(zip(plain, modulated)):
        # Eq. 4 by hand: V' = [1 - v + v k (1 - exp(-(z - z*)^2 / (2 c^2)))] V, c = one interval.
        gauss = torch.exp(-((planes[d] - stage_hints.double()) ** 2) / (2 * interval**2))
        factor = 1 - valid + valid * 10.0 * (1 - gauss)
        torch.testing.assert_close(b.double(), a.double() * factor, rtol=1e-5, atol=1e-6)
    # Some slices near a hint are (nearly) zeroed, so the modulation really acted.
    assert any(((b == 0) & (a != 0)).any() or ((b.abs() < 0.2 * a.abs()) & (a != 0)).any() for a, b in zip(plain, modulated))


def test_patchmatch_modulates_the_first_similarity_with_the_peak_form(scene: dict) -> None:
    hinted = with_hints(scene, 0.5, lattice=8)
    unguided, guided = twins("patchmatchnet", guidance=GuidanceConfig(k=10.0, c=1.0, c_units="interval"))
    plain = _capture_inputs(unguided.stages[0].similarity_net)
    modulated = _capture_inputs(guided.stages[0].similarity_net)
    samples: list[torch.Tensor] = []
    original = pm.initial_samples
    with torch.no_grad():
        unguided(hinted)
        pm.initial_samples = lambda *a, **k: samples.append(original(*a, **k)) or samples[-1]  # type: ignore[assignment]
        try:
            guided(hinted)
        finally:
            pm.initial_samples = original  # type: ignore[assignment]
    assert len(plain) == len(modulated) == 2  # two iterations at stage 1
    z = samples[0].double()  # [B, 48, 8, 10]
    stage_hints = hinted["hints"][..., ::8, ::8].double()
    valid = (stage_hints > 0).double()
    # Width: one stratum of the 48 initial samples (1/48 of the inverse range) converted to depth at the hint.
    inv_range = 1 / 2.0 - 1 / 6.0
    width = torch.where(stage_hints > 0, stage_hints, torch.ones_like(stage_hints)) ** 2 * inv_range / 48
    factor = 1 - valid + valid * 10.0 * torch.exp(-((z - stage_hints) ** 2) / (2 * width**2))
    torch.testing.assert_close(modulated[0].double(), plain[0].double() * factor.unsqueeze(1), rtol=1e-5, atol=1e-7)
    assert valid.sum() > 0 and (factor > 5).any() and (factor < 0.1).any()


def _count_guided_calls(model: torch.nn.Module, batch: dict) -> list[int]:
    stages: list[int] = []
    original = pm.guide_volume

    def spy(*args, **kwargs):
        stages.append(kwargs["stage"])
        return original(*args, **kwargs)

    pm.guide_volume = spy  # type: ignore[assignment]
    try:
        with torch.no_grad():
            model(batch)
    finally:
        pm.guide_volume = original  # type: ignore[assignment]
    return stages


@pytest.mark.parametrize(
    ("guidance", "config", "expected"),
    [
        (None, {}, [1, 2, 3]),  # the first iteration of each stage, as the authors do
        (None, {"guide_all_iterations": True}, [1, 1, 2, 2, 3]),  # iterations (2, 2, 1)
        (GuidanceConfig(stages=(2,)), {}, [2]),
        (GuidanceConfig(stages=(1, 3)), {"guide_all_iterations": True}, [1, 1, 3]),
    ],
)
def test_patchmatch_guided_iterations_and_stages(scene: dict, guidance, config: dict, expected: list[int]) -> None:
    model = build_model("patchmatchnet", guided=True, guidance=guidance, **config).eval()
    assert _count_guided_calls(model, with_hints(scene, 0.1)) == expected


def test_patchmatch_stage_selection_leaves_coarser_stages_unchanged(scene: dict) -> None:
    unguided, guided = twins("patchmatchnet", guidance=GuidanceConfig(stages=(3,)))
    hinted = with_hints(scene, 0.1)
    with torch.no_grad():
        a, b = unguided(hinted), guided(hinted)
    assert torch.equal(a["stage_depths"]["8"], b["stage_depths"]["8"])
    assert torch.equal(a["stage_depths"]["4"], b["stage_depths"]["4"])
    assert not torch.equal(a["stage_depths"]["2"], b["stage_depths"]["2"])


# --------------------------------------------------------------------------------------------
# PatchmatchNet hypotheses, grids and weights
# --------------------------------------------------------------------------------------------


def _inverse(x: torch.Tensor) -> torch.Tensor:
    return 1.0 / x.double()


def test_initial_samples_are_stratified_in_inverse_depth() -> None:
    dmin, dmax = torch.tensor([2.0, 1.0]), torch.tensor([6.0, 10.0])
    inv_far, inv_near = 1 / dmax.double(), 1 / dmin.double()
    strata = torch.arange(49, dtype=torch.float64) / 48
    bounds = inv_far[:, None] + strata[None] * (inv_near - inv_far)[:, None]  # [B, 49]
    centred = pm.initial_samples(dmin, dmax, 48, (3, 4))
    torch.testing.assert_close(_inverse(centred), (0.5 * (bounds[:, :-1] + bounds[:, 1:]))[..., None, None].expand(2, 48, 3, 4))
    gen = torch.Generator().manual_seed(3)
    drawn = _inverse(pm.initial_samples(dmin, dmax, 48, (3, 4), generator=gen))
    assert ((drawn >= bounds[:, :-1, None, None] - 1e-12) & (drawn <= bounds[:, 1:, None, None] + 1e-12)).all()
    assert drawn.std(dim=(2, 3)).min() > 0  # really random across pixels


def test_guided_initial_samples_lie_in_the_band_around_hints() -> None:
    dmin, dmax = torch.tensor([2.0]), torch.tensor([6.0])
    hints = torch.zeros(1, 1, 4, 5)
    hints[0, 0, 1, 2], hints[0, 0, 3, 0], hints[0, 0, 0, 4] = 3.0, 5.5, 2.05  # the last one near the range's end
    band, guided_count = 0.05, 16
    inv_range = 1 / 2.0 - 1 / 6.0
    unguided = pm.initial_samples(dmin, dmax, 48, (4, 5))
    for generator in (None, torch.Generator().manual_seed(0)):
        samples = pm.initial_samples(dmin, dmax, 48, (4, 5), hints=hints, num_guided=guided_count, band=band, generator=generator)
        assert samples.shape == (1, 48, 4, 5)
        assert ((samples >= 2.0 - 1e-6) & (samples <= 6.0 + 1e-6)).all()
        inverse = _inverse(samples)
        assert (inverse[:, 1:] >= inverse[:, :-1]).all()  # sorted far to near, like the unguided samples
        has_hint = hints[0, 0] > 0
        for i, j in has_hint.nonzero().tolist():
            distance = (inverse[0, :, i, j] - 1 / hints[0, 0, i, j].double()).abs()
            assert int((distance <= band * inv_range + 1e-9).sum()) >= guided_count
            assert float(distance.min()) < 1e-6  # one hypothesis is the hint itself
        if generator is None:
            assert torch.equal(samples[..., ~has_hint], unguided[..., ~has_hint])
            # Deterministic centres: the other 15 guided samples are the centres of 15 equal
            # strata of the band [1/z* - 0.05 r, 1/z* + 0.05 r].
            inner = inverse[0, :, 1, 2]
            steps = (torch.arange(15, dtype=torch.float64) + 0.5) / 15 * 2 - 1
            expected = 1 / 3.0 + band * inv_range * steps
            assert all(float((inner - e).abs().min()) < 1e-6 for e in expected)


def test_perturbed_samples_follow_the_inverse_depth_formula() -> None:
    depth = torch.tensor([[[[3.0, 2.05]]]])  # [1, 1, 1, 2]
    dmin, dmax = torch.tensor([2.0]), torch.tensor([6.0])
    samples = pm.perturbed_samples(depth, dmin, dmax, 8, 0.025)
    inv_range = 1 / 2.0 - 1 / 6.0
    steps = torch.arange(8, dtype=torch.float64) - 4
    expected = (1 / depth.double()[0, 0, 0, :, None] + steps * 0.025 * inv_range).clamp(1 / 6.0, 1 / 2.0)
    torch.testing.assert_close(_inverse(samples)[0, :, 0].T, expected)
    assert torch.equal(samples[0, 4, 0], depth[0, 0, 0])  # the middle sample is the current depth
    assert torch.equal(pm.perturbed_samples(depth, dmin, dmax, 1, 0.025), depth)


def test_adaptive_grid_samples_the_fixed_neighbours() -> None:
    values = torch.arange(6 * 7, dtype=torch.float32).view(1, 1, 6, 7)  # value = 7 row + col
    offsets = pm.propagation_offsets(16, 2)
    assert len(offsets) == 16 and (4, 4) in offsets and (0, 0) not in offsets
    assert pm.evaluation_offsets(9, 1) == [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    grid = pm.adaptive_grid(offsets, torch.zeros(1, 32, 6, 7))
    sampled = F.grid_sample(values, grid, align_corners=True, padding_mode="border").view(16, 6, 7)
    for k, (dx, dy) in enumerate(offsets):
        rows = (torch.arange(6)[:, None] + dy).clamp(0, 5)
        cols = (torch.arange(7)[None, :] + dx).clamp(0, 6)
        torch.testing.assert_close(sampled[k], (7 * rows + cols).float())
    # A learned offset of (+0.5, -1) px moves the sample accordingly.
    learned = torch.zeros(1, 2 * 9, 6, 7)
    learned[:, 8], learned[:, 9] = 0.5, -1.0  # neighbour 4 is the centre
    grid = pm.adaptive_grid(pm.evaluation_offsets(9, 1), learned)
    centre = F.grid_sample(values, grid, align_corners=True).view(9, 6, 7)[4]
    assert centre[3, 2] == pytest.approx(7 * 2 + 2.5)


def test_depth_weight_values() -> None:
    samples = torch.full((1, 2, 3, 3), 4.0)
    samples[0, 1, 1, 1] = 2.0  # hypothesis 1 of the centre pixel is far from its neighbours'
    grid = pm.adaptive_grid(pm.evaluation_offsets(9, 1), torch.zeros(1, 18, 3, 3))
    weight = pm.depth_weight(samples, torch.tensor([2.0]), torch.tensor([6.0]), grid, 9, 0.025)
    assert weight.shape == (1, 2, 9, 3, 3) and not weight.requires_grad
    torch.testing.assert_close(weight[0, 0, :, 1, 1], torch.full((9,), torch.sigmoid(torch.tensor(4.0)).item()))
    centre = weight[0, 1, :, 1, 1]
    assert centre[4] == pytest.approx(torch.sigmoid(torch.tensor(4.0)).item())  # the pixel itself
    torch.testing.assert_close(centre[[0, 1, 2, 3, 5, 6, 7, 8]], torch.full((8,), torch.sigmoid(torch.tensor(-4.0)).item()))


def test_inverse_regression_interpolates_in_inverse_depth() -> None:
    inverse = torch.linspace(0.2, 0.4, 5).view(1, 5, 1, 1)
    samples = 1 / inverse
    score = torch.zeros(1, 5, 1, 1)
    score[0, 1] = score[0, 2] = 0.5  # expected index 1.5
    assert pm._inverse_regression(score, samples).item() == pytest.approx(1 / 0.275)


# --------------------------------------------------------------------------------------------
# D2HC pieces
# --------------------------------------------------------------------------------------------


def test_downsample_images_keeps_the_intrinsics_lattice() -> None:
    # Scaling intrinsics by 1/4 maps pixel u to u / 4: output pixel i must describe input pixel 4 i.
    ramp = torch.arange(32, dtype=torch.float64).expand(1, 1, 16, 32)
    out = d2hc.downsample_images(ramp, 4)
    assert out.shape == (1, 1, 4, 8)
    torch.testing.assert_close(out[0, 0, 0, 1:], 4.0 * torch.arange(1, 8, dtype=torch.float64))
    assert out[0, 0, 0, 0] == pytest.approx(1.0)  # border window cut to pixels 0..2


def test_conv_lstm_cell_gates() -> None:
    cell = d2hc.ConvLSTMCell(1, 1, kernel_size=1)
    with torch.no_grad():
        cell.conv.weight.zero_()
        cell.conv.bias.copy_(torch.tensor([0.0, 100.0, 0.0, 100.0]))  # input 1/2, forget 1, output 1/2, candidate 1
    hidden, cell_state = cell(torch.zeros(1, 1, 2, 2), (torch.zeros(1, 1, 2, 2), torch.full((1, 1, 2, 2), 0.25)))
    torch.testing.assert_close(cell_state, torch.full((1, 1, 2, 2), 0.75))  # 1 * 0.25 + 0.5 * tanh(100)
    torch.testing.assert_close(hidden, 0.5 * torch.tanh(cell_state))


# --------------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "config"), [("patchmatchnet", {"guided_init": True}), ("d2hc_rmvsnet", {})])
def test_eval_mode_is_deterministic_and_ignores_the_global_rng(scene: dict, name: str, config: dict) -> None:
    _, model = twins(name, **config)
    hinted = with_hints(scene, 0.05)
    with torch.no_grad():
        torch.manual_seed(1)
        first = model(hinted)
        torch.manual_seed(2)
        torch.rand(100)
        assert outputs_equal(first, model(hinted))


def test_patchmatch_training_randomness_comes_from_the_seeded_generator(scene: dict) -> None:
    torch.manual_seed(0)
    a = build_model("patchmatchnet", seed=5).train()
    b = build_model("patchmatchnet", seed=5).train()
    c = build_model("patchmatchnet", seed=6).train()
    b.load_state_dict(a.state_dict())
    c.load_state_dict(a.state_dict())
    with torch.no_grad():
        torch.manual_seed(11)
        out_a = a(scene)["depth"]
        torch.manual_seed(12)
        out_b = b(scene)["depth"]
        out_c = c(scene)["depth"]
        assert torch.equal(out_a, out_b)  # same seed, whatever the global RNG
        assert not torch.equal(out_a, out_c)
        second = a(scene)["depth"]
        assert not torch.equal(second, out_a)  # the generator advances between steps
        a.reseed()
        a.load_state_dict(b.state_dict())  # undo the BN running-stat updates
        assert torch.equal(a(scene)["depth"], out_a)  # reseed restarts the sequence


def test_models_follow_the_input_dtype() -> None:
    batch = plane_batch(32, 32, num_depths=8)
    batch = {k: (v.double() if isinstance(v, torch.Tensor) and v.is_floating_point() else v) for k, v in batch.items()}
    for name in NAMES:
        model = build_model(name, guided=True).double().eval()
        with torch.no_grad():
            out = model(with_hints(batch, 0.2))
        assert out["depth"].dtype == torch.float64 and out["confidence"].dtype == torch.float64


# --------------------------------------------------------------------------------------------
# Overfitting one sample (slow)
# --------------------------------------------------------------------------------------------


def overfit_scene() -> dict:
    """Two fronto-parallel planes 1 apart whose depth edge lies in a textureless strip, with GT
    hints at 10 % of the pixels: matching alone is ambiguous there, the hints are not."""
    return with_hints(plane_batch(slope=0.0, step=1.0, flat_band=(-0.5, 0.5)), 0.1)


def _overfit(name: str, guided: bool, batch: dict, steps: int, config: dict, key: str) -> tuple[list[float], torch.nn.Module]:
    """Train on ``batch`` with Adam (lr 1e-3, as the paper); the training-mode error of stage ``key`` per step."""
    torch.manual_seed(0)
    model = build_model(name, guided=guided, **config).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    target, mask = batch["stages"][key]["depth"], batch["stages"][key]["mask"]
    errors = []
    for _ in range(steps):
        optimiser.zero_grad()
        outputs = model(batch)
        loss, _ = model.loss(outputs, batch)
        loss.backward()
        optimiser.step()
        errors.append(float((outputs["stage_depths"][key].detach() - target).abs()[mask].mean()))
    return errors, model


@pytest.mark.slow
def test_overfit_patchmatch_guided_with_gt_hints_beats_unguided() -> None:
    # Error of the last PatchMatch stage (1/2 resolution) while training, averaged over the last
    # 10 steps. Not the refined depth: the refinement never sees hints and its error dominates a
    # short run; not eval mode: after 120 steps the running BN statistics of the similarity
    # networks (shared by a stage's iterations, as upstream) still lag the weights.
    batch = overfit_scene()
    errors = {}
    for label, guided, config in (("unguided", False, {}), ("guided", True, {}), ("guided_init", True, {"guided_init": True})):
        history, _ = _overfit("patchmatchnet", guided, batch, 120, config, "2")
        errors[label] = sum(history[-10:]) / 10
    assert errors["guided"] < errors["unguided"], errors
    assert errors["guided_init"] < errors["unguided"], errors


@pytest.mark.slow
def test_overfit_d2hc_guided_with_gt_hints_beats_unguided() -> None:
    batch = overfit_scene()
    errors = {}
    for label, guided in (("unguided", False), ("guided", True)):
        _, model = _overfit("d2hc_rmvsnet", guided, batch, 30, {"num_depths": 32}, "1")
        with torch.no_grad():
            depth = model.eval()(batch)["depth"]
        errors[label] = float((depth - batch["depth"]).abs()[batch["mask"]].mean())
    assert errors["guided"] < errors["unguided"], errors
