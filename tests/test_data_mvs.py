"""MVSDataset: the sample dict, resizing/cropping and stage intrinsics against the ray-cast oracle,
the DTU and BlendedMVS layouts with their split lists, SfM hints, jitter, and every corrupt-file case."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from conftest import moved_world
from mvg.data import MVSDataset, io, splits, synth
from mvg.errors import DataError


@pytest.fixture(scope="module")
def oracle_scene(tmp_path_factory):
    """A 140x160 scene on disk plus its generator (the analytic world)."""
    root = tmp_path_factory.mktemp("oracle") / "scene"
    scene = synth.generate_scene(21, num_views=4, height=140, width=160)
    synth.write_scene(scene, root)
    return root, scene


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    synth.write_synth_dataset(root, num_scenes=3, num_views=4, height=48, width=64, seed=2)
    return root


def test_sample_dict_and_collate(synth_root):
    ds = MVSDataset(synth_root, split="train", num_views=3, stride=16, num_depths=32)
    assert len(ds) == 4  # one scene, 4 reference views
    sample = ds[1]
    V, H, W = 3, 48, 64
    assert sample["images"].shape == (V, 3, H, W) and sample["images"].dtype == torch.float32
    assert 0.0 <= float(sample["images"].min()) and float(sample["images"].max()) <= 1.0
    assert sample["intrinsics"].shape == (V, 3, 3) and sample["cam_from_world"].shape == (V, 4, 4)
    assert sample["depth"].shape == (H, W) and sample["mask"].dtype == torch.bool
    assert torch.equal(sample["mask"], sample["depth"] > 0)
    assert sample["hints"].shape == (1, H, W) and not sample["hints"].any()  # guidance "none"
    assert sample["depth_values"].shape == (32,) and sample["depth_values"].dtype == torch.float32
    dmin, dmax = float(sample["depth_min"]), float(sample["depth_max"])
    np.testing.assert_allclose(sample["depth_values"].numpy(), np.arange(32) * (dmax - dmin) / 32 + dmin, rtol=1e-6)
    assert sample["view_ids"].tolist()[0] == 1 and sample["scene"] == "scene_000"
    pairs = io.read_pair_file(synth_root / "scene_000" / "pair.txt")
    assert sample["view_ids"].tolist()[1:] == list(pairs[1].sources[:2])
    for key, s in (("1", 1), ("2", 2), ("4", 4), ("8", 8)):
        stage = sample["stages"][key]
        assert stage["depth"].shape == (H // s, W // s) and stage["intrinsics"].shape == (V, 3, 3)
        assert torch.equal(stage["depth"], sample["depth"][::s, ::s])  # nearest: no blending at edges
        assert torch.equal(stage["mask"], stage["depth"] > 0)
    batch = default_collate([ds[0], ds[2]])
    assert batch["images"].shape == (2, V, 3, H, W) and batch["stages"]["4"]["depth"].shape == (2, H // 4, W // 4)
    assert batch["scene"] == ["scene_000", "scene_000"]


@pytest.mark.parametrize(("height", "width", "scale", "top", "left"), [(64, 80, 0.5, 3, 0), (128, 160, 1.0, 6, 0), (32, 40, 0.25, 1, 0), (56, 48, 0.4, 0, 8)])
def test_resize_crop_and_stage_intrinsics_match_the_oracle(oracle_scene, height, width, scale, top, left):
    """Depth at every stage equals the analytic depth rendered with that stage's intrinsics."""
    root, scene = oracle_scene
    ds = MVSDataset(root, num_views=2, height=height, width=width, stride=8)
    sample = ds[0]
    ref = int(sample["view_ids"][0])
    expected_k = scene.intrinsics[ref].copy()
    expected_k[:2] *= scale
    expected_k[0, 2] -= left
    expected_k[1, 2] -= top
    np.testing.assert_allclose(sample["intrinsics"][0].numpy(), expected_k, rtol=1e-6, atol=1e-4)
    for key in ("1", "2", "4", "8"):
        stage = sample["stages"][key]
        K = stage["intrinsics"][0].numpy().astype(np.float64)
        h, w = stage["depth"].shape
        oracle = synth.raycast(scene.world, K, scene.cam_from_world[ref], h, w)[0]
        got = stage["depth"].numpy()
        # stage pixel (u, v) is native pixel ((s u + left) / scale, (s v + top) / scale): where that is
        # an integer the nearest lookup is exact, elsewhere it is the depth of the nearest native pixel
        src_v = (int(key) * np.arange(h) + top) / scale
        src_u = (int(key) * np.arange(w) + left) / scale
        on_grid = (np.abs(src_v - np.rint(src_v)) < 1e-6)[:, None] & (np.abs(src_u - np.rint(src_u)) < 1e-6)[None, :]
        assert on_grid.any()
        exact = on_grid & (oracle > 0)
        assert np.array_equal(oracle[on_grid] > 0, got[on_grid] > 0)
        np.testing.assert_allclose(got[exact], oracle[exact], rtol=2e-5)
        both = (oracle > 0) & (got > 0)
        rel = np.abs(got[both] - oracle[both]) / oracle[both]
        assert both.mean() > 0.5 and np.median(rel) < 2e-3 and np.mean(rel < 0.02) > 0.85


def test_stage_intrinsics_project_a_point(oracle_scene):
    root, scene = oracle_scene
    sample = MVSDataset(root, num_views=2, height=64, width=80, stride=16)[0]
    cam = sample["cam_from_world"][0].double()
    depth = sample["depth"].double()
    v, u = 40, 24  # a lattice pixel of every stage
    assert depth[v, u] > 0
    K = sample["intrinsics"][0].double()
    point_cam = torch.linalg.inv(K) @ torch.tensor([u, v, 1.0], dtype=torch.float64) * depth[v, u]
    point_world = torch.linalg.inv(cam) @ torch.cat([point_cam, torch.ones(1, dtype=torch.float64)])
    for s in (1, 2, 4, 8):
        Ks = sample["stages"][str(s)]["intrinsics"][0].double()
        p = Ks @ (cam @ point_world)[:3]
        np.testing.assert_allclose((p[:2] / p[2]).numpy(), [u / s, v / s], atol=1e-4)
        assert float(sample["stages"][str(s)]["depth"][v // s, u // s]) == pytest.approx(float(depth[v, u]))


def test_colour_jitter_never_touches_geometry(synth_root):
    plain = MVSDataset(synth_root, split="train", num_views=3, stride=16)
    jittered = MVSDataset(synth_root, split="train", num_views=3, stride=16, color_jitter=0.3, seed=4)
    a, b = plain[2], jittered[2]
    for key in ("intrinsics", "cam_from_world", "depth", "mask", "depth_values", "hints"):
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["images"], b["images"])
    assert torch.equal(jittered[2]["images"], b["images"])  # deterministic per (seed, epoch, index)
    jittered.set_epoch(1)
    assert not torch.equal(jittered[2]["images"], b["images"])


def test_random_source_sampling_per_epoch(synth_root):
    ds = MVSDataset(synth_root, split="train", num_views=2, stride=16, source_sampling="random", seed=3)
    pairs = {p.ref: p.sources for p in io.read_pair_file(synth_root / "scene_000" / "pair.txt")}
    draws = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        ids = ds[0]["view_ids"].tolist()
        assert ids[1] in pairs[ids[0]]
        draws.add(ids[1])
        assert ds[0]["view_ids"].tolist() == ids
    assert len(draws) > 1


def test_sfm_hints_are_rasterised_through_resize_and_crop(tmp_path, oracle_scene):
    pytest.importorskip("mvg.hints", reason="the hint core (mvg.hints) is needed for seeds")
    src, _ = oracle_scene
    root = tmp_path / "scene"
    shutil.copytree(src, root)
    uv = np.array([[10.0, 8.0], [11.0, 9.0], [11.4, 8.6], [100.2, 50.9], [150.0, 130.0], [0.0, 0.0], [40.0, 40.0]])
    depth = np.array([5.0, 4.0, 3.0, 6.0, 7.0, 2.0, 9.0], np.float32)
    track = np.array([3, 3, 3, 2, 5, 1, 4])
    error = np.array([0.5, 0.5, 0.5, 0.2, 3.0, 0.1, 0.1], np.float32)
    for vid in range(4):
        io.write_sparse_points(root / "hints" / f"{vid:08d}.npz", uv, depth, track, error)
    ds = MVSDataset(root, num_views=2, height=64, width=80, stride=16, guidance="g", hint_source="sfm", min_track=2, max_reproj_error=1.0)
    hints = ds[0]["hints"][0].numpy()
    expected = np.zeros((64, 80), np.float32)
    # scale 0.5, crop top 3: (10, 8)->(5, 1); (11, 9)->(5.5, 1.5)->(6, 2) and (11.4, 8.6)->(5.7, 1.3)->(6, 1)
    # (100.2, 50.9) -> (50.1, 22.45) -> (50, 22); (150,130): error 3 > 1; (0,0): track 1; (40,40) -> (20, 17)
    expected[1, 5], expected[2, 6], expected[1, 6], expected[22, 50], expected[17, 20] = 5.0, 4.0, 3.0, 6.0, 9.0
    np.testing.assert_array_equal(hints, expected)
    io.write_sparse_points(root / "hints" / "00000000.npz", [[20.0, 20.0], [20.2, 19.9]], [4.0, 2.5], [2, 2], [0.1, 0.1])
    ds = MVSDataset(root, num_views=2, height=128, width=160, stride=16, guidance="g", hint_source="sfm")
    hints = ds[0]["hints"][0].numpy()
    assert hints[20 - 6, 20] == 2.5 and np.count_nonzero(hints) == 1  # nearest kept on a collision


# ----------------------------------------------------------------------------- DTU


def _render_dtu_view(scene, vid, full_hw, image_hw, top, left):
    K_full = scene.intrinsics[vid]
    K_img = K_full.copy()
    K_img[:2] *= 0.5
    K_img[0, 2] -= left
    K_img[1, 2] -= top
    full_depth = synth.raycast(scene.world, K_full, scene.cam_from_world[vid], *full_hw)[0]
    light = synth.Lighting(np.array([0.0, 0.0, 1.0]), 0.4, 0.6, np.ones(3))
    image, img_depth = synth.render_view(scene.world, K_img, scene.cam_from_world[vid], *image_hw, light)
    return K_img, full_depth, image, img_depth


@pytest.fixture(scope="module")
def dtu_train_root(tmp_path_factory):
    """DTU training layout: full-res (72x92) cameras and depth, 32x40 rectified images (crop 2, 3)."""
    root = tmp_path_factory.mktemp("dtu_train")
    scene = synth.generate_scene(8, num_views=3, height=72, width=92)
    oracle = {}
    for vid in range(3):
        io.write_cam_file(root / "Cameras_1" / f"{vid:08d}_cam.txt", scene.cam_from_world[vid], scene.intrinsics[vid], scene.depth_min, scene.depth_max)
    io.write_pair_file(root / "Cameras_1" / "pair.txt", scene.pairs)
    for scan in ("scan3", "scan5"):
        for vid in range(3):
            K_img, full_depth, image, img_depth = _render_dtu_view(scene, vid, (72, 92), (32, 40), 2, 3)
            oracle[vid] = (K_img, img_depth)
            for light in (0, 3):
                io.write_image(root / "Rectified" / f"{scan}_train" / f"rect_{vid + 1:03d}_{light}_r5000.png", image)
            io.write_pfm(root / "Depths_raw" / scan / f"depth_map_{vid:04d}.pfm", full_depth)
            mask = np.where(full_depth > 0, 255, 0).astype(np.uint8)
            mask[:, :20] = 5  # below the > 10 threshold: invalid
            io.write_image(root / "Depths_raw" / scan / f"depth_visual_{vid:04d}.png", mask)
    return root, oracle


def test_dtu_train_layout_shifts_the_principal_point(dtu_train_root):
    root, oracle = dtu_train_root
    ds = MVSDataset(root, scenes=["scan3", "scan5"], dtu_lights=(0, 3), num_views=2, stride=8)
    assert ds.layout == "dtu_train" and len(ds) == 2 * 3 * 2
    sample = ds[1]
    ref = int(sample["view_ids"][0])
    K_img, img_depth = oracle[ref]
    np.testing.assert_allclose(sample["intrinsics"][0].numpy(), K_img, rtol=1e-6)  # cx - 3, cy - 2: shifted, not scaled
    got = sample["depth"].numpy()
    masked_cols = np.arange(40) * 2 + 6 < 20  # image column u <- full column 2u + 6
    assert not got[:, masked_cols].any()  # depth_visual <= 10 is invalid
    both = (got > 0) & (img_depth > 0)
    assert both.sum() > 0.4 * got.size
    np.testing.assert_allclose(got[both], img_depth[both], rtol=2e-5)


def test_dtu_train_split_lists(dtu_train_root):
    root, _ = dtu_train_root
    with pytest.raises(DataError, match="scan17_train") as info:  # val = scan3, scan5, scan17, ...
        MVSDataset(root, split="val", dtu_lights=(0,), num_views=2, stride=8)
    assert "Rectified" in str(info.value.path)
    ds = MVSDataset(root, dtu_lights=(3,), num_views=2, stride=8)  # split None: every scan on disk
    assert {ds.scenes[s.scene].name for s in ds.samples} == {"scan3", "scan5"}
    with pytest.raises(DataError, match="missing image of view 0, light 6"):
        MVSDataset(root, scenes=["scan3"], dtu_lights=(6,), num_views=2, stride=8)


def test_dtu_train_rejects_quarter_resolution_cameras(tmp_path, dtu_train_root):
    src, _ = dtu_train_root
    root = tmp_path / "dtu"
    shutil.copytree(src, root)
    cam = io.read_cam_file(root / "Cameras_1" / "00000000_cam.txt")
    io.write_cam_file(root / "Cameras_1" / "00000000_cam.txt", cam.cam_from_world, np.diag([0.25, 0.25, 1.0]) @ cam.intrinsics, cam.depth_min, cam.depth_max)
    ds = MVSDataset(root, scenes=["scan3"], dtu_lights=(0,), num_views=2, stride=8)
    with pytest.raises(DataError, match="principal point") as info:
        ds[0]
    assert info.value.path.name == "00000000_cam.txt"


def test_dtu_test_layout_with_training_depth(tmp_path):
    scene = synth.generate_scene(9, num_views=3, height=48, width=64)
    test_root, depth_root = tmp_path / "test", tmp_path / "Depths_raw"
    for scan in ("scan1", "scan4"):
        for vid in range(3):
            io.write_image(test_root / scan / "images" / f"{vid:08d}.jpg", scene.images[vid])
            io.write_cam_file(test_root / scan / "cams_1" / f"{vid:08d}_cam.txt", scene.cam_from_world[vid], scene.intrinsics[vid], scene.depth_min, scene.depth_max)
            io.write_pfm(depth_root / scan / f"depth_map_{vid:04d}.pfm", scene.depths[vid])
            io.write_image(depth_root / scan / f"depth_visual_{vid:04d}.png", np.full((48, 64), 255, np.uint8))
        io.write_pair_file(test_root / scan / "pair.txt", scene.pairs)
    ds = MVSDataset(test_root, scenes=["scan4"], num_views=3, stride=16, dtu_depth_root=depth_root)
    sample = ds[0]
    np.testing.assert_array_equal(sample["depth"].numpy(), scene.depths[0])
    with pytest.raises(DataError, match="scan9") as info:  # test = scan1, scan4, scan9, ...
        MVSDataset(test_root, split="test", num_views=3, stride=16)
    assert info.value.path.name == "scan9"


# ----------------------------------------------------------------------------- BlendedMVS


def _blended_scene(root, name, scene, *, bad_range_view=None):
    for vid in range(scene.images.shape[0]):
        io.write_image(root / name / "blended_images" / f"{vid:08d}.jpg", scene.images[vid])
        io.write_image(root / name / "blended_images" / f"{vid:08d}_masked.jpg", scene.images[vid] // 2)
        lo, hi = scene.depth_min, scene.depth_max
        io.write_cam_file(root / name / "cams" / f"{vid:08d}_cam.txt", scene.cam_from_world[vid], scene.intrinsics[vid], lo, hi)
        io.write_pfm(root / name / "rendered_depth_maps" / f"{vid:08d}.pfm", scene.depths[vid])
    if bad_range_view is not None:  # BlendedMVS has a few cams with depth_min <= 0
        path = root / name / "cams" / f"{bad_range_view:08d}_cam.txt"
        lines = path.read_text().splitlines()
        lines[-1] = "0 0.1 192 19.1"
        path.write_text("\n".join(lines) + "\n")
    io.write_pair_file(root / name / "cams" / "pair.txt", scene.pairs)


def test_blendedmvg_layout_and_splits(tmp_path):
    scene = synth.generate_scene(10, num_views=3, height=48, width=64)
    train_a, train_b = "0123456789abcdef01234567", "89abcdef0123456789abcdef"
    val = splits.BLENDED_VAL[0]
    _blended_scene(tmp_path, train_a, scene, bad_range_view=2)
    _blended_scene(tmp_path, val, scene)
    (tmp_path / "BlendedMVG_list.txt").write_text("\n".join([train_a, val, splits.BLENDED_TEST[3], train_b]) + "\n")
    with pytest.raises(DataError, match=train_b):  # listed, not on disk
        MVSDataset(tmp_path, split="train", num_views=3, stride=16)
    (tmp_path / "BlendedMVG_list.txt").write_text("\n".join([train_a, val, splits.BLENDED_TEST[3]]) + "\n")
    ds = MVSDataset(tmp_path, split="train", num_views=3, stride=16)
    assert [s.name for s in ds.scenes] == [train_a]
    assert [s.ref for s in ds.samples] == [0, 1]  # view 2's cam has no valid depth range
    sample = ds[0]
    np.testing.assert_array_equal(sample["depth"].numpy(), scene.depths[0])
    assert float(sample["images"][0].mean()) > 0.8 * scene.images[0].mean() / 255  # not the *_masked image
    assert not ds.fixed_hints
    with pytest.raises(DataError, match=splits.BLENDED_VAL[1]):  # 1 of the 8 val scenes on disk
        MVSDataset(tmp_path, split="val", num_views=3, stride=16)
    val_ds = MVSDataset(tmp_path, split="val", scenes=[val], num_views=3, stride=16)
    assert [s.name for s in val_ds.scenes] == [val] and val_ds.fixed_hints
    with pytest.raises(DataError, match=splits.BLENDED_TEST[0]):
        MVSDataset(tmp_path, split="test", num_views=3, stride=16)


def test_split_lists():
    train, val, test = (splits.dtu_scans(s) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (79, 18, 22)
    assert not (set(train) & set(val) or set(train) & set(test) or set(val) & set(test))
    assert "scan24" in test and "scan3" in val and "scan2" in train
    assert len(set(splits.BLENDED_VAL)) == 8 and len(set(splits.BLENDED_TEST)) == 7
    assert not set(splits.BLENDED_VAL) & set(splits.BLENDED_TEST)
    assert splits.split_scenes([f"s{i}" for i in range(10)]) == {"train": [f"s{i}" for i in range(8)], "val": ["s8"], "test": ["s9"]}
    with pytest.raises(ValueError, match="split"):
        splits.dtu_scans("training")


def test_blended_full_list_fallbacks(tmp_path):
    names = [f"{i:024x}" for i in range(20)]
    (tmp_path / "training_list.txt").write_text("\n".join(names[:12] + list(splits.BLENDED_VAL)) + "\n")
    (tmp_path / "validation_list.txt").write_text("\n".join(splits.BLENDED_TEST) + "\n")
    assert splits.blended_scenes(tmp_path, "train", "blendedmvs") == names[:12]
    (tmp_path / "all_list.txt").write_text("\n".join(names + list(splits.BLENDED_TEST)) + "\n")
    assert splits.blended_scenes(tmp_path, "train", "blendedmvs") == names  # all_list.txt first
    with pytest.raises(DataError, match="no blendedmvg scene list"):
        splits.blended_scenes(tmp_path / "nowhere", "train")


# ----------------------------------------------------------------------------- corrupt and inconsistent scenes


@pytest.fixture
def scene_copy(tmp_path, synth_root):
    root = tmp_path / "scene"
    shutil.copytree(synth_root / "scene_000", root)
    return root


def test_missing_source_view(scene_copy):
    pairs = io.read_pair_file(scene_copy / "pair.txt")
    pairs[0] = io.ViewPair(0, (7, *pairs[0].sources), (1.0, *pairs[0].scores))
    io.write_pair_file(scene_copy / "pair.txt", pairs)
    with pytest.raises(DataError, match="missing cam file of view 7") as info:
        MVSDataset(scene_copy, num_views=2, stride=16)
    assert info.value.path == scene_copy / "cams" / "00000007_cam.txt"
    (scene_copy / "cams" / "00000007_cam.txt").write_bytes((scene_copy / "cams" / "00000001_cam.txt").read_bytes())
    with pytest.raises(DataError, match="missing image of view 7"):
        MVSDataset(scene_copy, num_views=2, stride=16)
    (scene_copy / "images" / "00000007.png").write_bytes((scene_copy / "images" / "00000001.png").read_bytes())
    with pytest.raises(DataError, match="missing depth map of view 7") as info:
        MVSDataset(scene_copy, num_views=2, stride=16)
    assert info.value.path == scene_copy / "depths" / "00000007.pfm"


def test_mismatched_sizes(scene_copy):
    io.write_pfm(scene_copy / "depths" / "00000000.pfm", np.ones((40, 64), np.float32))
    ds = MVSDataset(scene_copy, num_views=2, stride=16)
    with pytest.raises(DataError, match="depth map is 64x40 but image 00000000.png is 64x48") as info:
        ds[0]
    assert info.value.path.name == "00000000.pfm"
    src = ds.samples[0].sources[0]
    io.write_pfm(scene_copy / "depths" / "00000000.pfm", np.ones((48, 64), np.float32))
    io.write_image(scene_copy / "images" / f"{src:08d}.png", np.zeros((48, 48, 3), np.uint8))
    with pytest.raises(DataError, match="image is 48x48, the reference view's is 64x48") as info:
        ds[0]
    assert info.value.path.name == f"{src:08d}.png"


def test_corrupt_files_in_a_scene(scene_copy):
    ds = MVSDataset(scene_copy, num_views=2, stride=16)
    depth = scene_copy / "depths" / "00000000.pfm"
    depth.write_bytes(depth.read_bytes()[:-100])
    with pytest.raises(DataError, match="truncated PFM") as info:
        ds[0]
    assert info.value.path == depth
    cam = scene_copy / "cams" / "00000001_cam.txt"
    cam.write_text(" ".join(cam.read_text().split()[:-4]))  # drop the whole depth line
    with pytest.raises(DataError, match="depth line has 0 numbers") as info:
        MVSDataset(scene_copy, num_views=2, stride=16)
    assert info.value.path == cam


def test_argument_errors(synth_root, tmp_path):
    with pytest.raises(ValueError, match="guidance"):
        MVSDataset(synth_root, split="train", guidance="mv")
    with pytest.raises(ValueError, match="density"):
        MVSDataset(synth_root, split="train", density=1.5)
    with pytest.raises(ValueError, match="height: expected a multiple of stride 32"):
        MVSDataset(synth_root, split="train", height=50, width=64)
    with pytest.raises(ValueError, match="stride"):
        MVSDataset(synth_root, split="train", stride=12)
    with pytest.raises(ValueError, match="hint_source"):
        MVSDataset(synth_root, split="train", guidance="g", hint_source="sfm")  # no hints/ folder
    with pytest.raises(DataError, match="no samples"):
        MVSDataset(synth_root, split="train", num_views=6)  # 4-view scenes
    with pytest.raises(DataError, match="no scene list for split 'train'"):
        MVSDataset(tmp_path, split="train")
    nodepth = tmp_path / "nodepth"
    shutil.copytree(synth_root / "scene_000", nodepth)
    shutil.rmtree(nodepth / "depths")
    with pytest.raises(ValueError, match="needs ground-truth depth"):
        MVSDataset(nodepth, guidance="mvg", num_views=2)
    sample = MVSDataset(nodepth, num_views=2, stride=16)[0]
    assert not sample["mask"].any() and not sample["depth"].any()
    with pytest.raises(IndexError):
        MVSDataset(nodepth, num_views=2, stride=16)[100]


# ----------------------------------------------------------------------------- shared data (no depth)


def test_poses_from_reference_known_answers_and_errors():
    from mvg.data.sample import poses_from_reference

    rng = np.random.default_rng(0)
    rotations = [cv2.Rodrigues(rng.normal(size=3))[0] for _ in range(3)]
    poses = np.stack([np.block([[r, rng.normal(size=(3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]) for r in rotations])
    cam_from_ref, ref_cam_from_world = poses_from_reference(poses)
    assert cam_from_ref.dtype == torch.float32 and ref_cam_from_world.dtype == torch.float64
    np.testing.assert_array_equal(cam_from_ref[0].numpy(), np.eye(4))
    np.testing.assert_array_equal(ref_cam_from_world.numpy(), poses[0])
    # Every view's pose back in the world: the relative pose times the reference's.
    np.testing.assert_allclose(cam_from_ref.double().numpy() @ poses[0], poses, atol=1e-6)
    # A point seen by the reference at depth 2 on its axis, in view 1: from the relative pose alone.
    point = np.linalg.inv(poses[0]) @ np.array([0.0, 0.0, 2.0, 1.0])
    np.testing.assert_allclose(cam_from_ref[1].double().numpy() @ [0.0, 0.0, 2.0, 1.0], poses[1] @ point, atol=1e-6)
    with pytest.raises(ValueError, match=r"cam_from_world: expected \[V, 4, 4\]"):
        poses_from_reference(poses[0])


def test_a_far_world_origin_changes_no_sample(oracle_scene, tmp_path):
    """Georeferenced poses (the world's origin 5e6 units from the cameras, where a float32 step
    is 0.5): the sample's poses, relative to its reference camera, are those of the same scene
    near the origin, and its reference pose keeps the far one in float64."""
    root, scene = oracle_scene
    offset = (4.5e5, 5.0e6, 100.0)
    far_root = tmp_path / "far"
    shutil.copytree(root, far_root)
    for view in range(len(scene.cam_from_world)):
        path = far_root / "cams" / f"{view:08d}_cam.txt"
        cam = io.read_cam_file(path)
        io.write_cam_file(path, moved_world(cam.cam_from_world, offset), cam.intrinsics, cam.depth_min, cam.depth_max)
    assert np.abs(moved_world(scene.cam_from_world, offset).astype(np.float32) - moved_world(scene.cam_from_world, offset)).max() > 0.05
    near, far = (MVSDataset(r, num_views=3, guidance="fmvg", density=0.05)[1] for r in (root, far_root))
    # To a float32 step (measured 2.4e-7; cam files keep every float64 digit), not float32's 0.5 at 5e6.
    np.testing.assert_allclose(far["cam_from_world"].numpy(), near["cam_from_world"].numpy(), rtol=0, atol=1e-6)
    assert (far["hints"] > 0).sum() > 100 and torch.equal(far["hints"] > 0, near["hints"] > 0)
    np.testing.assert_allclose(far["hints"].numpy(), near["hints"].numpy(), rtol=1e-6)
    far_pose = io.read_cam_file(far_root / "cams" / f"{int(far['view_ids'][0]):08d}_cam.txt").cam_from_world
    np.testing.assert_array_equal(far["ref_cam_from_world"].numpy(), far_pose)


def test_shared_dtu_and_middlebury_scenes(shared_data):
    dtu = MVSDataset(shared_data("dtu-scan24-subset"), num_views=3, height=96, width=128)
    assert len(dtu) == 13 and dtu.scenes[0].image_path(6).name == "000015.png"  # via view_index.txt
    sample = dtu[6]
    # 1600x1200 -> scale 0.08 -> 128x96: the principal point scales (no crop)
    np.testing.assert_allclose(sample["intrinsics"][0, 0, 2].item(), 823.206177 * 0.08, rtol=1e-5)
    assert (float(sample["depth_min"]), float(sample["depth_max"])) == pytest.approx((425.0, 902.5))
    # the object mask (white object) projects inside the image: the sphere centre is in front of the camera
    mask = cv2.imread(str(shared_data("dtu-scan24-subset") / "mask" / "015.png"), cv2.IMREAD_GRAYSCALE)
    assert mask is not None and sample["images"].shape == (3, 3, 96, 128)
    centre = np.array([-28.5, -13.2, 641.5, 1.0])
    p = sample["intrinsics"][0].double().numpy() @ (sample["ref_cam_from_world"].numpy() @ centre)[:3]
    u, v = p[0] / p[2], p[1] / p[2]
    assert mask[int(round(v / 0.08)), int(round(u / 0.08))] > 127
    temple = MVSDataset(shared_data("middlebury-mview-templeRing"), num_views=2)
    s = temple[0]
    assert s["images"].shape == (2, 3, 480, 640) and s["scene"] == "middlebury-mview-templeRing"
