"""Assembling the sample dict that both datasets return (see docs/architecture.md, ``mvg.data``).

The datasets read a reference view and its sources into :class:`RawView` records at their native
resolution; :func:`build_sample` brings them to the requested size, computes the stage pyramid,
the depth hypotheses and the hints (in the DataLoader worker, through :mod:`mvg.hints`), and
returns numpy-free tensors that ``torch.utils.data.default_collate`` batches.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import get_worker_info

from mvg import hints as hint_core
from mvg.data.io import SparsePoints
from mvg.data.transforms import ViewTransform, color_jitter, fit_transform, rasterize_points, resample_depth, resample_image, stage_pyramid
from mvg.errors import DataError
from mvg.models.common import uniform_hypotheses

GUIDANCE_MODES = ("none", "g", "mvg", "fmvg")
HINT_SOURCES = ("gt", "sfm")
HINT_PATTERNS = ("uniform", "grid", "lines")

#: Stream numbers of the per-sample random generators (``derive_seed(seed, epoch, index, stream)``).
SOURCE_SAMPLING_STREAM = 1
JITTER_STREAM = 2
HINT_AUGMENT_STREAM = 3
HINT_COMPAT = (None, "reference")


@dataclass(frozen=True)
class HintAugment:
    """Per-sample random hint conditions for training models that survive missing or noisy hints.

    Each sample draws, from its own generator (``derive_seed(seed, epoch, index, 3)``): with
    probability ``empty`` no hints at all; otherwise a density log-uniform in ``density``, a
    relative noise uniform in ``noise``, an outlier fraction uniform in ``outliers`` and, when
    ``patterns`` is not empty, one of those sampling patterns (each equally likely). The draws
    replace :class:`HintOptions`' ``density``/``noise``/``outliers`` (and ``pattern``) for that sample.

    Attributes:
        density: ``(min, max)`` fractions in (0, 1], min <= max.
        empty: probability in [0, 1] of a sample without hints.
        noise: ``(min, max)`` relative Gaussian noise std, >= 0.
        outliers: ``(min, max)`` fractions in [0, 1].
        patterns: sampling patterns to draw from (:data:`HINT_PATTERNS`); empty: keep the options' own.
    """

    density: tuple[float, float] = (0.03, 0.03)
    empty: float = 0.0
    noise: tuple[float, float] = (0.0, 0.0)
    outliers: tuple[float, float] = (0.0, 0.0)
    patterns: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name, low_bound, high_bound in (("density", 0.0, 1.0), ("noise", 0.0, math.inf), ("outliers", 0.0, 1.0)):
            value = getattr(self, name)
            try:
                low, high = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"hint_augment.{name}: expected (min, max), got {value!r}") from None
            open_low = name == "density"
            if not ((low > low_bound if open_low else low >= low_bound) and low <= high <= high_bound):
                raise ValueError(
                    f"hint_augment.{name}: expected {'0 <' if open_low else '0 <='} min <= max <= {high_bound:g}, got {value!r}"
                )
            object.__setattr__(self, name, (low, high))
        if not (0.0 <= self.empty <= 1.0):
            raise ValueError(f"hint_augment.empty: expected a probability in [0, 1], got {self.empty!r}")
        patterns = (self.patterns,) if isinstance(self.patterns, str) else tuple(self.patterns)
        bad = [p for p in patterns if p not in HINT_PATTERNS]
        if bad:
            raise ValueError(f"hint_augment.patterns: expected names from {HINT_PATTERNS}, got {bad}")
        object.__setattr__(self, "patterns", patterns)

    @classmethod
    def from_value(cls, value: "HintAugment | Mapping[str, Any] | None") -> "HintAugment | None":
        """``value`` as a HintAugment (a mapping of its fields, e.g. from a YAML config) or None."""
        if value is None or isinstance(value, HintAugment):
            return value
        if not isinstance(value, Mapping):
            raise ValueError(f"hint_augment: expected a mapping of {sorted(f.name for f in fields(cls))}, got {value!r}")
        unknown = sorted(set(value) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"hint_augment: unknown keys {unknown}; expected some of {sorted(f.name for f in fields(cls))}")
        return cls(**value)

    def draw(self, rng: np.random.Generator) -> tuple[float, float, float, str | None]:
        """``(density, noise, outliers, pattern)`` of one sample (density 0: no hints; pattern None:
        the options' own)."""
        empty = rng.random() < self.empty
        low, high = self.density
        density = float(np.exp(rng.uniform(np.log(low), np.log(high))))
        noise = float(rng.uniform(*self.noise))
        outliers = float(rng.uniform(*self.outliers))
        pattern = self.patterns[int(rng.integers(len(self.patterns)))] if self.patterns else None
        return (0.0 if empty else density), noise, outliers, pattern


@dataclass(frozen=True)
class HintOptions:
    """How the ``hints`` of a sample are made.

    Attributes:
        guidance: "none" (zeros), "g" (the reference view's own hints), "mvg" (hints of all views
            aggregated into the reference, :func:`mvg.hints.aggregate_hints`) or "fmvg" (the same
            with ``filter="occlusion"``).
        density: fraction of valid-depth pixels kept by :func:`mvg.hints.sample_hints` (source "gt").
        pattern, noise, outliers: passed to :func:`mvg.hints.sample_hints`.
        source: "gt" samples the ground-truth depth; "sfm" rasterises the scene's SfM points
            (``hints/{id:08d}.npz``), and ``density``/``pattern``/``noise``/``outliers`` do not apply.
        min_track, max_reproj_error: SfM points with a shorter track or a larger reprojection error
            (pixels) are dropped (source "sfm").
        compat: None (this project's aggregation and filter) or "reference" (the authors'
            implementation's, see :func:`mvg.hints.aggregate_hints`), for "mvg"/"fmvg".
        augment: per-sample random density/noise/outliers (:class:`HintAugment`), or None.
    """

    guidance: str = "none"
    density: float = 0.03
    pattern: str = "uniform"
    noise: float = 0.0
    outliers: float = 0.0
    source: str = "gt"
    min_track: int = 2
    max_reproj_error: float | None = None
    compat: str | None = None
    augment: HintAugment | None = None

    def __post_init__(self) -> None:
        if self.compat not in HINT_COMPAT:
            raise ValueError(f"hint_compat: expected one of {HINT_COMPAT}, got {self.compat!r}")
        object.__setattr__(self, "augment", HintAugment.from_value(self.augment))
        if self.guidance not in GUIDANCE_MODES:
            raise ValueError(f"guidance: expected one of {GUIDANCE_MODES}, got {self.guidance!r}")
        if self.source not in HINT_SOURCES:
            raise ValueError(f"hint_source: expected one of {HINT_SOURCES}, got {self.source!r}")
        if self.pattern not in HINT_PATTERNS:
            raise ValueError(f"hint_pattern: expected one of {HINT_PATTERNS}, got {self.pattern!r}")
        if not (0.0 <= self.density <= 1.0):
            raise ValueError(f"density: expected a fraction in [0, 1], got {self.density}")
        if not (self.noise >= 0.0):
            raise ValueError(f"hint_noise: expected >= 0 (relative std), got {self.noise}")
        if not (0.0 <= self.outliers <= 1.0):
            raise ValueError(f"hint_outliers: expected a fraction in [0, 1], got {self.outliers}")
        if self.min_track < 0:
            raise ValueError(f"min_track: expected >= 0, got {self.min_track}")
        if self.max_reproj_error is not None and not (self.max_reproj_error >= 0):
            raise ValueError(f"max_reproj_error: expected >= 0 pixels or None, got {self.max_reproj_error}")

    @property
    def guided(self) -> bool:
        return self.guidance != "none"

    @property
    def needs_all_views(self) -> bool:
        return self.guidance in ("mvg", "fmvg")

    def for_sample(self, rng: np.random.Generator | None) -> "HintOptions":
        """The options of one sample: ``augment``'s draws from ``rng`` replace density/noise/outliers."""
        if self.augment is None or not self.guided or self.source != "gt":
            return self
        if rng is None:
            raise ValueError("rng: required when hint_augment is set")
        density, noise, outliers, pattern = self.augment.draw(rng)
        return replace(self, density=density, noise=noise, outliers=outliers, pattern=pattern or self.pattern, augment=None)


@dataclass
class RawView:
    """One view at its native resolution.

    Attributes:
        image: ``[h,w,3]`` uint8 RGB.
        intrinsics: ``[3,3]`` float64 for the image's pixel grid.
        cam_from_world: ``[4,4]`` float64.
        depth: ``[h,w]`` float32 ground truth on the image grid (0 = invalid), or None.
        points: SfM points of the view (pixel coordinates of the image), or None.
        view_id: the view's id in its scene.
        image_path: where the image came from (for error messages).
    """

    image: np.ndarray
    intrinsics: np.ndarray
    cam_from_world: np.ndarray
    depth: np.ndarray | None
    points: SparsePoints | None
    view_id: int
    image_path: Path


def check_same_size(views: list[RawView]) -> tuple[int, int]:
    """The common native ``(h, w)`` of the views' images and depths; DataError naming the odd file."""
    height, width = views[0].image.shape[:2]
    for view in views:
        if view.image.shape[:2] != (height, width):
            raise DataError(view.image_path, f"image is {view.image.shape[1]}x{view.image.shape[0]}, the reference view's is {width}x{height}")
        if view.depth is not None and view.depth.shape != (height, width):
            raise DataError(view.image_path, f"depth map is {view.depth.shape[1]}x{view.depth.shape[0]} but the image is {width}x{height}")
    return height, width


def _hint_maps(views: list[RawView], transform: ViewTransform, depths: list[np.ndarray | None], options: HintOptions) -> np.ndarray:
    """Per-view input maps of the hint core ``[V',H,W]`` (V' = 1 for "g", V for "mvg"/"fmvg")."""
    count = len(views) if options.needs_all_views else 1
    maps = []
    for view, depth in zip(views[:count], depths[:count]):
        if options.source == "sfm":
            if view.points is None:
                maps.append(np.zeros((transform.height, transform.width), np.float32))
                continue
            points = view.points.select(min_track=options.min_track, max_reproj_error=options.max_reproj_error)
            maps.append(rasterize_points(transform.points(points.uv), points.depth, transform.height, transform.width))
        else:
            if depth is None:
                raise DataError(view.image_path, f"guidance {options.guidance!r} with hint_source 'gt' needs ground-truth depth for this view")
            maps.append(depth)
    return np.stack(maps)


def make_hints(
    views: list[RawView],
    transform: ViewTransform,
    depths: list[np.ndarray | None],
    intrinsics: np.ndarray,
    cam_from_world: np.ndarray,
    options: HintOptions,
    seed: int,
    num_threads: int | None = None,
) -> np.ndarray:
    """The ``[1,H,W]`` float32 hint map of a sample (zeros for guidance "none").

    Args:
        depths: per view, the depth on the output grid or None.
        intrinsics, cam_from_world: ``[V,3,3]``, ``[V,4,4]`` on the output grid.
        seed: the per-sample seed (``derive_seed(seed, epoch, index)``); the core draws per view.
        num_threads: threads of the hint core (None: its default; 1 inside DataLoader workers,
            which are already parallel).
    """
    if not options.guided:
        return np.zeros((1, transform.height, transform.width), np.float32)

    maps = _hint_maps(views, transform, depths, options)
    if options.source == "gt":
        maps = hint_core.sample_hints(
            maps, options.density, seed=seed, pattern=options.pattern, noise=options.noise, outliers=options.outliers, num_threads=num_threads
        )
    if options.guidance == "g":
        return np.ascontiguousarray(maps[:1], dtype=np.float32)
    aggregated = hint_core.aggregate_hints(
        maps,
        np.ascontiguousarray(intrinsics, np.float64),
        np.ascontiguousarray(cam_from_world, np.float64),
        filter="occlusion" if options.guidance == "fmvg" else None,
        compat=options.compat,
        num_threads=num_threads,
    )
    return np.ascontiguousarray(aggregated[None], dtype=np.float32)


#: Depth hypotheses per sample where a dataset is not told otherwise (what ``mvg eval`` uses).
NUM_DEPTHS = 128
#: Percentiles of the valid depths, and the relative margin around them, that set a sample's
#: depth range where no camera file gives one (:func:`depth_range_from`).
RANGE_PERCENTILES = (1.0, 99.0)
RANGE_MARGIN = 0.1


def depth_range_from(
    depths: np.ndarray, percentiles: tuple[float, float] = RANGE_PERCENTILES, margin: float = RANGE_MARGIN
) -> tuple[float, float] | None:
    """``(min, max)``: the ``percentiles`` of the finite positive values of ``depths`` (any shape),
    widened by the relative ``margin``; None when there are none. A range of one value is
    widened to ``(d, 1.01 d + 1e-6)``."""
    values = np.asarray(depths, dtype=np.float64)
    valid = values[np.isfinite(values) & (values > 0)]
    if not valid.size:
        return None
    lo, hi = np.percentile(valid, percentiles)
    lo, hi = float(lo) * (1 - margin), float(hi) * (1 + margin)
    return (lo, hi) if hi > lo else (lo, lo * 1.01 + 1e-6)


def poses_from_reference(cam_from_world: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses of a sample's views as the networks take them: in the reference camera's frame.

    Depth from multi-view stereo depends on the views' relative poses alone, but float32 poses in
    a world frame whose origin is far from the cameras lose them (georeferenced coordinates: a
    float32 step is 0.5 m at 5e6 m). So the change of frame runs in float64, and only its result,
    of the size of the baselines, is cast.

    Args:
        cam_from_world: ``[V,4,4]`` (view 0 the reference), in the scene's world frame.

    Returns:
        ``(cam_from_ref [V,4,4] float32, ref_cam_from_world [4,4] float64)``: each view's pose in
        the reference camera's frame (view 0's the identity), and the reference's in the world's,
        which places the sample's depth in the scene (fusion).
    """
    poses = np.asarray(cam_from_world, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"cam_from_world: expected [V, 4, 4] poses, got shape {list(poses.shape)}")
    cam_from_ref = poses @ np.linalg.inv(poses[0])
    cam_from_ref[0] = np.eye(4)
    return torch.from_numpy(cam_from_ref.astype(np.float32)), torch.from_numpy(poses[0].copy())


def depth_hypotheses(depth_min: float, depth_max: float, num_depths: int) -> torch.Tensor:
    """``[D]`` float32 planes ``depth_min + i (depth_max - depth_min) / D`` (``depth_max`` excluded)."""
    bounds = torch.tensor([[depth_min], [depth_max]], dtype=torch.float64)
    return uniform_hypotheses(bounds[0], bounds[1], num_depths)[0].to(torch.float32)


def build_sample(
    views: list[RawView],
    *,
    scene: str,
    depth_range: tuple[float, float],
    height: int | None,
    width: int | None,
    stride: int,
    num_depths: int,
    hints: HintOptions,
    hint_seed: int,
    jitter: float = 0.0,
    jitter_rng: np.random.Generator | None = None,
    hint_rng: np.random.Generator | None = None,
) -> dict[str, Any]:
    """The sample dict of ``views`` (view 0 = reference) at ``height x width`` (None: native, cropped to ``stride``).

    Returns a dict with ``images [V,3,H,W]``, ``intrinsics [V,3,3]``, ``cam_from_world [V,4,4]``
    (in the reference camera's frame, float32), ``ref_cam_from_world [4,4]`` (the reference's
    pose in the scene, float64; see :func:`poses_from_reference`), ``depth [H,W]``, ``mask [H,W]``,
    ``depth_values [D]``, ``depth_min``, ``depth_max``, ``hints [1,H,W]``, ``stages``,
    ``view_ids [V]`` and ``scene`` (see docs/architecture.md).
    """
    native_h, native_w = check_same_size(views)
    transform = fit_transform(native_h, native_w, height, width, stride)
    depth_min, depth_max = depth_range
    if not (np.isfinite(depth_min) and np.isfinite(depth_max) and 0 < depth_min < depth_max):
        raise ValueError(f"depth_range: expected 0 < min < max, got ({depth_min}, {depth_max})")
    images = np.stack([resample_image(v.image, transform) for v in views]).astype(np.float32) / 255.0
    if jitter > 0:
        if jitter_rng is None:
            raise ValueError("jitter_rng: required when jitter > 0")
        images = color_jitter(images, jitter_rng, jitter)
    intrinsics = np.stack([transform.intrinsics(v.intrinsics) for v in views])
    cam_from_world = np.stack([v.cam_from_world for v in views])
    need = len(views) if hints.guided and hints.needs_all_views and hints.source == "gt" else 1
    depths = [resample_depth(v.depth, transform) if (v.depth is not None and k < need) else None for k, v in enumerate(views)]
    ref_depth = depths[0] if depths[0] is not None else np.zeros((transform.height, transform.width), np.float32)

    threads = 1 if get_worker_info() is not None else None
    hint_map = make_hints(views, transform, depths, intrinsics, cam_from_world, hints.for_sample(hint_rng), hint_seed, threads)
    stages = stage_pyramid(intrinsics.astype(np.float32), ref_depth)
    cam_from_ref, ref_cam_from_world = poses_from_reference(cam_from_world)
    return {
        "images": torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))),
        "intrinsics": torch.from_numpy(intrinsics.astype(np.float32)),
        "cam_from_world": cam_from_ref,
        "ref_cam_from_world": ref_cam_from_world,
        "depth": torch.from_numpy(ref_depth),
        "mask": torch.from_numpy(ref_depth > 0),
        "depth_values": depth_hypotheses(depth_min, depth_max, num_depths),
        "depth_min": torch.tensor(depth_min, dtype=torch.float32),
        "depth_max": torch.tensor(depth_max, dtype=torch.float32),
        "hints": torch.from_numpy(hint_map),
        "stages": {key: {name: torch.from_numpy(value) for name, value in stage.items()} for key, stage in stages.items()},
        "view_ids": torch.tensor([v.view_id for v in views], dtype=torch.int64),
        "scene": scene,
    }


__all__ = [
    "GUIDANCE_MODES",
    "HINT_COMPAT",
    "HINT_PATTERNS",
    "HintAugment",
    "HINT_SOURCES",
    "HintOptions",
    "NUM_DEPTHS",
    "RANGE_MARGIN",
    "RANGE_PERCENTILES",
    "RawView",
    "build_sample",
    "check_same_size",
    "depth_hypotheses",
    "depth_range_from",
    "poses_from_reference",
    "make_hints",
]
