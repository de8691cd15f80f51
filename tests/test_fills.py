"""The fill table of :mod:`mvg.fills`: each name runs its function with its frozen settings, the
settings read as keyword arguments and cannot change, and bad calls name what is missing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mvg.fills import (
    BILATERAL,
    BILATERAL_MVS,
    FILLS,
    PLANE,
    bilateral_batch_fill,
    fill_hints,
    interpolate_hints,
    plane_fill,
    reject_outliers,
)
from mvg.hints import BilateralSettings, bilateral_fill, reject_outlier_hints
from mvg.models.blend import BLEND_FILLS, HintBlend
from mvg.models.guidenet import GuideNet


def _batch() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two samples of sparse hints on a slanted plane (the second without hints), their images and
    a guide depth: ``[2,1,24,32]``, ``[2,3,24,32]``, ``[2,24,32]``."""
    rng = np.random.default_rng(4)
    v, u = np.mgrid[0:24, 0:32]
    depth = 2.0 + 0.05 * u + 0.02 * v
    hints = np.where(rng.random(depth.shape) < 0.1, depth, 0.0).astype(np.float32)
    batch = torch.from_numpy(np.stack([hints, np.zeros_like(hints)]))[:, None]
    images = torch.from_numpy(rng.random((2, 3, 24, 32)).astype(np.float32))
    return batch, images, torch.from_numpy(np.stack([depth, depth]).astype(np.float32) * 1.3)


def test_each_fill_is_its_function_with_its_settings() -> None:
    hints, images, guide = _batch()
    expected = {
        "interpolation": torch.from_numpy(np.stack([interpolate_hints(m) for m in hints[:, 0].numpy()]))[:, None],
        "plane": plane_fill(hints, sigma_factor=0.4)[0],
        "bilateral": bilateral_fill(hints[:, 0], images)[:, None],
        "bilateral_mvs": bilateral_fill(hints[:, 0], images, guide=guide, spatial=0.5, color_window=5, guide_sigma=0.07)[:, None],
    }
    assert list(FILLS) == list(expected)
    for name, want in expected.items():
        fill, has_hints = fill_hints(name, hints, images=images, guide=guide)
        assert fill.shape == (2, 1, 24, 32) and fill.dtype == hints.dtype, name
        assert torch.equal(fill, want), name
        assert has_hints.tolist() == [True, False] and not fill[1].any(), name
    # a setting given replaces the fill's own
    assert torch.equal(fill_hints("plane", hints, sigma_factor=0.8)[0], plane_fill(hints, sigma_factor=0.8)[0])
    assert not torch.equal(fill_hints("plane", hints, sigma_factor=0.8)[0], fill_hints("plane", hints)[0])


def test_the_settings_are_frozen_records_that_read_as_keyword_arguments() -> None:
    assert dict(BILATERAL) == {"neighbors": 12, "spatial": 0.4, "color": 0.15, "ridge": 0.01, "color_window": 1, "guide_sigma": 0.07}
    assert {**BILATERAL_MVS} == {**BILATERAL, "spatial": 0.5, "color_window": 5, "guide_sigma": 0.07}
    assert BILATERAL == BilateralSettings() and dict(PLANE) == {"sigma_factor": 0.4} and len(PLANE) == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        BILATERAL_MVS.spatial = 0.3  # type: ignore[misc]
    with pytest.raises(KeyError):
        BILATERAL["sigma_factor"]
    hints, images, _ = _batch()
    assert torch.equal(bilateral_batch_fill(hints, images, **BILATERAL)[0], bilateral_batch_fill(hints, images)[0])


def test_the_networks_take_their_defaults_from_the_table() -> None:
    assert GuideNet.Config().prior_sigma == PLANE.sigma_factor == HintBlend.Config.prior_sigma
    assert set(BLEND_FILLS) <= set(FILLS) and "interpolation" not in BLEND_FILLS


def test_the_batch_clean_up_keeps_the_dtype() -> None:
    hints, _, _ = _batch()
    hints = hints.double()
    hints[0, 0, 5, 5] = 40.0  # far off the plane
    cleaned = reject_outliers(hints)
    assert cleaned.dtype == torch.float64 and cleaned[0, 0, 5, 5] == 0
    assert torch.equal(cleaned, reject_outlier_hints(hints).double())


def test_bad_calls_name_what_is_missing() -> None:
    hints, images, _ = _batch()
    with pytest.raises(ValueError, match=r"fill: expected one of \['interpolation', 'plane', 'bilateral', 'bilateral_mvs'\], got 'cubic'"):
        fill_hints("cubic", hints)
    with pytest.raises(ValueError, match=r"images: the 'bilateral' fill needs the \[B, 3, H, W\] reference images"):
        fill_hints("bilateral", hints)
    with pytest.raises(ValueError, match=r"guide: the 'bilateral_mvs' fill needs a \[B, H, W\] guide depth"):
        fill_hints("bilateral_mvs", hints, images=images)
    with pytest.raises(ValueError, match=r"settings: the 'plane' fill takes \['sigma_factor'\], got \['spatial'\]"):
        fill_hints("plane", hints, spatial=0.5)
    with pytest.raises(ValueError, match=r"settings: the 'interpolation' fill takes \[\], got \['sigma_factor'\]"):
        fill_hints("interpolation", hints, sigma_factor=0.5)
