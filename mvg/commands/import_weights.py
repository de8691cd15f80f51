"""``mvg import-weights``: an upstream network's published checkpoint as an mvg checkpoint.

::

    mvg import-weights --format patchmatchnet --ckpt params_000007.ckpt --out patchmatchnet-dtu.pt

The result holds weights only (no optimizer state) and the mvg configuration that matches the
upstream model; ``mvg eval --ckpt``, ``mvg reconstruct --ckpt`` and ``mvg train --init`` take it.
``--guided`` builds the guided variant (needed for the paper authors' guided checkpoints; with
an unguided upstream checkpoint it starts a guided network from its weights). Nothing is written
when the checkpoint does not fit the format, is damaged (a zip member whose CRC fails, a NaN or
inf weight) or when ``--out`` is the ``--ckpt`` file itself.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from mvg.fsutil import refuse_overwriting
from mvg.weights import FORMATS, import_weights, write_imported

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg import-weights``."""
    parser.add_argument("--format", required=True, choices=sorted(FORMATS), help="the upstream repository's format")
    parser.add_argument("--ckpt", type=Path, required=True, help="the upstream checkpoint file")
    parser.add_argument("--out", type=Path, required=True, help="mvg checkpoint to write (atomically)")
    parser.add_argument("--guided", action="store_true", help="build the guided variant of the network")
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="read a file that holds pickled Python objects beyond tensors (only from a source you trust)",
    )


def run(args: argparse.Namespace) -> int:
    """Convert, write, and print what was written."""
    refuse_overwriting(args.out, {"--ckpt": args.ckpt})  # before anything is read or written
    model = import_weights(args.ckpt, args.format, guided=args.guided, trust_pickle=args.trust_pickle)
    path = write_imported(model, args.out, source=args.ckpt, format=args.format)
    count = sum(t.numel() for t in model.state_dict().values())
    print(f"checkpoint: {path} ({model.name}{', guided' if model.guided else ''}, {count:,} values from {args.format})")
    return 0
