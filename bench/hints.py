"""Speed of hint aggregation and filtering: the Rust core against the numpy reference and a
plain copy of the input (the memory-bandwidth floor), measured in the same run.

For B=4 samples of V=5 views with 3 % hints, at 512x640 and 1200x1600, prints milliseconds per
sample for aggregation and aggregation+filter with the core on 1 and 2 threads, the numpy
reference (tests/hints_reference.py) and the input copy, with ratios to the copy.
Target (issue 2): aggregation+filter at 512x640 on one thread within 3x of the copy.

    python bench/hints.py [--repeat 20] [--sizes 512x640,1200x1600]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import hints_reference as ref  # noqa: E402

from mvg.hints import aggregate_hints, sample_hints  # noqa: E402

B, V, DENSITY = 4, 5, 0.03


def scene(h: int, w: int, seed: int = 0):
    """A ground plane with boxes, seen by a reference and 4 sources on an arc (DTU-like mm)."""
    rng = np.random.default_rng(seed)
    f = 1.1 * w
    k = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    depth = np.zeros((B, V, h, w), np.float32)
    cams = np.zeros((B, V, 4, 4))
    rows = np.arange(h)[:, None]
    cols = np.arange(w)[None, :]
    for b in range(B):
        for v in range(V):
            angle = np.deg2rad([0, -12, 12, -24, 24][v])
            c, s = np.cos(angle), np.sin(angle)
            rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
            centre = np.array([650 * np.sin(angle), 0, 650 * (1 - np.cos(angle))])
            cams[b, v, :3, :3] = rot
            cams[b, v, :3, 3] = -rot @ centre
            cams[b, v, 3, 3] = 1
            d = 700 + 200 * (rows / h) + 0 * cols
            for _ in range(6):
                r0, c0 = rng.integers(0, h), rng.integers(0, w)
                d[max(0, r0 - h // 8):r0 + h // 8, max(0, c0 - w // 10):c0 + w // 10] -= rng.uniform(50, 150)
            depth[b, v] = d
    intrinsics = np.broadcast_to(k, (B, V, 3, 3)).copy()
    return sample_hints(depth, DENSITY, seed=seed), intrinsics, cams


def best_ms(fn, repeat: int) -> float:
    fn()  # warm-up (page faults, pool start)
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times)) / B


def numpy_reference(hints, k, e, filt: bool):
    for b in range(1 if hints.shape[-1] > 1000 else B):
        d, s, dx, dy = ref.aggregate_clean(hints[b], k[b], e[b])
        if filt:
            ref.filter_clean(d, s, dx, dy, k[b], e[b])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--sizes", default="512x640,1200x1600")
    args = parser.parse_args(argv)
    ok = True
    for size in args.sizes.split(","):
        h, w = (int(x) for x in size.split("x"))
        hints, k, e = scene(h, w)
        dst = np.empty_like(hints)
        copy = best_ms(lambda: np.copyto(dst, hints), args.repeat)
        print(f"\n{h}x{w}, B={B}, V={V}, {DENSITY:.0%} hints: ms per sample (ratio to input copy)")
        print(f"{'':24s} {'aggregate':>18s} {'aggregate+filter':>18s}")
        print(f"{'input copy (floor)':24s} {copy:9.3f}          {copy:9.3f}")
        results = {}
        for threads in (1, 2):
            row = []
            for filt in (None, "occlusion"):
                ms = best_ms(
                    lambda: aggregate_hints(hints, k, e, filter=filt, num_threads=threads),
                    args.repeat,
                )
                row.append(ms)
                results[(threads, filt)] = ms
            print(f"{f'rust, {threads} thread' + ('s' if threads > 1 else ''):24s} "
                  f"{row[0]:9.3f} ({row[0] / copy:5.1f}x) {row[1]:9.3f} ({row[1] / copy:5.1f}x)")
        n_ref = 1 if w > 1000 else B
        row = []
        for filt in (False, True):
            t = time.perf_counter()
            numpy_reference(hints, k, e, filt)
            row.append(1e3 * (time.perf_counter() - t) / n_ref)
        print(f"{'numpy reference':24s} {row[0]:9.1f} ({row[0] / copy:5.0f}x) "
              f"{row[1]:9.1f} ({row[1] / copy:5.0f}x)")
        print(f"speed-up of rust (1 thread) over numpy: {row[1] / results[(1, 'occlusion')]:.0f}x")
        if (h, w) == (512, 640):
            ratio = results[(1, "occlusion")] / copy
            hit = ratio <= 3.0
            ok &= hit
            print(f"target aggregate+filter, 1 thread <= 3x copy: {ratio:.2f}x "
                  + ("met" if hit else "MISSED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
