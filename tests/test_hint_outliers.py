"""Outlier rejection of hints (mvg.hints.reject_outlier_hints) on hand-built hint maps.

Known answers: on a slanted plane with a few hints moved far off it, exactly the moved hints go and
every other stays; across a depth edge (two planes, 40 % apart) no hint goes (each has neighbours on
its own side that agree with it); a constant map keeps
every hint; the result is the same for numpy and torch input, per map of a batch, and does not
depend on the depth unit. A brute-force median check (an independent reference) gives the same
verdicts as the kd-tree on a random map.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mvg.hints import reject_outlier_hints


def _plane_hints(height: int = 48, width: int = 64, density: float = 0.08, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:height, 0:width]
    depth = (2.0 + 0.01 * u + 0.005 * v).astype(np.float32)
    return np.where(rng.random((height, width)) < density, depth, 0.0).astype(np.float32)


def test_moved_hints_go_and_the_rest_stay() -> None:
    hints = _plane_hints()
    v, u = np.nonzero(hints)
    moved = np.random.default_rng(1).choice(len(v), 12, replace=False)
    corrupted = hints.copy()
    corrupted[v[moved[:6]], u[moved[:6]]] *= 1.5
    corrupted[v[moved[6:]], u[moved[6:]]] *= 0.6
    cleaned = reject_outlier_hints(corrupted)
    gone = (corrupted > 0) & (cleaned == 0)
    expected = np.zeros_like(gone)
    expected[v[moved], u[moved]] = True
    np.testing.assert_array_equal(gone, expected)
    kept = cleaned > 0
    np.testing.assert_array_equal(cleaned[kept], corrupted[kept])  # kept hints keep their value


def test_a_depth_edge_keeps_every_hint() -> None:
    hints = _plane_hints(seed=3)
    hints[:, 32:] *= 1.4  # a step of 40 % between the halves: neighbours disagree there
    np.testing.assert_array_equal(reject_outlier_hints(hints), hints)
    constant = np.where(hints > 0, 5.0, 0.0).astype(np.float32)
    np.testing.assert_array_equal(reject_outlier_hints(constant), constant)


def test_brute_force_reference_agrees() -> None:
    """One pass against the definition, brute force: the median, MAD and agreeing count of the 8
    nearest other hints. Pixel distances tie often; hints whose 8th and 9th nearest tie (their
    neighbour set is ambiguous) are not compared."""
    rng = np.random.default_rng(7)
    hints = np.where(rng.random((24, 32)) < 0.2, rng.uniform(1.0, 1.6, (24, 32)), 0.0).astype(np.float32)
    v, u = np.nonzero(hints)
    logs = np.log(hints[v, u].astype(np.float64))
    distance = ((v[:, None] - v[None]) ** 2 + (u[:, None] - u[None]) ** 2).astype(np.float64)
    np.fill_diagonal(distance, np.inf)
    bad, clear = [], []
    for i in range(len(v)):
        order = np.argsort(distance[i], kind="stable")
        clear.append(distance[i, order[7]] < distance[i, order[8]])
        around = logs[order[:8]]
        median = np.median(around)
        agree = np.count_nonzero(np.abs(around - logs[i]) <= 0.1)
        bad.append(abs(logs[i] - median) > 0.1 + 3.0 * np.median(np.abs(around - median)) and agree < 2)
    bad, clear = np.array(bad), np.array(clear)
    assert clear.mean() > 0.3 and bad[clear].sum() >= 3  # enough unambiguous hints, some rejected
    got = reject_outlier_hints(hints, iterations=1)[v, u] == 0
    np.testing.assert_array_equal(got[clear], bad[clear])


def test_torch_batches_and_units() -> None:
    maps = np.stack([_plane_hints(seed=s) for s in range(3)])
    maps[1, 10, 10] = 9.0  # an outlier in the second map only
    tensor = torch.from_numpy(maps)[:, None]
    got = reject_outlier_hints(tensor)
    assert isinstance(got, torch.Tensor) and got.shape == tensor.shape and got.dtype == torch.float32
    for b in range(3):
        np.testing.assert_array_equal(got[b, 0].numpy(), reject_outlier_hints(maps[b]))
    np.testing.assert_array_equal(reject_outlier_hints(maps * 1000.0), reject_outlier_hints(maps) * 1000.0)
    assert float(got[1, 0, 10, 10]) == 0.0
    few = np.zeros((8, 8), np.float32)
    few[0, :5] = [1.0, 1.0, 1.0, 1.0, 9.0]  # at most `neighbors` hints: returned as they are
    np.testing.assert_array_equal(reject_outlier_hints(few), few)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"neighbors": 1}, "neighbors: expected an integer >= 2"),
        ({"iterations": 0}, "iterations: expected an integer >= 1"),
        ({"min_agree": 0}, "min_agree: expected an integer >= 1"),
        ({"tolerance": -0.1}, "tolerance: expected"),
        ({"mad_factor": float("nan")}, "mad_factor: expected"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        reject_outlier_hints(_plane_hints(), **kwargs)
    with pytest.raises(ValueError, match=r"hints: expected shape \[\.\.\., H, W\]"):
        reject_outlier_hints(np.ones(5, np.float32))
