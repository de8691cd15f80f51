"""Peak resident memory (RSS) of one training step (forward, loss, backward) on CPU.

Each measurement runs in a fresh subprocess so that ``ru_maxrss`` (the process's high-water mark)
belongs to that step alone. It prints the peak RSS, the RSS before the step (Python, torch, the
model and the batch), and their difference.

    python bench/train_memory.py                                  # D2HC-RMVSNet at 512x640, 128 planes
    python bench/train_memory.py --models d2hc_rmvsnet patchmatchnet

For D2HC-RMVSNet it measures the default (slice checkpointing) at the full plane count and, as the
baseline, the same step without checkpointing at ``--baseline-depths`` planes (16 and 32 by default),
extrapolated linearly to the full count (autograd keeps every slice's activations, so memory grows
linearly with the planes); ``--full-baseline`` runs that baseline at the full count instead (over
10 GB). Every number printed is measured in this run; the authors' network is not measured, so no
number of theirs is printed.
"""

from __future__ import annotations

import argparse
import json
import logging
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

from mvg.models import MODELS, build_model

LOG = logging.getLogger("bench.train_memory")

def _rss_gb() -> float:
    """Peak RSS of this process so far, in GB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def _current_rss_gb() -> float:
    with open("/proc/self/statm") as statm:
        pages = int(statm.read().split()[1])
    return pages * resource.getpagesize() / 1024**3


def training_batch(height: int, width: int, views: int, num_depths: int, seed: int) -> dict[str, Any]:
    """``bench/models.py``'s synthetic sample plus the per-stage ground truth the losses read."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from models import synthetic_batch  # bench/models.py

    batch = synthetic_batch(height, width, views, num_depths, 0.03, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    depth = 425.0 + 510.0 * torch.rand(1, height, width, generator=gen)
    batch["stages"] = {
        str(s): {"depth": depth[:, ::s, ::s].contiguous(), "mask": torch.ones(1, height // s, width // s, dtype=torch.bool)}
        for s in (1, 2, 4, 8)
    }
    return batch


def child(args: argparse.Namespace) -> None:
    """One measurement; prints a JSON line."""
    torch.set_num_threads(args.threads)
    config: dict[str, Any] = {}
    if args.model == "d2hc_rmvsnet":
        config["checkpoint_slices"] = bool(args.checkpoint)
    torch.manual_seed(args.seed)
    model = build_model(args.model, guided=True, **config).train()
    batch = training_batch(args.height, args.width, args.views, args.num_depths, args.seed)
    before = _current_rss_gb()
    start = time.perf_counter()
    loss, _ = model.loss(model(batch), batch)
    loss.backward()
    seconds = time.perf_counter() - start
    print(json.dumps({"before_gb": before, "peak_gb": _rss_gb(), "seconds": seconds}))


def measure(args: argparse.Namespace, model: str, num_depths: int, checkpoint: bool) -> dict[str, float]:
    cmd = [
        sys.executable, __file__, "--child", "--model", model, "--num-depths", str(num_depths),
        "--checkpoint", str(int(checkpoint)), "--height", str(args.height), "--width", str(args.width),
        "--views", str(args.views), "--threads", str(args.threads), "--seed", str(args.seed),
    ]  # fmt: skip
    LOG.info("running %s", " ".join(cmd))
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def row(label: str, result: dict[str, float]) -> str:
    delta = result["peak_gb"] - result["before_gb"]
    return f"{label:<44}{result['peak_gb']:>9.2f}{result['before_gb']:>9.2f}{delta:>9.2f}{result['seconds']:>9.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="+", default=["d2hc_rmvsnet"], choices=sorted(MODELS))
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--num-depths", type=int, default=128)
    parser.add_argument("--baseline-depths", type=int, nargs="+", default=[16, 32])
    parser.add_argument("--full-baseline", action="store_true", help="run D2HC without checkpointing at the full count")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--model", help=argparse.SUPPRESS)
    parser.add_argument("--checkpoint", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    if args.child:
        child(args)
        return 0
    print(f"one training step, {args.height}x{args.width}, {args.views} views, {args.threads} threads (torch {torch.__version__})")
    print(f"{'':<44}{'peak GB':>9}{'before':>9}{'step':>9}{'time s':>9}")
    for model in args.models:
        full = measure(args, model, args.num_depths, True)
        print(row(f"{model} ({args.num_depths} planes)", full))
        if model != "d2hc_rmvsnet":
            continue
        if args.full_baseline:
            plain = measure(args, model, args.num_depths, False)
            print(row(f"{model} no checkpointing ({args.num_depths})", plain))
            estimate = plain["peak_gb"]
        else:
            points = [(d, measure(args, model, d, False)) for d in args.baseline_depths]
            for d, result in points:
                print(row(f"{model} no checkpointing ({d} planes)", result))
            (d0, r0), (d1, r1) = points[0], points[-1]
            per_plane = (r1["peak_gb"] - r0["peak_gb"]) / max(d1 - d0, 1)
            estimate = r1["peak_gb"] + per_plane * (args.num_depths - d1)
            print(f"{model} no checkpointing, extrapolated to {args.num_depths} planes: {estimate:.2f} GB ({per_plane * 1024:.0f} MB per plane)")
        print(f"{model}: checkpointing {full['peak_gb']:.2f} GB vs {estimate:.2f} GB without ({estimate / full['peak_gb']:.1f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
