"""Time the procedural scene generator: 5 views at 512x640 on one core (target: under 2 s).

    python bench/synth.py [--repeats 3] [--views 5 --height 512 --width 640]

Pins the process to one CPU and one thread (numpy FFT, OpenCV), then prints, per seed, the
seconds to generate a scene (textures, ray casting, shading) and to write it (PNG, PFM, cams), and
their ratio to the 2 s target. Baseline measured in the same run: the time to fill and copy the
same number of float32 image-sized buffers (the memory traffic floor of rendering).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

TARGET_S = 2.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--views", type=int, default=5)
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=640)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    import cv2

    cv2.setNumThreads(1)
    from mvg.data.synth import generate_scene, write_scene

    generate_scene(999, num_views=2, height=64, width=80)  # warm-up (imports, FFT plans)
    pixels = args.views * args.height * args.width
    start = time.perf_counter()
    for _ in range(20):  # ~20 full-size float32 arrays per view touched by rendering
        np.copy(np.ones(pixels * 3, np.float32))
    floor_s = time.perf_counter() - start
    print(f"{args.views} views at {args.height}x{args.width}, one core; baseline (20 buffer fills+copies): {floor_s:.3f} s")
    print(f"load average {os.getloadavg()[0]:.1f} (wall times grow when other processes share the core; CPU s does not)")
    print(f"{'seed':>4} {'generate s':>11} {'(CPU s)':>8} {'write s':>8} {'total s':>8} {'gen/target':>11} {'gen/baseline':>13}")
    totals, cpu = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            scene = generate_scene(seed, num_views=args.views, height=args.height, width=args.width)
            t1, c1 = time.perf_counter(), time.process_time()
            write_scene(scene, os.path.join(tmp, f"scene_{seed}"))
            t2 = time.perf_counter()
            totals.append(t1 - t0)
            cpu.append(c1 - c0)
            print(f"{seed:>4} {t1 - t0:>11.3f} {c1 - c0:>8.3f} {t2 - t1:>8.3f} {t2 - t0:>8.3f} {(t1 - t0) / TARGET_S:>11.2f} {(t1 - t0) / floor_s:>13.1f}")
    verdict = "within" if np.median(totals) < TARGET_S else "OVER"
    print(f"median generate: {np.median(totals):.3f} s wall, {np.median(cpu):.3f} s CPU ({verdict} the {TARGET_S:.0f} s target)")


if __name__ == "__main__":
    main()
