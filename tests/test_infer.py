"""mvg.infer.DepthEstimator: depth from arrays in memory, checked against the dataset pipeline of
``mvg eval`` on the same scene, known answers of the interpolation baseline, and bad input."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import moved_world, skewed
from mvg.data.sample import depth_range_from
from mvg.data.synth import generate_scene, write_scene
from mvg.hints import aggregate_hints, sample_hints
from mvg.infer import DepthEstimator

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CHECKPOINTS = Path(__file__).resolve().parents[1] / "mvg" / "checkpoints"


@pytest.fixture(scope="module")
def scene():
    return generate_scene(4, num_views=4, height=64, width=96)


@pytest.fixture(scope="module")
def recommended():
    return DepthEstimator.from_checkpoint(device="cpu")


def _err(depth: np.ndarray, gt: np.ndarray, threshold: float = 0.02) -> float:
    valid = gt > 0
    return float((np.abs(depth[valid] - gt[valid]) > threshold * gt[valid]).mean())


def test_depth_range_from_takes_percentiles_and_widens_them() -> None:
    depths = np.concatenate([np.arange(1.0, 101.0), [0.0, -3.0, np.nan, np.inf]])
    found = depth_range_from(depths)
    assert found is not None
    lo, hi = found
    assert lo == pytest.approx(1.99 * 0.9) and hi == pytest.approx(99.01 * 1.1)
    assert depth_range_from(np.zeros(5)) is None
    assert depth_range_from(np.full(3, 2.0)) == (pytest.approx(1.8), pytest.approx(2.2))
    assert depth_range_from(np.full(3, 2.0), margin=0.0) == (2.0, pytest.approx(2.02 + 1e-6))


def test_equals_the_dataset_pipeline_of_mvg_eval(scene, recommended, tmp_path: Path) -> None:
    """With density 1 the dataset's hints are every view's depth, so the estimator given the same
    depth maps, cameras and range must see the same batch and return the same depth, to the bit."""
    from torch.utils.data import default_collate

    from mvg.data import MVSDataset
    from mvg.data.io import read_cam_file
    from mvg.evaluate import predict

    root = write_scene(scene, tmp_path / "scene")
    dataset = MVSDataset(root, guidance="fmvg", density=1.0, num_views=4)
    sample = dataset[0]
    ids = sample["view_ids"].tolist()
    cams = [read_cam_file(root / "cams" / f"{i:08d}_cam.txt") for i in ids]
    _, expected = next(predict(recommended.model, [default_collate([sample])], progress=False))

    result = recommended(
        scene.images[ids],
        np.stack([c.intrinsics for c in cams]),
        np.stack([c.cam_from_world for c in cams]),
        scene.depths[ids],
        depth_range=(float(sample["depth_min"]), float(sample["depth_max"])),
    )
    np.testing.assert_array_equal(result.hints, sample["hints"][0].numpy())
    np.testing.assert_array_equal(result.depth, expected["depth"][0].numpy())
    np.testing.assert_array_equal(result.confidence, expected["confidence"][0].numpy())


def test_predict_restarts_the_random_draws_for_every_batch(scene, tmp_path: Path) -> None:
    """A PatchmatchNet that draws its initial samples at inference (``eval_init="random"``, as
    upstream): a batch's depth is the same evaluated alone or after others (``--limit``, sharded
    evaluation), and the draws do matter (two calls without a restart differ)."""
    from torch.utils.data import default_collate

    from mvg.data import MVSDataset
    from mvg.evaluate import predict
    from mvg.models import build_model

    dataset = MVSDataset(write_scene(scene, tmp_path / "scene"), guidance="fmvg", num_views=3, num_depths=16)
    batches = [default_collate([dataset[i]]) for i in range(3)]
    model = build_model("patchmatchnet", guided=True, eval_init="random").eval()
    after_others = [out["depth"] for _, out in predict(model, batches, progress=False)]
    alone = next(predict(model, batches[2:], progress=False))[1]["depth"]
    assert torch.equal(after_others[2], alone)
    with torch.no_grad():
        first, second = model(batches[2])["depth"], model(batches[2])["depth"]
    assert not torch.equal(first, second)


def test_batches_keep_float64_poses_off_a_device_without_float64() -> None:
    """``to_device`` moves a batch's tensors, but leaves its float64 ones (``ref_cam_from_world``,
    read by fusion on the CPU) where they are for Apple's ``mps``, which has no float64 (nothing is
    moved there: the batch holds only float64 tensors, so this runs on any machine)."""
    from mvg.device import holds_float64, to_device

    pose = torch.eye(4, dtype=torch.float64)[None] * 5.0e6
    moved = to_device({"ref_cam_from_world": pose, "views": [pose]}, torch.device("mps"))
    assert moved["ref_cam_from_world"] is pose and moved["views"][0] is pose
    assert not holds_float64(torch.device("mps")) and holds_float64(torch.device("cuda")) and holds_float64("cpu")
    on_meta = to_device({"ref_cam_from_world": pose, "images": torch.zeros(2)}, torch.device("meta"))
    assert on_meta["ref_cam_from_world"].device.type == "meta" and on_meta["ref_cam_from_world"].dtype == torch.float64
    assert on_meta["images"].device.type == "meta"


def test_guidance_helps_and_the_range_comes_from_the_hints(scene, recommended) -> None:
    sparse = sample_hints(scene.depths, 0.03, seed=1)
    guided = recommended(scene.images, scene.intrinsics, scene.cam_from_world, sparse)
    unguided = recommended(scene.images, scene.intrinsics, scene.cam_from_world, depth_range=guided.depth_range)
    assert not unguided.hints.any()
    gt = scene.depths[0]
    assert _err(guided.depth, gt) < 0.5 * _err(unguided.depth, gt)
    aggregated = aggregate_hints(sparse, scene.intrinsics, scene.cam_from_world, filter="occlusion")
    np.testing.assert_array_equal(guided.hints, aggregated)
    values = aggregated[aggregated > 0].astype(np.float64)
    assert guided.depth_range == pytest.approx((np.percentile(values, 1) * 0.9, np.percentile(values, 99) * 1.1))
    assert guided.depth_range[0] < gt[gt > 0].min() * 1.05 and guided.depth_range[1] > np.percentile(gt[gt > 0], 95)


def test_any_image_size_is_padded_and_cropped_back_in_place() -> None:
    """The interpolation baseline passes through its hints: at 50x70 (padded to 64x96) every hint
    pixel must come back with its own value, which fails if the padding shifted the grid."""
    rng = np.random.default_rng(0)
    views, height, width = 3, 50, 70
    images = rng.integers(0, 256, (views, height, width, 3), dtype=np.uint8)
    k = np.array([[60.0, 0, 34.5], [0, 60.0, 24.5], [0, 0, 1]])
    poses = np.stack([np.eye(4)] * views)
    poses[1:, 0, 3] = [0.1, -0.1]
    sparse = np.zeros((height, width), np.float32)
    rows, cols = rng.integers(0, height, 40), rng.integers(0, width, 40)
    sparse[rows, cols] = rng.uniform(2.0, 4.0, 40)
    estimator = DepthEstimator.from_baseline("interpolation", guidance="g", device="cpu")
    result = estimator(images, np.stack([k] * views), poses, sparse)
    assert result.depth.shape == (height, width) and result.confidence.shape == (height, width)
    hit = sparse > 0
    np.testing.assert_allclose(result.depth[hit], sparse[hit], rtol=1e-6)
    np.testing.assert_array_equal(result.hints, sparse)
    assert np.isfinite(result.depth).all() and result.depth.min() >= sparse[hit].min() - 1e-5


def test_tensors_in_give_tensors_out_with_the_same_values(scene) -> None:
    estimator = DepthEstimator.from_baseline("bilateral", guidance="mvg", device="cpu")
    sparse = sample_hints(scene.depths, 0.05, seed=2)
    as_numpy = estimator(scene.images, scene.intrinsics, scene.cam_from_world, sparse)
    as_torch = estimator(
        torch.from_numpy(scene.images), torch.from_numpy(scene.intrinsics), torch.from_numpy(scene.cam_from_world),
        torch.from_numpy(sparse),
    )  # fmt: skip
    assert isinstance(as_torch.depth, torch.Tensor) and isinstance(as_numpy.depth, np.ndarray)
    np.testing.assert_array_equal(as_torch.depth.numpy(), as_numpy.depth)
    np.testing.assert_array_equal(as_torch.hints.numpy(), as_numpy.hints)
    float_images = estimator(scene.images / 255.0, scene.intrinsics, scene.cam_from_world, sparse)
    np.testing.assert_allclose(float_images.depth, as_numpy.depth, rtol=1e-5)


def test_an_unguided_network_uses_the_sparse_depth_for_its_range_only(scene) -> None:
    estimator = DepthEstimator.from_checkpoint(CHECKPOINTS / "patchmatchnet-dtu.pt", device="cpu")
    assert estimator.guidance == "none"
    sparse = sample_hints(scene.depths, 0.03, seed=3)
    with_hints = estimator(scene.images, scene.intrinsics, scene.cam_from_world, sparse)
    plain = estimator(scene.images, scene.intrinsics, scene.cam_from_world, depth_range=with_hints.depth_range)
    assert not with_hints.hints.any()
    np.testing.assert_array_equal(with_hints.depth, plain.depth)


def _call(estimator, scene, **changes):
    args = {
        "images": scene.images, "intrinsics": scene.intrinsics, "cam_from_world": scene.cam_from_world,
        "sparse_depth": scene.depths * (np.arange(scene.depths[0].size).reshape(scene.depths[0].shape) % 17 == 0),
    }  # fmt: skip
    depth_range = changes.pop("depth_range", None)
    args.update(changes)
    return estimator(**args, depth_range=depth_range)


@pytest.mark.parametrize(
    ("changes", "error", "names"),
    [
        ({"images": np.zeros((4, 64, 96), np.uint8)}, ValueError, "images: expected [V, H, W, 3]"),
        ({"images": np.zeros((4, 3, 64, 96), np.uint8)}, ValueError, "channels first? pass images.permute(0, 2, 3, 1)"),
        ({"images": np.zeros((1, 64, 96, 3), np.uint8)}, ValueError, "images: expected at least 2 views"),
        ({"images": np.full((4, 64, 96, 3), 200.0)}, ValueError, "divide by 255"),
        ({"images": np.full((4, 64, 96, 3), np.nan)}, ValueError, "images: expected finite"),
        ({"images": np.zeros((4, 64, 96, 3), np.int32)}, TypeError, "images: expected uint8"),
        ({"intrinsics": np.eye(3)[None]}, ValueError, "intrinsics: expected shape [4, 3, 3]"),
        ({"cam_from_world": np.full((4, 4, 4), np.nan)}, ValueError, "cam_from_world: expected finite"),
        ({"cam_from_world": np.ones((4, 4, 4))}, ValueError, "cam_from_world[0]: last row is [1.0, 1.0, 1.0, 1.0]"),
        ({"intrinsics": np.zeros((4, 3, 3))}, ValueError, "intrinsics[0]: last row is [0.0, 0.0, 0.0]"),
        ({"sparse_depth": np.zeros((4, 32, 96))}, ValueError, "sparse_depth: expected shape [4, 64, 96]"),
        ({"sparse_depth": None}, ValueError, "depth_range: needed"),
        ({"sparse_depth": np.zeros((64, 96))}, ValueError, "holds no measurement"),
        ({"depth_range": (5.0, 1.0)}, ValueError, "depth_range: expected (min, max) with 0 < min < max"),
        ({"depth_range": 3.0}, ValueError, "depth_range: expected (min, max)"),
        ({"sparse_depth": "deep"}, TypeError, "sparse_depth: expected a real"),
        ({"images": [np.zeros((64, 96, 3), np.uint8)] * 2 + [np.zeros((48, 96, 3), np.uint8)] * 2}, ValueError,
         "images: the list's elements differ in shape: images[0] is [64, 96, 3], images[2] is [48, 96, 3]"),
        ({"intrinsics": np.eye(3)[None].repeat(4, 0) * [[[1.0], [-1.0], [1.0]]]}, ValueError,
         "intrinsics[0]: focal lengths fx = 1, fy = -1; expected fx > 0 and fy > 0"),
        ({"depth_range": (1e39, 2e39)}, ValueError, "depth_range: expected (min, max) within [1.18e-38, 3.4e+38]"),
        ({"depth_range": (1e-45, 1e-44)}, ValueError, "depth_range: expected (min, max) within [1.18e-38, 3.4e+38]"),
        ({"sparse_depth": np.full((64, 96), 1e39)}, ValueError, "sparse_depth: measurements from 1e+39 to 1e+39; float32"),
    ],
)  # fmt: skip
def test_bad_input_names_the_argument(scene, changes, error, names) -> None:
    estimator = DepthEstimator.from_baseline("interpolation", guidance="fmvg", device="cpu")
    with pytest.raises(error) as info:
        _call(estimator, scene, **changes)
    assert names in str(info.value)


def test_a_negative_focal_length_is_refused_where_no_hint_core_sees_it(scene) -> None:
    """Hint mode ``g`` with a depth range: the cameras reach the network without the hint core."""
    from mvg.baselines import build_baseline

    estimator = DepthEstimator(build_baseline("interpolation"), guidance="g", device="cpu")
    intrinsics = scene.intrinsics.copy()
    intrinsics[2, 0, 0] *= -1
    with pytest.raises(ValueError, match=re.escape("intrinsics[2]: focal lengths fx = -")):
        estimator(scene.images, intrinsics, scene.cam_from_world, scene.depths[0], depth_range=(1.0, 9.0))


def test_lists_of_views_and_uint16_images(scene, recommended) -> None:
    sparse = sample_hints(scene.depths, 0.03, seed=1)
    reference = recommended(scene.images, scene.intrinsics, scene.cam_from_world, sparse)
    as_list = recommended(list(scene.images), scene.intrinsics, scene.cam_from_world, sparse)
    np.testing.assert_array_equal(as_list.depth, reference.depth)
    wide = recommended(scene.images.astype(np.uint16) * 257, scene.intrinsics, scene.cam_from_world, sparse)
    np.testing.assert_array_equal(wide.depth, reference.depth)  # 257 x / 65535 == x / 255 in float32


@pytest.mark.parametrize("scale", [1e30, 1e-30, 1e20, 1e-20, 1e-8])
def test_a_scene_far_from_unit_scale_gives_its_depth_scaled(scene, recommended, scale) -> None:
    """MVS depth follows the scene's scale (depth, hints and translations together): the same
    scene in units 1e30 times smaller (or larger) has depth 1e30 times larger. In float32 the
    network overflowed (NaN depth everywhere, or wrong by 2x at 1e-8), so a scene far from unit
    scale is scaled by a power of two before it runs; at unit scale nothing changes."""
    from mvg.infer import UNSCALED_FAR_DEPTHS, scene_scale

    sparse = sample_hints(scene.depths, 0.03, seed=1).astype(np.float64)
    reference = recommended(scene.images, scene.intrinsics, scene.cam_from_world, sparse)
    assert scene_scale(reference.depth_range) == 1.0 and UNSCALED_FAR_DEPTHS[0] < reference.depth_range[1] < UNSCALED_FAR_DEPTHS[1]
    poses = scene.cam_from_world.copy()
    poses[:, :3, 3] *= scale
    result = recommended(scene.images, scene.intrinsics, poses, sparse * scale)
    assert result.depth_range == pytest.approx(tuple(v * scale for v in reference.depth_range), rel=1e-6)
    np.testing.assert_allclose(result.hints, reference.hints * scale, rtol=1e-6)
    depth = result.depth.astype(np.float64) / scale
    assert np.isfinite(depth).all()
    assert np.mean(np.abs(depth - reference.depth) <= 0.01 * reference.depth) > 0.99
    given = recommended(scene.images, scene.intrinsics, poses, sparse * scale, depth_range=result.depth_range)
    np.testing.assert_array_equal(given.depth, result.depth)


def test_scene_scale_is_a_power_of_two_outside_the_unscaled_range() -> None:
    from mvg.infer import UNSCALED_FAR_DEPTHS, scene_scale

    assert scene_scale((0.5, UNSCALED_FAR_DEPTHS[1])) == 1.0 and scene_scale((1e-9, UNSCALED_FAR_DEPTHS[0])) == 1.0
    assert scene_scale((1e29, 3e30)) == 2.0**-101 and scene_scale((1e-31, 3e-30)) == 2.0**98
    assert scene_scale((1.0, 3e38)) == 2.0**-128


def test_a_baseline_without_hints_says_that_it_fills_nothing(scene, caplog) -> None:
    estimator = DepthEstimator.from_baseline("interpolation", guidance="g", device="cpu")
    with caplog.at_level("WARNING", logger="mvg.infer"):
        result = estimator(scene.images, scene.intrinsics, scene.cam_from_world, np.zeros((64, 96)), depth_range=(1.0, 9.0))
    assert not result.depth.any()
    assert "no hint reaches the reference view: the interpolation baseline fills nothing (zero depth)" in caplog.text


def test_bad_settings_name_the_argument() -> None:
    from mvg.baselines import build_baseline

    with pytest.raises(ValueError, match="guidance: a guided network needs a hint mode"):
        DepthEstimator(build_baseline("prior"), guidance="none", device="cpu")
    with pytest.raises(ValueError, match="guidance: a baseline fills the hints"):
        DepthEstimator.from_baseline("prior", guidance="none", device="cpu")
    with pytest.raises(ValueError, match="guidance: expected one of"):
        DepthEstimator(build_baseline("prior"), guidance="dense", device="cpu")
    with pytest.raises(ValueError, match="num_depths: expected an integer >= 1"):
        DepthEstimator(build_baseline("prior"), guidance="g", num_depths=0, device="cpu")
    with pytest.raises(ValueError, match="baseline"):
        DepthEstimator.from_baseline("median", device="cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_without_cuda_says_so_in_the_api_s_words() -> None:
    """The message names the argument and its values, not a command-line flag."""
    with pytest.raises(ValueError, match=r"^device: 'cuda' requested but CUDA is not available here \(") as info:
        DepthEstimator.from_checkpoint(device="cuda")
    assert "--" not in str(info.value) and "use 'cpu' or 'auto'" in str(info.value)


def test_reconstruct_equals_mvg_reconstruct_on_the_same_scene(tmp_path: Path) -> None:
    """Exact hints (every pixel of the reference's depth, interpolated: the depth itself) through
    both paths: the same depth maps and the same fused cloud as the ``mvg reconstruct`` command,
    and every fused point on the true surface."""
    from mvg.cli import main
    from mvg.data.io import read_cam_file
    from mvg.fusion import FusionConfig, pairs_from_file, read_ply

    scene = generate_scene(5, num_views=5, height=64, width=96)
    root = write_scene(scene, tmp_path / "scene")
    out = tmp_path / "recon"
    args = ["reconstruct", "--scene", str(root), "--baseline", "interpolation", "--guidance", "g", "--density", "1",
            "--views", "3", "--out", str(out), "--min-views", "2", "--device", "cpu"]  # fmt: skip
    assert main(args) == 0
    cams = [read_cam_file(root / "cams" / f"{i:08d}_cam.txt") for i in range(5)]
    estimator = DepthEstimator.from_baseline("interpolation", guidance="g", num_views=3, device="cpu")
    result = estimator.reconstruct(
        scene.images, np.stack([c.intrinsics for c in cams]), np.stack([c.cam_from_world for c in cams]), scene.depths,
        sources=pairs_from_file(root / "pair.txt"), fusion=FusionConfig(min_consistent_views=2), progress=False,
    )  # fmt: skip
    points, colours = read_ply(out / "fused.ply")
    # Both fuse with the float64 poses; the command's intrinsics are its batch's float32 ones.
    assert result.cloud.points.shape == points.shape
    np.testing.assert_allclose(result.cloud.points, points, rtol=0, atol=1e-6 * np.abs(points).max())
    np.testing.assert_array_equal(result.cloud.colors, colours)
    for frame, prediction in result.depths.items():
        valid = scene.depths[frame] > 0
        np.testing.assert_allclose(prediction.depth[valid], scene.depths[frame][valid], rtol=1e-6)
    # Every fused point lies on the surface its frame sees: depth within the fusion's 1 %.
    for frame in result.depths:
        mine = result.cloud.points[result.cloud.view_ids == frame].astype(np.float64)
        cam = scene.cam_from_world[frame] @ np.c_[mine, np.ones(len(mine))].T
        uv = scene.intrinsics[frame] @ cam[:3]
        u, v = np.rint(uv[:2] / uv[2]).astype(int)
        gt = scene.depths[frame][v, u]
        assert (np.abs(cam[2] - gt) <= 0.0101 * gt).all()
    assert len(points) > 0.5 * (scene.depths > 0).sum()


def test_a_far_world_origin_changes_no_depth_and_moves_the_cloud(scene, recommended) -> None:
    """Georeferenced poses, the world's origin 5e6 units from the cameras (a float32 step there is
    0.5 units, as large as the baselines): the same hints and depth as near the origin, since the
    core and the network take the poses relative to the reference camera, composed in float64 with
    the poses' own inverse; and the fused cloud is the same cloud moved by the offset, in float64."""
    offset = np.array([4.5e5, 5.0e6, 100.0])
    # Rotations off by 4e-6, as real pose files give them: R^T in place of R^-1 would move a
    # point by that times the translation (20 units here).
    near_poses = skewed(scene.cam_from_world)
    far_poses = moved_world(near_poses, offset)
    assert np.abs(far_poses.astype(np.float32) - far_poses).max() > 0.05
    sparse = sample_hints(scene.depths, 0.03, seed=1)
    near = recommended(scene.images, scene.intrinsics, near_poses, sparse)
    far = recommended(scene.images, scene.intrinsics, far_poses, sparse)
    np.testing.assert_array_equal(far.hints, near.hints)
    np.testing.assert_allclose(far.depth, near.depth, rtol=1e-5)
    assert _err(far.depth, scene.depths[0]) < 0.2
    interpolation = DepthEstimator.from_baseline("interpolation", guidance="fmvg", num_views=3, device="cpu")
    clouds = [interpolation.reconstruct(scene.images, scene.intrinsics, poses, sparse, progress=False).cloud
              for poses in (near_poses, far_poses)]  # fmt: skip
    assert clouds[1].points.dtype == np.float64 and len(clouds[1]) == len(clouds[0]) > 1000
    np.testing.assert_allclose(clouds[1].points - offset, clouds[0].points, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(clouds[1].colors, clouds[0].colors)


def test_float32_poses_far_from_the_origin_get_a_warning(scene, caplog) -> None:
    """Float32 poses (or world points) 5e6 units from the origin were rounded (steps of 0.5) before
    mvg saw them: the hint functions and the estimator say so and ask for float64; float64 ones,
    and float32 ones near the origin, pass quietly."""
    far = moved_world(scene.cam_from_world, [4.5e5, 5.0e6, 100.0])
    sparse = sample_hints(scene.depths, 0.03, seed=1)
    interpolation = DepthEstimator.from_baseline("interpolation", guidance="g", num_views=4, device="cpu")
    for poses, warned in ((far, False), (scene.cam_from_world.astype(np.float32), False), (far.astype(np.float32), True)):
        for run in (lambda: aggregate_hints(sparse, scene.intrinsics, poses),
                    lambda: interpolation(scene.images, scene.intrinsics, torch.from_numpy(poses), sparse)):  # fmt: skip
            caplog.clear()
            with caplog.at_level("WARNING", logger="mvg.hints"):
                run()
            messages = [r.getMessage() for r in caplog.records if "cam_from_world: float32 values" in r.getMessage()]
            assert len(messages) == int(warned), (poses.dtype, messages)
            assert not warned or "pass float64" in messages[0]
    # World points (a LiDAR scan) in float32 there: the same warning, naming them.
    from mvg.hints import points_to_hints

    points = np.array([4.5e5, 5.0e6, 100.0]) + np.random.default_rng(0).normal(size=(200, 3))
    for dtype, warned in ((np.float64, False), (np.float32, True)):
        caplog.clear()
        with caplog.at_level("WARNING", logger="mvg.hints"):
            points_to_hints(points.astype(dtype), scene.intrinsics, far, (64, 96))
        assert sum("points: float32 values" in r.getMessage() for r in caplog.records) == int(warned)


def test_reconstruct_picks_sources_by_pose_and_refuses_bad_ones(scene) -> None:
    from mvg.data.datasets import rank_sources_by_pose

    estimator = DepthEstimator.from_baseline("prior", guidance="mvg", num_views=3, device="cpu")
    sparse = scene.depths * (np.indices(scene.depths.shape[1:]).sum(0) % 7 == 0)
    result = estimator.reconstruct(scene.images, scene.intrinsics, scene.cam_from_world, sparse, progress=False)
    ranked = rank_sources_by_pose(np.linalg.inv(scene.cam_from_world))
    assert result.sources == {i: r for i, r in enumerate(ranked) if r} and set(result.depths) == set(result.sources)
    first = estimator(scene.images[[0, *ranked[0][:2]]], scene.intrinsics[[0, *ranked[0][:2]]],
                      scene.cam_from_world[[0, *ranked[0][:2]]], sparse[[0, *ranked[0][:2]]])  # fmt: skip
    np.testing.assert_array_equal(result.depths[0].depth, first.depth)
    for sources, names in [({0: [0]}, "sources[0]: expected at least one source"), ({0: [9]}, "in [0, 4)"), ({}, "at least one")]:
        with pytest.raises(ValueError, match=re.escape(names)):
            estimator.reconstruct(scene.images, scene.intrinsics, scene.cam_from_world, sparse, sources=sources)
    with pytest.raises(ValueError, match="num_views: expected an integer >= 2"):
        DepthEstimator.from_baseline("prior", num_views=1, device="cpu")
