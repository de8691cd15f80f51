"""The README's Python example runs as written, on a generated scene, and does what it says."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_example_runs_and_aggregates_every_view() -> None:
    from mvg.data.synth import generate_scene
    from mvg.hints import hints_density

    blocks = _python_blocks()
    assert blocks, "README.md has no python example"
    scene = generate_scene(3, num_views=4, height=48, width=64)
    names = {
        "depth": scene.depths, "images": scene.images, "intrinsics": scene.intrinsics, "cam_from_world": scene.cam_from_world,
    }  # fmt: skip
    for code in blocks:
        exec(compile(code, str(README), "exec"), names)  # noqa: S102 - the README's own code
    hints, ref_hints = names["hints"], names["ref_hints"]
    assert hints.shape == scene.depths.shape and ref_hints.shape == scene.depths.shape[1:]
    # "3% of each view's valid pixels"; the aggregate holds the reference's own hints and more.
    valid = (scene.depths > 0).reshape(len(scene.depths), -1).mean(axis=1)
    np.testing.assert_allclose(hints_density(hints) / valid, 0.03, atol=0.005)
    own = hints[0] > 0
    np.testing.assert_array_equal(ref_hints[own], hints[0][own])
    assert (ref_hints > 0).sum() > 2 * own.sum()
    # The estimator's depth is on view 0's grid, and the network was given the aggregated hints.
    depth, confidence = names["depth"], names["confidence"]
    assert depth.shape == confidence.shape == scene.depths.shape[1:]
    gt = scene.depths[0]
    valid = gt > 0
    assert np.median(np.abs(depth[valid] - gt[valid]) / gt[valid]) < 0.05
    assert (names["result"].hints > 0).sum() > own.sum()
