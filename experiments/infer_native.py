"""The in-memory estimator (:class:`mvg.infer.DepthEstimator`) at the native size of real frames,
every pixel: the recommended model against interpolating the same hints and the colour-guided fill,
on the HoloLens test keyframes (the last 40 % of the sequence, 540x360, 4 views).

``mvg eval`` centre-crops a frame to a multiple of 32 (512x352 here) and scores that crop; the
estimator pads instead and returns every pixel, so this also shows what the padded border costs:
``err_rel_0.02_nonhint`` over the whole frame, over the 512x352 centre crop, and over the border
outside it. Hints: 3 % of every view's sensor depth (``sample_hints``, seed = the keyframe's
position), aggregated and filtered (fmvg), the same draws for every method.

With ``--cloud`` it instead reconstructs every frame of the test part (``DepthEstimator.reconstruct``:
sources by pose, PatchmatchNet's fusion thresholds, as ``mvg reconstruct``) and scores the fused
cloud against the sensor depth of all those frames (``mvg reconstruct --json``'s accuracy,
completeness and F-score at 1 % of the scene size).

    python experiments/infer_native.py [--limit N] [--threads 2] [--cloud] [--report-only]

Writes ``experiments/results/infer_native.json`` and the sections :data:`TITLE` and
:data:`CLOUD_TITLE` of docs/results/density.md, and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from runner import HOLOLENS, RESULTS, hololens, write_results_section  # noqa: E402

METHODS = ("recommended", "interpolation", "bilateral")
REGIONS = ("frame", "crop", "border")
TITLE = "Every pixel at native size: the in-memory estimator on the HoloLens test keyframes"
CLOUD_TITLE = "Fused point clouds at native size: every HoloLens test frame"
CLOUD_METRICS = ("accuracy", "completeness", "fscore", "num_pred")


def region_masks(height: int, width: int, stride: int = 32) -> dict[str, np.ndarray]:
    """``frame`` (all pixels), ``crop`` (``mvg eval``'s centre crop to a multiple of ``stride``) and
    ``border`` (the rest), as ``[H,W]`` masks."""
    from mvg.data.transforms import fit_transform

    t = fit_transform(height, width, None, None, stride)
    crop = np.zeros((height, width), bool)
    crop[t.top : t.top + t.height, t.left : t.left + t.width] = True
    return {"frame": np.ones_like(crop), "crop": crop, "border": ~crop}


def err_nonhint(depth: np.ndarray, gt: np.ndarray, hints: np.ndarray, region: np.ndarray, threshold: float = 0.02) -> tuple[int, int]:
    """``(bad, counted)`` pixels: valid GT, not a hint, inside ``region``."""
    counted = region & (gt > 0) & ~(hints > 0)
    bad = counted & (np.abs(depth - gt) > threshold * gt)
    return int(bad.sum()), int(counted.sum())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limit", type=int, default=None, help="first N test keyframes only")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--density", type=float, default=0.03)
    parser.add_argument("--cloud", action="store_true", help="reconstruct and score the fused clouds (instead of the depth part)")
    parser.add_argument("--report-only", action="store_true", help="rewrite the sections from the saved JSON")
    args = parser.parse_args(argv)
    out = RESULTS / "infer_native.json"
    if not args.report_only:
        import torch

        from mvg.fsutil import atomic_write_text

        torch.set_num_threads(args.threads)
        saved = json.loads(out.read_text()) if out.is_file() else {}
        result = {**saved, "cloud": measure_cloud(args)} if args.cloud else {**saved, **measure(args)}
        atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    result = json.loads(out.read_text())
    if "err_rel_0.02_nonhint" in result:
        report(result)
    if "cloud" in result:
        report_cloud(result["cloud"])
    return 0


def test_part():
    """The HoloLens test part (:data:`runner.HOLOLENS_PARTS`) as an RGB-D dataset of 4-view keyframes."""
    from mvg.data import RGBDSequenceDataset

    return RGBDSequenceDataset(HOLOLENS, poses="world_from_cam", depth_scale=1000, num_views=4, **hololens("test"))


def estimators() -> dict:
    """The compared methods by name (:data:`METHODS`), on the CPU."""
    from mvg.infer import DepthEstimator

    return {
        "recommended": DepthEstimator.from_checkpoint(device="cpu"),
        "interpolation": DepthEstimator.from_baseline("interpolation", guidance="fmvg", num_views=4, device="cpu"),
        "bilateral": DepthEstimator.from_baseline("bilateral", guidance="fmvg", num_views=4, device="cpu"),
    }


def measure_cloud(args: argparse.Namespace) -> dict:
    """Reconstruct every test frame with every method; the fused clouds' metrics and times."""
    from mvg.commands.reconstruct import cloud_metrics
    from mvg.geometry import depth_to_points
    from mvg.hints import sample_hints
    import torch

    dataset = test_part()
    frames = [dataset.read_frame(p) for p in range(len(dataset.image_paths))][: args.limit]
    depths = np.stack([f.depth for f in frames])
    images = np.stack([f.image for f in frames])
    intrinsics = np.stack([f.intrinsics for f in frames])
    cam_from_world = np.stack([f.cam_from_world for f in frames])
    sparse = np.stack([sample_hints(d, args.density, seed=i) for i, d in enumerate(depths)])
    points = depth_to_points(torch.from_numpy(depths.astype(np.float64)), torch.from_numpy(intrinsics), torch.from_numpy(cam_from_world)).numpy()
    reference = points[depths > 0]
    out: dict = {"frames": len(frames), "size": list(depths.shape[1:]), "density": args.density, "threads": args.threads}
    for method, estimator in estimators().items():
        start = time.perf_counter()
        scene = estimator.reconstruct(images, intrinsics, cam_from_world, sparse, progress=False)
        seconds = time.perf_counter() - start
        out[method] = {**cloud_metrics(scene.cloud.points, reference), "seconds": seconds, "references": len(scene.depths)}
        print(f"{method}: {len(scene.cloud)} points, {seconds:.0f} s", file=sys.stderr)
    return out


def report_cloud(result: dict) -> None:
    """Write the section :data:`CLOUD_TITLE` and print it."""
    height, width = result["size"]
    lines = [
        f"`python experiments/infer_native.py --cloud` ({result['frames']} frames at {width}x{height}, "
        f"{result['density']:.0%} hints from each frame's sensor depth, fmvg; each frame a reference with its 3 "
        "nearest frames that look the same way; PatchmatchNet's fusion thresholds; against the sensor depth of every "
        f"frame, F-score at 1 % of the scene size; {result['threads']} CPU threads):",
        "",
        "| method | accuracy (m) | completeness (m) | F-score | points | s |",
        "|---|---|---|---|---|---|",
        *(
            f"| {m} | {result[m]['accuracy']:.4f} | {result[m]['completeness']:.4f} | {result[m]['fscore']:.3f} | "
            f"{result[m]['num_pred']:.0f} | {result[m]['seconds']:.0f} |"
            for m in METHODS
        ),
    ]
    body = "\n".join(lines)
    write_results_section(CLOUD_TITLE, body)
    print(body)


def measure(args: argparse.Namespace) -> dict:
    """Run every method on every test keyframe; the pooled error rates and times."""

    from mvg.hints import sample_hints

    dataset = test_part()
    estimators_by_name = estimators()
    counts = {m: {r: [0, 0] for r in REGIONS} for m in METHODS}
    seconds = {m: 0.0 for m in METHODS}
    refs = dataset.samples[: args.limit]
    size = None
    for index, ref in enumerate(refs):
        views = [dataset.read_frame(p) for p in [ref.ref, *ref.sources[:3]]]
        depths = np.stack([v.depth for v in views])
        sparse = sample_hints(depths, args.density, seed=index)
        images = np.stack([v.image for v in views])
        intrinsics = np.stack([v.intrinsics for v in views])
        cam_from_world = np.stack([v.cam_from_world for v in views])
        regions = region_masks(*depths.shape[1:])
        size = depths.shape[1:]
        for method, estimator in estimators_by_name.items():
            start = time.perf_counter()
            result = estimator(images, intrinsics, cam_from_world, sparse)
            seconds[method] += time.perf_counter() - start
            for name, mask in regions.items():
                bad, counted = err_nonhint(result.depth, depths[0], result.hints, mask)
                counts[method][name][0] += bad
                counts[method][name][1] += counted
        print(f"keyframe {index + 1}/{len(refs)}", file=sys.stderr)
    table = {
        m: {r: counts[m][r][0] / max(counts[m][r][1], 1) for r in REGIONS} | {"seconds_per_frame": seconds[m] / len(refs)}
        for m in METHODS
    }
    return {"frames": len(refs), "size": list(size or ()), "density": args.density, "threads": args.threads, "err_rel_0.02_nonhint": table}


def report(result: dict) -> None:
    """Write the section :data:`TITLE` and print it."""
    table, (height, width) = result["err_rel_0.02_nonhint"], result["size"]
    frames, density, threads = result["frames"], result["density"], result["threads"]
    lines = [
        f"`python experiments/infer_native.py` ({frames} keyframes at {width}x{height}, 4 views, {density:.0%} fmvg hints "
        f"from every view's sensor depth, the same draws for every method; {threads} CPU threads). "
        "`err_rel_0.02` on the pixels without a hint, pooled over the whole frame, over `mvg eval`'s centre crop to a "
        "multiple of 32, and over the border outside it, which `mvg eval` never scores and `mvg.infer` pads:",
        "",
        "| method | frame | crop | border | s per frame |",
        "|---|---|---|---|---|",
        *(f"| {m} | " + " | ".join(f"{table[m][r]:.4f}" for r in REGIONS) + f" | {table[m]['seconds_per_frame']:.2f} |" for m in METHODS),
        "",
        "recommended: `DepthEstimator.from_checkpoint()`; interpolation and bilateral: `DepthEstimator.from_baseline`.",
    ]
    body = "\n".join(lines)
    write_results_section(TITLE, body)
    print(body)


if __name__ == "__main__":
    raise SystemExit(main())
