"""``mvg synth``: procedural scenes with exact depth, in the MVSNet layout.

::

    mvg synth --out DIR [--scenes N --views V --height H --width W --seed S --camera-path ring|walk]

writes ``DIR/scene_000 ...`` (``images/``, ``cams/``, ``depths/``, ``pair.txt``) and, for several
scenes, ``train.txt``/``val.txt``/``test.txt``; ``DIR`` is then a dataset root for ``mvg train``.
Units are metres (see :mod:`mvg.data.synth`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvg.data.io import read_scene_list
from mvg.data.synth import write_synth_dataset


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg synth``."""
    parser.add_argument("--out", type=Path, required=True, help="output folder (a dataset root)")
    parser.add_argument("--scenes", type=_positive, default=1, help="number of scenes (default: 1)")
    parser.add_argument("--views", type=_positive, default=5, help="views per scene (default: 5)")
    parser.add_argument("--height", type=_positive, default=512, help="image height in pixels (default: 512)")
    parser.add_argument("--width", type=_positive, default=640, help="image width in pixels (default: 640)")
    parser.add_argument("--seed", type=int, default=0, help="seed; scene k depends only on (seed, k) (default: 0)")
    parser.add_argument("--camera-path", choices=("ring", "walk"), default=None, help="camera layout (default: chosen per scene)")


def run(args: argparse.Namespace) -> int:
    """Generate the scenes; print where they are."""
    folders = write_synth_dataset(
        args.out, num_scenes=args.scenes, num_views=args.views, height=args.height, width=args.width,
        seed=args.seed, camera_path=args.camera_path, progress=True,
    )  # fmt: skip
    counts = ", ".join(
        f"{len(read_scene_list(args.out / f'{split}.txt'))} {split}"
        for split in ("train", "val", "test")
        if (args.out / f"{split}.txt").is_file()
    )
    print(f"{args.out}: {len(folders)} scene(s) with {args.views} views at {args.width}x{args.height} ({counts})")
    return 0
