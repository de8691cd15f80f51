"""The hint core against the numpy reference (tests/hints_reference.py) on the benchmark's
disagreeing scene (bench/hints.py): every view sees the same depth function from a different
pose, so most projected hints conflict — the case where the filter's tests do the most work."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import hints_reference as ref
from mvg import hints as H

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def disagreeing():
    """``(hints, intrinsics, cam_from_world)`` of bench/hints.py's disagreeing scene at 96x128."""
    spec = importlib.util.spec_from_file_location("bench_hints", ROOT / "bench" / "hints.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench.disagreeing_scene(96, 128, seed=3)


@pytest.mark.parametrize("surface", [True, False], ids=["full filter", "angle test"])
def test_disagreeing_views_match_the_reference(disagreeing, surface):
    hints, k, e = disagreeing
    got, src = H.aggregate_hints(hints, k, e, filter="occlusion", surface_test=surface,
                                 return_source=True, num_threads=1)
    threaded = H.aggregate_hints(hints, k, e, filter="occlusion", surface_test=surface,
                                 num_threads=2)
    np.testing.assert_array_equal(threaded, got)
    removed_fraction = []
    for b in range(len(hints)):
        d, s, dx, dy = ref.aggregate_clean(hints[b], k[b], e[b])
        removed = ref.filter_clean(d, s, dx, dy, k[b], e[b],
                                   surface=H.SURFACE_TEST if surface else None)
        np.testing.assert_array_equal(got[b], np.where(removed, 0, d))
        np.testing.assert_array_equal(src[b], np.where(removed, -1, s))
        removed_fraction.append(removed.sum() / (s > 0).sum())
    # The scene is conflict-heavy: the projected hints outnumber the reference's own, and the
    # tests remove a large share of them (under 10 % on the benchmark's consistent scene).
    _, s0, _, _ = ref.aggregate_clean(hints[0], k[0], e[0])
    assert (s0 > 0).sum() > 2 * (s0 == 0).sum()
    assert min(removed_fraction) > (0.6 if surface else 0.15), removed_fraction
