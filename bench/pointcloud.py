"""Speed of the point-cloud metrics' nearest-neighbour search (``mvg.pointcloud.nearest_distances``,
used by ``mvg reconstruct --json`` and ``mvg demo``): every CPU (``workers=-1``, the default)
against one thread (the previous behaviour, the baseline), in the same rounds, on two noisy copies
of a random surface. The distances are checked equal first.

    python bench/pointcloud.py [--points 2000000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from mvg.pointcloud import nearest_distances


def surface(count: int, seed: int) -> np.ndarray:
    """``[count, 3]`` points on a bumpy height field over the unit square, with 1 mm noise."""
    rng = np.random.default_rng(seed)
    xy = rng.random((count, 2))
    z = 0.1 * np.sin(6 * xy[:, 0]) * np.cos(4 * xy[:, 1]) + rng.normal(0, 1e-3, count)
    return np.c_[xy, z]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    pred, ref = surface(args.points, 0), surface(args.points, 1)
    one = nearest_distances(pred, ref, max_distance=0.05, workers=1)
    assert np.array_equal(one, nearest_distances(pred, ref, max_distance=0.05)), "distances differ"
    rounds = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        nearest_distances(pred, ref, max_distance=0.05, workers=1)
        middle = time.perf_counter()
        nearest_distances(pred, ref, max_distance=0.05)
        rounds.append((middle - start, time.perf_counter() - middle))
    print(f"{args.points} query and reference points, {os.cpu_count()} CPUs, median of {args.repeat} rounds")
    print(f"  one thread   {statistics.median(r[0] for r in rounds):7.2f} s")
    print(f"  every CPU    {statistics.median(r[1] for r in rounds):7.2f} s   {statistics.median(r[1] / r[0] for r in rounds):.3f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
