"""Speed of hint aggregation and filtering: the Rust core against the numpy reference and a
plain copy of the input (the memory-bandwidth floor), measured in the same run.

For B=4 samples of V=5 views with 3 % hints on a consistent scene (a tilted plane with boxes),
at 512x640 and 1200x1600, prints milliseconds per sample for aggregation and
aggregation+filter with the core on 1 and 2 threads (and the filter's occlusion test alone),
the numpy reference (tests/hints_reference.py) and the input copy, with ratios to the copy.
Each timed call alternates with a copy of the input, so every ratio compares timings taken
under the same machine load (printed, with the load average, since the copy is memory-bound
and the core compute-bound, the ratio grows when the machine is idle).
Target (issue 2): aggregation+filter at 512x640 on one thread within 3x of the copy.

    python bench/hints.py [--repeat 20] [--sizes 512x640,1200x1600]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import hints_reference as ref  # noqa: E402

from mvg.hints import SURFACE_TEST, aggregate_hints, sample_hints  # noqa: E402

B, V, DENSITY = 4, 5, 0.03


def render(planes, intrinsics: np.ndarray, cam_from_world: np.ndarray, h: int, w: int) -> np.ndarray:
    """Depth ``[H,W]`` of the nearest of the world-space planar rectangles ``planes`` (each
    ``(normal [3], offset, low [3], high [3])``: points ``x`` with ``normal . x = offset`` inside
    the box ``[low, high]``) seen by one camera; 0 where nothing is hit."""
    rot, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -rot.T @ t
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    # World directions of the pixel rays, scaled so that their camera z is 1 (depth = ray length).
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(intrinsics).T @ rot
    depth = np.full((h, w), np.inf)
    for normal, offset, low, high in planes:
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (offset - normal @ centre) / (rays @ normal)
        points = centre + z[..., None] * rays
        inside = (z > 0) & np.all((points >= low) & (points <= high), -1)
        depth = np.where(inside & (z < depth), z, depth)
    return np.where(np.isfinite(depth), depth, 0).astype(np.float32)


def scene(h: int, w: int, seed: int = 0):
    """A tilted background plane with 6 boxes in front of it (one consistent world, DTU-like
    millimetres), seen by a reference and 4 sources on an arc (-24..24 degrees)."""
    rng = np.random.default_rng(seed)
    f = 1.1 * w
    k = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    far = np.full(3, 1e9)
    tilt = np.deg2rad(15)
    depth = np.zeros((B, V, h, w), np.float32)
    cams = np.zeros((B, V, 4, 4))
    for b in range(B):
        planes = [(np.array([0, -np.sin(tilt), np.cos(tilt)]), 800.0, -far, far)]
        for _ in range(6):
            x, y = rng.uniform(-250, 250), rng.uniform(-200, 200)
            corner = np.array([60.0, 45.0, 1e9])
            planes.append((np.array([0, 0, 1.0]), rng.uniform(600, 720),
                           np.array([x, y, 0]) - corner, np.array([x, y, 0]) + corner))
        for v in range(V):
            angle = np.deg2rad([0, -12, 12, -24, 24][v])
            c, s = np.cos(angle), np.sin(angle)
            rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
            centre = np.array([650 * np.sin(angle), 0, 650 * (1 - np.cos(angle))])
            cams[b, v, :3, :3] = rot
            cams[b, v, :3, 3] = -rot @ centre
            cams[b, v, 3, 3] = 1
            depth[b, v] = render(planes, k, cams[b, v], h, w)
    intrinsics = np.broadcast_to(k, (B, V, 3, 3)).copy()
    return sample_hints(depth, DENSITY, seed=seed), intrinsics, cams


def paired_ms(fn, copy, repeat: int) -> tuple[float, float]:
    """Median milliseconds per sample of ``fn`` and of ``copy``, timed alternately."""
    fn()  # warm-up (page faults, pool start)
    copy()
    times: tuple[list[float], list[float]] = ([], [])
    for _ in range(repeat):
        for f, out in ((fn, times[0]), (copy, times[1])):
            t = time.perf_counter()
            f()
            out.append(time.perf_counter() - t)
    return tuple(1e3 * float(np.median(x)) / B for x in times)


def numpy_reference(hints, k, e, filt: bool):
    for b in range(1 if hints.shape[-1] > 1000 else B):
        d, s, dx, dy = ref.aggregate_clean(hints[b], k[b], e[b])
        if filt:
            ref.filter_clean(d, s, dx, dy, k[b], e[b], surface=SURFACE_TEST)


def load() -> str:
    return "load average %.2f, %.2f, %.2f" % os.getloadavg() + f" on {os.cpu_count()} CPUs"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--sizes", default="512x640,1200x1600")
    args = parser.parse_args(argv)
    ok = True
    print(f"start: {load()}")
    for size in args.sizes.split(","):
        h, w = (int(x) for x in size.split("x"))
        hints, k, e = scene(h, w)
        dst = np.empty_like(hints)

        def copy():
            np.copyto(dst, hints)

        print(f"\n{h}x{w}, B={B}, V={V}, {DENSITY:.0%} hints: ms per sample (ratio to the input "
              f"copy timed alongside it, in ms)")
        print(f"{'':36s} {'aggregate':>24s} {'aggregate+filter':>24s}")
        results, copies = {}, []
        runs = [(1, True), (2, True), (1, False)]
        for threads, surface in runs:
            row = []
            for filt in (None, "occlusion"):
                if filt is None and not surface:
                    continue
                ms, floor = paired_ms(
                    lambda: aggregate_hints(hints, k, e, filter=filt, num_threads=threads,
                                            surface_test=surface),
                    copy, args.repeat,
                )
                row.append((ms, floor))
                copies.append(floor)
                results[(threads, filt, surface)] = ms / floor
            name = f"rust, {threads} thread" + ("s" if threads > 1 else "")
            cells = [f"{ms:9.3f} ({ms / floor:4.1f}x {floor:5.3f})" for ms, floor in row]
            if not surface:
                name += ", occlusion test only"
                cells = [" " * 24] + cells
            print(f"{name:36s} " + " ".join(cells))
        copy_ms = float(np.median(copies))
        print(f"{'input copy (floor), median of all':36s} {copy_ms:9.3f} {'':14s} {copy_ms:9.3f}")
        n_ref = 1 if w > 1000 else B
        row = []
        for filt in (False, True):
            t = time.perf_counter()
            numpy_reference(hints, k, e, filt)
            row.append(1e3 * (time.perf_counter() - t) / n_ref)
        print(f"{'numpy reference (vs the median copy)':36s} {row[0]:9.1f} ({row[0] / copy_ms:5.0f}x)"
              f"{'':8s} {row[1]:9.1f} ({row[1] / copy_ms:5.0f}x)")
        one = results[(1, "occlusion", True)] * copy_ms
        print(f"speed-up of rust (1 thread) over numpy: {row[1] / one:.0f}x")
        if (h, w) == (512, 640):
            ratio = results[(1, "occlusion", True)]
            hit = ratio <= 3.0
            ok &= hit
            print(f"target aggregate+filter, 1 thread <= 3x copy: {ratio:.2f}x "
                  + ("met" if hit else "MISSED"))
    print(f"\nend: {load()}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
