"""Tests of mvg.sfm and ``mvg sfm``: COLMAP models and photos to MVSNet-layout scenes with hints.

Known answers come from hand-built scenes: a COLMAP model made with pycolmap objects from known
cameras and points (written as text or binary and read back), a hand-built :class:`SfmModel`
for the view-selection, depth-range and filter formulas, and photos rendered from a textured
room corner with known cameras for the full SfM pipeline. The real-data run is ``slow``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest

from mvg.data.io import read_cam_file, read_image, read_pair_file, read_sparse_points, write_image
from mvg.errors import DataError
from mvg.sfm import (
    SfmModel,
    SfmOptions,
    depth_ranges,
    load_colmap_model,
    model_from_reconstruction,
    select_source_views,
    sfm_scene_from_colmap,
    sfm_scene_from_images,
    view_selection_scores,
    view_sparse_points,
)

pycolmap = pytest.importorskip("pycolmap")


# ------------------------------------------------------------------------------------ builders


def look_at(centre: np.ndarray, target: np.ndarray, down: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """``[4,4]`` cam_from_world of a camera at ``centre`` looking at ``target`` (x right, y down)."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(down, forward)
    right /= np.linalg.norm(right)
    rotation = np.stack([right, np.cross(forward, right), forward])
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = -rotation @ centre
    return pose


def ring_poses(azimuths_deg: list[float], radius: float) -> np.ndarray:
    """``[V,4,4]`` cameras on a horizontal circle around the origin, looking at it."""
    poses = []
    for azimuth in np.radians(azimuths_deg):
        centre = radius * np.array([np.sin(azimuth), 0.0, -np.cos(azimuth)])
        poses.append(look_at(centre, np.zeros(3)))
    return np.stack(poses)


class SyntheticModel:
    """A COLMAP reconstruction built with pycolmap from known cameras and points.

    Five cameras on a ring look at a cloud of points; every point visible in an image is
    observed at its exact projection (through the camera's own distortion when it has one).
    """

    width, height = 64, 48
    colmap_calibration = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])

    def __init__(self, root: Path, *, camera_model: str = "PINHOLE", radial: float = 0.0, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.poses = ring_poses([0.0, 6.0, 12.0, 18.0, 40.0], radius=4.0)
        self.points = rng.uniform(-0.6, 0.6, size=(80, 3))
        self.names = [f"view_{k}.png" for k in range(len(self.poses))]
        params = [60.0, 60.0, 32.0, 24.0] if camera_model == "PINHOLE" else [60.0, 32.0, 24.0, radial]
        self.camera = pycolmap.Camera(camera_id=1, model=camera_model, width=self.width, height=self.height, params=params)
        self.reconstruction = pycolmap.Reconstruction()
        self.reconstruction.add_camera_with_trivial_rig(self.camera)
        # visible[v, p]: observation index of point p in view v, or -1
        self.visible = -np.ones((len(self.poses), len(self.points)), dtype=int)
        for view, pose in enumerate(self.poses):
            cam_points = self.points @ pose[:3, :3].T + pose[:3, 3]
            pixels = self.camera.img_from_cam(cam_points)
            inside = (pixels[:, 0] > 1) & (pixels[:, 0] < self.width - 1) & (pixels[:, 1] > 1) & (pixels[:, 1] < self.height - 1)
            self.visible[view, inside] = np.arange(inside.sum())
            image = pycolmap.Image(name=self.names[view], keypoints=pixels[inside], camera_id=1, image_id=view + 1)
            self.reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose[:3]))
        self.track_length = (self.visible >= 0).sum(axis=0)
        for point in np.flatnonzero(self.track_length >= 2):
            track = pycolmap.Track()
            for view in np.flatnonzero(self.visible[:, point] >= 0):
                track.add_element(int(view + 1), int(self.visible[view, point]))
            self.reconstruction.add_point3D(self.points[point], track)
        self.image_dir = root / "photos"
        for view, name in enumerate(self.names):
            write_image(self.image_dir / name, rng.integers(0, 256, size=(self.height, self.width, 3), dtype=np.uint8))

    def write(self, folder: Path, *, text: bool) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        (self.reconstruction.write_text if text else self.reconstruction.write_binary)(folder)
        return folder

    def depth(self, view: int) -> np.ndarray:
        """``[P]`` depth of every point in ``view``."""
        return self.points @ self.poses[view, 2, :3] + self.poses[view, 2, 3]


def read_scene(scene: Path) -> dict:
    names = (scene / "image_names.txt").read_text().splitlines()
    return {
        "names": names,
        "cams": [read_cam_file(scene / "cams" / f"{view:08d}_cam.txt") for view in range(len(names))],
        "hints": [read_sparse_points(scene / "hints" / f"{view:08d}.npz") for view in range(len(names))],
        "pairs": read_pair_file(scene / "pair.txt"),
        "images": [read_image(next((scene / "images").glob(f"{view:08d}.*"))) for view in range(len(names))],
    }


def hand_model(centres: np.ndarray, points: np.ndarray, seen: list[list[int]], uv: np.ndarray | None = None) -> SfmModel:
    """An :class:`SfmModel` with cameras at ``centres`` looking at the origin; ``seen[p]`` = views of point p."""
    poses = np.stack([look_at(c, np.zeros(3)) for c in centres])
    obs_view = np.array([v for views in seen for v in views], dtype=np.int64)
    obs_point = np.array([p for p, views in enumerate(seen) for _ in views], dtype=np.int64)
    if uv is None:
        cam_points = np.einsum("mij,mj->mi", poses[obs_view, :3, :3], points[obs_point]) + poses[obs_view, :3, 3]
        uv = 100.0 * cam_points[:, :2] / cam_points[:, 2:3] + 50.0
    return SfmModel(
        names=tuple(f"{v}.png" for v in range(len(centres))),
        intrinsics=np.tile(np.array([[100.0, 0, 50.0], [0, 100.0, 50.0], [0, 0, 1]]), (len(centres), 1, 1)),
        cam_from_world=poses,
        image_sizes=np.full((len(centres), 2), 101),
        points_xyz=points,
        track_length=np.array([len(set(views)) for views in seen], dtype=np.int32),
        obs_view=obs_view,
        obs_point=obs_point,
        obs_uv=uv,
    )


# ----------------------------------------------------------------------- formulas (known answers)


def test_view_selection_scores_follow_mvsnet_angle_prior():
    # Points at the ring centre: the triangulation angle between two views is their azimuth gap.
    azimuths = [0.0, 5.0, 10.0, 30.0, 2.5]
    centres = np.stack([10.0 * np.array([np.sin(a), 0.0, -np.cos(a)]) for a in np.radians(azimuths)])
    points = np.zeros((4, 3))
    seen = [[0, 1, 2, 3, 4]] * 3 + [[0, 3]]
    scores = view_selection_scores(hand_model(centres, points, seen))

    def g(theta: float) -> float:  # MVSNet: theta0 = 5, sigma1 = 1 below, sigma2 = 10 above
        return math.exp(-((theta - 5.0) ** 2) / (2 * (1.0 if theta <= 5.0 else 10.0) ** 2))

    expected = np.zeros((5, 5))
    for i in range(5):
        for j in range(5):
            if i != j:
                expected[i, j] = 3 * g(abs(azimuths[i] - azimuths[j]))
    expected[0, 3] = expected[3, 0] = 4 * g(30.0)
    np.testing.assert_allclose(scores, expected, rtol=1e-9, atol=1e-12)
    assert scores[0, 1] == pytest.approx(3.0)  # 5 degrees: full weight per shared point
    assert scores[0, 4] == pytest.approx(3 * math.exp(-3.125))  # 2.5 degrees: the narrow side


def test_select_source_views_orders_by_score_breaks_ties_by_id_and_drops_zeros():
    scores = np.array(
        [
            [0.0, 3.0, 2.0, 0.0],
            [3.0, 0.0, 3.0, 1.0],
            [2.0, 3.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
        ]
    )
    pairs = select_source_views(scores, num_source_views=2)
    assert [p.ref for p in pairs] == [0, 1, 2, 3]
    assert pairs[0].sources == (1, 2) and pairs[0].scores == (3.0, 2.0)
    assert pairs[1].sources == (0, 2)  # tie at 3.0: lower id first; view 3 cut by num_source_views
    assert pairs[3].sources == (1,)  # zero scores are not listed
    with pytest.raises(ValueError, match="scores"):
        select_source_views(np.zeros((2, 3)), 1)


def test_depth_ranges_from_percentiles_with_margin():
    # One view sees 101 points straight ahead at depths 1, 2, ..., 101.
    depths = np.arange(1.0, 102.0)
    points = np.c_[np.zeros(101), np.zeros(101), depths - 200.0]  # camera at z = -200 looking at +z
    model = hand_model(np.array([[0.0, 0.0, -200.0]]), points, [[0]] * 101)
    np.testing.assert_allclose(model.observation_depths(), depths)
    np.testing.assert_allclose(depth_ranges(model, percentiles=(1.0, 99.0), margin=0.0), [[2.0, 100.0]])
    # extent 100 * 0.1 = 10 -> 1 - 10 < 0 is clamped at half the low percentile
    np.testing.assert_allclose(depth_ranges(model, percentiles=(0.0, 100.0), margin=0.1), [[0.5, 111.0]])
    np.testing.assert_allclose(depth_ranges(model, percentiles=(1.0, 99.0), margin=0.2), [[1.0, 119.6]])
    behind = hand_model(np.array([[0.0, 0.0, -5.0]]), np.array([[0.0, 0.0, -10.0]]), [[0]], uv=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="sees no 3D point"):
        depth_ranges(behind)


def test_view_sparse_points_filter_by_track_length_and_reprojection_error():
    centres = ring_poses([0.0, 10.0, 20.0], 5.0)
    centres = -np.einsum("vji,vj->vi", centres[:, :3, :3], centres[:, :3, 3])
    points = np.array([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0], [-0.2, 0.0, 0.1]])
    seen = [[0, 1], [0, 1, 2], [0, 1, 2]]
    exact = hand_model(centres, points, seen)
    uv = exact.obs_uv.copy()
    # Move point 2's observation in view 2 by 3 px: its track mean error becomes 1 px.
    moved = np.flatnonzero((exact.obs_point == 2) & (exact.obs_view == 2))[0]
    uv[moved] += [3.0, 0.0]
    model = hand_model(centres, points, seen, uv=uv)

    all_points = view_sparse_points(model, 0, min_track=2)
    assert len(all_points) == 3
    np.testing.assert_allclose(all_points.uv, exact.obs_uv[exact.obs_view == 0])
    np.testing.assert_allclose(all_points.depth, points @ model.cam_from_world[0, 2, :3] + model.cam_from_world[0, 2, 3], rtol=1e-6)
    np.testing.assert_array_equal(all_points.track_length, [2, 3, 3])
    np.testing.assert_allclose(all_points.reproj_error, [0.0, 0.0, 1.0], atol=1e-6)
    assert all_points.uv.dtype == np.float64 and all_points.depth.dtype == np.float32
    assert all_points.track_length.dtype == np.int32 and all_points.reproj_error.dtype == np.float32

    long_tracks = view_sparse_points(model, 0, min_track=3)
    np.testing.assert_array_equal(long_tracks.track_length, [3, 3])
    accurate = view_sparse_points(model, 0, min_track=2, max_reproj_error=0.5)
    np.testing.assert_allclose(accurate.uv, exact.obs_uv[exact.obs_view == 0][:2])
    with pytest.raises(ValueError, match="view"):
        view_sparse_points(model, 3)


# ------------------------------------------------------------- COLMAP model -> scene (known answers)


@pytest.mark.parametrize("text", [True, False], ids=["text", "binary"])
def test_scene_from_colmap_model_matches_known_cameras_and_points(tmp_path, text):
    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=text)
    summary = sfm_scene_from_colmap(model_dir, synthetic.image_dir, tmp_path / "scene", SfmOptions(num_source_views=3))
    scene = read_scene(tmp_path / "scene")

    assert scene["names"] == synthetic.names and summary.registered == tuple(synthetic.names)
    # COLMAP's pixel centre (0.5, 0.5) -> mvg's (0, 0): the principal point moves by -0.5 px.
    expected_k = synthetic.colmap_calibration - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    for view, cam in enumerate(scene["cams"]):
        np.testing.assert_allclose(cam.intrinsics, expected_k, atol=1e-9)
        np.testing.assert_allclose(cam.cam_from_world, synthetic.poses[view], atol=1e-9)
        assert scene["images"][view].shape == (synthetic.height, synthetic.width, 3)
        assert cam.depth_num == 192
        hints = scene["hints"][view]
        point_ids = np.flatnonzero((synthetic.visible[view] >= 0) & (synthetic.track_length >= 2))
        assert len(hints) == len(point_ids)
        # Hints: exact projections with the written K, the true depth, the true track length.
        cam_points = synthetic.points[point_ids] @ synthetic.poses[view, :3, :3].T + synthetic.poses[view, :3, 3]
        uv = cam_points @ expected_k.T
        np.testing.assert_allclose(hints.uv, uv[:, :2] / uv[:, 2:], atol=1e-6)
        np.testing.assert_allclose(hints.depth, synthetic.depth(view)[point_ids], rtol=1e-6)
        np.testing.assert_array_equal(hints.track_length, synthetic.track_length[point_ids])
        np.testing.assert_allclose(hints.reproj_error, 0.0, atol=1e-4)
        assert cam.depth_min < hints.depth.min() and hints.depth.max() < cam.depth_max
        assert cam.depth_min > 0
    # pair.txt: the neighbours on the ring come first; view 4 (22 degrees away) is last for view 3.
    pairs = {p.ref: p.sources for p in scene["pairs"]}
    assert set(pairs[0][:2]) == {1, 2} and pairs[2][:2] in ((1, 3), (3, 1))
    assert pairs[4][0] == 3
    assert (tmp_path / "scene" / "colmap" / "sparse" / "0" / "images.bin").is_file()


def test_scene_max_image_size_scales_intrinsics_and_hints(tmp_path):
    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    sfm_scene_from_colmap(model_dir, synthetic.image_dir, tmp_path / "scene", SfmOptions(max_image_size=32))
    scene = read_scene(tmp_path / "scene")
    # 64x48 -> 32x24: focal and COLMAP principal point halve, then the -0.5 px shift.
    expected_k = np.array([[30.0, 0, 16.0 - 0.5], [0, 30.0, 12.0 - 0.5], [0, 0, 1]])
    for view, cam in enumerate(scene["cams"]):
        assert scene["images"][view].shape == (24, 32, 3)
        np.testing.assert_allclose(cam.intrinsics, expected_k, atol=1e-9)
        hints = scene["hints"][view]
        point_ids = np.flatnonzero((synthetic.visible[view] >= 0) & (synthetic.track_length >= 2))
        cam_points = synthetic.points[point_ids] @ synthetic.poses[view, :3, :3].T + synthetic.poses[view, :3, 3]
        colmap_uv = synthetic.camera.img_from_cam(cam_points)
        np.testing.assert_allclose(hints.uv, colmap_uv * 0.5 - 0.5, atol=1e-6)
        np.testing.assert_allclose(hints.depth, synthetic.depth(view)[point_ids], rtol=1e-6)


def test_distorted_camera_is_undistorted_for_images_and_hints(tmp_path):
    synthetic = SyntheticModel(tmp_path, camera_model="SIMPLE_RADIAL", radial=0.08)
    model_dir = synthetic.write(tmp_path / "model", text=False)
    sfm_scene_from_colmap(model_dir, synthetic.image_dir, tmp_path / "scene")
    scene = read_scene(tmp_path / "scene")
    for view, cam in enumerate(scene["cams"]):
        hints = scene["hints"][view]
        assert len(hints) > 10
        assert scene["images"][view].shape[:2] != (0, 0)
        # The written pinhole camera reprojects each hint's 3D point onto the hint: the
        # distorted observations were undistorted consistently with the camera.
        world = np.linalg.solve(cam.intrinsics, np.c_[hints.uv, np.ones(len(hints))].T).T * hints.depth[:, None]
        world = (world - cam.cam_from_world[:3, 3]) @ cam.cam_from_world[:3, :3]
        true_depth = synthetic.depth(view)[np.flatnonzero((synthetic.visible[view] >= 0) & (synthetic.track_length >= 2))]
        nearest = np.linalg.norm(world[:, None] - synthetic.points[None], axis=-1).min(axis=1)
        assert nearest.max() < 1e-6, "hint does not lift back onto its 3D point"
        np.testing.assert_allclose(np.sort(hints.depth), np.sort(true_depth), rtol=1e-6)
        np.testing.assert_allclose(cam.cam_from_world, synthetic.poses[view], atol=1e-9)


def test_model_from_reconstruction_rejects_distorted_cameras(tmp_path):
    synthetic = SyntheticModel(tmp_path, camera_model="SIMPLE_RADIAL", radial=0.05)
    with pytest.raises(ValueError, match="SIMPLE_RADIAL"):
        model_from_reconstruction(synthetic.reconstruction)


def test_min_track_and_max_reproj_error_filter_written_hints(tmp_path):
    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    sfm_scene_from_colmap(model_dir, synthetic.image_dir, tmp_path / "scene", SfmOptions(min_track=4, max_reproj_error=0.5))
    for view, hints in enumerate(read_scene(tmp_path / "scene")["hints"]):
        expected = np.flatnonzero((synthetic.visible[view] >= 0) & (synthetic.track_length >= 4))
        assert len(hints) == len(expected) and np.all(hints.track_length >= 4)


# --------------------------------------------------------------------------- errors and the CLI


def test_too_few_registered_images_is_a_clear_error(tmp_path):
    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    with pytest.raises(DataError, match=r"only 5 of 5 images registered \(need at least 6\)"):
        sfm_scene_from_colmap(model_dir, synthetic.image_dir, tmp_path / "scene", SfmOptions(min_registered=6))


def test_bad_inputs_raise_errors_naming_the_argument(tmp_path):
    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    (synthetic.image_dir / synthetic.names[2]).unlink()
    with pytest.raises(DataError, match="missing.*view_2.png"):
        sfm_scene_from_colmap(model_dir, synthetic.image_dir, tmp_path / "scene")
    with pytest.raises(DataError, match="no COLMAP model"):
        load_colmap_model(tmp_path / "photos")
    with pytest.raises(NotADirectoryError, match="colmap"):
        load_colmap_model(tmp_path / "nowhere")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "cameras.txt").write_text("1 PINHOLE 64\n")
    (tmp_path / "junk" / "images.txt").write_text("")
    (tmp_path / "junk" / "points3D.txt").write_text("")
    with pytest.raises(DataError, match="cannot read the COLMAP model"):
        load_colmap_model(tmp_path / "junk")
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="out: .* not empty"):
        sfm_scene_from_colmap(model_dir, synthetic.image_dir, occupied)
    with pytest.raises(DataError, match="expected at least 3 images"):
        sfm_scene_from_images(tmp_path / "junk", tmp_path / "scene2")
    for kwargs, name in [
        ({"camera_model": "FISHEYE"}, "camera_model"),
        ({"matcher": "vocab"}, "matcher"),
        ({"max_image_size": 8}, "max_image_size"),
        ({"min_track": 1}, "min_track"),
        ({"max_reproj_error": 0.0}, "max_reproj_error"),
        ({"depth_percentiles": (50.0, 10.0)}, "depth_percentiles"),
        ({"min_registered": 1}, "min_registered"),
    ]:
        with pytest.raises(ValueError, match=name):
            SfmOptions(**kwargs)


def test_overwrite_replaces_an_earlier_scene_without_stale_views(tmp_path):
    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    scene = tmp_path / "scene"
    sfm_scene_from_colmap(model_dir, synthetic.image_dir, scene)
    (scene / "images" / "00000042.png").write_bytes(b"stale")
    (scene / "hints" / "00000042.npz").write_bytes(b"stale")
    (scene / "keep.txt").write_text("user file")
    sfm_scene_from_colmap(model_dir, synthetic.image_dir, scene, overwrite=True)
    assert not (scene / "images" / "00000042.png").exists() and not (scene / "hints" / "00000042.npz").exists()
    assert (scene / "keep.txt").read_text() == "user file"
    assert len(list((scene / "cams").iterdir())) == 5


def test_cli_sfm_from_colmap_model(tmp_path, capsys):
    from mvg.commands import sfm as command

    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(
        ["--colmap", str(model_dir), "--images", str(synthetic.image_dir), "--out", str(tmp_path / "scene"),
         "--min-track", "3", "--num-source-views", "2"]
    )
    assert command.run(args) == 0
    out = capsys.readouterr().out
    assert "registered images" in out and "5 / 5" in out
    scene = read_scene(tmp_path / "scene")
    assert all(len(p.sources) == 2 for p in scene["pairs"])
    assert all(np.all(h.track_length >= 3) for h in scene["hints"])
    with pytest.raises(SystemExit):
        parser.parse_args(["--images", "x", "--out", "y", "--camera-model", "FISHEYE"])


def test_cli_main_reports_bad_input_in_one_line(tmp_path, capsys):
    from mvg.cli import main

    assert main(["sfm", "--images", str(tmp_path / "nowhere"), "--out", str(tmp_path / "scene")]) == 2
    err = capsys.readouterr().err
    assert "mvg sfm: error: images:" in err and "nowhere" in err
    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    argv = ["sfm", "--colmap", str(model_dir), "--images", str(synthetic.image_dir), "--out", str(tmp_path / "scene")]
    assert main(argv + ["--min-registered", "9"]) == 2
    assert "only 5 of 5 images registered" in capsys.readouterr().err
    assert main(argv) == 0


def test_written_scene_loads_with_sfm_hints(tmp_path):
    pytest.importorskip("mvg.hints")  # the dataset draws hint seeds from mvg.hints
    from mvg.data.datasets import MVSDataset

    synthetic = SyntheticModel(tmp_path)
    model_dir = synthetic.write(tmp_path / "model", text=True)
    sfm_scene_from_colmap(model_dir, synthetic.image_dir, tmp_path / "scene")
    dataset = MVSDataset(tmp_path / "scene", guidance="g", hint_source="sfm", num_views=3, stride=16)
    assert len(dataset) == 5
    sample = dataset[0]
    hints = sample["hints"][0].numpy()
    expected = read_sparse_points(tmp_path / "scene" / "hints" / "00000000.npz")
    values = hints[hints > 0]
    assert 0 < len(values) <= len(expected)
    assert np.all(np.min(np.abs(values[:, None] - expected.depth[None]), axis=1) < 1e-5)
    assert sample["view_ids"][0] == 0 and set(sample["view_ids"][1:].tolist()) <= {1, 2}


# ------------------------------------------------------------------ the photo pipeline end to end


def _texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A seeded multi-scale noise texture ``[size,size,3]`` float32 (rich in SIFT features)."""
    import cv2

    texture = np.zeros((size, size, 3), np.float32)
    for cells, weight in ((8, 1.0), (32, 0.7), (128, 0.5)):
        noise = rng.uniform(0, 1, size=(cells, cells, 3)).astype(np.float32)
        texture += weight * cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    texture -= texture.min()
    return texture / texture.max()


def render_room_corner(
    poses: np.ndarray, calibration: np.ndarray, size: tuple[int, int], seed: int
) -> tuple[list[np.ndarray], list[tuple[np.ndarray, float]]]:
    """Images of a textured room corner (floor and two walls) seen by ``poses``.

    ``calibration`` is in COLMAP's pixel convention (pixel ``(0, 0)`` centred at 0.5). Returns
    the uint8 images and the planes as ``(normal, offset)`` with ``normal . x = offset``.
    """
    import cv2

    rng = np.random.default_rng(seed)
    width, height = size
    # (normal, offset, in-plane axes) of: back wall z = 3, side wall x = -1.5, floor y = 1.
    planes = [
        (np.array([0.0, 0.0, 1.0]), 3.0, (0, 1)),
        (np.array([1.0, 0.0, 0.0]), -1.5, (2, 1)),
        (np.array([0.0, 1.0, 0.0]), 1.0, (0, 2)),
    ]
    textures = [_texture(rng) for _ in planes]
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays_cam = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(calibration).T
    images = []
    for pose in poses:
        rotation, centre = pose[:3, :3], -pose[:3, :3].T @ pose[:3, 3]
        rays = rays_cam @ rotation  # world directions [H, W, 3]
        best_t = np.full((height, width), np.inf)
        image = np.zeros((height, width, 3), np.float32)
        for (normal, offset, axes), texture in zip(planes, textures):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (offset - centre @ normal) / (rays @ normal)
            hit = centre + t[..., None] * rays
            coords = (hit[..., axes] * 128.0).astype(np.float32)  # 128 texture px per unit
            colour = cv2.remap(texture, coords[..., 0], coords[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            closer = (t > 0) & (t < best_t)
            best_t[closer] = t[closer]
            image[closer] = colour[closer]
        images.append(np.clip(image * 255.0, 0, 255).astype(np.uint8))
    return images, [(normal, offset) for normal, offset, _ in planes]


# exhaustive: pairs matched in chunks from a pair list; sequential with spaces in the names
# (which no pair list can hold): COLMAP's own sequential matcher.
@pytest.mark.parametrize("matcher, name", [("exhaustive", "frame_{:02d}.png"), ("sequential", "frame {:02d}.png")])
def test_photo_pipeline_recovers_known_cameras_and_geometry(tmp_path, matcher, name):
    width, height = 320, 240
    focal = 1.2 * width  # COLMAP's initial guess, principal point at the centre: as rendered
    calibration = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    centres = [np.array([x, -0.2 + 0.1 * k % 0.3, -1.0 + 0.1 * k]) for k, x in enumerate([-0.6, -0.3, 0.0, 0.3, 0.6])]
    poses = np.stack([look_at(c, np.array([-0.3, 0.4, 3.0])) for c in centres])
    images, planes = render_room_corner(poses, calibration, (width, height), seed=3)
    photos = tmp_path / "photos"
    for k, image in enumerate(images):
        write_image(photos / name.format(k), image)

    options = SfmOptions(
        camera_model="PINHOLE", single_camera=True, matcher=matcher, sequential_overlap=1,
        num_threads=1, max_num_features=2048, seed=0,
    )
    summary = sfm_scene_from_images(photos, tmp_path / "scene", options)
    scene = read_scene(tmp_path / "scene")
    assert len(summary.registered) == 5
    assert (tmp_path / "scene" / "image_names.txt").read_text().splitlines() == [name.format(k) for k in range(5)]
    with pycolmap.Database.open(tmp_path / "scene" / "colmap" / "database.db") as database:
        # exhaustive: all 10 pairs; sequential with overlap 1: the 4 consecutive frames
        assert database.num_matched_image_pairs() == (10 if matcher == "exhaustive" else 4)
        assert database.num_cameras() == 1

    sfm_pose = np.stack([cam.cam_from_world for cam in scene["cams"]])
    sfm_centres = -np.einsum("vji,vj->vi", sfm_pose[:, :3, :3], sfm_pose[:, :3, 3])
    gt_from_sfm = pycolmap.estimate_sim3d(sfm_centres, np.stack(centres))
    align = gt_from_sfm.matrix()
    align_rotation = align[:, :3] / gt_from_sfm.scale
    centre_error = np.linalg.norm(sfm_centres @ align[:, :3].T + align[:, 3] - np.stack(centres), axis=1)
    assert centre_error.max() < 0.01 * 4.0  # 1 % of the ~4 units camera-to-wall distance
    relative = np.einsum("vji,vjk->vik", poses[:, :3, :3], sfm_pose[:, :3, :3] @ align_rotation.T)
    angles = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angles.max() < 0.5
    # The focal length was estimated; the written K is in mvg's convention (centre - 0.5).
    for cam in scene["cams"]:
        assert cam.intrinsics[0, 0] == pytest.approx(focal, rel=0.02)
        np.testing.assert_allclose(cam.intrinsics[:2, 2], [width / 2 - 0.5, height / 2 - 0.5], atol=1e-6)
    # Every hint, lifted with its SfM camera and moved to the true frame, lies on a wall.
    for cam, hints in zip(scene["cams"], scene["hints"]):
        assert len(hints) > 50
        rays = np.linalg.solve(cam.intrinsics, np.c_[hints.uv, np.ones(len(hints))].T).T
        world = (rays * hints.depth[:, None] - cam.cam_from_world[:3, 3]) @ cam.cam_from_world[:3, :3]
        world = world @ align[:, :3].T + align[:, 3]
        distance = np.min([np.abs(world @ normal - offset) for normal, offset in planes], axis=0)
        assert np.median(distance) < 0.01 and np.mean(distance < 0.05) > 0.95


def test_photos_that_do_not_match_raise_and_leave_no_scene(tmp_path):
    rng = np.random.default_rng(5)
    for k in range(3):  # independent noise: features, but no verified pair
        write_image(tmp_path / "photos" / f"{k}.png", rng.integers(0, 256, size=(96, 128, 3), dtype=np.uint8))
    options = SfmOptions(num_threads=1, max_num_features=512)
    with pytest.raises(DataError, match="no SfM model could be built from 3 images|only [0-2] of 3 images registered"):
        sfm_scene_from_images(tmp_path / "photos", tmp_path / "scene", options)
    assert not (tmp_path / "scene").exists()


# ------------------------------------------------------------------------------------ real data


@pytest.mark.slow
def test_real_dtu_scan24_registers_and_matches_provided_cameras(tmp_path, shared_data):
    data = shared_data("dtu-scan24-subset")
    options = SfmOptions(single_camera=True, max_image_size=800, num_threads=2)
    summary = sfm_scene_from_images(data / "images", tmp_path / "scene", options)
    assert len(summary.registered) >= 12
    scene = read_scene(tmp_path / "scene")
    provided = {}
    for line in (data / "view_index.txt").read_text().splitlines():
        index, image = line.split()[:2]
        provided[Path(image).name] = read_cam_file(data / "cams" / f"{int(index):08d}_cam.txt").cam_from_world
    gt = np.stack([provided[name] for name in scene["names"]])
    sfm = np.stack([cam.cam_from_world for cam in scene["cams"]])
    gt_centres = -np.einsum("vji,vj->vi", gt[:, :3, :3], gt[:, :3, 3])
    sfm_centres = -np.einsum("vji,vj->vi", sfm[:, :3, :3], sfm[:, :3, 3])
    gt_from_sfm = pycolmap.estimate_sim3d(sfm_centres, gt_centres)
    align = gt_from_sfm.matrix()
    error_mm = np.linalg.norm(sfm_centres @ align[:, :3].T + align[:, 3] - gt_centres, axis=1)
    assert np.median(error_mm) < 5.0  # cameras ~670 mm from the object
    relative = np.einsum("vji,vjk->vik", gt[:, :3, :3], sfm[:, :3, :3] @ (align[:, :3] / gt_from_sfm.scale).T)
    angles = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.median(angles) < 1.5  # includes ~0.6 degrees from the unrefined principal point
    for cam, hints in zip(scene["cams"], scene["hints"]):
        assert len(hints) > 100
        scaled = hints.depth * gt_from_sfm.scale  # DTU depths are 425-935 mm
        assert 400 < np.median(scaled) < 950
