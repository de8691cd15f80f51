"""mvg.data.synth: exact ray-cast depth, multi-view consistency, determinism, textures, layout, CLI."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mvg.data import io, synth


def _inside(prim: synth.Primitive, points: np.ndarray) -> np.ndarray:
    """Whether world points [3,N] are strictly inside a closed primitive (independent of the renderer)."""
    local = prim.rotation.T @ (points - prim.center[:, None])
    if prim.kind == "sphere":
        return np.linalg.norm(local, axis=0) < prim.size[0] * (1 - 1e-5)
    if prim.kind == "box":
        return np.all(np.abs(local) < prim.size[:, None] * (1 - 1e-5), axis=0)
    if prim.kind == "cylinder":
        return (np.hypot(local[0], local[1]) < prim.size[0] * (1 - 1e-5)) & (np.abs(local[2]) < prim.size[2] * (1 - 1e-5))
    return np.zeros(points.shape[1], bool)


def _on_surface(prim: synth.Primitive, points: np.ndarray, tol: float) -> np.ndarray:
    local = prim.rotation.T @ (points - prim.center[:, None])
    if prim.kind == "sphere":
        return np.abs(np.linalg.norm(local, axis=0) - prim.size[0]) < tol
    if prim.kind == "box":
        excess = np.abs(local) - prim.size[:, None]
        return (np.abs(excess.max(axis=0)) < tol) & np.all(excess < tol, axis=0)
    if prim.kind == "cylinder":
        rho_excess = np.hypot(local[0], local[1]) - prim.size[0]
        z_excess = np.abs(local[2]) - prim.size[2]
        side = (np.abs(rho_excess) < tol) & (z_excess < tol)
        cap = (np.abs(z_excess) < tol) & (rho_excess < tol)
        return side | cap
    return (np.abs(local[2]) < tol) & (np.abs(local[0]) <= prim.size[0] + tol) & (np.abs(local[1]) <= prim.size[1] + tol)


def _world_points(depth, intrinsics, cam_from_world, rows, cols):
    rays = np.linalg.inv(intrinsics) @ np.stack([cols, rows, np.ones_like(cols)]).astype(np.float64)
    cam = rays * depth[rows, cols]
    return cam_from_world[:3, :3].T @ (cam - cam_from_world[:3, 3:4])


@pytest.fixture(scope="module")
def scene():
    return synth.generate_scene(11, num_views=4, height=96, width=120)


def test_depth_is_the_first_surface_along_each_ray(scene):
    """Every hit lies on its primitive's surface, nothing closed lies in front of it, and sky rays miss."""
    world, K, cams = scene.world, scene.intrinsics[0], scene.cam_from_world[0]
    depth, index, centre, dirs = synth.raycast(world, K, cams, 96, 120)
    np.testing.assert_array_equal(depth, scene.depths[0])
    rows, cols = np.nonzero(depth > 0)
    points = _world_points(depth, K, cams, rows, cols)
    hit_index = index[rows, cols]
    for k, prim in enumerate(world.primitives):
        sel = hit_index == k
        if sel.any():
            assert _on_surface(prim, points[:, sel], tol=2e-3).all(), prim.kind
    # the segment camera -> hit (and a sky ray up to 40 m) is outside every closed primitive
    ray_dirs = dirs.reshape(3, -1)
    t_end = np.where(depth > 0, depth, 40.0).reshape(-1)
    for fraction in np.linspace(0.02, 0.995, 40):
        samples = centre[:, None] + ray_dirs * (t_end * fraction)
        for prim in world.primitives:
            assert not _inside(prim, samples).any(), prim.kind
    # planes: a crossing before the hit must be outside the rectangle
    for prim in (p for p in world.primitives if p.kind == "plane"):
        o = prim.rotation.T @ (centre - prim.center)
        d = prim.rotation.T @ ray_dirs
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cross = -o[2] / d[2]
        before = (t_cross > 1e-3) & (t_cross < t_end * (1 - 1e-4))
        x, y = o[0] + t_cross * d[0], o[1] + t_cross * d[1]
        assert not np.any(before & (np.abs(x) < prim.size[0] - 1e-4) & (np.abs(y) < prim.size[1] - 1e-4))


def test_sphere_depth_known_answer():
    texture = np.full((8, 8, 3), 0.5, np.float32)
    sphere = synth.Primitive("sphere", np.zeros(3), np.eye(3), np.array([1.0, 1.0, 1.0]), 0, 0.01, np.zeros(2))
    world = synth.SynthWorld([sphere], [texture])
    cam = synth.look_at(np.array([0.0, -5.0, 0.0]), np.zeros(3))
    K = np.array([[100.0, 0, 20.0], [0, 100.0, 15.0], [0, 0, 1]])
    depth, index, _, _ = synth.raycast(world, K, cam, 31, 41)
    assert depth[15, 20] == pytest.approx(4.0, abs=1e-5)
    # silhouette: the tangent cone has half-angle asin(1/5); a pixel hits iff its ray angle is inside it
    v, u = np.mgrid[0:31, 0:41]
    angle = np.arctan(np.hypot(u - 20.0, v - 15.0) / 100.0)
    limit = math.asin(1 / 5)
    np.testing.assert_array_equal(depth[angle < limit - 1e-3] > 0, True)
    np.testing.assert_array_equal(depth[angle > limit + 1e-3], 0.0)
    assert set(np.unique(index)) <= {-1, 0}


def _reproject(scene, i, j):
    rows, cols = np.nonzero(scene.depths[i] > 0)
    world = _world_points(scene.depths[i], scene.intrinsics[i], scene.cam_from_world[i], rows, cols)
    cam_j = scene.cam_from_world[j][:3, :3] @ world + scene.cam_from_world[j][:3, 3:4]
    pix = scene.intrinsics[j] @ cam_j
    return pix[0] / pix[2], pix[1] / pix[2], cam_j[2]


@pytest.mark.parametrize(("i", "j"), [(0, 1), (0, 3), (2, 1)])
def test_reprojected_depth_agrees_between_views(scene, i, j):
    """Depth of view i reprojected into view j agrees with view j's depth wherever visible."""
    _, height, width = scene.depths.shape
    u, v, z = _reproject(scene, i, j)
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    inside = (z > 0) & (ui >= 0) & (ui < width) & (vi >= 0) & (vi < height)
    d_j = scene.depths[j][vi[inside], ui[inside]]
    signed = (z[inside] - d_j) / np.maximum(d_j, 1e-9)
    visible = (d_j > 0) & (signed < 0.01)  # not hidden behind a nearer surface of view j
    rel = np.abs(signed[visible])
    assert visible.sum() > 0.5 * inside.sum()
    assert np.median(rel) < 2e-3 and np.mean(rel < 0.01) > 0.9  # nearest-pixel lookup on slanted surfaces
    assert np.mean(signed[d_j > 0] > 0.05) > 0.001  # there are occlusions


@pytest.mark.parametrize(("i", "j"), [(0, 1), (2, 1)])
def test_reprojected_points_are_never_in_front_of_the_other_views_surface(scene, i, j):
    """Exactly, at the sub-pixel position: a point of view i is either on view j's surface
    (visible) or behind it (occluded); it is never in free space in front of it."""
    _, height, width = scene.depths.shape
    u, v, z = _reproject(scene, i, j)
    inside = np.flatnonzero((z > 0) & (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1))
    pick = np.random.default_rng(0).choice(inside, size=300, replace=False)
    K = scene.intrinsics[j]
    exact = []
    for k in pick:  # a 1x1 image whose only pixel centre is (u, v)
        K_shift = K.copy()
        K_shift[0, 2] -= u[k]
        K_shift[1, 2] -= v[k]
        exact.append(synth.raycast(scene.world, K_shift, scene.cam_from_world[j], 1, 1)[0][0, 0])
    exact = np.array(exact, np.float64)
    assert np.all(exact > 0)  # the point itself is a surface, so the ray hits something
    signed = (z[pick] - exact) / exact
    assert signed.min() > -1e-5
    assert np.mean(np.abs(signed) < 1e-5) > 0.6


def test_deterministic_per_seed():
    a = synth.generate_scene(3, num_views=2, height=32, width=40)
    b = synth.generate_scene(3, num_views=2, height=32, width=40)
    c = synth.generate_scene(4, num_views=2, height=32, width=40)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.depths, b.depths)
    np.testing.assert_array_equal(a.cam_from_world, b.cam_from_world)
    assert a.pairs == b.pairs
    assert not np.array_equal(a.depths, c.depths)


def test_textures_are_rich_and_lighting_varies(scene):
    grey = scene.images[0].astype(np.float32).mean(axis=2)
    import cv2

    mean = cv2.blur(grey, (7, 7))
    local_std = np.sqrt(np.maximum(cv2.blur(grey * grey, (7, 7)) - mean * mean, 0))
    surface = scene.depths[0] > 0
    assert np.median(local_std[surface]) > 6.0  # grey levels: texture everywhere, not flat colours
    for texture in scene.world.textures:
        assert texture.std(axis=(0, 1)).max() > 0.04
    # the same surface points have different intensities in different views (lighting per view)
    ratios = []
    for j in range(1, scene.images.shape[0]):
        rows, cols = np.nonzero(scene.depths[0] > 0)
        world = _world_points(scene.depths[0], scene.intrinsics[0], scene.cam_from_world[0], rows, cols)
        cam_j = scene.cam_from_world[j][:3, :3] @ world + scene.cam_from_world[j][:3, 3:4]
        pix = scene.intrinsics[j] @ cam_j
        ui, vi = np.rint(pix[0] / pix[2]).astype(int), np.rint(pix[1] / pix[2]).astype(int)
        ok = (ui >= 0) & (ui < 120) & (vi >= 0) & (vi < 96)
        d_j = scene.depths[j][vi[ok], ui[ok]]
        vis = np.abs(cam_j[2, ok] - d_j) < 1e-3 * d_j
        a = scene.images[0][rows[ok][vis], cols[ok][vis]].astype(float).sum(axis=1)
        b = scene.images[j][vi[ok][vis], ui[ok][vis]].astype(float).sum(axis=1)
        ratios.append(np.median(b / np.maximum(a, 1)))
    assert max(abs(r - 1) for r in ratios) > 0.02


def test_view_selection_prefers_five_degrees():
    texture = np.full((8, 8, 3), 0.5, np.float32)
    world = synth.SynthWorld([synth.Primitive("sphere", np.zeros(3), np.eye(3), np.full(3, 0.05), 0, 0.01, np.zeros(2))], [texture])
    K = np.array([[2000.0, 0, 31.5], [0, 2000.0, 31.5], [0, 0, 1]])
    cams = [synth.look_at(10 * np.array([math.sin(a), -math.cos(a), 0.0]), np.zeros(3)) for a in np.radians([0.0, 5.0, 30.0])]
    depths = np.stack([synth.raycast(world, K, c, 64, 64)[0] for c in cams])
    scores = synth.view_selection_scores(depths, np.stack([K] * 3), np.stack(cams), num_points=500)
    valid = min(500, int((depths[0] > 0).sum()))
    assert scores[0, 1] == pytest.approx(valid, rel=0.02)  # 5 degrees: full weight per point
    assert scores[0, 2] == pytest.approx(valid * math.exp(-(25**2) / 200), rel=0.1)  # 30 degrees, sigma 10
    assert np.all(np.diag(scores) == 0)


def test_write_dataset_layout_and_lists(tmp_path):
    folders = synth.write_synth_dataset(tmp_path, num_scenes=3, num_views=3, height=32, width=40, seed=5)
    assert [f.name for f in folders] == ["scene_000", "scene_001", "scene_002"]
    lists = {s: io.read_scene_list(tmp_path / f"{s}.txt") for s in ("train", "val", "test")}
    assert lists == {"train": ["scene_000"], "val": ["scene_001"], "test": ["scene_002"]}
    scene = synth.generate_scene([5, 1], num_views=3, height=32, width=40)
    root = tmp_path / "scene_001"
    for v in range(3):
        cam = io.read_cam_file(root / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_allclose(cam.cam_from_world, scene.cam_from_world[v], atol=1e-10)
        np.testing.assert_allclose(cam.intrinsics, scene.intrinsics[v], rtol=1e-11)
        assert (cam.depth_min, cam.depth_max) == pytest.approx((scene.depth_min, scene.depth_max))
        np.testing.assert_array_equal(io.read_pfm(root / "depths" / f"{v:08d}.pfm"), scene.depths[v])
        np.testing.assert_array_equal(io.read_image(root / "images" / f"{v:08d}.png"), scene.images[v])
    pairs = io.read_pair_file(root / "pair.txt")
    assert [p.ref for p in pairs] == [0, 1, 2] and all(sorted(p.sources) == sorted({0, 1, 2} - {p.ref}) for p in pairs)
    valid = scene.depths[scene.depths > 0]
    assert scene.depth_min <= valid.min() and valid.max() <= scene.depth_max
    assert 1.0 < valid.min() and valid.max() < 15.0  # metres


def test_cli_synth(tmp_path, capsys):
    from mvg.cli import main

    assert main(["synth", "--out", str(tmp_path / "d"), "--scenes", "2", "--views", "2", "--height", "16", "--width", "24", "--seed", "1"]) == 0
    assert "2 scene(s)" in capsys.readouterr().out
    assert io.read_scene_list(tmp_path / "d" / "train.txt") == ["scene_000"]
    assert io.read_scene_list(tmp_path / "d" / "test.txt") == ["scene_001"]
    assert not (tmp_path / "d" / "val.txt").exists()
    assert io.read_image(tmp_path / "d" / "scene_001" / "images" / "00000001.png").shape == (16, 24, 3)
    with pytest.raises(SystemExit):
        main(["synth", "--out", str(tmp_path / "e"), "--views", "0"])


def test_bad_arguments():
    with pytest.raises(ValueError, match="num_views"):
        synth.generate_scene(0, num_views=1)
    with pytest.raises(ValueError, match="height"):
        synth.generate_scene(0, height=4)
    with pytest.raises(ValueError, match="camera_path"):
        synth.generate_scene(0, camera_path="orbit")
    with pytest.raises(ValueError, match="num_scenes"):
        synth.write_synth_dataset("unused", num_scenes=0)
