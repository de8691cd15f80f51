"""mvg.hints.points_to_hints: world points as hint maps, against an independent numpy z-buffer
and on a generated scene whose depth is known."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvg import hints as H
from mvg.geometry import depth_to_points


def _reference(points: np.ndarray, k: np.ndarray, cam_from_world: np.ndarray, height: int, width: int) -> np.ndarray:
    """One camera's map, written pixel by pixel in plain numpy (sums in the core's order)."""
    r, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    out = np.zeros((height, width), np.float32)
    for p in points:
        if not np.isfinite(p).all():
            continue
        x = [r[i, 0] * p[0] + r[i, 1] * p[1] + r[i, 2] * p[2] + t[i] for i in range(3)]
        if not x[2] > 0:
            continue
        u = (k[0, 0] * x[0] + k[0, 1] * x[1] + k[0, 2] * x[2]) / x[2]
        v = (k[1, 0] * x[0] + k[1, 1] * x[1] + k[1, 2] * x[2]) / x[2]
        col, row = int(np.round(u)), int(np.round(v))  # half to even, as the core
        if 0 <= row < height and 0 <= col < width:
            d = np.float32(x[2])
            if out[row, col] == 0 or d < out[row, col]:
                out[row, col] = d
    return out


def _rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    c, s = np.cos(angle), np.sin(angle)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return c * np.eye(3) + s * cross + (1 - c) * np.outer(axis, axis)


def test_matches_a_numpy_z_buffer_in_every_view() -> None:
    rng = np.random.default_rng(7)
    height, width, views = 24, 32, 3
    points = rng.uniform([-1.5, -1.0, 1.0], [1.5, 1.0, 4.0], size=(400, 3))
    points[::37] = np.nan  # missing returns
    points[5] = [0.0, 0.0, -3.0]  # behind every camera
    k = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
    poses = np.tile(np.eye(4), (views, 1, 1))
    for v in range(1, views):
        poses[v, :3, :3] = _rotation(rng, 0.1 * v)
        poses[v, :3, 3] = rng.normal(scale=0.2, size=3)
    got = H.points_to_hints(points, np.tile(k, (views, 1, 1)), poses, (height, width), num_threads=2)
    assert got.shape == (views, height, width) and got.dtype == np.float32
    for v in range(views):
        np.testing.assert_array_equal(got[v], _reference(points, k, poses[v], height, width))
    # Several points share pixels in every view: the z-buffer mattered.
    assert all((got[v] > 0).sum() < np.isfinite(points).all(axis=1).sum() for v in range(views))


def test_a_depth_map_back_projected_comes_back_in_its_view_and_in_the_others() -> None:
    from mvg.data.synth import generate_scene

    scene = generate_scene(5, num_views=3, height=48, width=64)
    depth = torch.from_numpy(scene.depths[:1]).double()
    world = depth_to_points(depth, torch.from_numpy(scene.intrinsics[:1]).double(), torch.from_numpy(scene.cam_from_world[:1]).double())
    valid = depth[0] > 0
    points = world[0][valid].double().numpy()
    maps = H.points_to_hints(points, scene.intrinsics, scene.cam_from_world, (48, 64))
    # Its own view: every valid pixel, at its depth.
    np.testing.assert_array_equal(maps[0] > 0, valid.numpy())
    np.testing.assert_allclose(maps[0][valid.numpy()], scene.depths[0][valid.numpy()], rtol=1e-5)
    # The other views: where a point lands it lies on the surface that view sees (or behind it,
    # when hidden from it), half a pixel from the pixel centre at most, so its depth agrees
    # with the view's own up to the surface's slope across that half pixel.
    for v in (1, 2):
        hit = (maps[v] > 0) & (scene.depths[v] > 0)
        rel = (maps[v][hit] - scene.depths[v][hit]) / scene.depths[v][hit]
        assert hit.sum() > 0.3 * valid.sum()
        assert np.median(np.abs(rel)) < 0.005 and np.mean(np.abs(rel) < 0.05) > 0.95, f"view {v}"


def test_shapes_kinds_and_errors() -> None:
    k, e = np.array([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]]), np.eye(4)
    points = torch.tensor([[0.2, 0.0, 2.0], [0.3, 0.0, 3.0]])
    one = H.points_to_hints(points, k, e, (6, 8))
    assert isinstance(one, torch.Tensor) and one.shape == (6, 8) and float(one[3, 5]) == 2.0
    batched = H.points_to_hints(np.stack([points.numpy(), points.numpy() * 2]), np.tile(k, (2, 1, 1, 1)), np.tile(e, (2, 1, 1, 1)), (6, 8))
    assert batched.shape == (2, 1, 6, 8) and batched[1, 0, 3, 5] == 4.0
    for args, words in (
        ((points[:, :2], k, e, (6, 8)), r"points: expected \[N, 3\] or \[B, N, 3\]"),
        ((points, k[None, None], e[None, None], (6, 8)), r"intrinsics: expected pixel intrinsics \[3, 3\] or \[V, 3, 3\]"),
        ((points, np.zeros((0, 3, 3)), np.zeros((0, 4, 4)), (6, 8)), r"intrinsics: expected .* got shape \[0, 3, 3\]"),
        ((points, k, e[:3], (6, 8)), r"cam_from_world: expected world-to-camera poses of shape \[4, 4\], got \[3, 4\]"),
        ((points, k, e, (0, 8)), "size: expected"),
        ((points, k, e, 8), r"size: expected \(height, width\)"),
        ((points, k, e, (10**6, 10**6)), "size: image of 1000000 x 1000000 pixels is too large"),
        ((points, np.where(k > 5, np.inf, k), e, (6, 8)), "intrinsics .*NaN or inf"),
        ((points, k, e * 2, (6, 8)), "cam_from_world .*rigid"),
    ):  # fmt: skip
        with pytest.raises(ValueError, match=words):
            H.points_to_hints(*args)
