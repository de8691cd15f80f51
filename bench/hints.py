"""Speed of hint aggregation and filtering: the Rust core against a plain copy of the input (the
memory-bandwidth floor) and the numpy reference, measured in the same run.

Scenes, each B=4 samples of V=5 views with 3 % hints:

- ``consistent``: one world (a tilted plane with boxes) seen from an arc of cameras;
- ``disagreeing``: every view sees the same depth function (a smooth bumpy surface) from a
  different pose, so most projected hints conflict with each other and with the reference's
  (the worst case of the filter: its tests do work per conflict);
- ``hololens`` and ``icl-nuim``: real frames at their native size (540x360 sensor depth, 640x480
  synthetic depth) from ``../shared/data``, each reference with its 4 nearest frames (the
  project's loader, ``RGBDSequenceDataset``); skipped with a reason when the data is absent.

Per scene, on one thread, milliseconds per sample of the input copy, aggregation alone,
aggregation + angle test, aggregation + full filter (angle and surface tests), and
aggregation + full filter on 2 threads. The calls are timed in rounds (one of each per round),
so all of a scene's numbers come from the same stretch of machine load (printed, with the load
average); each is the median over the rounds, and each ratio the median of the per-round
ratios. Targets: (aggregation + filter) / aggregation alone <= 2 on every scene, and on the
consistent scene at 512x640 aggregation + filter within 3x of the copy (also printed for the
angle test alone, the occlusion filter's first form, before the surface test was added).

    python bench/hints.py [--repeat 20] [--sizes 512x640,1200x1600]
        [--scenes consistent,disagreeing,hololens,icl-nuim] [--no-reference]
        [--baseline OTHER_CORE.so]

``--baseline`` times a second build of the core (for instance the previous commit's
``mvg/_core*.so``, copied aside) in the same rounds, for before/after ratios under one load.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# The test references, and this folder also when loaded by path (as tests/test_hints_conflicts.py does).
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "bench")]

import hints_reference as ref  # noqa: E402
from other_core import load_core, using_core  # noqa: E402

from mvg.data import io  # noqa: E402
from mvg.data.datasets import RGBDSequenceDataset  # noqa: E402
from mvg.hints import SURFACE_TEST, aggregate_hints, sample_hints  # noqa: E402

B, V, DENSITY = 4, 5, 0.03
SHARED_DATA = Path(os.environ.get("MVG_SHARED_DATA", ROOT.parent / "shared" / "data"))
REAL_SCENES = {"hololens": "dvmvs-hololens", "icl-nuim": "iclnuim-livingroom1-synthetic"}
SCENES = ("consistent", "disagreeing", *REAL_SCENES)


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


def pinhole(h: int, w: int) -> np.ndarray:
    """Intrinsics ``[3,3]`` of the synthetic scenes: focal length 1.1 w, centred."""
    f = 1.1 * w
    return np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])


def scene(h: int, w: int, seed: int = 0):
    """A tilted background plane with 6 boxes in front of it (one consistent world, DTU-like
    millimetres), seen by a reference and 4 sources on an arc (-24..24 degrees)."""
    rng = np.random.default_rng(seed)
    k = pinhole(h, w)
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


def look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``cam_from_world [4,4]`` of a camera at ``centre`` whose optical axis points at ``target``
    (image rows along world +y as far as the axis allows)."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z])
    cam_from_world = np.eye(4)
    cam_from_world[:3, :3] = rot
    cam_from_world[:3, 3] = -rot @ centre
    return cam_from_world


def bumpy_depth(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Depth ``[H,W]`` float32 of a smooth bumpy surface about 800 units away: a slope of
    0.1 unit per column plus a product of sines of +-60 units with random phases."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    bumps = np.sin(u / 37 + rng.uniform(0, 6)) * np.cos(v / 29 + rng.uniform(0, 6))
    return (800 + 60 * bumps + 0.1 * (u - w / 2)).astype(np.float32)


def disagreeing_scene(h: int, w: int, seed: int = 0):
    """Every view of a sample holds the same depth map (``bumpy_depth``), but the views have
    different poses: the reference at the origin looking along +z, the 4 sources 800 units from
    the point (0, 0, 800), at random azimuths within +-24 degrees and elevations within +-12,
    looking at it. No world explains all views, so the projected hints disagree with each
    other and with the reference's own hints (a worst case for the occlusion filter)."""
    rng = np.random.default_rng(seed)
    target = np.array([0.0, 0.0, 800.0])
    depth = np.zeros((B, V, h, w), np.float32)
    cams = np.zeros((B, V, 4, 4))
    for b in range(B):
        depth[b] = bumpy_depth(h, w, rng)
        cams[b, 0] = look_at(np.zeros(3), target)
        for v in range(1, V):
            azimuth = np.deg2rad(rng.uniform(-24, 24))
            elevation = np.deg2rad(rng.uniform(-12, 12))
            direction = np.array([np.sin(azimuth) * np.cos(elevation), np.sin(elevation),
                                  np.cos(azimuth) * np.cos(elevation)])
            cams[b, v] = look_at(target - 800 * direction, target)
    intrinsics = np.broadcast_to(pinhole(h, w), (B, V, 3, 3)).copy()
    return sample_hints(depth, DENSITY, seed=seed), intrinsics, cams


def sequence_scene(folder: Path, seed: int = 0):
    """B samples of a real RGB-D sequence at its native size: references spread evenly over the
    sequence, each with its V-1 nearest frames (``RGBDSequenceDataset``'s view selection),
    depth in the units of the poses, 3 % hints."""
    data = RGBDSequenceDataset(folder, poses="world_from_cam", depth_scale=1000, num_views=V)
    picks = [data.samples[i * len(data.samples) // B] for i in range(B)]
    views = np.array([(s.ref, *s.sources[: V - 1]) for s in picks])
    depth = np.stack([
        np.stack([io.read_depth_png(data.depth_paths[i], data.depth_scale) for i in row])
        for row in views
    ]).astype(np.float32)
    return sample_hints(depth, DENSITY, seed=seed), data.intrinsics[views], data.cam_from_world[views]


def timed_rounds(fns: dict, repeat: int) -> dict[str, list[float]]:
    """Milliseconds per sample of each of ``fns`` over ``repeat`` rounds, one call of each per
    round (after a warm-up round: page faults, pool start)."""
    for fn in fns.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(1e3 * (time.perf_counter() - t) / B)
    return times


def numpy_reference(hints, k, e, filt: bool):
    for b in range(1 if hints.shape[-1] > 1000 else B):
        d, s, dx, dy = ref.aggregate_clean(hints[b], k[b], e[b])
        if filt:
            ref.filter_clean(d, s, dx, dy, k[b], e[b], surface=SURFACE_TEST)


def load() -> str:
    return "load average %.2f, %.2f, %.2f" % os.getloadavg() + f" on {os.cpu_count()} CPUs"


def make_scene(name: str, size: tuple[int, int] | None):
    """``(hints, intrinsics, cam_from_world)`` of scene ``name``, or a string saying why not."""
    if name == "consistent":
        return scene(*size)
    if name == "disagreeing":
        return disagreeing_scene(*size)
    folder = SHARED_DATA / REAL_SCENES[name]
    if not folder.is_dir():
        return f"skipped: shared data {REAL_SCENES[name]!r} not found at {folder} (set MVG_SHARED_DATA)"
    return sequence_scene(folder)


def run_scene(name: str, hints, k, e, repeat: int, reference: bool,
              baseline=None) -> tuple[float, float, float]:
    """Prints one scene's table; returns ((agg+filter)/agg, (agg+filter)/copy, (agg+angle
    test)/copy), medians of per-round ratios, one thread. ``baseline``: another core module timed
    alongside."""
    h, w = hints.shape[-2:]
    dst = np.empty_like(hints)

    def core(filt, surface=True, threads=1, module=None):
        def run():
            with using_core(module):
                aggregate_hints(hints, k, e, filter=filt, num_threads=threads,
                                surface_test=surface)
        return run

    fns = {
        "input copy (floor)": lambda: np.copyto(dst, hints),
        "aggregation": core(None),
        "aggregation + angle test": core("occlusion", surface=False),
        "aggregation + filter": core("occlusion"),
        "aggregation + filter, 2 threads": core("occlusion", threads=2),
    }
    if baseline is not None:
        fns.update({
            "baseline: aggregation": core(None, module=baseline),
            "baseline: aggregation + angle test": core("occlusion", surface=False,
                                                       module=baseline),
            "baseline: aggregation + filter": core("occlusion", module=baseline),
        })
    raw = (hints[:, 0] > 0).mean()
    held = (aggregate_hints(hints, k, e) > 0).mean()
    print(f"\n{name}, {w}x{h}, B={B}, V={V}, {DENSITY:.0%} hints ({raw:.1%} of the reference's "
          f"pixels hold one of its own hints, {held:.1%} a hint after aggregation); "
          f"{repeat} rounds, {load()}")
    times = timed_rounds(fns, repeat)
    agg, copy = np.array(times["aggregation"]), np.array(times["input copy (floor)"])
    print(f"  {'ms per sample, one thread unless said':40s} {'median':>8s} {'min':>8s}"
          f" {'/ copy':>7s} {'/ aggregation':>14s}")
    for label, t in times.items():
        t = np.array(t)
        print(f"  {label:40s} {np.median(t):8.3f} {t.min():8.3f} {np.median(t / copy):6.2f}x"
              f" {np.median(t / agg):13.2f}x")
    if reference:
        row = []
        n_ref = 1 if w > 1000 else B
        for filt in (False, True):
            t = time.perf_counter()
            numpy_reference(hints, k, e, filt)
            row.append(1e3 * (time.perf_counter() - t) / n_ref)
        one = float(np.median(times["aggregation + filter"]))
        print(f"  numpy reference: aggregation {row[0]:.1f} ms, + filter {row[1]:.1f} ms per sample"
              f" (rust is {row[1] / one:.0f}x faster)")
    if baseline is not None:
        base_agg = np.array(times["baseline: aggregation"])
        base_full = np.array(times["baseline: aggregation + filter"])
        print(f"  baseline (aggregation + filter) / aggregation: "
              f"{np.median(base_full / base_agg):.2f}x; this build's aggregation + filter takes "
              f"{np.median(np.array(times['aggregation + filter']) / base_full):.2f}x the "
              f"baseline's")
    full = np.array(times["aggregation + filter"])
    ratio = float(np.median(full / agg))
    print(f"  target (aggregation + filter) / aggregation <= 2: {ratio:.2f}x "
          + ("met" if ratio <= 2.0 else "MISSED"))
    angle = np.array(times["aggregation + angle test"])
    return ratio, float(np.median(full / copy)), float(np.median(angle / copy))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--sizes", default="512x640,1200x1600",
                        help="HxW of the synthetic scenes (the real ones keep their own)")
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the numpy reference (timed on the consistent scene)")
    parser.add_argument("--baseline", metavar="SO",
                        help="another build of mvg._core to time in the same rounds")
    args = parser.parse_args(argv)
    names = args.scenes.split(",")
    for name in names:
        if name not in SCENES:
            parser.error(f"--scenes: unknown scene {name!r}; expected some of {', '.join(SCENES)}")
    sizes = [tuple(int(x) for x in size.split("x")) for size in args.sizes.split(",")]
    baseline = None if args.baseline is None else load_core(args.baseline)
    print(f"start: {load()}")
    results = []
    for name in names:
        for size in sizes if name in ("consistent", "disagreeing") else [None]:
            made = make_scene(name, size)
            if isinstance(made, str):
                print(f"\n{name}: {made}")
                continue
            ratio, to_copy, angle_to_copy = run_scene(name, *made, repeat=args.repeat,
                                       reference=name == "consistent" and not args.no_reference,
                                       baseline=baseline)
            label = f"{name} {made[0].shape[-1]}x{made[0].shape[-2]}"
            results.append((label, ratio, ratio <= 2.0))
            if name == "consistent" and size == (512, 640):
                hit = to_copy <= 3.0
                results.append((f"{label}: aggregation + filter / copy <= 3", to_copy, hit))
                # The 3x target was set for the angle test alone (the surface test came later).
                results.append((f"{label}:   with the angle test alone", angle_to_copy,
                                angle_to_copy <= 3.0))
    print("\nsummary (one thread):")
    for label, ratio, hit in results:
        print(f"  {label:60s} {ratio:5.2f}x " + ("met" if hit else "MISSED"))
    print(f"\nend: {load()}")
    return 0 if all(hit for _, _, hit in results) else 1


if __name__ == "__main__":
    sys.exit(main())
