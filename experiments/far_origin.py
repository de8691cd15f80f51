"""Georeferenced poses: the in-memory estimator on the HoloLens test keyframes (540x360, 4 views,
3 % fmvg hints) with the poses as recorded and with the world's origin moved ``--offset`` away (a
UTM easting and northing by default), which must not change the depth: the recommended model, the
upstream DTU PatchmatchNet weights (unguided; the hints set the depth range) and interpolating the
hints.

The HoloLens rotations are rigid only to 4e-6, so this checks both the float32 poses of the
networks (a float32 step is 0.5 m at 5e6 m) and the inverses of slightly skewed rotations (``R^T t``
is off by 4e-6 |t|). Prints each method's ``err_rel_0.02_nonhint`` both ways and the largest depth
difference.

    python experiments/far_origin.py [--limit 5] [--step 5] [--offset 4.5e5,5e6,100] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from infer_native import err_nonhint, test_part  # noqa: E402


def moved(cam_from_world: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """``cam_from_world [..,4,4]`` in a world whose origin is ``offset`` away (points ``x`` become ``x + offset``)."""
    to_old = np.eye(4)
    to_old[:3, 3] = -offset
    return cam_from_world @ to_old


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, default=5, help="number of keyframes")
    parser.add_argument("--step", type=int, default=5, help="every STEP-th test keyframe")
    parser.add_argument("--offset", default="4.5e5,5e6,100", help="x,y,z of the moved origin (metres)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args(argv)
    import torch

    from mvg.hints import aggregate_hints, sample_hints
    from mvg.infer import DepthEstimator

    offset = np.array([float(v) for v in args.offset.split(",")])
    if offset.shape != (3,):
        parser.error("--offset: expected three numbers x,y,z")
    torch.set_num_threads(args.threads)
    dataset = test_part()
    checkpoints = Path(__file__).resolve().parents[1] / "mvg" / "checkpoints"
    estimators = {
        "recommended": DepthEstimator.from_checkpoint(device="cpu"),
        "upstream DTU PatchmatchNet": DepthEstimator.from_checkpoint(checkpoints / "patchmatchnet-dtu.pt", num_views=4, device="cpu"),
        "interpolation": DepthEstimator.from_baseline("interpolation", guidance="fmvg", num_views=4, device="cpu"),
    }
    counts = {(m, w): [0, 0] for m in estimators for w in ("as recorded", "moved")}
    largest = dict.fromkeys(estimators, 0.0)
    picks = list(range(0, len(dataset.samples), args.step))[: args.limit]
    for index in picks:
        sample = dataset.samples[index]
        views = [dataset.read_frame(p) for p in [sample.ref, *sample.sources[:3]]]
        depths = np.stack([v.depth for v in views])
        sparse = sample_hints(depths, 0.03, seed=index)
        images = np.stack([v.image for v in views])
        intrinsics = np.stack([v.intrinsics for v in views])
        poses = np.stack([v.cam_from_world for v in views])
        hints = aggregate_hints(sparse, intrinsics, poses, filter="occlusion")  # the pixels not scored, for every method
        for method, estimator in estimators.items():
            depth = {}
            for world, cams in (("as recorded", poses), ("moved", moved(poses, offset))):
                result = estimator(images, intrinsics, cams, sparse)
                depth[world] = result.depth
                bad, counted = err_nonhint(result.depth, depths[0], hints, np.ones(depths[0].shape, bool))
                counts[method, world][0] += bad
                counts[method, world][1] += counted
            largest[method] = max(largest[method], float(np.abs(depth["moved"] - depth["as recorded"]).max()))
    print(f"{len(picks)} HoloLens test keyframes, origin moved by {offset.tolist()} m; err_rel_0.02_nonhint:")
    print(f"  {'method':28s} {'as recorded':>12s} {'moved':>8s} {'largest depth change (m)':>26s}")
    for method in estimators:
        rates = [counts[method, w][0] / max(counts[method, w][1], 1) for w in ("as recorded", "moved")]
        print(f"  {method:28s} {rates[0]:12.4f} {rates[1]:8.4f} {largest[method]:26.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
