"""What the recommended model costs against the unguided network's forward alone, and per part.

On HoloLens test keyframes at their native 352x512 with 4 views (``../shared/data/dvmvs-hololens``;
``--data`` for another sequence in that layout), fmvg hints at ``--density``, this times in
alternating rounds, so that load changes on a shared machine hit both alike:

- ``network``: the unguided DTU PatchmatchNet's forward (``mvg/checkpoints/patchmatchnet-dtu.pt``);
- ``pipeline``: the recommended model's whole forward (``mvg/checkpoints/recommended.pt``), whose
  network is the same one;

and, once per round, each part of the pipeline after its network: the hint clean-up, the fills (of the
cleaned hints, and of the raw ones where the clean-up dropped any: two fills then), the chooser's
features and the chooser. It prints the best-of-N time of each, the ratio
``pipeline / network`` (target: at most 1.3x) and each part's share of the network's time.

    python bench/pipeline.py [--repeat 5] [--density 0.001] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import default_collate

REPO = Path(__file__).resolve().parents[1]
HOLOLENS = REPO.parent / "shared" / "data" / "dvmvs-hololens"
TARGET = 1.3


def _timed(run: Callable[[], Any]) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def load_batch(root: Path, density: float, index: int) -> dict[str, Any]:
    """One HoloLens test keyframe (frames 00087 on), native size, 4 views, fmvg hints, seed 0."""
    from mvg.config import DataConfig
    from mvg.data.datasets import build_dataset

    options = {"keyframes": "keyframes/keyframe+hololens-dataset+000+nmeas+3", "frames": "00087:"}
    config = DataConfig(root=str(root), layout="rgbd", poses="world_from_cam", depth_scale=1000.0, guidance="fmvg",
                        density=density, num_views=4, seed=0, options=options)  # fmt: skip
    return default_collate([build_dataset(config)[index]])


def main(argv: list[str] | None = None) -> int:
    from mvg.checkpoint import load_model
    from mvg.evaluate import restart_random_draws
    from mvg.models.pipeline import HintPipeline, choice_features

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=HOLOLENS)
    parser.add_argument("--density", type=float, default=0.001)
    parser.add_argument("--frame", type=int, default=0, help="which test keyframe")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    if not args.data.is_dir():
        print(f"{args.data}: the HoloLens sequence is not here; nothing to time", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    checkpoints = REPO / "mvg" / "checkpoints"
    network, _ = load_model(checkpoints / "patchmatchnet-dtu.pt")
    pipeline, _ = load_model(checkpoints / "recommended.pt")
    if not isinstance(pipeline, HintPipeline):
        raise TypeError(f"recommended.pt: expected a hint_pipeline, got {pipeline.name}")
    network.eval()
    pipeline.eval()
    batch = load_batch(args.data, args.density, args.frame)
    height, width = batch["images"].shape[-2:]
    times: dict[str, list[float]] = {k: [] for k in ("network", "pipeline", "clean", "fills", "features", "chooser")}
    with torch.inference_mode():
        net_out = network(batch)  # warm-up
        pipeline(batch)
        for _ in range(args.repeat):
            restart_random_draws(network)
            times["network"].append(_timed(lambda: network(batch)))
            restart_random_draws(pipeline)
            times["pipeline"].append(_timed(lambda: pipeline(batch)))
            raw = pipeline.hints(batch)
            times["clean"].append(_timed(lambda: pipeline.clean_hints(raw)))
            hints = pipeline.clean_hints(raw)
            image = batch["images"][:, 0]
            depth, confidence = net_out["depth"], net_out["confidence"]
            times["fills"].append(_timed(lambda: pipeline.fills(image, raw, hints, depth)))
            fill, raw_fill = pipeline.fills(image, raw, hints, depth)
            feats = choice_features(image, hints, depth, confidence, fill, raw, raw_fill)
            times["features"].append(_timed(lambda: choice_features(image, hints, depth, confidence, fill, raw, raw_fill)))
            times["chooser"].append(_timed(lambda: pipeline.chooser(feats)))
    best = {k: min(v) for k, v in times.items()}
    hint_count = int((batch["hints"] > 0).sum())
    dropped = int(((batch["hints"] > 0) & ~(pipeline.clean_hints(pipeline.hints(batch)) > 0)).sum())
    print(f"HoloLens test keyframe {args.frame}, {height}x{width}, 4 views, fmvg hints at {args.density:g} ({hint_count} hints, {dropped} dropped by the clean-up), "
          f"{args.threads} threads, best of {args.repeat}")  # fmt: skip
    print(f"{'part':<12}{'seconds':>10}{'/ network':>12}")
    for name, value in best.items():
        print(f"{name:<12}{value:>10.3f}{value / best['network']:>11.2f}x")
    ratio = best["pipeline"] / best["network"]
    verdict = "met" if ratio <= TARGET else "missed"
    print(f"pipeline / network = {ratio:.2f}x (target <= {TARGET}x: {verdict})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
