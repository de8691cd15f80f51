"""Speed of :func:`mvg.hints.points_to_hints` (world points as each camera's hint map, Rust core)
against the same projection and z-buffer written with numpy (vectorised: one matrix product, a
rounding and ``mvg.data.transforms.rasterize_points``' lexsort per view), measured in the same
rounds; the outputs are compared (pixels that differ, of those holding a hint).

Clouds: uniform random points in a box seen by ``--views`` cameras on a short baseline, at each
``--sizes`` image size, ``--points`` points. Each time is the median over ``--repeat`` rounds
(one call of each per round), each ratio the median of the per-round ratios.

    python bench/points.py [--repeat 5] [--points 100000,1000000] [--sizes 480x640] [--views 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from mvg.data.transforms import rasterize_points
from mvg.hints import points_to_hints


def numpy_hints(points: np.ndarray, intrinsics: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``[V, H, W]``: the baseline a user would write with numpy."""
    maps = []
    for k, pose in zip(intrinsics, cam_from_world):
        x = points @ pose[:3, :3].T + pose[:3, 3]
        z = x[:, 2]
        front = z > 0
        uvw = x[front] @ k.T
        uv = uvw[:, :2] / uvw[:, 2:]
        maps.append(rasterize_points(uv, z[front].astype(np.float32), *size))
    return np.stack(maps)


def scene(count: int, views: int, size: tuple[int, int], seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    height, width = size
    points = rng.uniform([-2.0, -1.5, 1.0], [2.0, 1.5, 6.0], size=(count, 3))
    focal = 0.8 * width
    k = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    poses = np.tile(np.eye(4), (views, 1, 1))
    poses[:, 0, 3] = np.linspace(-0.2, 0.2, views)
    return points, np.tile(k, (views, 1, 1)), poses


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--points", default="100000,1000000")
    parser.add_argument("--sizes", default="480x640")
    parser.add_argument("--views", type=int, default=5)
    args = parser.parse_args(argv)
    print(f"{'points':>9} {'size':>9} {'views':>5} {'numpy':>9} {'core 1T':>9} {'core all':>9} {'1T/numpy':>9} {'all/numpy':>9} {'differ':>7}")
    for count in (int(c) for c in args.points.split(",")):
        for size in (tuple(int(s) for s in text.split("x")) for text in args.sizes.split(",")):
            points, k, poses = scene(count, args.views, size)
            times: dict[str, list[float]] = {"numpy": [], "one": [], "all": []}
            calls = {
                "numpy": lambda: numpy_hints(points, k, poses, size),
                "one": lambda: points_to_hints(points, k, poses, size, num_threads=1),
                "all": lambda: points_to_hints(points, k, poses, size),
            }
            outputs = {}
            for _ in range(args.repeat):
                for name, call in calls.items():
                    start = time.perf_counter()
                    outputs[name] = call()
                    times[name].append(time.perf_counter() - start)
            held = (outputs["numpy"] > 0) | (outputs["one"] > 0)
            differ = int((outputs["numpy"] != outputs["one"]).sum())
            med = {name: statistics.median(t) for name, t in times.items()}
            ratio = {name: statistics.median(a / b for a, b in zip(times[name], times["numpy"])) for name in ("one", "all")}
            print(
                f"{count:>9} {size[0]}x{size[1]:<5} {args.views:>5} {med['numpy'] * 1e3:>7.1f}ms {med['one'] * 1e3:>7.1f}ms "
                f"{med['all'] * 1e3:>7.1f}ms {ratio['one']:>9.3f} {ratio['all']:>9.3f} {differ:>3}/{int(held.sum())}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
