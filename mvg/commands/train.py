"""``mvg train``: train a (guided) MVS network.

::

    mvg train --model mvsnet --guidance fmvg --data DIR --out runs/x [--density 0.03 --stages all
              --iters N --lr 1e-3 --batch-size 1 --workers 2 --device auto --checkpoint-every 100]
    mvg train --config run.yaml [--set train.lr=1e-4 --set model.options.num_depths=32]
    mvg train --resume runs/x/last.pt [--iters 2000]     # continue exactly where it stopped
    mvg train --init blended.pt --data dtu/ ...          # fine-tune from weights

Settings come from, in increasing priority: the defaults, the checkpoint's config (``--resume``),
``--config`` YAML, ``--set`` assignments, the flags; ``--init`` adds the network options its
checkpoint was built with where none of these sets them. Launch with ``torchrun --nproc_per_node N -m
mvg train ...`` for distributed data-parallel training.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import yaml

from mvg.checkpoint import load_checkpoint
from mvg.config import ExperimentConfig, apply_overrides, from_dict, load_config, parse_assignment
from mvg.device import DistEnv
from mvg.errors import CheckpointError
from mvg.train import CHECKPOINT_NAME, train

log = logging.getLogger(__name__)

# flag dest -> dotted config key
_FLAG_KEYS: dict[str, str] = {
    "model": "model.name",
    "stages": "model.stages",
    "k": "model.k",
    "c": "model.c",
    "c_units": "model.c_units",
    "downsample": "model.downsample",
    "data": "data.root",
    "layout": "data.layout",
    "guidance": "data.guidance",
    "density": "data.density",
    "views": "data.num_views",
    "split": "data.split",
    "poses": "data.poses",
    "depth_scale": "data.depth_scale",
    "data_seed": "data.seed",
    "hint_source": "data.hint_source",
    "frames": "data.options.frames",
    "iters": "train.iters",
    "lr": "train.lr",
    "weight_decay": "train.weight_decay",
    "batch_size": "train.batch_size",
    "workers": "train.workers",
    "device": "train.device",
    "amp": "train.amp",
    "checkpoint_every": "train.checkpoint_every",
    "log_every": "train.log_every",
    "seed": "train.seed",
    "out": "train.out",
    "tensorboard": "train.tensorboard",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``mvg train`` (all optional: unset flags keep the config's value)."""
    parser.add_argument("--config", type=Path, help="YAML file with sections model, data, train")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a setting, e.g. train.lr=1e-4")
    model = parser.add_argument_group("model")
    model.add_argument("--model", help="network: mvsnet, cas_mvsnet, ucsnet, patchmatchnet, d2hc_rmvsnet, guidenet (depth completion)")
    model.add_argument("--stages", help="guided stages, 1-based coarse to fine: 'all' or e.g. '1,3'")
    model.add_argument("--k", type=float, help="modulation peak height (paper: 10)")
    model.add_argument("--c", type=float, help="modulation Gaussian width, in --c-units")
    model.add_argument("--c-units", help="depth, interval or range")
    model.add_argument("--downsample", help="hints at a stage's resolution: sparse or nearest")
    data = parser.add_argument_group("data")
    data.add_argument("--data", help="scene folder or dataset root")
    data.add_argument("--layout", help="mvsnet (default) or rgbd")
    data.add_argument("--guidance", help="hints: none, g, mvg or fmvg")
    data.add_argument("--density", type=float, help="fraction of depth pixels sampled as hints, in [0, 1]")
    data.add_argument("--views", type=int, help="views per sample (reference + sources)")
    data.add_argument("--split", help="train, val or test list of a dataset root")
    data.add_argument("--poses", help="rgbd layout: cam_from_world or world_from_cam")
    data.add_argument("--depth-scale", type=float, help="rgbd layout: depth PNG units per scene unit")
    data.add_argument("--data-seed", type=int, help="seed of the hint sampling")
    data.add_argument("--hint-source", help="gt (sample the GT depth, default) or sfm (the scenes' hints/ SfM points)")
    data.add_argument(
        "--frames", metavar="SELECTION",
        help="train on these frames only, the others being absent (as for mvg eval: names, FIRST:LAST ranges, @FILE)",
    )  # fmt: skip
    train = parser.add_argument_group("optimisation")
    train.add_argument("--iters", type=int, help="total optimisation steps")
    train.add_argument("--lr", type=float, help="Adam learning rate")
    train.add_argument("--weight-decay", type=float)
    train.add_argument("--batch-size", type=int, help="samples per step (per process)")
    train.add_argument("--workers", type=int, help="DataLoader worker processes")
    train.add_argument("--device", help="auto, cpu, cuda or cuda:N")
    train.add_argument("--amp", action=argparse.BooleanOptionalAction, default=None, help="mixed precision (default: on CUDA)")
    train.add_argument("--checkpoint-every", type=int, help="steps between checkpoints")
    train.add_argument("--log-every", type=int, help="steps between rows of metrics.csv")
    train.add_argument("--seed", type=int, help="seed of model initialisation and data order")
    train.add_argument("--out", help="output folder (last.pt, metrics.csv, config.yaml)")
    train.add_argument("--tensorboard", action="store_true", default=None, help="also log to TensorBoard")
    start = parser.add_argument_group("starting point").add_mutually_exclusive_group()
    start.add_argument(
        "--resume", nargs="?", const=True, default=None, metavar="CKPT",
        help="continue an interrupted run (default: OUT/last.pt); its config is the base",
    )
    start.add_argument(
        "--init", type=Path, metavar="CKPT",
        help="initialise the weights from a checkpoint (fine-tuning); its network options carry over unless set",
    )


def _file_overrides(path: Path) -> dict[str, Any]:
    """The settings a YAML file names, as dotted keys (checked by :func:`mvg.config.load_config`)."""
    load_config(path)  # validates types, names and values, with the file in the message
    data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    return {f"{section}.{key}": value for section, values in data.items() for key, value in (values or {}).items()}


def build_config(args: argparse.Namespace) -> tuple[Any, str | Path | bool | None]:
    """The :class:`mvg.config.ExperimentConfig` of the command line, and the resume target."""
    overrides: dict[str, Any] = {} if args.config is None else _file_overrides(args.config)
    overrides.update(parse_assignment(text) for text in args.set)
    for dest, key in _FLAG_KEYS.items():
        value = getattr(args, dest)
        if value is not None:
            overrides[key] = value
    base = ExperimentConfig()
    resume: str | Path | None
    if args.resume is True:  # the run's own last checkpoint
        resume = Path(overrides.get("train.out", base.train.out)) / CHECKPOINT_NAME
        if not resume.is_file():
            raise CheckpointError(f"{resume}: no checkpoint to resume (give --resume CKPT or the run's --out)")
    else:
        resume = args.resume
    if resume is not None:
        ckpt = load_checkpoint(resume)
        if ckpt.get("config") is None:
            raise CheckpointError(f"{resume}: holds no training config; use --init to start a new run from its weights")
        base = from_dict(ckpt["config"])
    return apply_overrides(base, overrides), resume


def run(args: argparse.Namespace) -> int:
    """Train; print where the checkpoint is."""
    config, resume = build_config(args)
    if not config.data.root:
        raise ValueError("data: expected --data DIR (a scene folder or dataset root) or data.root in --config")
    result = train(config, resume=resume, init=args.init)
    if DistEnv.from_environ().is_main:
        log.info("step %d, loss %.4g", result.step, result.loss)
        print(f"checkpoint: {result.checkpoint} (step {result.step})")
    return 0
