"""``mvg sfm``: photos (or an existing COLMAP model) to an mvg scene with SfM points as hints.

::

    mvg sfm --images DIR --out SCENE [--camera-model SIMPLE_RADIAL] [--single-camera] [--max-image-size N]
    mvg sfm --colmap MODEL_DIR --images DIR --out SCENE [--max-image-size N]

The scene is in the MVSNet layout (``images/``, ``cams/``, ``pair.txt``, ``hints/``,
``image_names.txt``), ready for ``mvg reconstruct --scene SCENE --hints sfm --out DIR``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from mvg.extras import require
from mvg.sfm import CAMERA_MODELS, MATCHERS, SfmOptions, sfm_scene_from_colmap, sfm_scene_from_images


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg sfm``."""
    default = SfmOptions()
    parser.add_argument("--images", type=Path, required=True, help="folder with the photos (png, jpg, tif, bmp)")
    parser.add_argument("--out", type=Path, required=True, help="scene folder to write (MVSNet layout)")
    parser.add_argument(
        "--colmap", type=Path, default=None, metavar="MODEL_DIR",
        help="use this existing COLMAP model (text or binary) instead of running SfM",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing, non-empty --out folder")
    sfm = parser.add_argument_group("structure from motion (photos only)")
    sfm.add_argument("--camera-model", choices=CAMERA_MODELS, default=default.camera_model, help="COLMAP camera model")
    sfm.add_argument("--single-camera", action="store_true", help="all photos share one camera (same lens and zoom)")
    sfm.add_argument(
        "--matcher", choices=MATCHERS, default=default.matcher,
        help="auto: exhaustive up to 100 images, else sequential (video frames, in name order)",
    )
    sfm.add_argument(
        "--refine-principal-point", action="store_true",
        help="let bundle adjustment refine the principal point (default: kept at the image centre)",
    )
    sfm.add_argument("--max-features", type=_positive_int, default=default.max_num_features, help="SIFT features per image")
    sfm.add_argument("--min-registered", type=_positive_int, default=default.min_registered, help="fewer registered images is an error")
    sfm.add_argument("--threads", type=_positive_int, default=None, help="CPU threads for COLMAP (default: all cores)")
    sfm.add_argument("--seed", type=int, default=default.seed, help="seed of COLMAP's random number generators")
    scene = parser.add_argument_group("scene")
    scene.add_argument(
        "--max-image-size", type=_positive_int, default=None, metavar="N",
        help="longest image side in px for features and for the written scene (default: original size)",
    )
    scene.add_argument("--min-track", type=_positive_int, default=default.min_track, help="hints: points seen by at least this many views")
    scene.add_argument(
        "--max-reproj-error", type=_positive_float, default=math.inf, metavar="PX",
        help="hints: points whose mean reprojection error is at most this, px of the written images (default: all)",
    )
    scene.add_argument("--num-source-views", type=_positive_int, default=default.num_source_views, help="source views per view in pair.txt")
    scene.add_argument("--num-depths", type=_positive_int, default=default.num_depths, help="depth hypotheses on the cam-file depth line")


def _options(args: argparse.Namespace):  # -> mvg.sfm.SfmOptions

    return SfmOptions(
        camera_model=args.camera_model,
        single_camera=args.single_camera,
        max_image_size=args.max_image_size,
        matcher=args.matcher,
        max_num_features=args.max_features,
        refine_principal_point=args.refine_principal_point,
        min_registered=args.min_registered,
        min_track=args.min_track,
        max_reproj_error=args.max_reproj_error,
        num_source_views=args.num_source_views,
        num_depths=args.num_depths,
        num_threads=args.threads,
        seed=args.seed,
    )


def run(args: argparse.Namespace) -> int:
    """Run ``mvg sfm``; prints a summary table and returns 0.

    Without pycolmap it raises :class:`mvg.errors.MissingDependencyError` (``mvg sfm: error: ...``,
    exit status 2) before anything is written.
    """
    require("pycolmap", extra="sfm", command="mvg sfm")

    options = _options(args)
    if args.colmap is not None:
        summary = sfm_scene_from_colmap(args.colmap, args.images, args.out, options, overwrite=args.overwrite)
    else:
        summary = sfm_scene_from_images(args.images, args.out, options, overwrite=args.overwrite)
    hints = summary.num_hints
    rows = [
        ("scene", str(summary.scene)),
        ("registered images", f"{len(summary.registered)} / {summary.num_images}"),
        ("3D points", str(summary.num_points)),
        ("hints per view", f"{min(hints)} .. {max(hints)} (median {sorted(hints)[len(hints) // 2]})"),
        ("depth range", f"{summary.depth_ranges[:, 0].min():.4g} .. {summary.depth_ranges[:, 1].max():.4g}"),
        ("mean reprojection error", f"{summary.mean_reproj_error:.3f} px"),
    ]
    if summary.unregistered:
        rows.append(("not registered", ", ".join(summary.unregistered)))
    width = max(len(name) for name, _ in rows)
    print("\n".join(f"{name:<{width}}  {value}" for name, value in rows))
    return 0
