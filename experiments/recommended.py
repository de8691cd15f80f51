"""The recommended model (``mvg/checkpoints/recommended.pt``): a :class:`mvg.models.pipeline.HintPipeline`
around the upstream DTU-trained PatchmatchNet (``mvg/checkpoints/patchmatchnet-dtu.pt``, unguided),
its chooser trained here.

The network stays frozen and does not see the hints, so it runs once per training sample
(:mod:`guided_sets`' cache); only the fill and the chooser's features are computed per hint
condition:

1. for every sample of the training sets (:data:`TRAIN_SETS`: the HoloLens fine-tuning part, the 8
   Middlebury training scenes, every 6th synthetic training sample) and every hint condition of
   :data:`guided_sets.CONDITIONS` (densities 0-10 %, noisy and scan-line hints), with hint seed
   :data:`TRAIN_SEED` (not the evaluation's 0), the pipeline's own :meth:`HintPipeline.prepare`
   gives the candidates' depths (the network's, the fill of the cleaned hints, the fill of the
   hints as they came) and the features; ``--pixels`` random valid-GT pixels per sample and condition
   (drawn per (set, condition, sample)) become rows of a table, labelled by whether the network's
   and the fill's depth are within 2 % of the GT (``$MVG_RUNS/pipeline-table.pt``, resumable);
2. the chooser (:class:`mvg.models.pipeline.Chooser`) is trained on the table with
   :func:`mvg.models.pipeline.chooser_loss` (the model's own loss), Adam, ``--epochs`` passes;
3. exported (weights only) to ``mvg/checkpoints/recommended.pt``.

Then ``python experiments/density_sweep.py`` measures it on the evaluation sets.

    python experiments/recommended.py [--pixels 3000] [--epochs 20] [--hidden 32] [--out PATH]
"""

from __future__ import annotations

import argparse
import logging
import time
import zlib
from pathlib import Path

import guided_sets
import torch
from runner import REPO, RUNS, configure_logging

from mvg.checkpoint import save_checkpoint
from mvg.models.pipeline import CANDIDATES, FEATURES, HintPipeline, chooser_loss, right_labels

log = logging.getLogger("recommended")

TRAIN_SETS = ("hololens-train", "middlebury-train", "synth-train")
TRAIN_SEED = 1
TABLE = RUNS / "pipeline-table.pt"
EXPORT = REPO / "mvg" / "checkpoints" / "recommended.pt"


def sample_rows(model: HintPipeline, name: str, condition: str, pixels: int) -> list[dict[str, torch.Tensor]]:
    """The table rows of set ``name`` under ``condition``: per sample, ``pixels`` random valid-GT
    pixels' features ``[N, F]``, labels ``[N, K]`` and whether the sample has hints ``[N]``."""
    rows = []
    for index, batch in guided_sets.batches(name, condition, TRAIN_SEED):
        net = guided_sets.network_outputs(model, name, index, batch)
        with torch.inference_mode():
            depths, features, has_hints = model.prepare(batch, net["depth"], net["confidence"])
        gt, mask = batch["depth"].float(), batch["mask"].bool() & (batch["depth"] > 0)
        labels = right_labels(list(depths.unbind(1)), gt)
        where = mask[0].flatten().nonzero().flatten()
        seed = zlib.crc32(f"{name}/{condition}/{index}".encode())
        pick = where[torch.randperm(where.numel(), generator=torch.Generator().manual_seed(seed))[:pixels]]
        rows.append({
            "features": features[0].flatten(1)[:, pick].T.contiguous(),
            "labels": labels[0].flatten(1)[:, pick].T.contiguous(),
            "has_hints": has_hints.expand(pick.numel()).clone(),
        })  # fmt: skip
    return rows


def build_table(model: HintPipeline, pixels: int) -> dict[str, torch.Tensor]:
    """The training table (cached in :data:`TABLE` per set and condition)."""
    parts = torch.load(TABLE) if TABLE.is_file() else {}
    for name in TRAIN_SETS:
        for condition in guided_sets.CONDITIONS:
            key = f"{name}/{condition}/{pixels}"
            if key in parts:
                continue
            start = time.time()
            rows = sample_rows(model, name, condition, pixels)
            parts[key] = {k: torch.cat([r[k] for r in rows]) for k in rows[0]}
            log.info("%s: %d rows in %.0f s", key, parts[key]["labels"].shape[0], time.time() - start)
            tmp = TABLE.with_suffix(".tmp")
            torch.save(parts, tmp)
            tmp.replace(TABLE)
    chosen = [parts[f"{n}/{c}/{pixels}"] for n in TRAIN_SETS for c in guided_sets.CONDITIONS]
    return {k: torch.cat([p[k] for p in chosen]) for k in chosen[0]}


def train_chooser(model: HintPipeline, table: dict[str, torch.Tensor], *, epochs: int, batch: int = 8192, lr: float = 3e-3) -> None:
    """Fit ``model.chooser`` to ``table`` (:func:`chooser_loss` on the rows), seed 0."""
    features, labels, has_hints = table["features"].float(), table["labels"].float(), table["has_hints"]
    model.chooser.set_standardisation(features)
    generator = torch.Generator().manual_seed(0)
    optimizer = torch.optim.Adam(model.chooser.parameters(), lr=lr)
    steps = epochs * (features.shape[0] // batch)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    ones = torch.ones(batch, dtype=torch.bool)
    for epoch in range(epochs):
        order = torch.randperm(features.shape[0], generator=generator)
        total = 0.0
        for i in range(features.shape[0] // batch):
            rows = order[i * batch : (i + 1) * batch]
            logits = model.chooser.rows(features[rows])
            # rows as a [N, K, 1, 1] batch of one-pixel images, each its own sample
            loss = chooser_loss(logits[..., None, None], [labels[rows, k, None, None] for k in range(len(CANDIDATES))],
                                torch.ones(batch, 1, 1), ones[:, None, None], has_hints[rows])  # fmt: skip
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            total += float(loss.detach())
        log.info("epoch %d: loss %.4f", epoch + 1, total / max(1, features.shape[0] // batch))


def run_config(model: HintPipeline) -> dict:
    """The checkpoint's training config: what ``mvg eval`` and ``mvg reconstruct`` default to (fmvg
    hints at 3 %, 4 views, seed 0) and the chooser's training with the network frozen."""
    from mvg.compose import wrapper_run_config
    from mvg.config import from_dict, to_dict

    run = {"data": {"root": "", "guidance": "fmvg", "density": 0.03, "num_views": 4, "seed": 0}, "train": {}}
    config = wrapper_run_config(run, model, "", freeze=["network"])
    return to_dict(from_dict(config))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pixels", type=int, default=3000, help="table rows per sample and condition")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--hidden", type=int, default=32)
    parser.add_argument("--out", type=Path, default=EXPORT)
    args = parser.parse_args(argv)
    configure_logging()
    torch.set_num_threads(2)
    model = guided_sets.pipeline_for_cache()
    table = build_table(model, args.pixels)
    right = ", ".join(f"{c} {float(table['labels'][table['has_hints'], k].mean()):.3f}" for k, c in enumerate(CANDIDATES))
    log.info("table: %d rows, %d features; right (rows with hints): %s", table["labels"].shape[0], len(FEATURES), right)
    if args.hidden != model.config.hidden:
        from mvg.compose import pipeline_from_checkpoint
        from mvg.packaged import DEMO_CHECKPOINTS, packaged_checkpoint

        model, _ = pipeline_from_checkpoint(packaged_checkpoint(DEMO_CHECKPOINTS["none"]), hidden=args.hidden)
    train_chooser(model, table, epochs=args.epochs)
    path = save_checkpoint(args.out, model.eval(), config=run_config(model), extra={"trained_by": "experiments/recommended.py"})
    log.info("exported %s (%.0f KB)", path, path.stat().st_size / 1024)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
