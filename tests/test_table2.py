"""experiments/table2.py: its rows (the GuideNet prior rows among them) and its no-network fills."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


@pytest.fixture(scope="module")
def table2(tmp_path_factory):
    """The script as a module, its synthetic data root pointed at an empty temporary folder (the
    row definitions only name it; no scenes are generated)."""
    sys.path.insert(0, str(EXPERIMENTS))
    import runner
    import table2

    saved, root = runner.synth_data, str(tmp_path_factory.mktemp("synth"))
    runner.synth_data = lambda: root
    try:
        yield table2
    finally:
        runner.synth_data = saved
        sys.path.remove(str(EXPERIMENTS))


def test_rows_add_the_prior_variant_and_its_continuations(table2) -> None:
    rows = {row.name: row for row in table2.rows(600, [1500, 3000])}
    assert list(rows) == [
        "t2-guidenet-g", "t2-guidenet-g-1500", "t2-guidenet-g-3000",
        "t2-guidenet-fmvg", "t2-guidenet-fmvg-1500", "t2-guidenet-fmvg-3000",
        "t2-guidenet-prior-g", "t2-guidenet-prior-g-1500", "t2-guidenet-prior-g-3000",
        "t2-guidenet-prior-fmvg", "t2-guidenet-prior-fmvg-1500", "t2-guidenet-prior-fmvg-3000",
        "t2-guidenet-prior-l1-g", "t2-guidenet-prior-l1-g-1500", "t2-guidenet-prior-l1-g-3000",
        "t2-guidenet-prior-l1-fmvg", "t2-guidenet-prior-l1-fmvg-1500", "t2-guidenet-prior-l1-fmvg-3000",
    ]  # fmt: skip
    prior = rows["t2-guidenet-prior-fmvg"]
    base = rows["t2-guidenet-fmvg"]
    assert prior.train_args == (*base.train_args, "--set", "model.options.output=prior") and prior.iters == 600
    assert "model.options.output=prior" not in base.train_args  # the old rows are unchanged
    assert rows["t2-guidenet-prior-fmvg-1500"].extends == "t2-guidenet-prior-fmvg"
    assert rows["t2-guidenet-prior-fmvg-3000"].extends == "t2-guidenet-prior-fmvg-1500"
    l1 = rows["t2-guidenet-prior-l1-fmvg"].train_args
    assert l1 == (*prior.train_args, "--set", "model.options.depth_loss=log_l1")


def test_fills_on_a_plane(table2) -> None:
    """A plane's 10 % hints (depths 2-3.6): Delaunay interpolation is exact inside their hull; the
    prior is close on average (measured: mean 0.0021, 0.075 at worst inside, in a hint-free hole
    wider than its window, filled by zeroth-order push-pull)."""
    y, x = np.mgrid[0:32, 0:40]
    depth = (2.0 + 0.03 * x + 0.02 * y).astype(np.float32)
    mask = np.random.default_rng(0).random(depth.shape) < 0.1
    hints = np.where(mask, depth, 0.0).astype(np.float32)
    inner = (slice(6, -6), slice(6, -6))
    errors = {}
    for name, fill in table2.FILLS.items():
        dense = fill(hints)
        assert dense.shape == depth.shape and dense.dtype == np.float32, name
        errors[name] = np.abs(dense - depth)
    assert errors["interp"][inner].max() < 1e-4
    assert errors["prior"].mean() < 0.005 and errors["prior"][inner].max() < 0.1
    assert np.array_equal(table2.plane_fill_map(np.zeros((8, 8), np.float32)), np.zeros((8, 8), np.float32))
