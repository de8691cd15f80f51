"""Pictures: turbo colours on a fixed range, dilated hints, relative-error maps, colour bars,
panels, line charts, PNG files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mvg.viz import (
    ROW_LABEL_HEIGHT,
    SCALE_HEIGHT,
    TITLE_HEIGHT,
    Scale,
    Tile,
    colorbar,
    colorize_depth,
    colorize_error,
    colorize_hints,
    depth_panel,
    dilate_hints,
    grid,
    line_chart,
    nice_ticks,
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


def test_error_map_is_relative():
    gt = np.array([[8.0, 8.0, 2.0, 8.0, 0.0]], np.float32)
    pred = np.array([[8.0, 9.0, 2.25, 20.0, 5.0]], np.float32)
    rgb = colorize_error(pred, gt, max_rel_error=0.25)
    np.testing.assert_array_equal(rgb[0, 0], INFERNO[0])
    np.testing.assert_array_equal(rgb[0, 1], INFERNO[128])  # 1 m of 8 m, 12.5 %: half the scale
    np.testing.assert_array_equal(rgb[0, 2], INFERNO[128])  # 0.25 m of 2 m is 12.5 % too: the same colour
    np.testing.assert_array_equal(rgb[0, 3], INFERNO[255])  # saturates
    np.testing.assert_array_equal(rgb[0, 4], [0, 0, 0])  # no GT
    with pytest.raises(ValueError, match="max_rel_error"):
        colorize_error(pred, gt, max_rel_error=0)


def test_nice_ticks_are_round_and_inside_the_range():
    assert nice_ticks(0.0, 0.1, 3) == [0.0, 0.05, 0.1]
    assert nice_ticks(1.23, 4.56, 4) == [2.0, 3.0, 4.0]
    assert nice_ticks(400.0, 900.0, 6) == [400.0, 500.0, 600.0, 700.0, 800.0, 900.0]
    assert nice_ticks(0.0, 0.95, 4) == [0.0, 0.25, 0.5, 0.75]
    with pytest.raises(ValueError, match="vmin/vmax"):
        nice_ticks(1.0, 1.0)


def test_colour_bar_shows_the_map_colours_end_to_end():
    width = 400
    depth = colorbar(Scale("depth", 2.0, 6.0), width)
    assert depth.shape == (SCALE_HEIGHT, width, 3)
    row = depth[5, 8 : width - 8]
    np.testing.assert_array_equal(row[0], TURBO[255])  # depth_min: the near (red) end, as colorize_depth
    np.testing.assert_array_equal(row[-1], TURBO[0])
    error = colorbar(Scale("error", 0.0, 0.1), width)
    np.testing.assert_array_equal(error[5, 8], INFERNO[0])
    np.testing.assert_array_equal(error[5, width - 9], INFERNO[255])
    # a tick mark under the bar at each round value (2, 3, 4, 5, 6 m over 384 px: one per 80 px or so)
    marks = np.flatnonzero((depth[14] == 0).all(axis=1))
    np.testing.assert_array_equal(marks, [8 + round(k * 383 / 4) for k in range(5)])
    with pytest.raises(ValueError, match="kind"):
        Scale("speed", 0.0, 1.0)


def test_depth_panel_layout(tmp_path):
    h, w = 24, 32
    image = torch.rand(3, h, w)
    gt = np.full((h, w), 4.0, np.float32)
    hints = np.zeros((h, w), np.float32)
    hints[10, 10] = 4.0
    panel = depth_panel(image, {"unguided": gt + 0.5, "guided": gt}, depth_min=2.0, depth_max=6.0, gt=gt, hints=hints, unit="m")
    factor = 8  # 32 px wide: enlarged by a whole factor to at least 240 px
    th, tw = h * factor, w * factor
    cell = TITLE_HEIGHT + th + SCALE_HEIGHT
    assert panel.shape == (3 * (ROW_LABEL_HEIGHT + cell), 3 * tw, 3)
    # every row starts with the reference image; the unguided row's depth is colorize_depth's output
    rgb = np.repeat(np.repeat(to_rgb8(image), factor, axis=0), factor, axis=1)
    for row in range(3):
        top = row * (ROW_LABEL_HEIGHT + cell) + ROW_LABEL_HEIGHT + TITLE_HEIGHT
        np.testing.assert_array_equal(panel[top : top + th, 0:tw], rgb)
    top = ROW_LABEL_HEIGHT + cell + ROW_LABEL_HEIGHT + TITLE_HEIGHT
    np.testing.assert_array_equal(panel[top : top + th : factor, tw : 2 * tw : factor], colorize_depth(gt + 0.5, 2.0, 6.0))
    # its error: 0.5 / 4 = 12.5 %, past the 10 % scale
    np.testing.assert_array_equal(panel[top : top + th, 2 * tw : 3 * tw], np.broadcast_to(INFERNO[255], (th, tw, 3)))
    # without ground truth: a hints row and a depth row, two columns
    no_gt = depth_panel(image, {"guided": gt}, depth_min=2.0, depth_max=6.0, hints=hints)
    assert no_gt.shape == (2 * (ROW_LABEL_HEIGHT + cell), 2 * tw, 3)
    alone = depth_panel(image, {"guided": gt}, depth_min=2.0, depth_max=6.0)
    assert alone.shape == (ROW_LABEL_HEIGHT + cell, 2 * tw, 3)
    with pytest.raises(ValueError, match="depths"):
        depth_panel(image, {}, depth_min=2.0, depth_max=6.0)


def test_large_images_are_reduced_in_a_panel():
    image = np.zeros((600, 1600, 3), np.uint8)
    panel = depth_panel(image, {"x": np.full((600, 1600), 3.0, np.float32)}, depth_min=2.0, depth_max=6.0)
    assert panel.shape == (ROW_LABEL_HEIGHT + TITLE_HEIGHT + 240 + SCALE_HEIGHT, 2 * 640, 3)


def test_grid_fills_missing_cells_with_white_and_checks_its_rows():
    tile = np.zeros((4, 5, 3), np.uint8)
    out = grid([[("a", tile), ("b", tile)], [("c", tile)]])
    assert out.shape == (2 * (TITLE_HEIGHT + 4), 10, 3)
    np.testing.assert_array_equal(out[TITLE_HEIGHT + 4 :, 5:], 255)  # the short row's empty cell
    labelled = grid([[Tile("a", tile, Scale("depth", 1.0, 2.0))]], row_labels=["row"])
    assert labelled.shape == (ROW_LABEL_HEIGHT + TITLE_HEIGHT + 4 + SCALE_HEIGHT, 5, 3)
    with pytest.raises(ValueError, match="row_labels"):
        grid([[("a", tile)]], row_labels=["one", "two"])
    with pytest.raises(ValueError, match="tile 'b'"):
        grid([[("a", tile), ("b", np.zeros((4, 6, 3), np.uint8))]])


def test_line_chart_puts_points_where_their_values_are():
    red, blue = (220, 0, 0), (0, 0, 220)
    chart = line_chart(
        {"a": [(0.0, 0.0), (1.0, 0.5)]}, levels={"b": 0.25}, x_ticks=[(0.0, "0"), (1.0, "1")],
        x_label="x", y_label="y", title="t", colors={"a": red, "b": blue}, size=(300, 400),
    )  # fmt: skip
    assert chart.shape == (300, 400, 3)
    # the axes: x from 58 to 384 px, y from 0 (bottom, 300 - 44 - 16 px) to the top tick
    def found(colour, x, y):
        window = chart[y - 2 : y + 3, x - 2 : x + 3].reshape(-1, 3)
        return bool((np.abs(window.astype(int) - colour).sum(axis=1) < 60).any())

    bottom, top = 300 - 44 - 16, 30
    y_max = 0.6  # the first round tick above 1.05 x 0.5
    assert found(red, 384, round(bottom - 0.5 / y_max * (bottom - top)))  # the point (1, 0.5)
    assert found(blue, 200, round(bottom - 0.25 / y_max * (bottom - top)))  # the level across
    assert not found(red, 384, bottom)
    with pytest.raises(ValueError, match="colors"):
        line_chart({"a": [(0.0, 1.0)]}, x_ticks=[(0.0, "0"), (1.0, "1")], x_label="", y_label="", title="", colors={})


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
