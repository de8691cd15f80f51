"""Camera geometry in torch: intrinsics at other scales, rigid transforms, projection, and
the one differentiable plane-sweep warp used by every network.

Conventions (see docs/architecture.md): pixel centres at integer coordinates, ``(u, v)`` =
(column, row); ``cam_from_world`` maps world points to camera coordinates; depth is the
camera z. Every function is dtype- and device-generic; ``scale_intrinsics`` and
``crop_intrinsics`` also accept numpy arrays.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

#: Points nearer than this to a camera plane (in depth units) are treated as invalid.
MIN_DEPTH = 1e-6


def _check_tail(x: torch.Tensor | np.ndarray, name: str, tail: tuple[int, ...]) -> None:
    if tuple(x.shape[-len(tail) :]) != tail:
        raise ValueError(f"{name}: expected shape [..., {', '.join(map(str, tail))}], got {list(x.shape)}")


def scale_intrinsics(intrinsics: ArrayT, scale: float | tuple[float, float]) -> ArrayT:
    """Intrinsics of the image resized by ``scale`` (e.g. ``1/4`` for a stride-4 feature map).

    Args:
        intrinsics: ``[..., 3, 3]`` pixel intrinsics.
        scale: one factor, or ``(scale_x, scale_y)``.

    Returns:
        ``[..., 3, 3]`` copy whose first row is multiplied by ``scale_x`` and second by ``scale_y``.
    """
    _check_tail(intrinsics, "intrinsics", (3, 3))
    if isinstance(scale, (int, float, np.integer, np.floating)):
        sx = sy = float(scale)
    else:
        sx, sy = (float(s) for s in scale)
    out = intrinsics.clone() if isinstance(intrinsics, torch.Tensor) else intrinsics.copy()
    out[..., 0, :] *= sx
    out[..., 1, :] *= sy
    return out


def crop_intrinsics(intrinsics: ArrayT, top: float, left: float) -> ArrayT:
    """Intrinsics after cropping ``top`` rows and ``left`` columns (negative = padding).

    A crop shifts the principal point; it never scales it.
    """
    _check_tail(intrinsics, "intrinsics", (3, 3))
    out = intrinsics.clone() if isinstance(intrinsics, torch.Tensor) else intrinsics.copy()
    out[..., 0, 2] -= left
    out[..., 1, 2] -= top
    return out


def invert_rigid(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``[..., 4, 4]`` (``R^T``, ``-R^T t``), exact for rotations."""
    _check_tail(transform, "transform", (4, 4))
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    trans = -(rot_t @ transform[..., :3, 3:4])
    out = torch.zeros_like(transform)
    out[..., :3, :3] = rot_t
    out[..., :3, 3:4] = trans
    out[..., 3, 3] = 1
    return out


def invert_pose(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of poses ``[..., 4, 4]`` as given: ``[R^-1, -R^-1 t]``.

    Poses are rigid only to their files' precision (the HoloLens poses' rotations are off by
    4e-6), and :func:`invert_rigid`'s ``R^T t`` is then off by that times ``|t|``: metres for a
    world origin far from the cameras (georeferenced poses, ``|t|`` ~ 5e6 m). Whatever maps
    camera points back into the world (fusion, :func:`depth_to_points`) uses this inverse.
    """
    _check_tail(transform, "transform", (4, 4))
    rot_inv = torch.linalg.inv(transform[..., :3, :3])
    out = torch.zeros_like(transform)
    out[..., :3, :3] = rot_inv
    out[..., :3, 3:4] = -(rot_inv @ transform[..., :3, 3:4])
    out[..., 3, 3] = 1
    return out


def relative_pose(dst_cam_from_world: torch.Tensor, src_cam_from_world: torch.Tensor) -> torch.Tensor:
    """``dst_from_src = dst_cam_from_world @ inverse(src_cam_from_world)``, both ``[..., 4, 4]``."""
    return dst_cam_from_world @ invert_rigid(src_cam_from_world)


def pixel_grid(height: int, width: int, *, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Homogeneous pixel coordinates ``[3, height*width]`` (rows ``u``, ``v``, ``1``), row-major."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def depth_to_points(
    depth: torch.Tensor, intrinsics: torch.Tensor, cam_from_world: torch.Tensor | None = None
) -> torch.Tensor:
    """Back-project depth maps to 3-D points.

    Args:
        depth: ``[B, H, W]`` depth in the camera.
        intrinsics: ``[B, 3, 3]``.
        cam_from_world: ``[B, 4, 4]``; when given the points are returned in world coordinates,
            otherwise in camera coordinates.

    Returns:
        ``[B, H, W, 3]`` points (invalid depths give points on the camera centre or behind it;
        mask them with ``depth > 0``).
    """
    if depth.dim() != 3:
        raise ValueError(f"depth: expected [B, H, W], got {list(depth.shape)}")
    _check_tail(intrinsics, "intrinsics", (3, 3))
    batch, height, width = depth.shape
    rays = torch.linalg.inv(intrinsics) @ pixel_grid(height, width, dtype=depth.dtype, device=depth.device)
    points = rays * depth.reshape(batch, 1, -1)  # [B, 3, HW]
    if cam_from_world is not None:
        world_from_cam = invert_pose(cam_from_world)
        points = world_from_cam[:, :3, :3] @ points + world_from_cam[:, :3, 3:4]
    return points.transpose(1, 2).reshape(batch, height, width, 3)


def project_points(
    points: torch.Tensor, intrinsics: torch.Tensor, cam_from_world: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project 3-D points into cameras.

    Args:
        points: ``[B, ..., 3]`` world points (camera points when ``cam_from_world`` is None).
        intrinsics: ``[B, 3, 3]``.
        cam_from_world: ``[B, 4, 4]`` or None.

    Returns:
        ``(uv [B, ..., 2], z [B, ...])``: pixel coordinates and depth in the camera. Points with
        ``z <= MIN_DEPTH`` get ``uv = nan``.
    """
    _check_tail(points, "points", (3,))
    _check_tail(intrinsics, "intrinsics", (3, 3))
    batch = points.shape[0]
    flat = points.reshape(batch, -1, 3).transpose(1, 2)  # [B, 3, N]
    if cam_from_world is not None:
        flat = cam_from_world[:, :3, :3] @ flat + cam_from_world[:, :3, 3:4]
    pix = intrinsics @ flat
    z = pix[:, 2]
    safe_z = torch.where(z > MIN_DEPTH, z, torch.full_like(z, float("nan")))
    uv = (pix[:, :2] / safe_z.unsqueeze(1)).transpose(1, 2)
    lead = points.shape[:-1]
    return uv.reshape(*lead, 2), flat[:, 2].reshape(lead)


def warp_to_reference(
    src_features: torch.Tensor,
    src_intrinsics: torch.Tensor,
    src_cam_from_world: torch.Tensor,
    ref_intrinsics: torch.Tensor,
    ref_cam_from_world: torch.Tensor,
    depth: torch.Tensor,
    *,
    ref_size: tuple[int, int] | None = None,
    align_corners: bool = True,
) -> torch.Tensor:
    """Plane-sweep warp: sample source features at the reference pixels' 3-D hypotheses.

    For reference pixel ``q`` and hypothesis depth ``d``, the source pixel is
    ``K_s (R d K_r^-1 q + t)`` with ``[R|t] = src_from_ref``; features are sampled bilinearly
    (zeros outside the source image and for points behind the source camera).

    Args:
        src_features: ``[B, C, Hs, Ws]``.
        src_intrinsics, ref_intrinsics: ``[B, 3, 3]`` at the feature resolutions.
        src_cam_from_world, ref_cam_from_world: ``[B, 4, 4]``.
        depth: ``[B, D, H, W]`` per-pixel hypotheses, or ``[B, D]`` fronto-parallel planes
            (then ``ref_size`` defaults to the source feature size).
        ref_size: ``(H, W)`` of the reference grid when ``depth`` is ``[B, D]``.
        align_corners: False samples the same grid with ``grid_sample(align_corners=False)``, what
            warps written for PyTorch <= 1.2 (normalised by ``(W - 1) / 2``) compute under a later
            PyTorch's default: source pixel ``u`` is read at ``u W / (W - 1) - 1/2`` (the guided-MVS
            authors' checkpoints were trained so). Only for reproducing such code.

    Returns:
        ``[B, C, D, H, W]`` warped features, in the dtype of ``src_features``.
    """
    if src_features.dim() != 4:
        raise ValueError(f"src_features: expected [B, C, H, W], got {list(src_features.shape)}")
    batch, channels, src_h, src_w = src_features.shape
    if depth.dim() == 2:
        height, width = ref_size if ref_size is not None else (src_h, src_w)
        depth = depth[:, :, None, None].expand(-1, -1, height, width)
    elif depth.dim() != 4:
        raise ValueError(f"depth: expected [B, D, H, W] or [B, D], got {list(depth.shape)}")
    num_depths, height, width = depth.shape[1:]
    # Geometry in at least float32 even when the features are half precision (AMP).
    geo_dtype = torch.promote_types(src_features.dtype, torch.float32)
    src_k = src_intrinsics.to(geo_dtype)
    ref_k = ref_intrinsics.to(geo_dtype)
    src_from_ref = relative_pose(src_cam_from_world.to(geo_dtype), ref_cam_from_world.to(geo_dtype))
    rot = src_k @ src_from_ref[:, :3, :3] @ torch.linalg.inv(ref_k)  # [B, 3, 3]
    trans = src_k @ src_from_ref[:, :3, 3:4]  # [B, 3, 1]
    with torch.no_grad():
        rays = rot @ pixel_grid(height, width, dtype=geo_dtype, device=src_features.device)  # [B, 3, HW]
        depth_flat = depth.detach().to(geo_dtype).reshape(batch, 1, num_depths, height * width)
        points = rays.unsqueeze(2) * depth_flat + trans.unsqueeze(2)  # [B, 3, D, HW]
        z = points[:, 2]
        valid = z > MIN_DEPTH
        z = torch.where(valid, z, torch.ones_like(z))
        u = torch.where(valid, points[:, 0] / z, torch.full_like(z, -2.0 * src_w))
        v = torch.where(valid, points[:, 1] / z, torch.full_like(z, -2.0 * src_h))
        # align_corners=True: -1 and +1 are the centres of the first and last pixels.
        grid = torch.stack([2.0 * u / max(src_w - 1, 1) - 1.0, 2.0 * v / max(src_h - 1, 1) - 1.0], dim=-1)
        grid = grid.reshape(batch, num_depths * height, width, 2).to(src_features.dtype)
    warped = F.grid_sample(src_features, grid, mode="bilinear", padding_mode="zeros", align_corners=align_corners)
    return warped.reshape(batch, channels, num_depths, height, width)


__all__ = [
    "MIN_DEPTH",
    "crop_intrinsics",
    "depth_to_points",
    "invert_pose",
    "invert_rigid",
    "pixel_grid",
    "project_points",
    "relative_pose",
    "scale_intrinsics",
    "warp_to_reference",
]
