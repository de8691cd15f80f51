"""``mvg reconstruct``: depth for every reference view of a scene, fused into a coloured point cloud.

::

    mvg reconstruct --scene SCENE --out DIR [--ckpt CKPT --guidance fmvg --density 0.03 --frames 3:7 --limit N
                    --min-views 3 --min-confidence 0.8 --max-reproj-error 1 --max-rel-depth-error 0.01]
    mvg reconstruct --scene SCENE --out DIR --baseline interpolation|prior|bilateral --guidance fmvg --density 0.03 [...]
    mvg reconstruct --scene SEQUENCE --out DIR --layout rgbd --poses world_from_cam [--depth-scale 1000] [...]

Without ``--ckpt`` the recommended model shipped with mvg (``mvg/checkpoints/recommended.pt``)
is used; ``--baseline NAME`` uses a no-network baseline of :mod:`mvg.baselines` instead (the
hints filled; ``--guidance`` and ``--density`` required, confidence 1, so ``--min-confidence``
keeps every pixel and the fusion filters by geometric consistency alone). ``--out`` is required
(nothing is written into the scene's folder, which may be shared or read-only). Writes
``OUT/fused.ply``, and per reference frame, named after it (an MVSNet scene's view id
``00000003``, an RGB-D sequence's image stem): ``OUT/depth_est/NAME.pfm``,
``OUT/confidence/NAME.pfm`` and ``OUT/pictures/NAME.png`` (the reference image beside the depth,
the hints and, where the scene has ground truth, its relative error; colour bars in scene units
and in relative error). ``--frames`` and ``--limit`` choose the frames, as for ``mvg eval``. The
fusion thresholds default to PatchmatchNet's (used by the paper).

A scene is an MVSNet folder (``images/``, ``cams/``, ``pair.txt``), or with ``--layout rgbd`` an
RGB-D sequence (:class:`mvg.data.RGBDSequenceDataset`: frames, depth maps, poses; the hints are
sampled from its depth maps): every frame with enough sources is a reference, and the fusion checks
its sources and then every other frame that looks the same way, nearest first (:func:`fusion_pairs`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvg.commands.eval import add_baseline_argument, add_data_arguments, add_layout_arguments, describe, layout_overrides
from mvg.commands.eval import limited, load_predictor, make_loader, predictor_data_config
from mvg.data.datasets import build_dataset, rank_sources_by_pose
from mvg.device import resolve_device
from mvg.errors import DataError
from mvg.evaluate import DepthMetrics, predict, save_prediction
from mvg.fsutil import atomic_write_text
from mvg.fusion import FusionConfig, fuse_depth_maps, pairs_from_file, views_from_batch, write_ply
from mvg.geometry import depth_to_points
from mvg.packaged import DEMO_CHECKPOINTS, packaged_checkpoint
from mvg.viz import depth_panel, save_png

log = logging.getLogger(__name__)


def add_fusion_arguments(parser: argparse.ArgumentParser) -> None:
    d = FusionConfig()
    group = parser.add_argument_group("fusion (geometric consistency)")
    group.add_argument("--min-views", type=int, default=d.min_consistent_views, help="consistent source views needed")
    group.add_argument("--min-confidence", type=float, default=d.min_confidence, help="photometric confidence threshold")
    group.add_argument("--max-reproj-error", type=float, default=d.max_reproj_error, help="pixels")
    group.add_argument("--max-rel-depth-error", type=float, default=d.max_rel_depth_error, help="relative")
    group.add_argument("--max-source-views", type=int, default=d.max_source_views, help="sources checked per view")
    group.add_argument("--prune-radius", type=float, default=None, help="drop near-duplicate points within this distance")


def fusion_config(args: argparse.Namespace):
    return FusionConfig(
        max_reproj_error=args.max_reproj_error,
        max_rel_depth_error=args.max_rel_depth_error,
        min_confidence=args.min_confidence,
        min_consistent_views=args.min_views,
        max_source_views=args.max_source_views,
        prune_radius=args.prune_radius,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg reconstruct``."""
    parser.add_argument("--scene", type=Path, required=True, help="scene folder (MVSNet layout, or an RGB-D sequence with --layout rgbd)")
    add_layout_arguments(parser)
    parser.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: the packaged recommended model, mvg/checkpoints/recommended.pt)")
    add_baseline_argument(parser, "instead of a checkpoint")
    parser.add_argument(
        "--out", type=Path, required=True,
        help="output folder (required: nothing is written into the scene's folder, which may be shared or read-only)",
    )  # fmt: skip
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="reconstruct only the first N reference frames")
    parser.add_argument(
        "--json", type=Path, default=None, metavar="FILE",
        help="write depth metrics and point-cloud accuracy/completeness against the scene's GT depth",
    )  # fmt: skip
    add_data_arguments(parser)
    add_fusion_arguments(parser)


@dataclass
class ScenePrediction:
    """Per reference view: the :class:`mvg.fusion.ViewDepth` and what the pictures need
    (``names``: the frame names that output files are named after)."""

    views: dict[int, Any] = field(default_factory=dict)
    names: dict[int, str] = field(default_factory=dict)
    hints: dict[int, Any] = field(default_factory=dict)
    gt: dict[int, Any] = field(default_factory=dict)
    depth_range: dict[int, tuple[float, float]] = field(default_factory=dict)
    scene: str = ""


def choose_hint_source(args: argparse.Namespace, scene: Path) -> None:
    """Without ``--hints``: a scene with SfM points but no GT depth (from `mvg sfm`) uses its points."""
    if args.hints is None and not (scene / "depths").is_dir() and (scene / "hints").is_dir():
        log.info("%s has SfM points and no depth maps: the hints are its SfM points", scene)
        args.hints = "sfm"


def check_scene(scene: Path) -> dict[int, list[int]]:
    """The scene's view pairs; a clear error when it is not a multi-view scene."""
    if not scene.is_dir():
        raise DataError(scene, "scene folder not found")
    pair_file = scene / "pair.txt"
    if not pair_file.is_file():
        raise DataError(pair_file, "missing (a scene needs images/, cams/ and pair.txt)")
    pairs = pairs_from_file(pair_file)
    views = set(pairs) | {s for sources in pairs.values() for s in sources}
    if len(views) < 2 or not any(pairs.values()):
        raise DataError(scene, f"a multi-view scene needs at least 2 views with sources, found {len(views)} view(s)")
    return pairs


def fusion_pairs(dataset: Any) -> dict[int, list[int]]:
    """The sources the fusion checks for each reference of an RGB-D sequence ``dataset``: the
    sample's own, then every other frame within 45 degrees of its axis, nearest first
    (:func:`mvg.data.datasets.rank_sources_by_pose`), as a ``pair.txt`` lists up to 10."""
    ranked = rank_sources_by_pose(np.linalg.inv(dataset.cam_from_world))
    pairs = {}
    for sample in dataset.samples:
        own = list(sample.sources)
        pairs[sample.ref] = own + [f for f in ranked[sample.ref] if f not in own]
    return pairs


def predict_scene(
    model: Any, dataset: Any, *, device: Any, workers: int = 0, limit: int | None = None, desc: str | None = None
) -> ScenePrediction:
    """Run ``model`` on every sample (reference view) of a one-scene ``dataset`` (its first
    ``limit``); ``desc`` labels the progress (default: the model's name)."""
    out = ScenePrediction()
    loader = make_loader(limited(dataset, limit), batch_size=1, workers=workers)
    amp = getattr(device, "type", "") == "cuda"
    for batch, outputs in predict(model, loader, device=device, amp=amp, desc=desc or model.name):
        for b, (view_id, view) in enumerate(views_from_batch(batch, outputs)):
            out.views[view_id] = view
            out.names[view_id] = dataset.frame_name(view_id)
            out.hints[view_id] = batch["hints"][b, 0].numpy() if "hints" in batch else None
            mask = batch["mask"][b].bool()
            out.gt[view_id] = (batch["depth"][b] * mask).numpy() if bool(mask.any()) else None
            out.depth_range[view_id] = (float(batch["depth_min"][b]), float(batch["depth_max"][b]))
            out.scene = str(batch["scene"][b])
    return out


def save_predictions(prediction: ScenePrediction, out: Path, label: str) -> None:
    """``out/depth_est``, ``out/confidence`` (PFM) and ``out/pictures`` (PNG: the reference image,
    hints, depth and, with ground truth, its error; the depth row labelled ``label``) per view,
    each named after its frame."""
    for view_id, view in prediction.views.items():
        name = prediction.names[view_id]
        depth = torch.from_numpy(view.depth)
        conf = torch.from_numpy(view.confidence) if view.confidence is not None else torch.ones_like(depth)
        save_prediction(out.parent, out.name, name, depth, conf)
        lo, hi = prediction.depth_range[view_id]
        picture = depth_panel(
            view.image, {label: view.depth}, depth_min=lo, depth_max=hi, gt=prediction.gt[view_id], hints=prediction.hints[view_id]
        )
        save_png(out / "pictures" / f"{name}.png", picture)


def gt_cloud(prediction: ScenePrediction) -> np.ndarray | None:
    """``[N,3]`` world points of every view's GT depth (None if a view has no GT)."""
    clouds = []
    for view_id, gt in prediction.gt.items():
        if gt is None:
            return None
        view = prediction.views[view_id]
        pts = depth_to_points(
            torch.from_numpy(gt.astype(np.float64))[None],
            torch.from_numpy(view.intrinsics)[None],
            torch.from_numpy(view.cam_from_world)[None],
        )[0].numpy()
        clouds.append(pts[gt > 0])
    return np.concatenate(clouds) if clouds else None


def prediction_depth_metrics(prediction: ScenePrediction) -> dict[str, float] | None:
    """Depth metrics (:class:`mvg.evaluate.DepthMetrics`) over every view, None without GT."""
    acc = DepthMetrics()
    for view_id, view in prediction.views.items():
        gt = prediction.gt[view_id]
        if gt is None:
            return None
        acc.update(view.depth, gt, prediction.hints[view_id])
    return acc.compute()


def cloud_metrics(points: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Accuracy/completeness of ``points [N,3]`` against ``reference [M,3]`` (scene units), with
    distances capped at 10 % and the F-score threshold at 1 % of the scene's size (the median
    distance of the reference points to their centroid), so any scene unit works; ``scale`` is
    that size."""
    # lazy: scipy (only the point-cloud metrics need it)
    from mvg.pointcloud import accuracy_completeness

    scale = float(np.median(np.linalg.norm(reference - reference.mean(0), axis=1)))
    m = accuracy_completeness(points, reference, max_distance=0.1 * scale, threshold=0.01 * scale)
    return {**{k: float(v) for k, v in m.to_dict().items()}, "scale": scale}


def finite_json(value: Any) -> Any:
    """``value`` with NaN/inf floats replaced by None, recursively (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def run(args: argparse.Namespace) -> int:
    """Predict, fuse, write the PLY; print the number of points."""
    fusion = fusion_config(args)
    rgbd = args.layout == "rgbd"
    pairs = None if rgbd else check_scene(args.scene)
    device = resolve_device(args.device)
    default = None if args.ckpt is not None or args.baseline is not None else packaged_checkpoint(DEMO_CHECKPOINTS["fmvg"])
    model, checkpoint = load_predictor(args, device, default_ckpt=default)
    source = args.ckpt or default
    if not rgbd:
        choose_hint_source(args, args.scene)
    data = predictor_data_config(args, model, checkpoint, args.scene, **layout_overrides(args))
    dataset = build_dataset(data)
    if pairs is None:
        pairs = fusion_pairs(dataset)
    out = args.out
    prediction = predict_scene(model, dataset, device=device, workers=args.workers, limit=args.limit)
    label = describe(model, data) if source is None else f"{source.name}: {describe(model, data)}"
    save_predictions(prediction, out, label)
    cloud = fuse_depth_maps(prediction.views, {ref: pairs[ref] for ref in prediction.views if ref in pairs}, fusion)
    write_ply(out / "fused.ply", cloud.points, cloud.colors)
    print(f"{out / 'fused.ply'}: {len(cloud)} points from {len(prediction.views)} views")
    if args.json is not None:
        _write_metrics(args.json, args.scene, prediction, cloud.points)
    return 0


def _write_metrics(path: Path, scene: Path, prediction: ScenePrediction, points: np.ndarray) -> None:
    """``path``: the scene's depth metrics and the fused cloud's accuracy/completeness against the
    GT depth of all views (null where the scene has no GT depth)."""
    reference = gt_cloud(prediction)
    if reference is not None and len(reference):
        log.info("cloud metrics: nearest neighbours of %d fused and %d GT points", len(points), len(reference))
    result = {
        "scene": str(scene),
        "views": len(prediction.views),
        "points": int(len(points)),
        "depth": prediction_depth_metrics(prediction),
        "cloud": cloud_metrics(points, reference) if reference is not None and len(reference) else None,
    }
    atomic_write_text(path, json.dumps(finite_json(result), indent=2, allow_nan=False) + "\n")
    log.info("metrics: %s", path)
