"""What PatchmatchNet's guided initialisation buys, on a procedural scene (``mvg.data.synth``).

1. **Coverage** (no training): at stage 1 (1/8 resolution) of a 512x640 scene with 3 % ground-truth
   hints, the distance from each pixel's true inverse depth to its nearest initial hypothesis, in
   units of one stratum of the unguided initialisation (``(1/d_min - 1/d_max) / 48``), for the
   unguided initialisation (the baseline) and the guided one, over all pixels and over the pixels
   that have a hint at that stage, with both hint downsampling modes.
2. **Training** (short overfit, one scene at a small resolution): unguided, guided as the authors
   (first iteration of each stage), and guided with the guided initialisation, trained identically;
   the training-mode error of the last PatchMatch stage (1/2 resolution, mean of the last 10 steps)
   and of the refined depth, and the refined depth's error in eval mode, in depth units.

    python bench/patchmatch_guided_init.py                  # both parts
    python bench/patchmatch_guided_init.py --steps 150 --train-size 128 160
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from typing import Any

import torch

from mvg.data.synth import generate_scene
from mvg.geometry import scale_intrinsics
from mvg.models import build_model
from mvg.models.patchmatchnet import initial_samples
from mvg.modulation import downsample_hints

LOG = logging.getLogger("bench.patchmatch_guided_init")


def scene_batch(seed: int, height: int, width: int, views: int, density: float) -> dict[str, Any]:
    """A collated one-sample batch of a synthetic scene with ``density`` GT hints in the reference."""
    scene = generate_scene(seed, num_views=views, height=height, width=width)
    depth = torch.from_numpy(scene.depths[0]).float()
    gen = torch.Generator().manual_seed(seed)
    keep = (torch.rand(depth.shape, generator=gen) < density) & (depth > 0)
    intrinsics = torch.from_numpy(scene.intrinsics).float()
    stages = {}
    for s in (1, 2, 4, 8):
        d = depth[::s, ::s]
        stages[str(s)] = {"intrinsics": scale_intrinsics(intrinsics, 1 / s)[None], "depth": d[None], "mask": (d > 0)[None]}
    return {
        "images": torch.from_numpy(scene.images).float().permute(0, 3, 1, 2)[None] / 255.0,
        "intrinsics": intrinsics[None],
        "cam_from_world": torch.from_numpy(scene.cam_from_world).float()[None],
        "depth": depth[None],
        "mask": (depth > 0)[None],
        "depth_values": torch.linspace(scene.depth_min, scene.depth_max, 129)[:-1][None],
        "depth_min": torch.tensor([scene.depth_min]),
        "depth_max": torch.tensor([scene.depth_max]),
        "hints": torch.where(keep, depth, torch.zeros(()))[None, None],
        "stages": stages,
    }


def coverage(batch: dict[str, Any], mode: str, *, num: int = 48, guided_num: int = 16, band: float = 0.05) -> dict[str, float]:
    """Distance to the nearest initial hypothesis at stage 1, in strata, unguided vs guided init.

    Returns the mean over all pixels with ground truth and over those with a stage hint, for both
    initialisations, and the fraction of pixels with a stage hint.
    """
    height, width = batch["images"].shape[-2:]
    size = (height // 8, width // 8)
    truth = batch["stages"]["8"]["depth"][0]
    hints = downsample_hints(batch["hints"][:, :1], size, mode)
    stratum = float(1 / batch["depth_min"] - 1 / batch["depth_max"]) / num
    valid = truth > 0
    hinted = valid & (hints[0, 0] > 0)
    out = {"hinted_fraction": float(hinted.sum() / valid.sum())}
    for label, guided in (("unguided", False), ("guided", True)):
        samples = initial_samples(
            batch["depth_min"], batch["depth_max"], num, size,
            hints=hints if guided else None, num_guided=guided_num if guided else 0, band=band,
        )[0]  # fmt: skip
        distance = (1 / samples - 1 / truth.clamp_min(1e-6)).abs().amin(dim=0) / stratum
        out[f"{label}_all"] = float(distance[valid].mean())
        out[f"{label}_hinted"] = float(distance[hinted].mean())
    return out


def overfit(batch: dict[str, Any], guided: bool, config: dict[str, Any], steps: int, seed: int) -> dict[str, float]:
    torch.manual_seed(seed)
    model = build_model("patchmatchnet", guided=guided, **config).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    history: dict[str, list[float]] = {"2": [], "1": []}

    def error(pred: torch.Tensor, key: str) -> float:
        gt, mask = batch["stages"][key]["depth"], batch["stages"][key]["mask"]
        return float((pred.detach() - gt).abs()[mask].mean())

    for _ in range(steps):
        optimiser.zero_grad()
        outputs = model(batch)
        loss, _ = model.loss(outputs, batch)
        loss.backward()
        optimiser.step()
        for key in history:
            history[key].append(error(outputs["stage_depths"][key], key))
    with torch.no_grad():
        refined = model.eval()(batch)["depth"]
    return {
        "train_half": sum(history["2"][-10:]) / 10,
        "train_full": sum(history["1"][-10:]) / 10,
        "eval_full": error(refined, "1"),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=3, help="synthetic scene (and weight) seed")
    parser.add_argument("--density", type=float, default=0.03)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--train-size", type=int, nargs=2, default=(128, 160), metavar=("H", "W"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-training", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    torch.set_num_threads(args.threads)

    batch = scene_batch(args.seed, 512, 640, args.views, args.density)
    print(f"coverage at stage 1 (64x80), scene {args.seed}, {100 * args.density:.0f} % hints: mean distance from the")
    print("true inverse depth to the nearest initial hypothesis, in strata of the unguided initialisation")
    print(f"  {'hint downsampling':<20}{'hinted px':>10}{'all: unguided':>15}{'guided':>8}{'hinted px: unguided':>21}{'guided':>8}")
    for mode in ("sparse", "nearest"):
        c = coverage(batch, mode)
        print(
            f"  {mode:<20}{100 * c['hinted_fraction']:>9.1f}%{c['unguided_all']:>15.3f}{c['guided_all']:>8.3f}"
            f"{c['unguided_hinted']:>21.3f}{c['guided_hinted']:>8.3f}"
        )
    if args.skip_training:
        return 0

    height, width = args.train_size
    small = scene_batch(args.seed, height, width, args.views, 0.1)
    print(f"\noverfit, {args.steps} steps at {height}x{width}, 10 % GT hints (depth units; lower is better):")
    print(f"  {'variant':<26}{'train 1/2':>10}{'train full':>11}{'eval full':>10}{'time s':>8}")
    variants = (("unguided (baseline)", False, {}), ("guided (authors)", True, {}), ("guided + guided init", True, {"guided_init": True}))
    for label, guided, config in variants:
        start = time.perf_counter()
        result = overfit(small, guided, config, args.steps, args.seed)
        seconds = time.perf_counter() - start
        print(f"  {label:<26}{result['train_half']:>10.4f}{result['train_full']:>11.4f}{result['eval_full']:>10.4f}{seconds:>8.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
