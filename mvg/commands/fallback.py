"""``mvg fallback``: one checkpoint from a guided and an unguided one, that runs the unguided network
on the samples without hints (see :mod:`mvg.models.fallback`).

::

    mvg fallback --guided runs/fmvg/last.pt --unguided runs/none/last.pt --out fallback.pt

The two must be the same network. The result loads like any checkpoint (``mvg eval --ckpt``,
``mvg reconstruct``). It holds weights only, so it is not resumed; to fine-tune it, fine-tune the
guided checkpoint (``mvg train --init``) and combine again. Its training config is the guided run's
with the unguided network frozen and ``OUT`` without its suffix as the run folder.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from mvg.checkpoint import save_checkpoint
from mvg.compose import fallback_from_checkpoints, fallback_run_config
from mvg.fsutil import refuse_overwriting

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg fallback``."""
    parser.add_argument("--guided", type=Path, required=True, help="checkpoint of a guided network")
    parser.add_argument("--unguided", type=Path, required=True, help="checkpoint of the same network, unguided")
    parser.add_argument("--out", type=Path, required=True, help="checkpoint to write (atomically)")


def run(args: argparse.Namespace) -> int:
    """Write the combined checkpoint; print where it is."""
    refuse_overwriting(args.out, {"--guided": args.guided, "--unguided": args.unguided})
    model, guided = fallback_from_checkpoints(args.guided, args.unguided)
    extra = {"fallback_of": {"guided": str(args.guided), "unguided": str(args.unguided)}}
    config = fallback_run_config(guided.get("config"), model, args.out.with_suffix(""))
    path = save_checkpoint(args.out, model, config=config, extra=extra)
    print(f"checkpoint: {path} ({model.guided_net.name}, guided where a sample has hints)")
    return 0
