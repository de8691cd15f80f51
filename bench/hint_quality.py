"""Quality of multi-view hints on real data: density and fraction of wrong hints.

For each reference frame of ICL-NUIM (exact depth) and HoloLens (real sensor depth), hints are
sampled at 3 % in the reference and 4 source frames (offsets -6, -3, +3, +6 in the stored
sequence), aggregated into the reference and optionally filtered. A hint is *bad* when it
differs from the reference's ground-truth depth by more than 2 % (pixels without ground truth
are not judged). Printed per method: density (fraction of pixels with a hint), bad fraction,
and for the filters the share of the aggregated bad hints removed and of the good ones kept.

Target: the clean filter removes >= 80 % of the bad aggregated hints and keeps
>= 97 % of the good ones. Also printed: the filter's occlusion (angle) test alone, the share
of the bad hints lying in front of / behind the truth that each removes, and with ``--curve``
the trade-off of the surface test's tolerance (``mvg.hints.SURFACE_TEST``).

    python bench/hint_quality.py [--frames 15] [--density 0.03] [--seed 0] [--curve]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from hints_reference import load_rgbd_sequence  # noqa: E402

import mvg.hints as mvg_hints  # noqa: E402
from mvg.hints import aggregate_hints, derive_seed, sample_hints  # noqa: E402

logger = logging.getLogger("hint_quality")
SHARED = Path(os.environ.get("MVG_SHARED_DATA", ROOT.parent / "shared" / "data"))
OFFSETS = (-6, -3, 3, 6)
BAD_RELATIVE_ERROR = 0.02


def judge(hints: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Masks ``(good, bad)`` of the hints of ``[H,W]`` ``hints`` that have ground truth."""
    judged = (hints > 0) & (gt > 0)
    bad = judged & (np.abs(hints - gt) > BAD_RELATIVE_ERROR * gt)
    return judged & ~bad, bad


def evaluate(name: str, frames: int, density: float, seed: int,
             tolerances: tuple[float, ...] = ()) -> list[tuple[str, dict]]:
    intrinsics, cam_from_world, depth = load_rgbd_sequence(SHARED / name, name)
    n = len(depth)
    refs = np.linspace(-min(OFFSETS), n - 1 - max(OFFSETS), frames).round().astype(int)
    stats: dict[str, dict[str, float]] = {}

    def add(method: str, **values: float) -> None:
        s = stats.setdefault(method, {})
        for k, v in values.items():
            s[k] = s.get(k, 0.0) + float(v)

    def add_filtered(method: str, filt: np.ndarray, g0, b0, gt, agg) -> None:
        g1, b1 = judge(filt, gt)
        # Removal shares are counted on the aggregated hints the filter saw.
        kept = filt > 0
        front = b0 & (agg < gt)
        add(method, hints=kept.sum(), pixels=gt.size, good=g1.sum(), bad=b1.sum(),
            good_before=g0.sum(), bad_before=b0.sum(), good_kept=(g0 & kept).sum(),
            bad_kept=(b0 & kept).sum(), front_before=front.sum(), front_kept=(front & kept).sum())

    for i, r in enumerate(refs):
        idx = [r] + [r + o for o in OFFSETS]
        hints = sample_hints(depth[idx], density, seed=derive_seed(seed, i))
        k, e, gt = intrinsics[idx], cam_from_world[idx], depth[r]
        pixels = gt.size
        single = hints[0]
        good, bad = judge(single, gt)
        add("single view", hints=(single > 0).sum(), pixels=pixels, good=good.sum(), bad=bad.sum())
        for compat in (None, "reference"):
            tag = "" if compat is None else " (compat=reference)"
            agg = aggregate_hints(hints, k, e, compat=compat)
            g0, b0 = judge(agg, gt)
            add("aggregated" + tag, hints=(agg > 0).sum(), pixels=pixels, good=g0.sum(), bad=b0.sum())
            filt = aggregate_hints(hints, k, e, compat=compat, filter="occlusion")
            add_filtered("aggregated+filtered" + tag, filt, g0, b0, gt, agg)
            if compat is None:
                angle = aggregate_hints(hints, k, e, filter="occlusion", surface_test=False)
                add_filtered("  occlusion test only", angle, g0, b0, gt, agg)
                default = dict(mvg_hints.SURFACE_TEST)
                try:
                    for tolerance in tolerances:
                        mvg_hints.SURFACE_TEST["tolerance"] = tolerance
                        curve = aggregate_hints(hints, k, e, filter="occlusion")
                        add_filtered(f"  surface tolerance {tolerance:.2%}", curve, g0, b0, gt, agg)
                finally:
                    mvg_hints.SURFACE_TEST.update(default)
    return list(stats.items())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=15, help="reference frames per dataset")
    parser.add_argument("--density", type=float, default=0.03)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--curve", action="store_true",
                        help="also sweep the surface test's tolerance")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    tolerances = (0.01, 0.0125, 0.015, 0.0175, 0.02, 0.025, 0.03) if args.curve else ()
    ok = True
    for name in ("iclnuim-livingroom1-synthetic", "dvmvs-hololens"):
        if not (SHARED / name).is_dir():
            logger.warning("skipping %s: not found under %s", name, SHARED)
            continue
        print(f"\n{name}: {args.frames} reference frames, 5 views, {args.density:.0%} hints")
        print(f"{'method':38s} {'density':>8s} {'bad':>7s} {'bad removed':>12s} {'good kept':>10s}"
              f" {'removed: in front / behind':>27s}")
        for method, s in evaluate(name, args.frames, args.density, args.seed, tolerances):
            line = f"{method:38s} {s['hints'] / s['pixels']:8.2%} {s['bad'] / max(s['good'] + s['bad'], 1):7.2%}"
            if "bad_before" in s:
                removed = 1 - s["bad_kept"] / max(s["bad_before"], 1)
                kept = s["good_kept"] / max(s["good_before"], 1)
                front = 1 - s["front_kept"] / max(s["front_before"], 1)
                behind_before = s["bad_before"] - s["front_before"]
                behind = 1 - (s["bad_kept"] - s["front_kept"]) / max(behind_before, 1)
                line += f" {removed:12.1%} {kept:10.2%} {front:13.1%} / {behind:6.1%}"
                if method == "aggregated+filtered":
                    hit = removed >= 0.80 and kept >= 0.97
                    ok &= hit
                    line += "  target met" if hit else "  TARGET MISSED (>=80% removed, >=97% kept)"
            print(line)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
