"""RGBDSequenceDataset on the shared HoloLens and ICL-NUIM sequences (reprojection consistency of the
samples' depth, intrinsics and poses), keyframe lists, and every corrupt-file case."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mvg.data import RGBDSequenceDataset, io
from mvg.data.datasets import select_sources_by_pose
from mvg.errors import DataError


def _world_poses(sample) -> np.ndarray:
    """A sample's ``cam_from_world [V,4,4]`` in the sequence's world frame (the sample holds them
    in its reference camera's frame, and the reference's pose in the world's)."""
    return sample["cam_from_world"].double().numpy() @ sample["ref_cam_from_world"].numpy()


def _reprojection_errors(ref_sample, src_depth, src_intrinsics, src_cam_from_world) -> np.ndarray:
    """Relative differences between the reference depth reprojected into the source and the source depth."""
    depth = ref_sample["depth"].numpy().astype(np.float64)
    K = ref_sample["intrinsics"][0].numpy().astype(np.float64)
    T = ref_sample["ref_cam_from_world"].numpy()
    rows, cols = np.nonzero(depth > 0)
    rays = np.linalg.inv(K) @ np.stack([cols, rows, np.ones_like(cols)]).astype(np.float64)
    world = np.linalg.inv(T) @ np.vstack([rays * depth[rows, cols], np.ones(rows.size)])
    cam = (src_cam_from_world @ world)[:3]
    pix = src_intrinsics @ cam
    u, v = np.rint(pix[0] / pix[2]).astype(int), np.rint(pix[1] / pix[2]).astype(int)
    h, w = src_depth.shape
    ok = (cam[2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d_src = src_depth[v[ok], u[ok]]
    valid = d_src > 0
    return np.abs(cam[2, ok][valid] - d_src[valid]) / d_src[valid]


def _median_errors(pairs_ds, depth_ds, indices):
    """For samples ``indices`` of ``pairs_ds``: median reprojection error into their first source,
    whose depth comes from the sample of ``depth_ds`` that has it as reference."""
    by_ref = {s.ref: k for k, s in enumerate(depth_ds.samples)}
    medians = []
    for index in indices:
        sample = pairs_ds[index]
        src = int(sample["view_ids"][1])
        src_sample = depth_ds[by_ref[src]]
        np.testing.assert_allclose(src_sample["intrinsics"][0].numpy(), sample["intrinsics"][1].numpy())
        np.testing.assert_allclose(src_sample["ref_cam_from_world"].numpy(), _world_poses(sample)[1], atol=1e-6)
        errors = _reprojection_errors(sample, src_sample["depth"].numpy(), sample["intrinsics"][1].numpy().astype(np.float64), _world_poses(sample)[1])
        assert errors.size > 1000
        medians.append(float(np.median(errors)))
    return medians


@pytest.mark.parametrize(("height", "width"), [(None, None), (192, 256)])
def test_hololens_samples_are_consistent(shared_data, height, width):
    root = shared_data("dvmvs-hololens")
    common = {"poses": "world_from_cam", "num_views": 2, "height": height, "width": width}
    keyframed = RGBDSequenceDataset(root, keyframes="keyframes/keyframe+hololens-dataset+000+nmeas+1", **common)
    every_frame = RGBDSequenceDataset(root, **common)
    assert len(every_frame) == 140
    sample = keyframed[0]
    expected = (352, 512) if height is None else (192, 256)  # 540x360 cropped to /32, or scaled 0.533 and cropped
    assert sample["images"].shape == (2, 3, *expected)
    medians = _median_errors(keyframed, every_frame, [0, 20, 45, 70, 100])
    assert max(medians) < 0.01, medians
    wrong = RGBDSequenceDataset(root, keyframes="keyframes/keyframe+hololens-dataset+000+nmeas+1", **{**common, "poses": "cam_from_world"})
    wrong_all = RGBDSequenceDataset(root, **{**common, "poses": "cam_from_world"})
    assert np.median(_median_errors(wrong, wrong_all, [0, 20, 45, 70, 100])) > 0.03  # the convention matters


def test_iclnuim_samples_are_consistent(shared_data):
    root = shared_data("iclnuim-livingroom1-synthetic")
    ds = RGBDSequenceDataset(root, poses="world_from_cam", num_views=2, height=224, width=288, min_baseline=0.1)
    assert ds.depth_scale == 1000.0  # from camera_intrinsic.json
    every = RGBDSequenceDataset(root, poses="world_from_cam", num_views=2, height=224, width=288)
    medians = _median_errors(ds, every, [0, 25, 50, 75, 95])
    assert max(medians) < 0.005, medians  # noise-free depth: tighter than the 1 % of real data
    sample = ds[10]
    valid = sample["depth"][sample["mask"]].numpy()
    assert float(sample["depth_min"]) < np.percentile(valid, 1) and float(sample["depth_max"]) > np.percentile(valid, 99)
    src = int(sample["view_ids"][1])
    centres = np.linalg.inv(ds.cam_from_world)[:, :3, 3]
    assert np.linalg.norm(centres[src] - centres[10]) >= 0.1


def test_keyframe_list_and_pair_file_agree(shared_data):
    root = shared_data("dvmvs-hololens")
    a = RGBDSequenceDataset(root, poses="world_from_cam", num_views=4, keyframes="keyframes/keyframe+hololens-dataset+000+nmeas+3")
    b = RGBDSequenceDataset(root, poses="world_from_cam", num_views=4, keyframes="pair_mvsnet_from_keyframes_nmeas3.txt")
    assert [(s.ref, s.sources) for s in a.samples] == [(s.ref, s.sources) for s in b.samples]
    lines = [line.split() for line in (root / "keyframes" / "keyframe+hololens-dataset+000+nmeas+3").read_text().splitlines()]
    full = [line for line in lines if len(line) == 4]
    assert len(a) == len(full)
    names = [p.name for p in a.image_paths]
    assert [names[i] for i in (a.samples[0].ref, *a.samples[0].sources)] == full[0]  # 00013.png 00012.png 00009.png 00003.png


def test_select_sources_by_pose():
    poses = np.repeat(np.eye(4)[None], 5, axis=0)
    poses[:, 0, 3] = [0.0, 0.05, 0.2, 0.5, 1.0]
    rot = cv2.Rodrigues(np.array([0.0, np.radians(60), 0.0]))[0]
    poses[4, :3, :3] = rot  # looks 60 degrees away
    pairs = dict(select_sources_by_pose(poses, 2, min_baseline=0.1, max_view_angle_deg=45))
    assert pairs[0] == (2, 3) and pairs[1] == (2, 3) and pairs[2] == (1, 0) and pairs[3] == (2, 1)
    assert 4 not in pairs  # no neighbour within 45 degrees


# ----------------------------------------------------------------------------- corrupt sequences


@pytest.fixture
def sequence(tmp_path):
    """A 3-frame DeepVideoMVS-style sequence: 40x32 images, mm depth, camera-to-world poses."""
    rng = np.random.default_rng(0)
    for k in range(3):
        io.write_image(tmp_path / "images" / f"{k:05d}.png", rng.integers(0, 255, (32, 40, 3), dtype=np.uint8))
        io.write_depth_png(tmp_path / "depth" / f"{k:05d}.png", np.full((32, 40), 2.0 + k), 1000.0)
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    poses[:, 0, 3] = [0.0, 0.1, 0.2]
    (tmp_path / "poses.txt").write_text("".join(" ".join(map(str, p.reshape(-1))) + "\n" for p in poses))
    (tmp_path / "K.txt").write_text("40 0 19.5\n0 40 15.5\n0 0 1\n")
    return tmp_path


def test_small_sequence_round_trip(sequence):
    ds = RGBDSequenceDataset(sequence, poses="world_from_cam", num_views=2, stride=8)
    sample = ds[1]
    np.testing.assert_allclose(sample["depth"].numpy(), 3.0)
    assert sample["ref_cam_from_world"][0, 3].item() == pytest.approx(-0.1)  # inverted pose
    # The sample's own poses are in the reference camera's frame: its source sits 0.1 along x.
    np.testing.assert_array_equal(sample["cam_from_world"][0].numpy(), np.eye(4))
    np.testing.assert_allclose(sample["cam_from_world"][1, 0, 3].item(), 0.1 if int(sample["view_ids"][1]) == 0 else -0.1, atol=1e-7)
    assert (float(sample["depth_min"]), float(sample["depth_max"])) == pytest.approx((2.7, 3.3))  # +-10 %
    ds2 = RGBDSequenceDataset(sequence, poses="cam_from_world", num_views=2, stride=8, depth_range=(1.0, 5.0))
    assert ds2[1]["ref_cam_from_world"][0, 3].item() == pytest.approx(0.1)
    assert float(ds2[1]["depth_max"]) == 5.0


def test_poses_convention_is_required(sequence):
    with pytest.raises(TypeError, match="poses"):
        RGBDSequenceDataset(sequence)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="poses: expected one of"):
        RGBDSequenceDataset(sequence, poses="camera_to_world")


def test_corrupt_sequences(sequence):
    (sequence / "poses.txt").write_text("\n".join((sequence / "poses.txt").read_text().splitlines()[:2]) + "\n")
    with pytest.raises(DataError, match="2 poses for 3 frames") as info:
        RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8)
    assert info.value.path.name == "poses.txt"


def test_missing_and_mismatched_depth(sequence):
    (sequence / "depth" / "00002.png").unlink()
    with pytest.raises(DataError, match="missing depth map of frame 00002.png") as info:
        RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8)
    assert info.value.path.name == "00002.png"
    io.write_depth_png(sequence / "depth" / "00002.png", np.full((16, 40), 2.0), 1000.0)
    ds = RGBDSequenceDataset(sequence, poses="world_from_cam", num_views=2, stride=8)
    with pytest.raises(DataError, match="depth is 40x16 but image 00002.png is 40x32"):
        ds[2]
    cv2.imwrite(str(sequence / "depth" / "00002.png"), np.full((32, 40), 9, np.uint8))
    with pytest.raises(DataError, match="16-bit"):
        ds[2]


def test_bad_intrinsics_files(sequence):
    (sequence / "K.txt").write_text("40 0 19.5\n0 40 15.5\n0 0 1\n" * 2)
    with pytest.raises(DataError, match="2 intrinsics matrices for 3 frames") as info:
        RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8)
    assert info.value.path.name == "K.txt"
    (sequence / "K.txt").unlink()
    (sequence / "camera_intrinsic.json").write_text(json.dumps({"width": 64, "height": 48, "fx": 40, "fy": 40, "cx": 19.5, "cy": 15.5, "depth_scale": 5000.0}))
    with pytest.raises(DataError, match="intrinsics are for 64x48 images"):
        RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8)
    (sequence / "camera_intrinsic.json").write_text(json.dumps({"width": 40, "height": 32, "fx": 40, "fy": 40, "cx": 19.5, "cy": 15.5, "depth_scale": 5000.0}))
    ds = RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8, num_views=2)
    assert ds.depth_scale == 5000.0
    np.testing.assert_allclose(ds[0]["depth"].numpy(), 2000.0 / 5000.0)
    with pytest.raises(ValueError, match="disagrees"):
        RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8, num_views=2, depth_scale=1000.0)


def test_bad_keyframe_file(sequence):
    (sequence / "kf.txt").write_text("00001.png 00000.png\n00002.png 00009.png\n")
    with pytest.raises(DataError, match="line 2: unknown frame '00009.png'") as info:
        RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8, num_views=2, keyframes="kf.txt")
    assert info.value.path.name == "kf.txt"
    (sequence / "kf.txt").write_text("1\n0\n1 5 0\n")
    with pytest.raises(DataError, match="frame index 5 out of range"):
        RGBDSequenceDataset(sequence, poses="world_from_cam", stride=8, num_views=2, keyframes="kf.txt")
