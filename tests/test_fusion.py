"""Geometric-consistency fusion on analytic scenes with known geometry, and PLY files."""

from __future__ import annotations

import numpy as np
import pytest

from mvg.fusion import (
    FusionConfig,
    ViewDepth,
    check_geometric_consistency,
    fuse_depth_maps,
    fuse_view,
    prune_points,
    read_ply,
    write_ply,
)
from mvg.pointcloud import accuracy_completeness

H, W = 48, 64
K = np.array([[60.0, 0, (W - 1) / 2], [0, 60.0, (H - 1) / 2], [0, 0, 1]])
SPHERE_RADIUS = 1.0
BACK_PLANE_Z = 1.5  # world plane z = 1.5 behind the unit sphere at the origin


def look_at(centre: np.ndarray) -> np.ndarray:
    """cam_from_world of a camera at ``centre`` looking at the origin (world y = image down)."""
    forward = -centre / np.linalg.norm(centre)
    right = np.cross([0.0, 1.0, 0.0], forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rot = np.stack([right, down, forward])
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ centre
    return out


def render_depth(cam_from_world: np.ndarray) -> np.ndarray:
    """Ray-cast depth (camera z) of the unit sphere in front of the plane z = 1.5."""
    rot, trans = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -rot.T @ trans
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1: t is the depth
    d = rays_cam @ rot  # world directions (R^T r)
    b = d @ centre
    a = (d * d).sum(-1)
    disc = b**2 - a * (centre @ centre - SPHERE_RADIUS**2)
    t_sphere = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    t_plane = np.where(d[..., 2] > 1e-9, (BACK_PLANE_Z - centre[2]) / np.where(d[..., 2] > 1e-9, d[..., 2], 1), np.inf)
    depth = np.minimum(t_sphere, t_plane)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def surface_distance(points: np.ndarray) -> np.ndarray:
    return np.minimum(np.abs(np.linalg.norm(points, axis=1) - SPHERE_RADIUS), np.abs(points[:, 2] - BACK_PLANE_Z))


def make_scene(num_views: int = 5, noise: float = 0.0, outliers: float = 0.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    angles = np.deg2rad(np.linspace(-16, 16, num_views))
    views, clean = {}, {}
    for i, a in enumerate(angles):
        e = look_at(np.array([4.0 * np.sin(a), -0.3, -4.0 * np.cos(a)]))
        depth = render_depth(e)
        clean[i] = ViewDepth(depth, K, e)
        noisy = depth * (1 + rng.normal(0, noise, depth.shape)).astype(np.float32)
        bad = rng.random(depth.shape) < outliers
        noisy[bad] = rng.uniform(2.0, 6.0, int(bad.sum()))
        image = np.full((H, W, 3), 40 * i, np.uint8)
        views[i] = ViewDepth(noisy, K, e, confidence=np.ones_like(depth), image=image)
    pairs = {i: [j for j in sorted(views, key=lambda j: abs(j - i)) if j != i] for i in views}
    return views, clean, pairs


def _gt_cloud(clean: dict[int, ViewDepth]) -> np.ndarray:
    import torch

    from mvg.geometry import depth_to_points

    pts = []
    for view in clean.values():
        p = depth_to_points(
            torch.from_numpy(view.depth.astype(np.float64))[None],
            torch.from_numpy(view.intrinsics)[None],
            torch.from_numpy(view.cam_from_world)[None],
        )[0].numpy()
        pts.append(p[view.depth > 0])
    return np.concatenate(pts)


def test_render_is_consistent_with_the_analytic_surface():
    _, clean, _ = make_scene()
    cloud = _gt_cloud(clean)
    assert surface_distance(cloud).max() < 1e-5


def test_exact_depths_fuse_onto_the_surface():
    views, clean, pairs = make_scene()
    cloud = fuse_depth_maps(views, pairs, FusionConfig(min_consistent_views=3), progress=False)
    # most pixels of the central view are seen by >= 3 of its 4 neighbours (the others are
    # occluded by the sphere or out of view in two of them)
    assert (cloud.view_ids == 2).sum() > 0.6 * H * W
    err = surface_distance(cloud.points.astype(np.float64))
    assert np.median(err) < 1e-4
    # bilinear sampling of the curved sphere's source depth averages in a little error; every
    # kept depth is within the 1 % relative test of views that are exact
    assert np.quantile(err, 0.99) < 5e-3 and err.max() < 0.01 * 5.5
    assert cloud.colors.dtype == np.uint8 and cloud.colors.shape == cloud.points.shape
    np.testing.assert_array_equal(cloud.colors[cloud.view_ids == 1], 40)


def test_noisy_depths_fusion_removes_outliers_and_recovers_geometry():
    views, clean, pairs = make_scene(noise=0.002, outliers=0.05, seed=3)
    raw = _gt_cloud({i: ViewDepth(v.depth, K, v.cam_from_world) for i, v in views.items()})
    raw_err = surface_distance(raw)
    cloud = fuse_depth_maps(views, pairs, FusionConfig(min_consistent_views=2), progress=False)
    err = surface_distance(cloud.points.astype(np.float64))
    assert len(cloud) > 0.6 * len(views) * H * W
    assert np.mean(raw_err > 0.1) > 0.03  # the outliers are there before fusion ...
    assert np.mean(err > 0.05) < 0.002  # ... and gone after it
    assert err.mean() < 0.5 * raw_err[raw_err < 0.05].mean()  # averaging reduces the noise
    m = accuracy_completeness(cloud.points, _gt_cloud(clean), max_distance=1.0, threshold=0.05)
    # the scene's edges are seen by one or two views only: they cannot be fused (recall < 1)
    assert m.accuracy < 0.01 and m.precision > 0.99 and m.recall > 0.75


def test_consistency_check_accepts_exact_and_rejects_scaled_depth():
    views, clean, _ = make_scene()
    ref, src = clean[2], clean[3]
    consistent, reprojected = check_geometric_consistency(ref, src)
    assert consistent.mean() > 0.75
    rel = np.abs(reprojected[consistent] / ref.depth[consistent] - 1)
    assert np.median(rel) < 1e-5 and rel.max() < 0.01  # exact on the plane, bilinear error on the sphere
    assert (reprojected[~consistent] == 0).all()
    scaled = ViewDepth(src.depth * 1.02, K, src.cam_from_world)
    consistent_scaled, _ = check_geometric_consistency(ref, scaled)
    assert consistent_scaled.mean() < 0.02
    # a looser relative threshold lets the 2 % error through where the reprojection is close
    loose, _ = check_geometric_consistency(ref, scaled, max_reproj_error=50, max_rel_depth_error=0.05)
    assert loose.mean() > 0.75


def test_fused_depth_is_the_mean_of_consistent_views():
    # sources at the reference pose: reprojection is the identity, so the arithmetic is exact
    e = np.eye(4)
    depth = np.full((H, W), 5.0, np.float32)
    ref = ViewDepth(depth, K, e)
    sources = [ViewDepth(depth * 1.006, K, e), ViewDepth(depth * 1.003, K, e), ViewDepth(depth * 1.05, K, e)]
    keep, fused, count = fuse_view(ref, sources, FusionConfig(min_consistent_views=2))
    assert keep.all() and (count == 2).all()  # the 5 % source is not consistent
    np.testing.assert_allclose(fused, 5.0 * (1 + 1.006 + 1.003) / 3, rtol=1e-6)
    keep3, _, _ = fuse_view(ref, sources, FusionConfig(min_consistent_views=3))
    assert not keep3.any()


def test_confidence_threshold_masks_pixels():
    e = np.eye(4)
    depth = np.full((H, W), 5.0, np.float32)
    conf = np.full((H, W), 0.9, np.float32)
    conf[:, : W // 2] = 0.5
    ref = ViewDepth(depth, K, e, confidence=conf)
    keep, _, _ = fuse_view(ref, [ViewDepth(depth, K, e)], FusionConfig(min_consistent_views=1))
    assert not keep[:, : W // 2].any() and keep[:, W // 2 :].all()
    keep_low, _, _ = fuse_view(ref, [ViewDepth(depth, K, e)], FusionConfig(min_consistent_views=1, min_confidence=0.4))
    assert keep_low.all()


def test_prune_drops_earlier_duplicates():
    pts = np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 0, 0], [5.05, 0, 0], [5.1, 0, 0]])
    assert prune_points(pts, 0.2).tolist() == [False, True, False, False, True]
    for bad, words in (((pts, -1.0), "radius: expected a finite distance > 0, got -1.0"),
                       ((pts, float("nan")), "radius: expected"),
                       ((pts[:, :2], 0.2), r"points: expected \[N, 3\] points, got shape \[5, 2\]"),
                       ((pts * np.nan, 0.2), "points: contains non-finite coordinates")):  # fmt: skip
        with pytest.raises(ValueError, match=words):
            prune_points(*bad)


def test_fusion_config_is_checked():
    with pytest.raises(ValueError, match="max_reproj_error"):
        FusionConfig(max_reproj_error=0)
    with pytest.raises(ValueError, match="min_confidence"):
        FusionConfig(min_confidence=1.5)
    with pytest.raises(ValueError, match="intrinsics"):
        ViewDepth(np.ones((4, 4)), np.eye(4), np.eye(4))


def test_ply_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)).astype(np.float32)
    colors = rng.integers(0, 256, (100, 3), dtype=np.uint8)
    path = tmp_path / "out" / "cloud.ply"
    write_ply(path, pts, colors)
    back, back_colors = read_ply(path)
    np.testing.assert_allclose(back, pts, rtol=1e-6)
    np.testing.assert_array_equal(back_colors, colors)
    assert sorted(p.name for p in path.parent.iterdir()) == ["cloud.ply"]
    with pytest.raises(ValueError, match="colors"):
        write_ply(path, pts, colors.astype(np.float32))


def test_ply_keeps_georeferenced_coordinates_to_the_bit(tmp_path):
    """Points 5e6 units from the origin (UTM northings), where a float32 step is 0.5: written as
    doubles, read back exactly, and readable by trimesh as the same vertices."""
    import trimesh

    rng = np.random.default_rng(1)
    pts = np.array([4.5e5, 5.0e6, 100.0]) + rng.normal(size=(50, 3))
    colors = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    path = tmp_path / "far.ply"
    write_ply(path, pts, colors)
    assert b"property double x\nproperty double y\nproperty double z\nproperty uchar red" in path.read_bytes()[:200]
    back, back_colors = read_ply(path)
    np.testing.assert_array_equal(back, pts)
    np.testing.assert_array_equal(back_colors, colors)
    np.testing.assert_array_equal(np.asarray(trimesh.load(path, process=False).vertices), pts)
    write_ply(path, pts)
    assert read_ply(path)[1] is None and np.array_equal(read_ply(path)[0], pts)


@pytest.mark.parametrize("with_colors", [False, True])
def test_an_empty_cloud_round_trips(tmp_path, with_colors):
    """A fusion that keeps no point (e.g. an untrained network) still writes a valid PLY."""
    path = tmp_path / "empty.ply"
    write_ply(path, np.zeros((0, 3)), np.zeros((0, 3), np.uint8) if with_colors else None)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\n")
    points, colors = read_ply(path)
    assert points.shape == (0, 3) and colors is None
