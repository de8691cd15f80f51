"""Depth-map fusion with geometric consistency (PatchmatchNet's fusion, used by the paper).

For every reference view and each of its source views (from ``pair.txt``):

1. project each reference pixel with its depth into the source view;
2. sample the source depth there (bilinear);
3. back-project that source point and project it into the reference view;
4. the pixel is *consistent* with the source when the reprojection lands within
   ``max_reproj_error`` pixels of where it started and its depth differs from the reference
   depth by less than ``max_rel_depth_error`` (relative).

A reference pixel is kept when its confidence exceeds ``min_confidence`` and it is consistent
with at least ``min_consistent_views`` sources; its fused depth is the mean of its own depth
and the reprojected depths of the consistent sources. Kept pixels are back-projected to world
points coloured by the reference image. Optionally, near-duplicate points are pruned
(``prune_radius``; the authors use 0.2 mm on DTU).

The geometric test runs in float64 regardless of the input dtype (a 1 px test on depths of
~1000 units is beyond float32's resolution).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mvg.data.io import read_pair_file
from mvg.errors import DataError
from mvg.fsutil import atomic_write_bytes
from mvg.geometry import MIN_DEPTH, depth_to_points, invert_pose, project_points
from mvg.progress import track
from mvg.viz import to_rgb8

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FusionConfig:
    """Thresholds of the geometric-consistency fusion (defaults: PatchmatchNet / the paper).

    Attributes:
        max_reproj_error: pixels; reprojection distance must be below it.
        max_rel_depth_error: relative depth difference must be below it.
        min_confidence: a pixel's confidence must exceed it (photometric mask).
        min_consistent_views: sources a pixel must be consistent with.
        max_source_views: at most this many sources (in ``pair.txt`` order) are checked.
        prune_radius: if set, drop a point when a later point lies within this distance.
    """

    max_reproj_error: float = 1.0
    max_rel_depth_error: float = 0.01
    min_confidence: float = 0.8
    min_consistent_views: int = 3
    max_source_views: int = 10
    prune_radius: float | None = None

    def __post_init__(self) -> None:
        if not (self.max_reproj_error > 0):
            raise ValueError(f"max_reproj_error: expected > 0 pixels, got {self.max_reproj_error}")
        if not (self.max_rel_depth_error > 0):
            raise ValueError(f"max_rel_depth_error: expected > 0, got {self.max_rel_depth_error}")
        if not (0.0 <= self.min_confidence <= 1.0):
            raise ValueError(f"min_confidence: expected a value in [0, 1], got {self.min_confidence}")
        if self.min_consistent_views < 0:
            raise ValueError(f"min_consistent_views: expected >= 0, got {self.min_consistent_views}")
        if self.max_source_views < 1:
            raise ValueError(f"max_source_views: expected >= 1, got {self.max_source_views}")
        if self.prune_radius is not None and not (self.prune_radius > 0):
            raise ValueError(f"prune_radius: expected > 0 or None, got {self.prune_radius}")


@dataclass
class ViewDepth:
    """One view's depth estimate and camera.

    Attributes:
        depth: ``[H, W]`` depth, ``<= 0`` = none.
        intrinsics: ``[3, 3]`` at ``H x W``.
        cam_from_world: ``[4, 4]``.
        confidence: ``[H, W]`` in [0, 1], or None (all pixels pass the photometric test).
        image: ``[H, W, 3]`` uint8 RGB for the point colours, or None (grey).
    """

    depth: np.ndarray
    intrinsics: np.ndarray
    cam_from_world: np.ndarray
    confidence: np.ndarray | None = None
    image: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.depth = np.asarray(self.depth, dtype=np.float32)
        if self.depth.ndim != 2:
            raise ValueError(f"depth: expected [H, W], got shape {list(self.depth.shape)}")
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        self.cam_from_world = np.asarray(self.cam_from_world, dtype=np.float64)
        if self.intrinsics.shape != (3, 3):
            raise ValueError(f"intrinsics: expected [3, 3], got shape {list(self.intrinsics.shape)}")
        if self.cam_from_world.shape != (4, 4):
            raise ValueError(f"cam_from_world: expected [4, 4], got shape {list(self.cam_from_world.shape)}")
        if self.confidence is not None:
            self.confidence = np.asarray(self.confidence, dtype=np.float32)
            if self.confidence.shape != self.depth.shape:
                raise ValueError(f"confidence: expected shape {list(self.depth.shape)}, got {list(self.confidence.shape)}")
        if self.image is not None:
            self.image = np.asarray(self.image)
            if self.image.shape != (*self.depth.shape, 3) or self.image.dtype != np.uint8:
                raise ValueError(
                    f"image: expected uint8 {[*self.depth.shape, 3]}, got {self.image.dtype} {list(self.image.shape)}"
                )


@dataclass
class FusedCloud:
    """The fused point cloud: ``points [N, 3]`` float64 (world: float32 would round georeferenced
    coordinates, 0.5 m at 5e6 m), ``colors [N, 3]`` uint8 RGB, ``view_ids [N]`` int64 (the
    reference view each point came from)."""

    points: np.ndarray
    colors: np.ndarray
    view_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float64)


def _sample_bilinear(values: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Sample ``values [H, W]`` at pixel coordinates ``uv [..., 2]`` (zeros outside / at NaN)."""
    height, width = values.shape
    finite = torch.isfinite(uv).all(dim=-1)
    uv = torch.where(finite.unsqueeze(-1), uv, torch.full_like(uv, -2.0 * max(height, width)))
    grid = torch.stack([2.0 * uv[..., 0] / max(width - 1, 1) - 1.0, 2.0 * uv[..., 1] / max(height - 1, 1) - 1.0], -1)
    out = F.grid_sample(values[None, None], grid.reshape(1, 1, -1, 2), mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.reshape(uv.shape[:-1])


def _pixels_to_camera(uv: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Camera points ``[..., 3]`` of pixels ``uv [..., 2]`` at ``depth [...]`` (``K^-1 [u, v, 1] z``).

    :func:`mvg.geometry.depth_to_points` does this on a full pixel grid; fusion needs it at the
    arbitrary sub-pixel positions where reference pixels land in a source view.
    """
    homog = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)
    rays = homog @ torch.linalg.inv(intrinsics).transpose(-1, -2)
    return rays * depth.unsqueeze(-1)


def check_geometric_consistency(
    ref: ViewDepth,
    src: ViewDepth,
    *,
    max_reproj_error: float = 1.0,
    max_rel_depth_error: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """Which reference pixels a source view confirms (steps 1-4 of the module docstring).

    Returns:
        ``(consistent [H, W] bool, reprojected_depth [H, W] float64)``; the reprojected depth is
        the source's depth estimate seen from the reference camera, 0 where not consistent.
    """
    height, width = ref.depth.shape
    ref_depth = _t(ref.depth)
    ref_k, ref_e = _t(ref.intrinsics), _t(ref.cam_from_world)
    src_k, src_e = _t(src.intrinsics), _t(src.cam_from_world)
    valid = torch.isfinite(ref_depth) & (ref_depth > 0)
    ref_depth = torch.where(valid, ref_depth, torch.zeros_like(ref_depth))
    # 1. reference pixels -> world -> source pixels.
    world = depth_to_points(ref_depth[None], ref_k[None], ref_e[None])  # [1, H, W, 3]
    uv_src, z_src = project_points(world, src_k[None], src_e[None])  # [1, H, W, 2], [1, H, W]
    # 2. the source depth there.
    src_depth = _t(src.depth)
    src_depth = torch.where(torch.isfinite(src_depth) & (src_depth > 0), src_depth, torch.zeros_like(src_depth))
    sampled = _sample_bilinear(src_depth, uv_src[0])  # [H, W]
    # 3. source point -> world -> reference pixel.
    src_cam = _pixels_to_camera(uv_src[0], sampled, src_k)  # [H, W, 3]
    world_from_src = invert_pose(src_e)
    back_world = src_cam @ world_from_src[:3, :3].T + world_from_src[:3, 3]
    uv_back, z_back = project_points(back_world[None], ref_k[None], ref_e[None])
    uv_back, z_back = uv_back[0], z_back[0]
    # 4. the tests.
    u, v = torch.meshgrid(
        torch.arange(width, dtype=torch.float64), torch.arange(height, dtype=torch.float64), indexing="xy"
    )
    dist = torch.sqrt((uv_back[..., 0] - u) ** 2 + (uv_back[..., 1] - v) ** 2)
    rel = (z_back - ref_depth).abs() / ref_depth.clamp_min(MIN_DEPTH)
    ok = valid & (z_src[0] > MIN_DEPTH) & (sampled > 0) & (z_back > MIN_DEPTH)
    consistent = ok & torch.nan_to_num(dist, nan=np.inf).lt(max_reproj_error) & rel.lt(max_rel_depth_error)
    reprojected = torch.where(consistent, z_back, torch.zeros_like(z_back))
    return consistent.numpy(), reprojected.numpy()


def fuse_view(
    ref: ViewDepth, sources: Sequence[ViewDepth], config: FusionConfig = FusionConfig()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse one reference view with its sources.

    Returns:
        ``(keep [H, W] bool, fused_depth [H, W] float64, consistent_count [H, W] int)``.
    """
    depth = ref.depth.astype(np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    photometric = valid if ref.confidence is None else valid & (ref.confidence > config.min_confidence)
    depth_sum = np.where(valid, depth, 0.0)
    count = np.zeros(depth.shape, dtype=np.int64)
    for src in sources[: config.max_source_views]:
        consistent, reprojected = check_geometric_consistency(
            ref, src, max_reproj_error=config.max_reproj_error, max_rel_depth_error=config.max_rel_depth_error
        )
        count += consistent
        depth_sum += reprojected
    keep = photometric & (count >= config.min_consistent_views)
    fused = np.where(keep, depth_sum / (count + 1), 0.0)
    return keep, fused, count


def prune_points(points: np.ndarray, radius: float) -> np.ndarray:
    """``[N]`` bool keep-mask: a point is dropped when a later-indexed point lies within ``radius``."""
    # lazy: scipy (only pruning needs it)
    from scipy.spatial import cKDTree

    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected [N, 3] points, got shape {list(points.shape)}")
    if not np.isfinite(points).all():
        raise ValueError("points: contains non-finite coordinates")
    if not (0 < radius < math.inf):
        raise ValueError(f"radius: expected a finite distance > 0, got {radius}")
    keep = np.ones(len(points), dtype=bool)
    if len(points) < 2:
        return keep
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")  # i < j
    keep[pairs[:, 0]] = False
    return keep


def fuse_depth_maps(
    views: Mapping[int, ViewDepth],
    pairs: Mapping[int, Sequence[int]],
    config: FusionConfig = FusionConfig(),
    *,
    progress: bool = True,
) -> FusedCloud:
    """Fuse the depth maps of a scene into one coloured point cloud.

    Args:
        views: ``{view_id: ViewDepth}``.
        pairs: ``{reference view_id: [source view_ids, best first]}`` (``pair.txt``); sources
            without a depth map are skipped. References missing from ``views`` are skipped.
        config: thresholds.

    Returns:
        :class:`FusedCloud` (possibly empty).
    """
    all_points, all_colors, all_ids = [], [], []
    for ref_id in track(list(pairs), desc="fuse", unit="view", enabled=progress):
        if ref_id not in views:
            log.warning("view %d has no depth map; skipped", ref_id)
            continue
        ref = views[ref_id]
        sources = [views[s] for s in pairs[ref_id] if s in views and s != ref_id]
        keep, fused, _ = fuse_view(ref, sources, config)
        points = depth_to_points(_t(fused)[None], _t(ref.intrinsics)[None], _t(ref.cam_from_world)[None])[0].numpy()
        colors = np.full((*fused.shape, 3), 128, np.uint8) if ref.image is None else ref.image
        all_points.append(points[keep])
        all_colors.append(colors[keep])
        all_ids.append(np.full(int(keep.sum()), ref_id, dtype=np.int64))
        log.debug("view %d: %d of %d pixels kept", ref_id, int(keep.sum()), keep.size)
    if not all_points:
        return FusedCloud(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64))
    cloud = FusedCloud(np.concatenate(all_points), np.concatenate(all_colors), np.concatenate(all_ids))
    if config.prune_radius is not None and len(cloud):
        keep = prune_points(cloud.points, config.prune_radius)
        cloud = FusedCloud(cloud.points[keep], cloud.colors[keep], cloud.view_ids[keep])
    return cloud


def views_from_batch(
    batch: Mapping[str, object], outputs: Mapping[str, torch.Tensor]
) -> list[tuple[int, ViewDepth]]:
    """The reference views of a collated batch with their predicted depth, as :class:`ViewDepth`.

    Args:
        batch: a collated sample dict (``images [B,V,3,H,W]``, ``intrinsics [B,V,3,3]``,
            ``ref_cam_from_world [B,4,4]`` float64, ``view_ids [B,V]``).
        outputs: ``{"depth": [B,H,W], "confidence": [B,H,W]}``.

    Returns:
        ``[(view_id, ViewDepth), ...]`` for each of the ``B`` reference views.
    """
    depth = outputs["depth"]
    if depth.dim() != 3:
        raise ValueError(f"outputs['depth']: expected [B, H, W], got {list(depth.shape)}")
    out = []
    for b in range(depth.shape[0]):
        out.append(
            (
                int(batch["view_ids"][b][0]),  # type: ignore[index]
                ViewDepth(
                    depth=depth[b].float().cpu().numpy(),
                    intrinsics=batch["intrinsics"][b][0].double().cpu().numpy(),  # type: ignore[index]
                    cam_from_world=batch["ref_cam_from_world"][b].double().cpu().numpy(),  # type: ignore[index]
                    confidence=outputs["confidence"][b].float().cpu().numpy(),
                    image=to_rgb8(batch["images"][b][0]),  # type: ignore[index]
                ),
            )
        )
    return out


def pairs_from_file(path: str | Path) -> dict[int, list[int]]:
    """``{reference view id: [source view ids, best first]}`` of a ``pair.txt``."""
    return {pair.ref: list(pair.sources) for pair in read_pair_file(path)}


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write a (coloured) point cloud as a binary little-endian PLY, atomically.

    The coordinates are written as doubles (``property double x``), so georeferenced clouds keep
    their precision (float32, trimesh's choice, steps by 0.5 m at 5e6 m).

    Args:
        points: ``[N, 3]``.
        colors: ``[N, 3]`` uint8 RGB, or None.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected [N, 3], got shape {list(points.shape)}")
    columns = [(name, "<f8", points[:, axis]) for axis, name in enumerate("xyz")]
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise ValueError(f"colors: expected uint8 {list(points.shape)}, got {colors.dtype} {list(colors.shape)}")
        columns += [(name, "u1", colors[:, channel]) for channel, name in enumerate(("red", "green", "blue"))]
    vertices = np.empty(len(points), dtype=[(name, kind) for name, kind, _ in columns])
    for name, _, values in columns:
        vertices[name] = values
    types = {"<f8": "double", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(points)}"]
    header += [f"property {types[kind]} {name}" for name, kind, _ in columns] + ["end_header", ""]
    atomic_write_bytes(path, "\n".join(header).encode("ascii") + vertices.tobytes())


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(points [N, 3] float64, colors [N, 3] uint8 or None)`` of a PLY point cloud."""
    # lazy: trimesh (only reading a PLY needs it)
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "PLY file not found")
    try:
        cloud = trimesh.load(path, file_type="ply", process=False)
    except Exception as exc:  # trimesh raises assorted errors on corrupt files
        raise DataError(path, f"not a readable PLY file: {exc}") from None
    if isinstance(cloud, trimesh.Scene) and not cloud.geometry:  # a PLY with no vertices
        return np.zeros((0, 3)), None
    vertices = getattr(cloud, "vertices", None)
    if vertices is None:
        raise DataError(path, f"holds a {type(cloud).__name__}, expected one point cloud or mesh")
    points = np.asarray(vertices, dtype=np.float64)
    colors = getattr(cloud, "colors", None)
    if colors is None or len(colors) != len(points):
        return points, None
    return points, np.asarray(colors)[:, :3].astype(np.uint8)


__all__ = [
    "FusedCloud",
    "FusionConfig",
    "ViewDepth",
    "check_geometric_consistency",
    "fuse_depth_maps",
    "fuse_view",
    "pairs_from_file",
    "prune_points",
    "read_ply",
    "views_from_batch",
    "write_ply",
]
