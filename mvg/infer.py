"""Depth from arrays in memory: a trained network (or a no-network baseline) on posed images and
the sparse depth measured in them, without writing a scene folder.

::

    from mvg.infer import DepthEstimator

    estimator = DepthEstimator.from_checkpoint()        # the recommended model shipped with mvg
    result = estimator(images, intrinsics, cam_from_world, sparse_depth)
    result.depth, result.confidence                     # [H, W], view 0's pixel grid
    scene = estimator.reconstruct(images, intrinsics, cam_from_world, sparse_depth)
    scene.cloud.points, scene.depths[3].depth           # fused world points; frame 3's depth

``images [V,H,W,3]`` (uint8 or uint16, divided by 255 or 65535, or float in [0, 1]; RGB),
``intrinsics [V,3,3]`` (focal lengths > 0), ``cam_from_world [V,4,4]`` and ``sparse_depth
[V,H,W]`` (or ``[H,W]``: the reference's alone; 0, negative or not finite = no measurement),
numpy or torch; view 0 is the reference, the others its sources. Depth is along each camera's
optical axis, in the units of the poses' translations: any units whose depths float32 holds
(:data:`DEPTH_LIMITS`), since a scene far from unit scale is scaled by a power of two before the
network sees it and its depth scaled back (:func:`scene_scale`; scenes whose far depth lies
within :data:`UNSCALED_FAR_DEPTHS` run as given).

The hints are made as ``mvg eval`` makes them for the checkpoint's hint mode (:mod:`mvg.hints`):
``"g"`` the reference's own sparse depth, ``"mvg"`` every view's aggregated into the reference,
``"fmvg"`` the same through the occlusion filter. Without ``depth_range`` the hypotheses span the
1st to 99th percentile of those hints (every view's, aggregated), widened by 10 %, as the RGB-D
datasets do with their depth maps. Images of any size are padded on the right and bottom (edge
pixels repeated, no hints) to a multiple of :data:`PAD_MULTIPLE`, which leaves the intrinsics
unchanged, and the outputs are cropped back: they cover every input pixel. Each call restarts the
network's random draws from its seed (:func:`restart_random_draws`), so equal inputs give equal
depth.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from mvg.baselines import build_baseline, is_baseline
from mvg.checkpoint import load_model
from mvg.data.datasets import rank_sources_by_pose
from mvg.data.sample import GUIDANCE_MODES, NUM_DEPTHS, depth_hypotheses, depth_range_from, poses_from_reference
from mvg.device import resolve_device
from mvg.evaluate import data_config_for_checkpoint, predict, restart_random_draws
from mvg.fusion import FusionConfig, ViewDepth, fuse_depth_maps
from mvg.hints import _camera_matrices, _check_focal_lengths, _to_numpy, _unit_image, aggregate_hints
from mvg.packaged import DEMO_CHECKPOINTS, packaged_checkpoint
from mvg.progress import track

log = logging.getLogger(__name__)

#: Image sides are padded to a multiple of this (what every mvg network accepts; the datasets'
#: default stride).
PAD_MULTIPLE = 32
#: How far the last rows of intrinsics ``[3,3]`` and poses ``[4,4]`` may be from ``[0, 0, 1]`` and
#: ``[0, 0, 0, 1]`` (the hint core's tolerances, ``rust/mvg-core/src/camera.rs``).
LAST_ROW_TOLERANCE = {3: 1e-6, 4: 1e-3}
#: Depths a call takes (sparse depth, ``depth_range``): those float32, the type of the depth maps,
#: holds at full precision (its smallest normal number to its largest).
DEPTH_LIMITS = (float(np.finfo(np.float32).tiny), float(np.finfo(np.float32).max))
#: A scene whose far depth (``depth_range``'s max) lies within these bounds runs as given. Far
#: outside them the networks' float32 arithmetic overflows or underflows (all-NaN depth at 1e20
#: or 1e-20 units), so the scene is scaled by the power of two that brings its far depth nearest
#: to 1 (hints, range and camera translations together, which MVS depth follows exactly; a power
#: of two changes no digit) and the depth scaled back: :func:`scene_scale`.
UNSCALED_FAR_DEPTHS = (1e-4, 1e8)


@dataclass(frozen=True)
class DepthPrediction:
    """What :class:`DepthEstimator` returns, on the reference view's ``H x W`` grid, as numpy
    arrays, or torch tensors on the images' device when the images were a tensor.

    Attributes:
        depth: ``[H,W]`` float32 depth along the reference camera's axis.
        confidence: ``[H,W]`` float32 in [0, 1] (the network's; 1 for a baseline).
        hints: ``[H,W]`` float32, the hints the network was given (0 = none).
        depth_range: the ``(min, max)`` of the depth hypotheses.
    """

    depth: Any
    confidence: Any
    hints: Any
    depth_range: tuple[float, float]


@dataclass(frozen=True)
class Reconstruction:
    """What :meth:`DepthEstimator.reconstruct` returns.

    Attributes:
        depths: ``{frame: DepthPrediction}`` (numpy) for every reference frame.
        sources: ``{frame: [frames]}``, each reference's sources, best first (the first
            ``num_views - 1`` were the network's; fusion checks up to its ``max_source_views``).
        cloud: the fused :class:`mvg.fusion.FusedCloud` (world points, colours, frame of each).
    """

    depths: dict[int, DepthPrediction]
    sources: dict[int, list[int]]
    cloud: Any


def _images(images: Any) -> np.ndarray:
    """``images [V,H,W,3]`` (or a list of ``[H,W,3]``) as float32 in [0, 1]: ``uint8`` / 255,
    ``uint16`` / 65535 (:func:`mvg.hints._unit_image`), floats as they are."""
    out = _unit_image(images, "images")
    if out.ndim != 4 or out.shape[-1] != 3:
        hint = " (channels first? pass images.permute(0, 2, 3, 1))" if out.ndim == 4 and out.shape[1] == 3 else ""
        raise ValueError(f"images: expected [V, H, W, 3] RGB images, got shape {list(out.shape)}{hint}")
    if out.shape[0] < 2:
        raise ValueError(f"images: expected at least 2 views (the reference and a source), got {out.shape[0]}")
    if not np.isfinite(out).all():
        raise ValueError("images: expected finite values, found NaN or inf")
    if out.min() < 0.0 or out.max() > 1.0:
        raise ValueError(
            f"images: floating-point images must lie in [0, 1], got values in [{out.min():g}, {out.max():g}] "
            "(pass uint8 images, or divide by 255)"
        )
    return out


def _cameras(x: Any, name: str, views: int, size: int) -> np.ndarray:
    arr = _camera_matrices(x, name)
    if arr.shape != (views, size, size):
        raise ValueError(f"{name}: expected shape [{views}, {size}, {size}] (one per image), got {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values, found NaN or inf")
    last = np.eye(size)[-1]
    bad = np.flatnonzero((np.abs(arr[:, -1] - last) > LAST_ROW_TOLERANCE[size]).any(axis=1))
    if bad.size:
        what = "a pixel intrinsic matrix" if size == 3 else "a rigid 4x4 pose"
        raise ValueError(f"{name}[{bad[0]}]: last row is {arr[bad[0], -1].tolist()}; expected {last.tolist()} ({what})")
    if size == 3:
        _check_focal_lengths(arr, name)
    return arr


def _sparse_depth(x: Any, views: int, height: int, width: int) -> np.ndarray:
    """``sparse_depth`` as float32 ``[V,H,W]`` with every non-measurement 0; measurements that
    float32 cannot hold (outside :data:`DEPTH_LIMITS`) are refused."""
    given = _to_numpy(x, "sparse_depth", None)
    measured = given[np.isfinite(given) & (given > 0)]
    if measured.size and not DEPTH_LIMITS[0] <= float(measured.min()) <= float(measured.max()) <= DEPTH_LIMITS[1]:
        raise ValueError(
            f"sparse_depth: measurements from {float(measured.min()):g} to {float(measured.max()):g}; float32 depth "
            f"holds [{DEPTH_LIMITS[0]:.3g}, {DEPTH_LIMITS[1]:.3g}] (pass the scene in other units)"
        )
    arr = np.ascontiguousarray(given, dtype=np.float32)
    if arr.shape == (height, width):
        arr = np.concatenate([arr[None], np.zeros((views - 1, height, width), np.float32)])
    if arr.shape != (views, height, width):
        raise ValueError(
            f"sparse_depth: expected shape [{views}, {height}, {width}] (one map per image) or [{height}, {width}] "
            f"(the reference's), got {list(arr.shape)}"
        )
    return np.where(np.isfinite(arr) & (arr > 0), arr, np.float32(0))


def _check_range(depth_range: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in depth_range)
    except (TypeError, ValueError):
        raise ValueError(f"depth_range: expected (min, max), got {depth_range!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"depth_range: expected (min, max) with 0 < min < max, got ({lo:g}, {hi:g})")
    if not DEPTH_LIMITS[0] <= lo < hi <= DEPTH_LIMITS[1]:
        raise ValueError(
            f"depth_range: expected (min, max) within [{DEPTH_LIMITS[0]:.3g}, {DEPTH_LIMITS[1]:.3g}], what float32 "
            f"depth holds, got ({lo:g}, {hi:g}) (pass the scene in other units)"
        )
    return lo, hi


def scene_scale(depth_range: tuple[float, float]) -> float:
    """The factor (a power of two) by which :class:`DepthEstimator` scales a scene of
    ``depth_range`` before its network sees it: 1 when the far depth lies within
    :data:`UNSCALED_FAR_DEPTHS`, else the power of two that brings it nearest to 1."""
    far = depth_range[1]
    if UNSCALED_FAR_DEPTHS[0] <= far <= UNSCALED_FAR_DEPTHS[1]:
        return 1.0
    return math.ldexp(1.0, -round(math.log2(far)))


def _choose_range(given: Any, found: tuple[float, float] | None, *, sparse_given: bool) -> tuple[float, float]:
    """The ``depth_range`` given (checked), else the one ``found`` from the hints, else an error
    that says why there is none."""
    if given is not None:
        return _check_range(given)
    if found is not None:
        return found
    why = "sparse_depth holds no measurement in the reference view's field of view" if sparse_given else "no sparse_depth was given"
    raise ValueError(f"depth_range: needed to place the depth hypotheses, since {why} (pass depth_range=(min, max))")


def _padded(x: torch.Tensor, height: int, width: int, mode: str) -> torch.Tensor:
    """``x [..,h,w]`` padded on the right and bottom to ``height x width``."""
    pad = (0, width - x.shape[-1], 0, height - x.shape[-2])
    return F.pad(x, pad, mode=mode) if any(pad) else x


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


class DepthEstimator:
    """A network (an :class:`mvg.models.MVSModel`, or a :class:`mvg.baselines.HintBaseline`) with
    the hint mode it was trained for, called on one reference view and its sources at a time.

    Args:
        model: the network, in eval mode on ``device`` (moved there).
        guidance: hint mode, one of ``"none"``, ``"g"``, ``"mvg"``, ``"fmvg"``.
        device: where the network runs (None: CUDA if available, else the CPU).
        num_depths: depth hypotheses ``D`` (``mvg eval``'s default).
        num_views: views per prediction in :meth:`reconstruct` (the reference and its nearest
            sources); :meth:`from_checkpoint` takes the checkpoint's.
        amp: float16 autocast on CUDA.
        num_threads: threads of the hint core (None: its default).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        *,
        guidance: str,
        device: str | torch.device | None = None,
        num_depths: int | None = None,
        num_views: int = 5,
        amp: bool = False,
        num_threads: int | None = None,
    ) -> None:
        if guidance not in GUIDANCE_MODES:
            raise ValueError(f"guidance: expected one of {GUIDANCE_MODES}, got {guidance!r}")
        if getattr(model, "guided", False) != (guidance != "none"):
            kind = "a guided" if getattr(model, "guided", False) else "an unguided"
            raise ValueError(f"guidance: {kind} network needs {'a hint mode' if kind == 'a guided' else 'none'}, got {guidance!r}")
        num_depths = NUM_DEPTHS if num_depths is None else num_depths
        if isinstance(num_depths, bool) or not isinstance(num_depths, int) or num_depths < 1:
            raise ValueError(f"num_depths: expected an integer >= 1, got {num_depths!r}")
        if isinstance(num_views, bool) or not isinstance(num_views, int) or num_views < 2:
            raise ValueError(f"num_views: expected an integer >= 2 (a reference and a source), got {num_views!r}")
        self.num_views = num_views
        self.device = resolve_device("auto" if device is None else str(device))
        self.model = model.to(self.device).eval()
        self.guidance = guidance
        self.num_depths = num_depths
        self.amp = bool(amp)
        self.num_threads = num_threads

    @classmethod
    def from_checkpoint(
        cls, path: str | Path | None = None, *, device: str | torch.device | None = None, **options: Any
    ) -> "DepthEstimator":
        """The network of an mvg checkpoint (None: the recommended model shipped with mvg), with
        the hint mode and views per sample it was trained with (as ``mvg eval`` takes them).
        ``options``: those of the class (``num_depths``, ``num_views``, ``amp``, ``num_threads``)."""
        if path is None:
            path = packaged_checkpoint(DEMO_CHECKPOINTS["fmvg"], option="path")
        model, checkpoint = load_model(path, "cpu")
        data = data_config_for_checkpoint(checkpoint, "")
        options = {"num_views": data.num_views, **options}
        return cls(model, guidance=data.guidance, device=device, **options)

    @classmethod
    def from_baseline(
        cls, name: str, *, guidance: str = "fmvg", device: str | torch.device | None = None, **options: Any
    ) -> "DepthEstimator":
        """A no-network baseline of :mod:`mvg.baselines` (``"interpolation"``, ``"prior"``,
        ``"bilateral"``) filling the hints of ``guidance`` (a hint mode other than ``"none"``)."""
        if guidance == "none":
            raise ValueError("guidance: a baseline fills the hints, so it needs a hint mode ('g', 'mvg' or 'fmvg'), got 'none'")
        return cls(build_baseline(name), guidance=guidance, device=device, **options)

    def _aggregate(self, sparse: np.ndarray, intrinsics: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
        """Every view's ``sparse [V,H,W]`` in the reference view ``[H,W]`` float32, through the
        occlusion filter in hint mode ``"fmvg"``."""
        filter = "occlusion" if self.guidance == "fmvg" else None
        return aggregate_hints(sparse, intrinsics, cam_from_world, filter=filter, num_threads=self.num_threads)

    def __call__(
        self,
        images: Any,
        intrinsics: Any,
        cam_from_world: Any,
        sparse_depth: Any = None,
        *,
        depth_range: tuple[float, float] | None = None,
    ) -> DepthPrediction:
        """Depth of view 0 from ``images [V,H,W,3]``, ``intrinsics [V,3,3]``, ``cam_from_world
        [V,4,4]`` and ``sparse_depth [V,H,W]`` or ``[H,W]`` (see the module docs); ``depth_range``
        ``(min, max)`` or None (from the hints; then ``sparse_depth`` must hold some)."""
        rgb = _images(images)
        views, height, width = rgb.shape[:3]
        k = _cameras(intrinsics, "intrinsics", views, 3)
        pose = _cameras(cam_from_world, "cam_from_world", views, 4)
        hints = np.zeros((height, width), np.float32)
        found = None
        sparse = None if sparse_depth is None else _sparse_depth(sparse_depth, views, height, width)
        multi_view = self.guidance in ("mvg", "fmvg")
        if sparse is not None and (multi_view or depth_range is None):
            aggregated = self._aggregate(sparse, k, pose)
            found = depth_range_from(aggregated)
            if multi_view:
                hints = aggregated
        if sparse is not None and self.guidance == "g":
            hints = sparse[0]
        lo, hi = _choose_range(depth_range, found, sparse_given=sparse is not None)
        if self.guidance != "none" and not hints.any():
            if is_baseline(self.model):
                log.warning("no hint reaches the reference view: the %s baseline fills nothing (zero depth)", self.model.name)
            else:
                log.info("no hint reaches the reference view: the network runs without hints")
        scale = scene_scale((lo, hi))
        batch = self._batch(rgb, k, pose, hints, (lo, hi), scale=scale)
        _, outputs = next(predict(self.model, [batch], device=self.device, amp=self.amp, progress=False))
        out = {name: outputs[name][0, :height, :width].contiguous() for name in ("depth", "confidence")}
        if scale != 1.0:
            depth = out["depth"]  # scaled back by a power of two (exact), which float32 may not hold
            out["depth"] = (depth.to(torch.float64) * (1.0 / scale)).to(depth.dtype)
        invalid = int((~torch.isfinite(out["depth"])).sum())
        if invalid:
            log.warning("%d of %d depth values are not finite (depth range %g to %g)", invalid, height * width, lo, hi)
        out["hints"] = torch.from_numpy(np.ascontiguousarray(hints))
        kind: dict[str, Any] = (
            {name: value.to(images.device) for name, value in out.items()}
            if isinstance(images, torch.Tensor)
            else {name: value.numpy() for name, value in out.items()}
        )
        return DepthPrediction(kind["depth"], kind["confidence"], kind["hints"], (lo, hi))

    def _batch(
        self,
        rgb: np.ndarray,
        k: np.ndarray,
        pose: np.ndarray,
        hints: np.ndarray,
        depth_range: tuple[float, float],
        *,
        scale: float = 1.0,
    ) -> dict[str, torch.Tensor]:
        """The collated one-sample batch ``mvg eval`` would build, padded to :data:`PAD_MULTIPLE`:
        ``images [1,V,3,H',W']``, ``intrinsics [1,V,3,3]``, ``cam_from_world [1,V,4,4]`` (in the
        reference camera's frame), ``ref_cam_from_world [1,4,4]``,
        ``depth_values [1,D]``, ``depth_min [1]``, ``depth_max [1]``, ``hints [1,1,H',W']``; with
        the scene scaled by ``scale`` (hints, depth range and translations; :func:`scene_scale`)."""
        height, width = rgb.shape[1:3]
        pad_h, pad_w = _round_up(height, PAD_MULTIPLE), _round_up(width, PAD_MULTIPLE)
        lo, hi = depth_range
        if scale != 1.0:
            lo, hi = lo * scale, hi * scale
            hints = (hints.astype(np.float64) * scale).astype(np.float32)
            pose = pose.copy()
            pose[:, :3, 3] *= scale
        images = torch.from_numpy(np.ascontiguousarray(rgb.transpose(0, 3, 1, 2)))
        cam_from_ref, ref_cam_from_world = poses_from_reference(pose)
        return {
            "images": _padded(images, pad_h, pad_w, "replicate")[None],
            "intrinsics": torch.from_numpy(k.astype(np.float32))[None],
            "cam_from_world": cam_from_ref[None],
            "ref_cam_from_world": ref_cam_from_world[None],
            "depth_values": depth_hypotheses(lo, hi, self.num_depths)[None],
            "depth_min": torch.tensor([lo], dtype=torch.float32),
            "depth_max": torch.tensor([hi], dtype=torch.float32),
            "hints": _padded(torch.from_numpy(np.ascontiguousarray(hints)), pad_h, pad_w, "constant")[None, None],
        }

    def reconstruct(
        self,
        images: Any,
        intrinsics: Any,
        cam_from_world: Any,
        sparse_depth: Any = None,
        *,
        sources: Mapping[int, Sequence[int]] | None = None,
        depth_range: tuple[float, float] | None = None,
        fusion: Any = None,
        progress: bool = True,
    ) -> Reconstruction:
        """Depth for every frame of a sequence, fused into one point cloud (as ``mvg reconstruct``).

        Args:
            images, intrinsics, cam_from_world, sparse_depth: ``[N,H,W,3]``, ``[N,3,3]``,
                ``[N,4,4]``, ``[N,H,W]`` or None, as for a call, for the ``N`` frames.
            sources: ``{reference frame: [source frames, best first]}`` (a ``pair.txt``); None:
                every frame, with the other frames whose optical axis is within 45 degrees of
                its own, nearest camera centre first (:func:`mvg.data.datasets.rank_sources_by_pose`).
            depth_range: one ``(min, max)`` for every frame, or None (each frame's from its hints).
            fusion: a :class:`mvg.fusion.FusionConfig` (None: its defaults, PatchmatchNet's).
            progress: log or show progress over the frames.
        """
        rgb = _images(images)
        frames, height, width = rgb.shape[:3]
        k = _cameras(intrinsics, "intrinsics", frames, 3)
        pose = _cameras(cam_from_world, "cam_from_world", frames, 4)
        sparse = None if sparse_depth is None else _sparse_depth(sparse_depth, frames, height, width)
        if sources is None:
            ranked = rank_sources_by_pose(np.linalg.inv(pose))
            sources = {i: others for i, others in enumerate(ranked) if others}
        pairs = _check_sources(sources, frames)
        colours = np.round(rgb * 255).astype(np.uint8)
        depths: dict[int, DepthPrediction] = {}
        views: dict[int, Any] = {}
        for ref in track(list(pairs), desc="reconstruct", unit="frame", enabled=progress):
            sub = [ref, *pairs[ref][: self.num_views - 1]]
            result = self(rgb[sub], k[sub], pose[sub], None if sparse is None else sparse[sub], depth_range=depth_range)
            depths[ref] = result
            views[ref] = ViewDepth(result.depth, k[ref], pose[ref], result.confidence, colours[ref])
        cloud = fuse_depth_maps(views, pairs, fusion if fusion is not None else FusionConfig(), progress=progress)
        return Reconstruction(depths, pairs, cloud)


def _check_sources(sources: Mapping[int, Sequence[int]], frames: int) -> dict[int, list[int]]:
    """``sources`` as ``{frame: [frames]}``, each index in ``[0, frames)``, none its own source."""
    if not isinstance(sources, Mapping) or not sources:
        raise ValueError(f"sources: expected {{reference frame: [source frames]}} with at least one reference, got {sources!r}")
    pairs: dict[int, list[int]] = {}
    for ref, others in sources.items():
        ids = [int(ref), *(int(o) for o in others)]
        bad = [i for i in ids if not 0 <= i < frames]
        if bad:
            raise ValueError(f"sources: frame indices must be in [0, {frames}), got {bad} (reference {ref})")
        if len(ids) < 2 or ids[0] in ids[1:]:
            raise ValueError(f"sources[{ref}]: expected at least one source frame other than the reference, got {list(others)}")
        pairs[ids[0]] = ids[1:]
    return pairs


__all__ = [
    "DEPTH_LIMITS",
    "PAD_MULTIPLE",
    "UNSCALED_FAR_DEPTHS",
    "DepthEstimator",
    "DepthPrediction",
    "Reconstruction",
    "restart_random_draws",
    "scene_scale",
]
