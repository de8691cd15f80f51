"""``mvg demo``: guided vs unguided multi-view stereo on a generated scene, with nothing to download.

::

    mvg demo [--out mvg-demo] [--scene SCENE] [--scene-views 5 --height 128 --width 160 --scene-seed 0]
             [--unguided CKPT --guided CKPT]

1. generates a procedural scene with exact depth (:mod:`mvg.data.synth`) into ``OUT/scene``, or
   uses ``--scene SCENE`` (MVSNet layout; metrics need its ``depths/``);
2. runs the two networks shipped with mvg, ``mvg/checkpoints/patchmatchnet-dtu.pt`` (the
   upstream DTU-trained PatchmatchNet, unguided) and ``mvg/checkpoints/recommended.pt`` (the
   recommended model: guided by filtered multi-view hints), or
   ``--unguided``/``--guided``, on every view with the same hints;
3. fuses each network's depth maps into ``OUT/unguided.ply`` and ``OUT/guided.ply``;
4. writes ``OUT/panels/NAME.png`` per view (a row each for the ground truth with the hints,
   the unguided and the guided depth, each beside the reference image, with their relative
   errors; colour bars in metres, or scene units for ``--scene``, and in relative error) and
   ``OUT/metrics.json``, and prints the depth and point-cloud metrics side by side, under the
   checkpoints they come from.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from mvg.checkpoint import load_model
from mvg.commands.eval import add_data_arguments, data_config, describe
from mvg.commands.reconstruct import (
    ScenePrediction,
    add_fusion_arguments,
    check_scene,
    choose_hint_source,
    cloud_metrics,
    finite_json,
    fusion_config,
    gt_cloud,
    predict_scene,
    prediction_depth_metrics,
)
from mvg.data.datasets import build_dataset
from mvg.data.synth import generate_scene, write_scene
from mvg.device import resolve_device
from mvg.evaluate import format_comparison
from mvg.fsutil import atomic_write_text
from mvg.fusion import fuse_depth_maps, write_ply
from mvg.packaged import DEMO_CHECKPOINTS, packaged_checkpoint
from mvg.viz import depth_panel, save_png

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg demo``."""
    parser.add_argument("--out", type=Path, default=Path("mvg-demo"), help="output folder (default: mvg-demo)")
    parser.add_argument("--scene", type=Path, default=None, help="run on this scene instead of a generated one")
    parser.add_argument("--unguided", type=Path, default=None, metavar="CKPT", help="instead of the packaged patchmatchnet-dtu.pt")
    parser.add_argument("--guided", type=Path, default=None, metavar="CKPT", help="instead of the packaged recommended.pt")
    gen = parser.add_argument_group("generated scene")
    gen.add_argument("--scene-views", type=int, default=5, help="views of the generated scene")
    gen.add_argument("--height", type=int, default=128, help="image height of the generated scene")
    gen.add_argument("--width", type=int, default=160, help="image width of the generated scene")
    gen.add_argument("--scene-seed", type=int, default=0, help="seed of the generated scene")
    add_data_arguments(parser)
    add_fusion_arguments(parser)


def _print_results(
    depth: dict[str, dict[str, float]] | None, cloud: dict[str, dict[str, float]] | None, sources: dict[str, str]
) -> None:
    """The tables; ``sources``: column label -> what it is (checkpoint, network, hints)."""
    width = max(len(label) for label in sources)
    for label, source in sources.items():
        print(f"{label + ':':<{width + 1}} {source}")
    print()
    if depth is not None:
        print("depth metrics over all valid-GT pixels (abs thresholds in scene units)")
        print(format_comparison(depth))
        print("\nthe same over the pixels that are not hints")
        print(format_comparison(depth, suffix="_nonhint"))
    if cloud is not None:
        names = list(cloud)
        print("\npoint cloud vs the GT depth of all views (scene units; F-score at 1 % of the scene size)")
        print(f"{'metric':<22}" + "".join(f"{n:>14}" for n in names))
        for key in ("accuracy", "completeness", "overall", "precision", "recall", "fscore", "num_pred"):
            print(f"{key:<22}" + "".join(f"{cloud[n][key]:>14.4g}" for n in names))


def _checkpoints(args: argparse.Namespace) -> dict[str, Path]:
    """``{"none": unguided, "fmvg": guided}`` checkpoint paths (given or packaged)."""
    given = {"none": args.unguided, "fmvg": args.guided}
    options = {"none": "--unguided", "fmvg": "--guided"}
    return {
        name: given[name] if given[name] is not None else packaged_checkpoint(file, option=options[name])
        for name, file in DEMO_CHECKPOINTS.items()
    }


def _scene(args: argparse.Namespace) -> Path:
    """``--scene``, or a generated scene written to ``OUT/scene``."""
    if args.scene is not None:
        return args.scene

    scene_dir = args.out / "scene"
    log.info("generating a %dx%d scene with %d views into %s", args.height, args.width, args.scene_views, scene_dir)
    scene = generate_scene(args.scene_seed, num_views=args.scene_views, height=args.height, width=args.width)
    return write_scene(scene, scene_dir)


def _all_metrics(predictions: dict[str, ScenePrediction], clouds: dict[str, Any]) -> dict[str, Any]:
    """Depth metrics per network and point-cloud metrics against the GT depth of all views."""
    depth: dict[str, dict[str, float]] | None = {}
    for label, prediction in predictions.items():
        m = prediction_depth_metrics(prediction)
        depth = None if m is None or depth is None else {**depth, label: m}
    reference = gt_cloud(predictions["guided"])
    cloud = None
    if reference is not None and len(reference):
        cloud = {label: cloud_metrics(c.points, reference) for label, c in clouds.items()}
    return {"depth": depth, "cloud": cloud}


def _write_panels(predictions: dict[str, ScenePrediction], labels: dict[str, str], folder: Path, unit: str) -> None:
    """``folder/NAME.png`` per view: a row per prediction (labelled ``labels[key]``) under the
    ground truth and the guided run's hints."""
    guided = predictions["guided"]
    for view_id, view in guided.views.items():
        lo, hi = guided.depth_range[view_id]
        depths = {labels[key]: p.views[view_id].depth for key, p in predictions.items()}
        hints = guided.hints[view_id] if guided.hints[view_id] is not None else np.zeros_like(view.depth)
        panel = depth_panel(view.image, depths, depth_min=lo, depth_max=hi, gt=guided.gt[view_id], hints=hints, unit=unit)
        save_png(folder / f"{guided.names[view_id]}.png", panel)


def run(args: argparse.Namespace) -> int:
    """Generate (or read) the scene, run both networks, fuse, draw, print."""
    fusion = fusion_config(args)
    ckpts = _checkpoints(args)  # fail before any work
    out: Path = args.out
    scene_dir = _scene(args)
    pairs = check_scene(scene_dir)
    choose_hint_source(args, scene_dir)
    device = resolve_device(args.device)
    models = {name: load_model(path, device) for name, path in ckpts.items()}
    guided_model, guided_ckpt = models["fmvg"]
    base = getattr(guided_model, "network", guided_model)  # a blend or a pipeline: the network inside
    base = getattr(base, "guided_net", base)  # a fallback: its guided network
    if not guided_model.guided or models["none"][0].guided or models["none"][0].name != base.name:
        log.warning("the demo checkpoints are not an unguided/guided pair of one network")
    data = data_config(args, guided_ckpt, scene_dir)
    dataset = build_dataset(data)  # the same hints for both
    labels = {"none": "unguided", "fmvg": "guided"}
    sources = {labels[n]: f"{ckpts[n].name}: {describe(m, data)}" for n, (m, _) in models.items()}
    predictions = {}
    for name, (model, _) in models.items():
        label = labels[name]
        log.info("running %s (%s) on %d views", label, sources[label], len(dataset))
        predictions[label] = predict_scene(model, dataset, device=device, workers=args.workers, desc=f"{label} ({model.name})")
    clouds = {}
    for label, prediction in predictions.items():
        log.info("fusing the %s depth maps into %s", label, out / f"{label}.ply")
        clouds[label] = fuse_depth_maps(prediction.views, pairs, fusion)
        write_ply(out / f"{label}.ply", clouds[label].points, clouds[label].colors)
    unit = "scene units" if args.scene is not None else "m"  # generated scenes are metric
    _write_panels(predictions, {label: f"{label}: {source}" for label, source in sources.items()}, out / "panels", unit)
    metrics = _all_metrics(predictions, clouds)
    result = {"scene": str(scene_dir), "checkpoints": {labels[n]: str(path) for n, path in ckpts.items()}, **metrics}
    atomic_write_text(out / "metrics.json", json.dumps(finite_json(result), indent=2, allow_nan=False) + "\n")
    _print_results(metrics["depth"], metrics["cloud"], sources)
    print(f"\nwrote {out / 'guided.ply'}, {out / 'unguided.ply'}, {out / 'panels'}/, {out / 'metrics.json'}")
    return 0
