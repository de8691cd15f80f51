"""Speed of the bilateral hint fill: the Rust core (:func:`mvg.hints.bilateral_fill`) against
the numpy + scipy implementation it replaced (``tests/bilateral_reference.py`` with ``ties=0``),
measured in the same run.

Frames: one view of a procedural scene (:func:`mvg.data.synth.generate_scene`, its image and exact
depth) at each ``--sizes`` (default the HoloLens evaluation size 352x512 and ICL-NUIM's 480x640),
hints drawn at each ``--densities`` (fraction of pixels, uniform); the fill with the image alone
(``mvg.fills.BILATERAL``, the recommended model's) and with the depth, scaled by 1.2, as a guide (the hint blend's
``mvg.fills.BILATERAL_MVS``). The calls are timed in rounds (one of each per round), so all
numbers of a frame come from the same stretch of machine load; each time is the median over the
rounds and each ratio the median of the per-round ratios. Outputs are checked against the
tie-exact reference once per frame (max relative difference printed).

    python bench/bilateral.py [--repeat 5] [--sizes 352x512,480x640] [--densities 0.001,0.03,0.1]
        [--baseline OTHER_CORE.so]

``--baseline`` also times a second build of the core on one thread (for instance the previous
commit's ``mvg/_core*.so``, copied aside) in the same rounds, and prints this build's time as a
fraction of it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# The test references, and this folder also when loaded by path (as tests/test_hints_conflicts.py does).
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "bench")]

from bilateral_reference import fill_reference  # noqa: E402
from other_core import load_core, using_core  # noqa: E402

from mvg.data.synth import generate_scene  # noqa: E402
from mvg.fills import BILATERAL, BILATERAL_MVS  # noqa: E402
from mvg.hints import bilateral_fill, sample_hints  # noqa: E402


def frame(height: int, width: int, density: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(hints [H,W], image [3,H,W] 0-1, depth [H,W])`` of view 0 of the scene of seed 0."""
    scene = generate_scene(0, num_views=2, height=height, width=width)
    depth = scene.depths[0]
    image = np.ascontiguousarray(np.moveaxis(scene.images[0], -1, 0), dtype=np.float32) / 255.0
    return sample_hints(depth, density, seed=1), image, depth


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sizes", default="352x512,480x640")
    parser.add_argument("--densities", default="0.001,0.03,0.1")
    parser.add_argument("--baseline", metavar="SO",
                        help="another build of mvg._core to time (one thread) in the same rounds")
    args = parser.parse_args(argv)
    baseline = None if args.baseline is None else load_core(args.baseline)
    threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    print(f"start: load average {os.getloadavg()[0]:.2f}, {threads} cores; ms per frame, median of {args.repeat} rounds")
    header = f"{'frame':<28} {'numpy+scipy':>12} {'rust 1 thr':>11} {'rust all':>9} {'x (1 thr)':>10} {'x (all)':>8} {'max rel diff':>13}"
    if baseline is not None:
        header += f" {'baseline 1 thr':>15} {'/ baseline':>11}"
    print(header)
    for size in args.sizes.split(","):
        height, width = (int(s) for s in size.split("x"))
        for density in (float(d) for d in args.densities.split(",")):
            hints, image, depth = frame(height, width, density)
            for name, options in (("image", dict(BILATERAL)), ("image+guide", {**BILATERAL_MVS, "guide": 1.2 * depth})):
                calls = {
                    "numpy": lambda: fill_reference(hints, image, ties=0, **options),
                    "rust1": lambda: bilateral_fill(hints, image, num_threads=1, **options),
                    "rust": lambda: bilateral_fill(hints, image, **options),
                }
                if baseline is not None:
                    def base(options=options):
                        with using_core(baseline):
                            bilateral_fill(hints, image, num_threads=1, **options)
                    calls["baseline"] = base
                rounds = [{key: timed(fn) for key, fn in calls.items()} for _ in range(args.repeat)]
                ms = {key: 1e3 * statistics.median(r[key] for r in rounds) for key in calls}
                ratio = {key: statistics.median(r["numpy"] / r[key] for r in rounds) for key in ("rust1", "rust")}
                want = fill_reference(hints, image, **options)
                diff = float(np.max(np.abs(bilateral_fill(hints, image, **options) - want) / want))
                label = f"{height}x{width} {100 * density:g}% {name}"
                line = (f"{label:<28} {ms['numpy']:>12.1f} {ms['rust1']:>11.1f} {ms['rust']:>9.1f} "
                        f"{ratio['rust1']:>9.1f}x {ratio['rust']:>7.1f}x {diff:>13.1e}")  # fmt: skip
                if baseline is not None:
                    own = statistics.median(r["rust1"] / r["baseline"] for r in rounds)
                    line += f" {ms['baseline']:>15.1f} {own:>10.2f}x"
                print(line)
    print(f"end: load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
