"""The recommended model (``checkpoints/recommended.pt``): a guided PatchmatchNet fine-tuned from the
upstream DTU weights, blended per pixel with its hints' dense prior (:mod:`mvg.models.blend`).

1. the network: ``pt-patchmatchnet-rand`` of ``experiments/pretrained.py`` (the upstream
   DTU-trained PatchmatchNet fine-tuned with a random hint density per sample, none for a quarter
   of them, on the synthetic scenes and the first 60 % of the HoloLens sequence);
2. ``mvg blend --network`` it: a fresh blend head, the network frozen;
3. the head trained on the synthetic 256x320 scenes, then on the HoloLens fine-tuning part at its
   native 352x512, with random hint conditions per sample (density log-uniform in [0.1 %, 10 %],
   relative noise up to 1 %, outliers up to 5 %);
4. exported (weights only) to ``checkpoints/recommended.pt`` (``--no-export``: left in
   ``$MVG_RUNS/rec-blend``; session 7 measured it with ``density_sweep.py --recommended`` and did not
   ship it: it stays behind its own prior, see docs/results/density.md).

Then ``python experiments/density_sweep.py`` measures it against interpolation and the prior.

    python experiments/recommended.py [--synth-iters 150] [--hololens-iters 100]
"""

from __future__ import annotations

import argparse
import sys

from runner import REPO, RUNS, Row, _mvg, configure_logging, export_weights, hololens_parts, train

from pretrained import synth256

NETWORK = "pt-patchmatchnet-rand"
AUGMENT = "{density: [0.001, 0.1], noise: [0.0, 0.01], outliers: [0.0, 0.05]}"
COMMON = ("--model", "hint_blend", "--guidance", "fmvg", "--lr", "1e-3", "--workers", "1", "--checkpoint-every", "25",
          "--log-every", "10", "--set", f"data.options.hint_augment={AUGMENT}", "--set", "train.freeze=[network]")  # fmt: skip


def blend_init() -> str:
    """``$MVG_RUNS/rec-blend0/last.pt``: the network with an untrained head (the row ``rec-blend0``)."""
    last = RUNS / "rec-blend0" / "last.pt"
    if not last.is_file():
        last.parent.mkdir(parents=True, exist_ok=True)
        _mvg(["blend", "--network", str(RUNS / NETWORK / "last.pt"), "--out", str(last)], 1)
    return "rec-blend0"


def rows(synth_iters: int, hololens_iters: int, finetune_root: str) -> list[Row]:
    synth = Row("rec-blend-synth", (*COMMON, "--data", synth256(), "--split", "train", "--views", "5"), synth_iters,
                init=blend_init())  # fmt: skip
    tune = Row(
        "rec-blend",
        (*COMMON, "--data", finetune_root, "--layout", "rgbd", "--poses", "world_from_cam", "--depth-scale", "1000",
         "--views", "4", "--set", "data.options.keyframes=keyframes.txt"),
        hololens_iters,
        init=synth.name,
    )  # fmt: skip
    return [synth, tune]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--synth-iters", type=int, default=150)
    parser.add_argument("--hololens-iters", type=int, default=100)
    parser.add_argument("--no-export", action="store_true", help="train only; leave checkpoints/ as it is")
    args = parser.parse_args(argv)
    configure_logging()
    finetune_root, _ = hololens_parts(0.6)
    for row in rows(args.synth_iters, args.hololens_iters, str(finetune_root)):
        train(row)
    if not args.no_export:
        path = export_weights(Row("rec-blend", (), 0), REPO / "checkpoints" / "recommended.pt")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
