"""``mvg blend``: a trained network wrapped with a fresh blend head over its hints' dense prior
(see :mod:`mvg.models.blend`), ready to train the head.

::

    mvg blend --network runs/pm-fmvg/last.pt --out blend0.pt
    mvg train --model hint_blend --init blend0.pt --guidance fmvg --data ... --set "train.freeze=[network]"

(``experiments/recommended.py`` trains the head faster: the frozen network runs once per sample
and hint draw, and the head trains on crops of the cached outputs.)

The result holds weights only; its training config is the network's run with the blend as the
model, the network frozen and ``OUT`` without its suffix as the run folder.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvg.checkpoint import save_checkpoint
from mvg.compose import blend_from_checkpoint, blend_run_config
from mvg.fsutil import refuse_overwriting


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg blend``."""
    parser.add_argument("--network", type=Path, required=True, help="checkpoint of a trained MVS network")
    parser.add_argument("--out", type=Path, required=True, help="checkpoint to write (atomically)")
    parser.add_argument("--width", type=int, default=16, help="base channels of the blend head's U-Net (a multiple of 4)")
    parser.add_argument("--levels", type=int, default=4, help="stride-2 levels of the blend head's U-Net")
    parser.add_argument("--prior", choices=["plane", "bilateral", "bilateral_mvs"], default="plane",
                        help="the hints' dense prior (mvg.models.blend.BLEND_FILLS): local plane fits; plane fits weighted "
                             "by colour similarity; the same weighted also by similarity in the network's depth")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Write the blend checkpoint; print where it is."""
    refuse_overwriting(args.out, {"--network": args.network})
    model, ckpt = blend_from_checkpoint(args.network, width=args.width, levels=args.levels, prior=args.prior)
    config = blend_run_config(ckpt.get("config"), model, args.out.with_suffix(""))
    path = save_checkpoint(args.out, model, config=config, extra={"blend_of": str(args.network)})
    print(f"checkpoint: {path} ({model.network.name} blended with its hints' prior; head untrained)")
    return 0
