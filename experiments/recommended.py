"""The recommended model (``mvg/checkpoints/recommended.pt``): the robust guided PatchmatchNet
(``checkpoints/patchmatchnet-fmvg-dtu-robust.pt``, fine-tuned from the upstream DTU weights) blended
per pixel with its hints' dense prior by a trained U-Net head (:class:`mvg.models.blend.HintBlend`:
outlier hints dropped first, then ``log depth = w log prior + (1 - w) log mvs + r``; the prior is
``bilateral_mvs``: plane fits to each pixel's nearest hints weighted by similarity in
colour and in the network's own depth, :func:`mvg.hints.bilateral_fill` with
:data:`mvg.fills.BILATERAL_MVS`, so the network shows the prior where depth edges are); a sample
without hints goes to the upstream DTU-trained PatchmatchNet (``mvg/checkpoints/patchmatchnet-dtu.pt``),
the best unguided network the project has (the robust one is 2-33 % worse without hints).

The network stays frozen, so it runs once per training sample and hint draw, not once per step:

1. ``mvg fallback`` the two networks (``$MVG_RUNS/rec2/fallback.pt``: the robust guided one for
   samples with hints, the DTU one for samples without), then ``mvg blend --prior bilateral_mvs
   --network`` it: a fresh head (``$MVG_RUNS/rec2/blend0-bilateral_mvs.pt``);
2. cache: for the first 60 % of the HoloLens sequence (native 352x512, 4 views) and the synthetic
   256x320 train scenes (5 views), ``--draws`` (``--synth-draws``) passes over every sample, each with its own
   random hint condition (:data:`AUGMENT`: density log-uniform in [0.08 %, 12 %], relative noise up
   to 1.5 %, outliers up to 8 %, uniform or scan-line pattern; fmvg hints, seeds per (seed, pass,
   sample)), the hints cleaned (:meth:`HintBlend.clean_hints`) and the frozen network run on them
   once; stored under ``$MVG_RUNS/rec2/cache`` (resumable);
3. the head trained on random crops of the cached samples (:meth:`HintBlend.blend`, the code the
   model runs at inference), with the model's own loss (:meth:`HintBlend.depth_loss`: a robust
   log-depth loss at 2 %; L1 had the head trade many near-exact pixels for a few far-off ones and
   end behind its own prior on ``err_rel_0.02``), Adam with a cosine schedule, resumable from
   ``$MVG_RUNS/rec2/last.pt``;
4. exported (weights only) to ``mvg/checkpoints/recommended.pt`` (``--export trained``).

**What ships** (``--export untrained``, the default): the head as built, so the model is the
``bilateral_mvs`` prior of the outlier-cleaned hints (``w = 0.998``) and, where no hint exists, the DTU
PatchmatchNet. Trained 900 steps (``--export none``, with the plane prior), the head did
not beat its own prior on held-out
HoloLens frames (6 test keyframes, ``err_rel_0.02_nonhint``: 0.1 % 0.389 vs 0.372, 0.5 % 0.169 vs
0.159, lines 0.095 vs 0.095, noisy 0.102 vs 0.101, 3 % 0.053 vs 0.052), and an L1-trained one was
worse still (3 %: 0.083).

Then ``python experiments/density_sweep.py`` measures it against interpolation, the prior and the
best unguided network.

    python experiments/recommended.py [--draws 3] [--synth-draws 1] [--iters 900] [--export untrained|trained|none]
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import time
from pathlib import Path

import torch

from runner import HOLOLENS, REPO, RUNS, _mvg, configure_logging, hololens

from pretrained import synth256

log = logging.getLogger("recommended")

GUIDED = REPO / "checkpoints" / "patchmatchnet-fmvg-dtu-robust.pt"
UNGUIDED = REPO / "mvg" / "checkpoints" / "patchmatchnet-dtu.pt"
OUT = RUNS / "rec2"
AUGMENT = {"density": (0.0008, 0.12), "noise": (0.0, 0.015), "outliers": (0.0, 0.08),
           "patterns": ("uniform", "uniform", "lines")}  # fmt: skip
CROP = (192, 256)
PRIOR = "bilateral_mvs"  # the blend's dense prior (mvg.models.blend.BLEND_FILLS)


def data_configs() -> dict[str, object]:
    """name -> the :class:`mvg.config.DataConfig` of a training set (hints drawn per sample)."""
    from mvg.config import DataConfig

    options = {"hint_augment": AUGMENT}
    return {
        "hololens": DataConfig(root=str(HOLOLENS), layout="rgbd", guidance="fmvg", num_views=4, poses="world_from_cam",
                               depth_scale=1000.0, options={**options, **hololens("finetune")}),
        "synth": DataConfig(root=synth256(), guidance="fmvg", num_views=5, split="train", options=options),
    }  # fmt: skip


def network() -> Path:
    """The frozen network of the blend: :data:`GUIDED` with hints, :data:`UNGUIDED` without."""
    path = OUT / "fallback.pt"
    if not path.is_file():
        OUT.mkdir(parents=True, exist_ok=True)
        _mvg(["fallback", "--guided", str(GUIDED), "--unguided", str(UNGUIDED), "--out", str(path)], 2)
    return path


def blend0() -> Path:
    path = OUT / f"blend0-{PRIOR}.pt"
    if not path.is_file():
        _mvg(["blend", "--prior", PRIOR, "--network", str(network()), "--out", str(path)], 2)
    return path


def cache_part(model, name: str, data, draw: int) -> Path:
    """``$MVG_RUNS/rec2/cache/{name}-{draw}.pt``: every sample of ``data`` under pass ``draw``'s
    hints, with the frozen network's outputs on the cleaned hints (float16 images)."""
    from mvg.fsutil import atomic_path
    from mvg.data.datasets import build_dataset, set_epoch

    path = OUT / "cache" / f"{name}-{draw}.pt"
    if path.is_file():
        return path
    dataset = build_dataset(data, split="train")
    set_epoch(dataset, draw)
    samples, start = [], time.time()
    with torch.inference_mode():
        for index in range(len(dataset)):
            item = dataset[index]
            batch = {k: v[None] for k, v in item.items() if isinstance(v, torch.Tensor)}
            raw = model.hints(batch)
            hints = model.clean_hints(raw)
            outputs = model.network({**batch, "hints": hints})
            samples.append({
                "image": item["images"][0].half(), "raw_hints": raw[0], "hints": hints[0],
                "depth": outputs["depth"][0], "confidence": outputs["confidence"][0],
                "gt": item["depth"], "mask": item["mask"].bool(),
            })  # fmt: skip
    with atomic_path(path) as tmp:
        torch.save(samples, tmp)
    log.info("cached %s pass %d: %d samples in %.0f s", name, draw, len(samples), time.time() - start)
    return path


def random_crop(samples: list[dict], generator: torch.Generator, size: tuple[int, int]) -> dict[str, torch.Tensor]:
    """One batch: a random ``size`` crop of each sample (whole when smaller), stacked."""
    out: dict[str, list[torch.Tensor]] = {}
    for sample in samples:
        height, width = sample["gt"].shape
        ch, cw = min(size[0], height), min(size[1], width)
        top = int(torch.randint(height - ch + 1, (1,), generator=generator))
        left = int(torch.randint(width - cw + 1, (1,), generator=generator))
        for key, value in sample.items():
            out.setdefault(key, []).append(value[..., top : top + ch, left : left + cw].float())
    return {key: torch.stack(values) for key, values in out.items()}


def train_head(model, samples: list[dict], iters: int, *, batch_size: int, lr: float, seed: int) -> Path:
    """Train ``model.head`` on ``samples``; checkpoints to ``$MVG_RUNS/rec2/last.pt`` (resumed)."""
    from mvg.checkpoint import load_checkpoint, save_checkpoint

    last = OUT / "last.pt"
    optimizer = torch.optim.Adam(model.head.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / iters, 1.0))))
    step = 0
    if last.is_file():
        ckpt = load_checkpoint(last)
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        schedule.last_epoch = step
    model.head.train()
    model.network.eval()
    running, start = 0.0, time.time()
    while step < iters:
        generator = torch.Generator().manual_seed(seed * 1_000_003 + step)
        pick = torch.randint(len(samples), (batch_size,), generator=generator).tolist()
        batch = random_crop([samples[i] for i in pick], generator, CROP)
        outputs = model.blend(batch["image"], batch["raw_hints"], batch["hints"],
                              {"depth": batch["depth"], "confidence": batch["confidence"]})  # fmt: skip
        loss = model.depth_loss(outputs["depth"], batch["gt"], batch["mask"])
        optimizer.zero_grad(set_to_none=True)
        if loss.requires_grad:  # a batch whose crops hold no hint has nothing to train
            loss.backward()
            optimizer.step()
        schedule.step()
        step += 1
        running += float(loss.detach())
        if step % 25 == 0 or step == iters:
            log.info("step %d/%d loss %.5f lr %.2e (%.2f s/step)", step, iters, running / 25, schedule.get_last_lr()[0],
                     (time.time() - start) / 25)  # fmt: skip
            running, start = 0.0, time.time()
        if step % 100 == 0 or step == iters:
            save_checkpoint(last, model, optimizer=optimizer, step=step, config=model_config(iters, batch_size, lr, seed))
    return last


def model_config(iters: int, batch_size: int, lr: float, seed: int) -> dict:
    """The checkpoint's run config: the evaluation defaults a user gets (fmvg hints, 4 views) and
    how the head was trained (no data root: ``mvg eval --data`` names it)."""
    from mvg.checkpoint import load_checkpoint
    from mvg.config import from_dict, to_dict

    config = from_dict(load_checkpoint(blend0())["config"])
    data = dataclasses.replace(config.data, root="", options={}, num_views=4, density=0.03, guidance="fmvg")
    train = dataclasses.replace(config.train, iters=iters, batch_size=batch_size, lr=lr, seed=seed, out="")
    return to_dict(dataclasses.replace(config, data=data, train=train))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--draws", type=int, default=3, help="hint draws (passes) per HoloLens training sample")
    parser.add_argument("--synth-draws", type=int, default=1, help="hint draws per synthetic training sample")
    parser.add_argument("--iters", type=int, default=900)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-only", action="store_true", help="build the cache and stop")
    parser.add_argument("--export", choices=["trained", "untrained", "none"], default="untrained",
                        help="what becomes mvg/checkpoints/recommended.pt: the trained head, the head as built "
                             "(no cache, no training; what ships, see the module docs), or nothing")  # fmt: skip
    args = parser.parse_args(argv)
    configure_logging()
    from mvg.checkpoint import load_model

    model, _ = load_model(blend0())
    model.eval()
    dest = REPO / "mvg" / "checkpoints" / "recommended.pt"
    if args.export == "untrained":  # the head as built: the cleaned hints' prior, the network without hints
        from mvg.checkpoint import save_checkpoint

        path = save_checkpoint(dest, model, config=model_config(1, args.batch_size, args.lr, args.seed))  # iters >= 1: an untrained run
        print(f"wrote {path} (untrained head)")
        return 0
    samples: list[dict] = []
    draws = {"hololens": args.draws, "synth": args.synth_draws}
    for name, data in data_configs().items():
        for draw in range(draws[name]):
            samples += torch.load(cache_part(model, name, data, draw), weights_only=False)
    if args.cache_only:
        return 0
    last = train_head(model, samples, args.iters, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    if args.export == "trained":
        from runner import Row, export_weights

        path = export_weights(Row(last.parent.name, (), 0), dest)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
