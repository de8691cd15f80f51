"""The plane-sweep warp against projections computed by hand (numpy), and intrinsics scaling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvg.geometry import scale_intrinsics, warp_to_reference


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rotation matrix ``Rz Ry Rx`` (radians)."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def rigid(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = trans
    return out


def bilinear_zeros(image: np.ndarray, x: float, y: float) -> np.ndarray:
    """Bilinear sample of ``image [C, H, W]`` at pixel ``(x, y)``; taps outside the image are zero."""
    channels, height, width = image.shape
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(channels)
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= xx < width and 0 <= yy < height:
                out += wx * wy * image[:, yy, xx]
    return out


def warp_by_hand(
    src: np.ndarray,
    src_k: np.ndarray,
    src_cam_from_world: np.ndarray,
    ref_k: np.ndarray,
    ref_cam_from_world: np.ndarray,
    depths: np.ndarray,
    ref_size: tuple[int, int],
) -> np.ndarray:
    """Independent per-pixel reference: back-project, transform through the world, project, sample."""
    height, width = ref_size
    out = np.zeros((src.shape[0], len(depths), height, width))
    ref_world_from_cam = np.linalg.inv(ref_cam_from_world)
    for d, depth in enumerate(depths):
        for v in range(height):
            for u in range(width):
                point_ref = depth * np.linalg.solve(ref_k, np.array([u, v, 1.0]))
                point_world = ref_world_from_cam[:3, :3] @ point_ref + ref_world_from_cam[:3, 3]
                point_src = src_cam_from_world[:3, :3] @ point_world + src_cam_from_world[:3, 3]
                if point_src[2] <= 1e-6:
                    continue
                pix = src_k @ point_src
                out[:, d, v, u] = bilinear_zeros(src, pix[0] / pix[2], pix[1] / pix[2])
    return out


def as_batch(*arrays: np.ndarray) -> list[torch.Tensor]:
    return [torch.from_numpy(np.asarray(a, dtype=np.float64))[None] for a in arrays]


def test_identity_pose_reproduces_the_input() -> None:
    gen = torch.Generator().manual_seed(0)
    features = torch.rand(2, 3, 6, 7, generator=gen, dtype=torch.float64)
    k = torch.tensor([[9.0, 0, 3.2], [0, 8.0, 2.7], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    pose = torch.from_numpy(rigid(rotation(0.1, -0.2, 0.3), np.array([0.5, -1.0, 2.0])))[None].expand(2, 4, 4)
    depth = torch.tensor([[0.5, 1.0, 7.0], [2.0, 3.0, 4.0]], dtype=torch.float64)
    warped = warp_to_reference(features, k, pose, k, pose, depth)
    assert warped.shape == (2, 3, 3, 6, 7)
    for d in range(3):
        torch.testing.assert_close(warped[:, :, d], features, rtol=0, atol=1e-12)


def test_fronto_parallel_plane_shifts_by_the_disparity() -> None:
    focal, baseline, height, width = 50.0, 0.3, 4, 20
    k = np.array([[focal, 0, 9.5], [0, focal, 1.5], [0, 0, 1]])
    ref_pose = np.eye(4)
    src_pose = rigid(np.eye(3), np.array([-baseline, 0.0, 0.0]))  # source camera centre at x = +baseline
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    src = (u + 100.0 * v)[None]  # a ramp: bilinear interpolation of it is exact
    depths = np.array([2.0, 3.0, 6.0])  # disparities f b / Z = 7.5, 5, 2.5 px
    (t_src, t_k, t_src_pose, t_ref_pose, t_depth) = as_batch(src, k, src_pose, ref_pose, depths)
    warped = warp_to_reference(t_src, t_k, t_src_pose, t_k, t_ref_pose, t_depth)[0, 0].numpy()
    for d, depth in enumerate(depths):
        disparity = focal * baseline / depth
        x = u - disparity
        inside = x >= 0
        np.testing.assert_allclose(warped[d][inside], (x + 100.0 * v)[inside], atol=1e-9)
        np.testing.assert_allclose(warped[d][x <= -1], 0.0, atol=1e-9)
        # One tap in, one out: half of the first column's value (zero padding).
        straddle = (x > -1) & (x < 0)
        np.testing.assert_allclose(warped[d][straddle], ((1 + x) * 100.0 * v)[straddle], atol=1e-9)


def test_general_pose_matches_a_hand_projection() -> None:
    rng = np.random.default_rng(3)
    src = rng.random((2, 9, 11))
    src_k = np.array([[12.0, 0, 5.3], [0, 11.0, 4.1], [0, 0, 1]])
    ref_k = np.array([[10.0, 0, 3.6], [0, 10.5, 2.9], [0, 0, 1]])
    ref_pose = rigid(rotation(0.05, 0.1, -0.02), np.array([0.2, -0.1, 0.3]))
    src_pose = rigid(rotation(-0.08, 0.15, 0.04), np.array([-0.4, 0.1, 0.2]))
    depths = np.array([1.5, 2.5, 4.0])
    expected = warp_by_hand(src, src_k, src_pose, ref_k, ref_pose, depths, (6, 8))
    t_src, t_sk, t_sp, t_rk, t_rp, t_d = as_batch(src, src_k, src_pose, ref_k, ref_pose, depths)
    warped = warp_to_reference(t_src, t_sk, t_sp, t_rk, t_rp, t_d, ref_size=(6, 8))
    assert warped.shape == (1, 2, 3, 6, 8)
    np.testing.assert_allclose(warped[0].numpy(), expected, atol=1e-9)
    # Per-pixel hypotheses equal to the planes give the same result.
    per_pixel = t_d[:, :, None, None].expand(1, 3, 6, 8)
    torch.testing.assert_close(warp_to_reference(t_src, t_sk, t_sp, t_rk, t_rp, per_pixel), warped, rtol=0, atol=0)


def test_points_behind_the_source_camera_are_zero() -> None:
    features = torch.ones(1, 1, 5, 5, dtype=torch.float64)
    k = torch.tensor([[[5.0, 0, 2], [0, 5.0, 2], [0, 0, 1]]], dtype=torch.float64)
    ref_pose = torch.eye(4, dtype=torch.float64)[None]
    facing_back = torch.from_numpy(rigid(rotation(0, np.pi, 0), np.zeros(3)))[None]
    warped = warp_to_reference(features, k, facing_back, k, ref_pose, torch.tensor([[1.0, 2.0]], dtype=torch.float64))
    assert torch.count_nonzero(warped) == 0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_output_dtype_follows_the_features(dtype: torch.dtype) -> None:
    features = torch.rand(1, 2, 4, 4, dtype=dtype)
    k = torch.tensor([[[4.0, 0, 1.5], [0, 4.0, 1.5], [0, 0, 1]]])
    pose = torch.eye(4)[None]
    assert warp_to_reference(features, k, pose, k, pose, torch.tensor([[1.0]])).dtype == dtype


def test_gradcheck_in_the_features() -> None:
    rng = np.random.default_rng(5)
    k = np.array([[6.0, 0, 2.4], [0, 6.0, 2.1], [0, 0, 1]])
    ref_pose = np.eye(4)
    src_pose = rigid(rotation(0.02, -0.05, 0.01), np.array([-0.2, 0.05, 0.0]))
    _, t_k, t_sp, t_rp, t_d = as_batch(np.zeros(1), k, src_pose, ref_pose, np.array([1.7, 2.9]))
    features = torch.from_numpy(rng.random((1, 2, 5, 6))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda f: warp_to_reference(f, t_k, t_sp, t_k, t_rp, t_d), (features,))


def test_bad_shapes_name_the_argument() -> None:
    k = torch.eye(3)[None]
    pose = torch.eye(4)[None]
    with pytest.raises(ValueError, match="src_features"):
        warp_to_reference(torch.zeros(2, 4, 4), k, pose, k, pose, torch.ones(1, 2))
    with pytest.raises(ValueError, match="depth"):
        warp_to_reference(torch.zeros(1, 2, 4, 4), k, pose, k, pose, torch.ones(1, 2, 4))


def test_scale_intrinsics_scales_the_first_two_rows() -> None:
    k = torch.tensor([[400.0, 1.0, 319.5], [0.0, 410.0, 255.5], [0.0, 0.0, 1.0]])
    quarter = scale_intrinsics(k, 0.25)
    torch.testing.assert_close(quarter, torch.tensor([[100.0, 0.25, 79.875], [0.0, 102.5, 63.875], [0.0, 0.0, 1.0]]))
    assert k[0, 0] == 400.0  # the input is not modified
    np.testing.assert_allclose(scale_intrinsics(k.numpy(), (0.5, 2.0))[1], [0.0, 820.0, 511.0])
