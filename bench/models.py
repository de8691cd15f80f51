"""Forward time per sample of each network, guided vs unguided, on CPU.

Runs every selected model of :data:`mvg.models.MODELS` in eval mode under ``torch.inference_mode``
on one synthetic sample (default 512x640, 5 views, 128 hypotheses over a DTU-like range, 3 % hints),
unguided and guided with the same weights, alternating the two so that load changes on a shared
machine hit both alike. It prints, per model, the best-of-N wall time of each, their ratio, and the
time spent inside the modulation itself (``guide_volume``, timed by wrapping it), whose share of the
unguided time is the modulation overhead (target: under 5 %).

Every number printed is measured in the same run, on the same input. No fixed reference numbers
are printed: the authors' networks are timed only when their code is available locally, side by
side with ours. ``--upstream-patchmatchnet DIR`` (a checkout of
github.com/FangjinhuaWang/PatchmatchNet, e.g. ``git -C MIRROR archive HEAD | tar -x -C DIR``;
never committed here) loads its ``models/net.py`` with the settings of our PatchmatchNet config,
times it in the same alternation as ours on the same batch, and adds its time and the ratio
``ours / upstream`` to the table; without it the table has no upstream column, and says so.

    python bench/models.py                          # every network of BENCH_MODELS
    python bench/models.py --models patchmatchnet --repeats 3 --upstream-patchmatchnet /tmp/pmnet

To add a network, register it in ``mvg.models.MODELS`` and (optionally) give it an entry in
:data:`BENCH_MODELS` with the config to benchmark.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import math
import sys
import time
import types
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mvg import modulation
from mvg.models import MODELS, MVSModel, build_model, model_class

LOG = logging.getLogger("bench.models")

#: The modulation overhead the issue allows, as a fraction of the unguided forward time.
MAX_OVERHEAD = 0.05


@dataclass(frozen=True)
class BenchSpec:
    """What to benchmark for a model: its config overrides."""

    config: Mapping[str, Any] = field(default_factory=dict)


#: Models with a benchmark entry; any other name of MODELS runs with its default config.
BENCH_MODELS: dict[str, BenchSpec] = {
    "mvsnet": BenchSpec(),
    "cas_mvsnet": BenchSpec(),
    "ucsnet": BenchSpec(),
    "patchmatchnet": BenchSpec(),
    "d2hc_rmvsnet": BenchSpec(),
}

#: The name under which the upstream PatchmatchNet's ``models`` folder is imported (its own
#: ``models/__init__.py`` imports ``models.net`` absolutely, which would find this file).
UPSTREAM_PACKAGE = "_bench_upstream_patchmatchnet"


def synthetic_batch(
    height: int, width: int, views: int, num_depths: int, density: float, seed: int
) -> dict[str, Any]:
    """A collated one-sample batch: random images, cameras on a short arc, random 3 % hints."""
    gen = torch.Generator().manual_seed(seed)
    depth_min, depth_max = 425.0, 935.0
    focal = 1.1 * width
    intrinsics = torch.tensor([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    cam_from_world = torch.eye(4).repeat(views, 1, 1)
    for view in range(1, views):
        angle = 0.06 * (view - views / 2)
        cos, sin = math.cos(angle), math.sin(angle)
        cam_from_world[view, :3, :3] = torch.tensor([[cos, 0.0, sin], [0.0, 1.0, 0.0], [-sin, 0.0, cos]])
        cam_from_world[view, :3, 3] = torch.tensor([-60.0 * (view - views / 2), 5.0 * view, 0.0])
    hint_depth = depth_min + (depth_max - depth_min) * torch.rand(1, height, width, generator=gen)
    hints = torch.where(torch.rand(1, height, width, generator=gen) < density, hint_depth, torch.zeros(()))
    step = (depth_max - depth_min) / num_depths
    return {
        "images": torch.rand(1, views, 3, height, width, generator=gen),
        "intrinsics": intrinsics.expand(1, views, 3, 3).clone(),
        "cam_from_world": cam_from_world[None],
        "depth_values": (depth_min + step * torch.arange(num_depths, dtype=torch.float32))[None],
        "depth_min": torch.tensor([depth_min]),
        "depth_max": torch.tensor([depth_max]),
        "hints": hints[None],
    }


@contextlib.contextmanager
def timed_modulation() -> Iterator[list[float]]:
    """Wrap ``guide_volume`` wherever an mvg model module imported it; yields the per-call times."""
    original = modulation.guide_volume
    times: list[float] = []

    def wrapper(*args: Any, **kwargs: Any) -> torch.Tensor:
        start = time.perf_counter()
        out = original(*args, **kwargs)
        times.append(time.perf_counter() - start)
        return out

    patched = [
        module
        for name, module in list(sys.modules.items())
        if name.startswith("mvg.models") and getattr(module, "guide_volume", None) is original
    ]
    for module in patched:
        module.guide_volume = wrapper  # type: ignore[attr-defined]
    try:
        yield times
    finally:
        for module in patched:
            module.guide_volume = original  # type: ignore[attr-defined]


def forward_seconds(model: MVSModel, batch: Mapping[str, Any]) -> float:
    """Wall time of one inference forward pass."""
    start = time.perf_counter()
    with torch.inference_mode():
        model(batch)
    return time.perf_counter() - start


def upstream_patchmatchnet(checkout: Path, config: Mapping[str, Any]) -> torch.nn.Module:
    """The upstream PatchmatchNet of a local checkout, built with the settings of our ``config``.

    Our config tuples run coarse to fine, upstream's lists fine to coarse; the settings upstream
    fixes in its code (48 initial hypotheses, groups 4/8/8 fine to coarse) must equal ours.
    Weights are random (the forward time does not depend on them).
    """
    net_file = checkout / "models" / "net.py"
    if not net_file.is_file():
        raise SystemExit(
            f"--upstream-patchmatchnet: {checkout} has no models/net.py "
            "(expected a checkout of github.com/FangjinhuaWang/PatchmatchNet)"
        )
    cfg = model_class("patchmatchnet").Config(**config)  # type: ignore[attr-defined]
    if cfg.init_samples != 48 or tuple(cfg.groups) != (8, 8, 4) or cfg.guided_init or cfg.guide_all_iterations:
        raise SystemExit("--upstream-patchmatchnet: the patchmatchnet config differs from what upstream can run")
    package = types.ModuleType(UPSTREAM_PACKAGE)
    package.__path__ = [str(net_file.parent)]
    sys.modules[UPSTREAM_PACKAGE] = package
    net = importlib.import_module(f"{UPSTREAM_PACKAGE}.net")
    return net.PatchmatchNet(
        patchmatch_interval_scale=list(reversed(cfg.interval_scale)),
        propagation_range=list(reversed(cfg.propagation_range)),
        patchmatch_iteration=list(reversed(cfg.iterations)),
        patchmatch_num_sample=list(reversed(cfg.num_samples)),
        propagate_neighbors=list(reversed(cfg.propagate_neighbors)),
        evaluate_neighbors=list(reversed(cfg.evaluate_neighbors)),
    )


def upstream_forward_seconds(model: torch.nn.Module, batch: Mapping[str, Any]) -> float:
    """Wall time of one inference forward pass of the upstream PatchmatchNet on our batch.

    It takes a list of ``[B,3,H,W]`` images and cam_from_world extrinsics (and may rescale the
    intrinsics in place, hence the copies).
    """
    images = batch["images"]
    start = time.perf_counter()
    with torch.inference_mode():
        model(
            [images[:, view] for view in range(images.shape[1])],
            batch["intrinsics"].clone(),
            batch["cam_from_world"].clone(),
            batch["depth_min"],
            batch["depth_max"],
        )
    return time.perf_counter() - start


def _params_m(model: torch.nn.Module) -> float:
    return sum(p.numel() for p in model.parameters()) / 1e6


@dataclass
class Result:
    name: str
    params_m: float
    unguided_s: float
    guided_s: float
    modulation_s: float
    upstream_params_m: float | None = None
    upstream_s: float | None = None


def bench_model(
    name: str, batch: Mapping[str, Any], repeats: int, seed: int, *, upstream: Path | None = None
) -> Result:
    """Best-of-``repeats`` forward times of ``name`` unguided and guided (same weights).

    With ``upstream`` (a checkout of the authors' code, PatchmatchNet only) their network is
    timed too, in the same alternation, on the same batch.
    """
    spec = BENCH_MODELS.get(name, BenchSpec())
    torch.manual_seed(seed)  # weight initialisation only; the batch has its own generator
    unguided = build_model(name, guided=False, **spec.config).eval()
    guided = build_model(name, guided=True, **spec.config).eval()
    guided.load_state_dict(unguided.state_dict())
    authors = upstream_patchmatchnet(upstream, spec.config).eval() if upstream is not None else None
    unguided_times, guided_times, modulation_times, upstream_times = [], [], [], []
    forward_seconds(unguided, batch)  # warm-up: allocator, thread pool, kernels
    forward_seconds(guided, batch)
    if authors is not None:
        upstream_forward_seconds(authors, batch)
    for _ in range(repeats):
        unguided_times.append(forward_seconds(unguided, batch))
        with timed_modulation() as calls:
            guided_times.append(forward_seconds(guided, batch))
        modulation_times.append(sum(calls))
        if authors is not None:
            upstream_times.append(upstream_forward_seconds(authors, batch))
        LOG.info("%s: unguided %.3f s, guided %.3f s", name, unguided_times[-1], guided_times[-1])
    return Result(
        name=name,
        params_m=_params_m(unguided),
        unguided_s=min(unguided_times),
        guided_s=min(guided_times),
        modulation_s=min(modulation_times),
        upstream_params_m=_params_m(authors) if authors is not None else None,
        upstream_s=min(upstream_times) if upstream_times else None,
    )


def format_table(results: list[Result]) -> str:
    """The results as a fixed-width table; upstream columns only when something was measured."""
    with_upstream = any(r.upstream_s is not None for r in results)
    header = f"{'model':<14}{'params':>9}{'unguided':>10}{'guided':>9}{'ratio':>7}{'modul.':>9}{'overhead':>10}"
    if with_upstream:
        header += f"   {'upstream: params':>16}{'unguided':>9}{'ours/upstream':>14}"
    lines = [header, "-" * len(header)]
    for r in results:
        overhead = r.modulation_s / r.unguided_s
        line = (
            f"{r.name:<14}{r.params_m:>8.3f}M{r.unguided_s:>9.2f}s{r.guided_s:>8.2f}s{r.guided_s / r.unguided_s:>7.3f}"
            f"{r.modulation_s:>8.3f}s{100 * overhead:>9.1f}%"
        )
        if r.upstream_s is not None and r.upstream_params_m is not None:
            line += f"   {r.upstream_params_m:>15.3f}M{r.upstream_s:>8.2f}s{r.unguided_s / r.upstream_s:>14.3f}"
        lines.append(line)
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--models", nargs="+", default=list(BENCH_MODELS), choices=sorted(MODELS), help="networks to time"
    )
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--num-depths", type=int, default=128, help="hypotheses in the batch's depth_values")
    parser.add_argument("--density", type=float, default=0.03, help="fraction of pixels with a hint")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=2, help="timed runs per variant (best is kept)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--strict", action="store_true", help="exit 1 if a modulation overhead exceeds 5 %%")
    parser.add_argument(
        "--upstream-patchmatchnet", type=Path, default=None, metavar="DIR",
        help="a local checkout of github.com/FangjinhuaWang/PatchmatchNet: time it side by side with ours",
    )
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None, *, report: Callable[[str], None] = print) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    if args.repeats < 1 or args.threads < 1:
        raise SystemExit("--repeats and --threads: expected >= 1")
    upstream = args.upstream_patchmatchnet
    if upstream is not None and "patchmatchnet" not in args.models:
        raise SystemExit("--upstream-patchmatchnet: expected patchmatchnet among --models")
    torch.set_num_threads(args.threads)
    batch = synthetic_batch(args.height, args.width, args.views, args.num_depths, args.density, args.seed)
    results = [
        bench_model(name, batch, args.repeats, args.seed, upstream=upstream if name == "patchmatchnet" else None)
        for name in args.models
    ]
    report(
        f"forward per sample, {args.height}x{args.width}, {args.views} views, {args.num_depths} hypotheses, "
        f"{args.threads} threads, best of {args.repeats} (torch {torch.__version__})"
    )
    report(format_table(results))
    if upstream is None:
        report(
            "upstream: not measured in this run, so not shown (pass --upstream-patchmatchnet DIR, a local "
            "checkout of github.com/FangjinhuaWang/PatchmatchNet, to time it side by side)"
        )
    else:
        report(
            f"upstream: PatchmatchNet from {upstream} (random weights, our config's settings), timed in the same "
            "run on the same batch, alternating with ours; ours/upstream = our unguided time / theirs"
        )
    over = [r.name for r in results if r.modulation_s / r.unguided_s > MAX_OVERHEAD]
    report(f"modulation overhead above {100 * MAX_OVERHEAD:.0f} %: {', '.join(over) if over else 'none'}")
    return 1 if (args.strict and over) else 0


if __name__ == "__main__":
    sys.exit(main())
