"""Speed of the hint blend's hint-density features (``mvg.models.blend.hint_density``): the
windowed hint fraction by integer prefix sums (``window_fraction``) against torch's
``avg_pool2d`` (the previous implementation, the baseline), measured in the same rounds, and the
whole forward of a hint blend around the packaged DTU PatchmatchNet (``mvg blend``'s model, its
head as built, through :class:`mvg.infer.DepthEstimator` on a generated 4-view scene) with either.
Outputs are checked equal to the bit first.

    python bench/blend_head.py [--repeat 5] [--sizes 384x544,1184x1600] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from unittest import mock

import torch
import torch.nn.functional as F

from mvg.models import blend

WINDOWS = (15, 63)


def pooled(valid: torch.Tensor, window: int) -> torch.Tensor:
    """The baseline: ``avg_pool2d`` without the padded pixels."""
    return F.avg_pool2d(valid.float(), window, stride=1, padding=window // 2, count_include_pad=False)


def seconds(call: Callable[[], object]) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def features(height: int, width: int, repeat: int) -> None:
    valid = torch.rand(1, 1, height, width, generator=torch.Generator().manual_seed(0)) < 0.05
    for window in WINDOWS:
        assert torch.equal(blend.window_fraction(valid, window), pooled(valid, window)), "outputs differ"
    rounds = [
        (seconds(lambda: [pooled(valid, k) for k in WINDOWS]), seconds(lambda: [blend.window_fraction(valid, k) for k in WINDOWS]))
        for _ in range(repeat)
    ]
    old = statistics.median(r[0] for r in rounds)
    new = statistics.median(r[1] for r in rounds)
    ratio = statistics.median(r[1] / r[0] for r in rounds)
    print(f"  {height}x{width} hint density (windows {WINDOWS}): avg_pool2d {old * 1e3:8.1f} ms, prefix sums {new * 1e3:7.1f} ms, {ratio:.3f}x")


def forward(height: int, width: int, repeat: int) -> None:
    from mvg.data.synth import generate_scene
    from mvg.hints import sample_hints
    from mvg.infer import DepthEstimator

    scene = generate_scene(0, num_views=4, height=height, width=width)
    sparse = sample_hints(scene.depths, 0.03, seed=0)
    from mvg.compose import blend_from_checkpoint
    from mvg.packaged import DEMO_CHECKPOINTS, packaged_checkpoint

    model, _ = blend_from_checkpoint(packaged_checkpoint(DEMO_CHECKPOINTS["none"]), prior="bilateral")
    estimator = DepthEstimator(model.eval(), guidance="fmvg", device="cpu", num_views=4)

    def run():
        return estimator(scene.images, scene.intrinsics, scene.cam_from_world, sparse).depth

    with mock.patch.object(blend, "window_fraction", pooled):
        before = run()
    assert (run() == before).all(), "the depth differs"
    rounds = []
    for _ in range(repeat):
        with mock.patch.object(blend, "window_fraction", pooled):
            old = seconds(run)
        rounds.append((old, seconds(run)))
    ratio = statistics.median(r[1] / r[0] for r in rounds)
    print(
        f"  {height}x{width} blend forward: with avg_pool2d {statistics.median(r[0] for r in rounds):6.2f} s, "
        f"with prefix sums {statistics.median(r[1] for r in rounds):6.2f} s, {ratio:.3f}x"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sizes", default="384x544,1184x1600")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--forward-sizes", default="384x544", help="sizes of the whole-forward timing ('' for none)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.repeat} rounds (ratio: new / baseline)")
    for size in filter(None, args.sizes.split(",")):
        features(*map(int, size.split("x")), args.repeat)
    for size in filter(None, args.forward_sizes.split(",")):
        forward(*map(int, size.split("x")), max(1, args.repeat // 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
