"""``mvg eval``: depth metrics of a checkpoint, or of a no-network baseline, on a dataset.

::

    mvg eval --ckpt run/last.pt --data DIR [--layout mvsnet|rgbd --poses cam_from_world|world_from_cam
             --depth-scale 1000 --guidance fmvg --density 0.03 --seed 0 --views 3 --split test
             --frames 00087: --limit N --json metrics.json --save preds/]
    mvg eval --baseline interpolation|prior|bilateral --guidance fmvg --density 0.03 --data DIR [same options]

Hint mode, density, views and seed default to the values the checkpoint was trained with. A
baseline (:mod:`mvg.baselines`: the hints filled without a network) has no checkpoint to inherit
them from: ``--guidance`` (not ``none``) and ``--density`` are required, views and seed default
to 3 and 0. The metrics (see :mod:`mvg.evaluate`) are printed as a table over all valid-GT pixels
and over the non-hint ones; ``--json`` writes them with the names ``err_abs_1`` ... ``mae``, the
same with ``_nonhint``, and ``images`` (the same keys for a checkpoint and a baseline).

``--frames`` evaluates the frames it names only (:mod:`mvg.data.frames`: names, ``FIRST:LAST``
ranges, ``@FILE``), the others being absent (neither references nor sources), so a part of a
sequence is evaluated as if it were a folder of its own; ``--limit N`` then keeps the first N samples.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, Subset

from mvg.baselines import BASELINES, build_baseline, is_baseline
from mvg.checkpoint import load_model
from mvg.config import parse_assignment
from mvg.data.datasets import build_dataset
from mvg.device import resolve_device
from mvg.evaluate import data_config_for_baseline, data_config_for_checkpoint, evaluate, format_table
from mvg.fsutil import atomic_write_text

log = logging.getLogger(__name__)


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``eval``, ``reconstruct`` and ``demo`` for reading a dataset."""
    group = parser.add_argument_group("data and hints")
    group.add_argument("--guidance", help="hints: none, g, mvg or fmvg (default: as trained)")
    group.add_argument("--density", type=float, help="fraction of depth pixels sampled as hints, in [0, 1] (default: as trained)")
    group.add_argument("--hints", choices=("gt", "sfm"), default=None, help="hint source: sample the GT depth, or the scene's SfM points (hints/)")
    group.add_argument("--seed", type=int, help="seed of the hint sampling (default: as trained)")
    group.add_argument("--views", type=int, help="views per sample, reference + sources (default: as trained)")
    group.add_argument(
        "--frames", default=None, metavar="SELECTION",
        help="use only these frames, the others being absent: names (an RGB-D sequence's image stems, an MVSNet "
        "scene's view ids), FIRST:LAST ranges (both included; an end may be left out) or @FILE, joined by commas",
    )  # fmt: skip
    group.add_argument("--data-option", action="append", default=[], metavar="KEY=VALUE", help="extra dataset argument")
    group.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    group.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg eval``."""
    parser.add_argument("--ckpt", type=Path, default=None, help="checkpoint written by mvg train")
    add_baseline_argument(parser, "instead of --ckpt")
    parser.add_argument("--data", type=Path, required=True, help="scene folder or dataset root")
    add_layout_arguments(parser)
    parser.add_argument("--split", default=None, help="list of a dataset root (default: test.txt if present, else all)")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--limit", type=int, default=None, metavar="N", help="evaluate only the first N samples")
    parser.add_argument("--json", type=Path, default=None, help="write the metrics to this JSON file")
    parser.add_argument("--save", type=Path, default=None, metavar="DIR", help="write depth/confidence PFMs here")
    add_data_arguments(parser)


def add_layout_arguments(parser: argparse.ArgumentParser) -> None:
    """``--layout``, ``--poses`` and ``--depth-scale`` (``eval`` and ``reconstruct``)."""
    parser.add_argument("--layout", default="mvsnet", help="mvsnet (default) or rgbd")
    parser.add_argument("--poses", default=None, help="rgbd layout: cam_from_world or world_from_cam")
    parser.add_argument("--depth-scale", type=float, default=None, help="rgbd layout: depth PNG units per scene unit")


def layout_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The DataConfig fields of :func:`add_layout_arguments` (None = not given)."""
    return {"layout": args.layout, "poses": args.poses, "depth_scale": args.depth_scale}


def add_baseline_argument(parser: argparse.ArgumentParser, when: str) -> None:
    """``--baseline NAME`` (``eval`` and ``reconstruct``): a no-network baseline of :mod:`mvg.baselines`."""
    parser.add_argument(
        "--baseline", default=None, metavar="NAME",
        help=f"{when}: the hints filled without a network, 'interpolation' (linear over their Delaunay "
        "triangulation, nearest outside its hull), 'prior' (GuideNet's output=prior hint prior) or "
        "'bilateral' (plane fits to each pixel's nearest hints, weighted by distance and colour "
        "similarity); needs --guidance and --density",
    )  # fmt: skip


def _data_overrides(args: argparse.Namespace, **extra) -> dict:
    """The DataConfig fields the command line sets (None = not given)."""
    options = dict(parse_assignment(text) for text in args.data_option)
    if args.frames is not None:
        options["frames"] = args.frames
    return {
        "guidance": args.guidance,
        "density": args.density,
        "seed": args.seed,
        "num_views": args.views,
        "hint_source": args.hints,
        "options": options or None,
        **extra,
    }


def data_config(args: argparse.Namespace, checkpoint: dict, root: Path, **extra):
    """The DataConfig of the command line for ``checkpoint`` (see ``data_config_for_checkpoint``)."""
    return data_config_for_checkpoint(checkpoint, root, **_data_overrides(args, **extra))


def baseline_data_config(args: argparse.Namespace, baseline: str, root: Path, **extra):
    """The DataConfig of the command line for a baseline (see ``data_config_for_baseline``)."""
    return data_config_for_baseline(baseline, root, **_data_overrides(args, **extra))


def predictor_data_config(args: argparse.Namespace, model, checkpoint: dict | None, root: Path, **extra):
    """The DataConfig for what :func:`load_predictor` returned: a checkpoint's, or a baseline's."""
    if checkpoint is None:
        return baseline_data_config(args, model.name, root, **extra)
    return data_config(args, checkpoint, root, **extra)


def load_predictor(args: argparse.Namespace, device, *, default_ckpt: Path | None = None):
    """``(model, checkpoint)`` of ``--ckpt``, or ``(baseline, None)`` of ``--baseline`` (one of the
    two; ``default_ckpt`` when neither is given, an error when it is None)."""
    if args.baseline is not None:
        if args.ckpt is not None:
            raise ValueError(f"--ckpt/--baseline: give a checkpoint or a baseline, not both (got {args.ckpt} and {args.baseline!r})")
        if args.baseline not in BASELINES:
            raise ValueError(f"--baseline: expected one of {sorted(BASELINES)}, got {args.baseline!r}")
        return build_baseline(args.baseline).to(device), None
    path = args.ckpt if args.ckpt is not None else default_ckpt
    if path is None:
        raise ValueError("--ckpt: expected a checkpoint written by mvg train (or --baseline NAME for a no-network baseline)")
    return load_model(path, device)


def describe(model, data) -> str:
    """The title of a results table: the network (or baseline) and its hints (``hints none`` for an
    unguided network, whatever hints the data would have)."""
    kind = "baseline, no network" if is_baseline(model) else ("guided" if model.guided else "unguided")
    if not model.guided or not data.guided:
        return f"{model.name} ({kind}), hints none"
    if data.hint_source == "sfm":
        return f"{model.name} ({kind}), hints {data.guidance} from SfM points"
    return f"{model.name} ({kind}), hints {data.guidance} at density {data.density:g}"


def limited(dataset, limit: int | None):
    """``dataset``, or its first ``limit`` samples (``--limit``)."""
    if limit is None:
        return dataset
    if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
        raise ValueError(f"limit: expected >= 1 samples, got {limit}")
    return Subset(dataset, range(min(limit, len(dataset))))


def make_loader(dataset, *, batch_size: int = 1, workers: int = 0):
    """A sequential DataLoader (evaluation order = dataset order)."""
    if batch_size < 1 or workers < 0:
        raise ValueError(f"batch_size/workers: expected >= 1 and >= 0, got {batch_size} and {workers}")
    return DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers, generator=torch.Generator())


def run(args: argparse.Namespace) -> int:
    """Evaluate; print the table; optionally write JSON and predictions."""
    device = resolve_device(args.device)
    model, checkpoint = load_predictor(args, device)
    extra = {**layout_overrides(args), "split": args.split}
    data = predictor_data_config(args, model, checkpoint, args.data, **extra)
    if checkpoint is None:
        log.info("%s baseline: %s hints at density %g, %d views, seed %d", model.name, data.guidance, data.density, data.num_views, data.seed)
    if data.guided and not model.guided:
        log.warning("the checkpoint is an unguided %s: the %s hints are not used", model.name, data.guidance)
    dataset = build_dataset(data, split="test")  # test.txt of a dataset root, unless --split
    if len(dataset) == 0:
        raise ValueError(f"data: {args.data} has no samples to evaluate")
    loader = make_loader(limited(dataset, args.limit), batch_size=args.batch_size, workers=args.workers)
    metrics = evaluate(model, loader, device=device, amp=device.type == "cuda", save_dir=args.save)
    print(format_table(metrics, title=describe(model, data)))
    if args.json is not None:
        clean = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in metrics.items()}
        atomic_write_text(args.json, json.dumps(clean, indent=2) + "\n")
    return 0
