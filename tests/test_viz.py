"""Pictures: turbo colours on a fixed range, dilated hints, error maps, panels, PNG files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mvg.viz import (
    TITLE_HEIGHT,
    colorize_depth,
    colorize_error,
    colorize_hints,
    comparison_panel,
    dilate_hints,
    save_png,
    to_rgb8,
)


def _lut(colormap: int) -> np.ndarray:
    """OpenCV's colormap as a [256, 3] RGB table (an independent reference)."""
    return cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], colormap)[0, :, ::-1]


TURBO = _lut(cv2.COLORMAP_TURBO)
INFERNO = _lut(cv2.COLORMAP_INFERNO)


def test_depth_colours_use_the_fixed_range():
    depth = np.array([[2.0, 6.0, 4.0, 0.0, 100.0, np.nan]], np.float32)
    rgb = colorize_depth(depth, 2.0, 6.0)
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 6, 3)
    np.testing.assert_array_equal(rgb[0, 0], TURBO[255])  # near = red end
    np.testing.assert_array_equal(rgb[0, 1], TURBO[0])  # far = blue end
    np.testing.assert_array_equal(rgb[0, 2], TURBO[128])  # rint(0.5 * 255) = 128
    np.testing.assert_array_equal(rgb[0, 3], [0, 0, 0])  # invalid
    np.testing.assert_array_equal(rgb[0, 4], TURBO[0])  # saturates
    np.testing.assert_array_equal(rgb[0, 5], [0, 0, 0])  # NaN
    # the same depth gives the same colour whatever else is in the map (fixed range)
    other = colorize_depth(np.array([[4.0, 5.9]], np.float32), 2.0, 6.0)
    np.testing.assert_array_equal(other[0, 0], rgb[0, 2])
    # torch input, [1, H, W] accepted
    np.testing.assert_array_equal(colorize_depth(torch.from_numpy(depth)[None], 2.0, 6.0), rgb)


def test_depth_range_must_be_valid():
    with pytest.raises(ValueError, match="depth_min/depth_max"):
        colorize_depth(np.ones((2, 2)), 5.0, 5.0)
    with pytest.raises(ValueError, match="depth"):
        colorize_depth(np.ones((2, 2, 2)), 1.0, 2.0)


def test_hints_are_dilated_into_disks_and_nearer_wins():
    hints = np.zeros((20, 20), np.float32)
    hints[5, 5] = 3.0
    grown = dilate_hints(hints, radius=2)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)).astype(bool)
    expected = np.zeros_like(hints)
    expected[3:8, 3:8][kernel] = 3.0
    np.testing.assert_array_equal(grown, expected)
    # two overlapping disks: the nearer hint covers the overlap
    hints[5, 7] = 1.5
    grown = dilate_hints(hints, radius=2)
    assert grown[5, 6] == 1.5 and grown[5, 5] == 1.5  # within 2 px of the near hint
    assert grown[5, 3] == 3.0  # only the far hint reaches here
    assert grown[15, 15] == 0.0
    np.testing.assert_array_equal(dilate_hints(hints, radius=0), hints)


def test_colorize_hints_over_a_dimmed_background():
    hints = np.zeros((10, 10), np.float32)
    hints[4, 4] = 2.0
    bg = np.full((10, 10, 3), 200, np.uint8)
    rgb = colorize_hints(hints, 2.0, 6.0, radius=1, background=bg, background_weight=0.5)
    np.testing.assert_array_equal(rgb[4, 4], TURBO[255])
    np.testing.assert_array_equal(rgb[4, 5], TURBO[255])  # dilated
    np.testing.assert_array_equal(rgb[0, 0], [100, 100, 100])
    with pytest.raises(ValueError, match="background"):
        colorize_hints(hints, 2.0, 6.0, background=np.zeros((10, 10, 3), np.float32))


def test_error_map():
    gt = np.array([[10.0, 10.0, 10.0, 0.0]], np.float32)
    pred = np.array([[10.0, 11.0, 30.0, 5.0]], np.float32)
    rgb = colorize_error(pred, gt, max_error=2.0)
    np.testing.assert_array_equal(rgb[0, 0], INFERNO[0])
    np.testing.assert_array_equal(rgb[0, 1], INFERNO[128])
    np.testing.assert_array_equal(rgb[0, 2], INFERNO[255])
    np.testing.assert_array_equal(rgb[0, 3], [0, 0, 0])  # no GT
    with pytest.raises(ValueError, match="max_error"):
        colorize_error(pred, gt, max_error=0)


def test_comparison_panel_layout(tmp_path):
    h, w = 24, 32
    image = torch.rand(3, h, w)
    gt = np.full((h, w), 4.0, np.float32)
    hints = np.zeros((h, w), np.float32)
    hints[10, 10] = 4.0
    panel = comparison_panel(image, hints, gt + 0.5, gt, depth_min=2.0, depth_max=6.0, gt=gt)
    assert panel.shape == (3 * (TITLE_HEIGHT + h), 3 * w, 3)
    # tile (row 1, col 0) is the unguided depth: exactly colorize_depth's output
    top = 2 * TITLE_HEIGHT + h
    np.testing.assert_array_equal(panel[top : top + h, 0:w], colorize_depth(gt + 0.5, 2.0, 6.0))
    np.testing.assert_array_equal(panel[TITLE_HEIGHT : TITLE_HEIGHT + h, 0:w], to_rgb8(image))
    no_gt = comparison_panel(image, hints, gt, gt, depth_min=2.0, depth_max=6.0)
    assert no_gt.shape == (2 * (TITLE_HEIGHT + h), 2 * w, 3)


def test_save_png_round_trip(tmp_path):
    rgb = np.zeros((5, 7, 3), np.uint8)
    rgb[..., 0] = 255  # pure red
    rgb[2, 3] = [1, 2, 3]
    path = tmp_path / "sub" / "x.png"
    save_png(path, rgb)
    back = cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(back, rgb)
    assert [p.name for p in path.parent.iterdir()] == ["x.png"]  # no temporary left behind
    with pytest.raises(ValueError, match="rgb"):
        save_png(path, rgb.astype(np.float32))


def test_to_rgb8_reads_integer_images_by_their_range():
    """uint16 is 0-65535 (it came out white, clipped as if in [0, 1]); integer types without a
    known range are refused, as everywhere images enter."""
    rgb = np.random.default_rng(2).integers(0, 256, (5, 7, 3)).astype(np.uint8)
    np.testing.assert_array_equal(to_rgb8(rgb.astype(np.uint16) * 257), rgb)
    np.testing.assert_array_equal(to_rgb8(rgb.astype(np.float32) / 255), rgb)
    with pytest.raises(TypeError, match=r"image: expected uint8 \(0-255\), uint16 \(0-65535\) or floating-point"):
        to_rgb8(rgb.astype(np.int32))
