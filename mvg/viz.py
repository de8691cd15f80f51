"""Pictures: depth maps and hints in the turbo colormap, relative-error maps, panels with colour
bars, line charts (OpenCV drawing only).

All functions take numpy arrays or torch tensors and return ``[H, W, 3]`` uint8 **RGB** images;
:func:`save_png` converts to OpenCV's BGR and writes atomically. Depth colours use a fixed range
given by the caller (``depth_min``, ``depth_max``) so that maps of one scene are comparable:
near is red, far is blue (turbo reversed), and invalid pixels (``<= 0`` or non-finite) are black.
Errors are relative (``|depth - gt| / gt``, a fraction) in the inferno colormap.

A panel (:func:`depth_panel`, :func:`grid`) is a grid of titled tiles under labelled rows; each
colour-mapped tile carries its colour bar with ticks in the map's unit (:class:`Scale`), and each
row shows the reference image beside its depth map.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mvg.fsutil import atomic_write_bytes
from mvg.hints import _unit_image

#: Height in pixels of the title bar above each panel tile.
TITLE_HEIGHT = 18
#: Height in pixels of a row's label bar in a panel.
ROW_LABEL_HEIGHT = 22
#: Height in pixels of the strip under each tile of a panel that has colour bars.
SCALE_HEIGHT = 30
#: The width a panel's tiles are brought into: smaller images are enlarged by a whole factor
#: (nearest pixel), so that titles and tick labels stay legible; larger ones are reduced.
TILE_WIDTH_RANGE = (240, 640)
#: Saturation of the relative-error colours: 10 % off and more is the brightest colour.
MAX_REL_ERROR = 0.1
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_WHITE = (255, 255, 255)


def _as_numpy(x, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")
    return x


def _as_map(x, name: str) -> np.ndarray:
    arr = _as_numpy(x, name)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected an [H, W] map, got shape {list(arr.shape)}")
    return arr.astype(np.float32, copy=False)


def _check_range(vmin: float, vmax: float, what: str) -> None:
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"{what}: expected finite min < max, got {vmin} and {vmax}")


def _apply_colormap(values01: np.ndarray, valid: np.ndarray, colormap: int) -> np.ndarray:
    """Colour ``values01`` in [0, 1] with an OpenCV colormap; black where not ``valid``."""
    index = np.rint(np.clip(np.nan_to_num(values01), 0.0, 1.0) * 255.0).astype(np.uint8)
    bgr = cv2.applyColorMap(index, colormap)
    rgb = bgr[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def colorize_depth(depth, depth_min: float, depth_max: float) -> np.ndarray:
    """Turbo colours of a depth map over the fixed range ``[depth_min, depth_max]``.

    Args:
        depth: ``[H, W]`` (``[1, H, W]`` accepted); ``<= 0`` / non-finite = invalid (black).
        depth_min, depth_max: the range mapped onto the colormap (near = red, far = blue);
            values outside it saturate.

    Returns:
        ``[H, W, 3]`` uint8 RGB.
    """
    depth = _as_map(depth, "depth")
    _check_range(depth_min, depth_max, "depth_min/depth_max")
    valid = np.isfinite(depth) & (depth > 0)
    t = (depth - depth_min) / (depth_max - depth_min)
    return _apply_colormap(1.0 - t, valid, cv2.COLORMAP_TURBO)


def dilate_hints(hints, radius: int = 2) -> np.ndarray:
    """Grow each hint into a disk of ``radius`` pixels; where disks overlap the nearer hint wins.

    Args:
        hints: ``[H, W]``, ``<= 0`` / non-finite = no hint.
        radius: disk radius in pixels (0 = unchanged).

    Returns:
        ``[H, W]`` float32 hint map, 0 where no disk covers a pixel.
    """
    hints = _as_map(hints, "hints")
    if radius < 0:
        raise ValueError(f"radius: expected >= 0, got {radius}")
    valid = np.isfinite(hints) & (hints > 0)
    if radius == 0:
        return np.where(valid, hints, 0.0).astype(np.float32)
    # Dilation is a max filter: dilate -depth (invalid = -inf) so that the nearest hint wins.
    neg = np.where(valid, -hints, -np.inf).astype(np.float32)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    grown = cv2.dilate(neg, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    return np.where(np.isfinite(grown), -grown, 0.0).astype(np.float32)


def colorize_hints(
    hints,
    depth_min: float,
    depth_max: float,
    *,
    radius: int = 2,
    background=None,
    background_weight: float = 0.35,
) -> np.ndarray:
    """Hints in the depth colours, dilated by ``radius`` so that single pixels are visible.

    Args:
        hints: ``[H, W]`` hint map.
        depth_min, depth_max: colour range (use the same as for the depth maps).
        radius: dilation radius in pixels (the paper's figures enlarge hints too).
        background: optional ``[H, W, 3]`` uint8 RGB image shown dimmed behind the hints.
        background_weight: brightness of the background, in [0, 1].

    Returns:
        ``[H, W, 3]`` uint8 RGB.
    """
    grown = dilate_hints(hints, radius)
    rgb = colorize_depth(grown, depth_min, depth_max)
    if background is not None:
        bg = _as_numpy(background, "background")
        if bg.shape != rgb.shape or bg.dtype != np.uint8:
            raise ValueError(f"background: expected a uint8 RGB image of shape {list(rgb.shape)}, got {bg.dtype} {list(bg.shape)}")
        empty = grown <= 0
        rgb[empty] = np.rint(bg[empty].astype(np.float32) * background_weight).astype(np.uint8)
    return rgb


def colorize_error(pred, gt, max_rel_error: float = MAX_REL_ERROR) -> np.ndarray:
    """Relative depth error ``|pred - gt| / gt`` in the inferno colormap, saturating at ``max_rel_error``.

    Args:
        pred, gt: ``[H, W]`` depth maps.
        max_rel_error: the error (a fraction of the true depth) shown by the brightest colour.

    Returns:
        ``[H, W, 3]`` uint8 RGB; pixels without valid GT are black, a non-finite prediction shows
        as the maximum error.
    """
    pred = _as_map(pred, "pred")
    gt = _as_map(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred/gt: shapes differ: {list(pred.shape)} and {list(gt.shape)}")
    if not (np.isfinite(max_rel_error) and max_rel_error > 0):
        raise ValueError(f"max_rel_error: expected a positive fraction, got {max_rel_error}")
    valid = np.isfinite(gt) & (gt > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.where(np.isfinite(pred) & valid, np.abs(pred - gt) / np.where(valid, gt, 1.0), np.inf)
    return _apply_colormap(np.minimum(err, max_rel_error) / max_rel_error, valid, cv2.COLORMAP_INFERNO)


def to_rgb8(image) -> np.ndarray:
    """An image ``[3, H, W]`` or ``[H, W, 3]`` (float in [0, 1], uint8, or uint16 read as 0-65535:
    :func:`mvg.hints._unit_image`) as ``[H, W, 3]`` uint8."""
    arr = _as_numpy(image, "image")
    if arr.ndim == 3 and arr.shape[0] == 3 and arr.shape[-1] != 3:
        arr = np.transpose(arr, (1, 2, 0))
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"image: expected [3, H, W] or [H, W, 3], got shape {list(arr.shape)}")
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    return np.rint(np.clip(_unit_image(arr, "image"), 0.0, 1.0) * 255.0).astype(np.uint8)


def default_hint_radius(height: int, width: int) -> int:
    """Dilation radius that keeps hints visible but separate: 1 px per 256 px of the short side."""
    return max(1, round(min(height, width) / 256))


# -- colour bars and panels ---------------------------------------------------------------------


@dataclass(frozen=True)
class Scale:
    """The colour bar of a tile: ``kind`` ``"depth"`` (:func:`colorize_depth`'s colours over
    ``[vmin, vmax]``) or ``"error"`` (:func:`colorize_error`'s, ``vmin`` 0 to ``vmax`` =
    ``max_rel_error``)."""

    kind: str
    vmin: float
    vmax: float

    def __post_init__(self) -> None:
        if self.kind not in ("depth", "error"):
            raise ValueError(f"kind: expected 'depth' or 'error', got {self.kind!r}")
        _check_range(self.vmin, self.vmax, "vmin/vmax")


@dataclass(frozen=True)
class Tile:
    """One cell of a :func:`grid`: a titled ``[H, W, 3]`` uint8 RGB image, with its colour bar."""

    title: str
    rgb: np.ndarray
    scale: Scale | None = None


def nice_ticks(vmin: float, vmax: float, count: int = 4) -> list[float]:
    """At most ``count`` (>= 2) round values in ``[vmin, vmax]``, a step of 1, 2, 2.5 or 5 x 10^k apart."""
    _check_range(vmin, vmax, "vmin/vmax")
    if count < 2:
        raise ValueError(f"count: expected >= 2, got {count}")
    exponent = math.floor(math.log10((vmax - vmin) / count))
    for step in (m * 10.0**e for e in (exponent, exponent + 1, exponent + 2) for m in (1, 2, 2.5, 5)):
        first = math.ceil(vmin / step - 1e-9)
        ticks = [k * step for k in range(first, math.floor(vmax / step + 1e-9) + 1)]
        if len(ticks) <= count:
            return [0.0 if abs(t) < step * 1e-9 else t for t in ticks]
    return [vmin, vmax]


def _tick_label(value: float, ticks: Sequence[float]) -> str:
    """``value`` with the decimals its tick spacing needs."""
    step = min((b - a for a, b in zip(ticks, ticks[1:])), default=abs(value) or 1.0)
    decimals = max(0, -math.floor(math.log10(step) + 1e-9) + (1 if round(step / 10.0 ** math.floor(math.log10(step)), 3) == 2.5 else 0))
    text = f"{value:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def _put_text(image: np.ndarray, text: str, origin: tuple[int, int], scale: float, colour, *, max_width: int | None = None) -> int:
    """Draw ``text`` at ``origin`` (left, baseline), shrunk to fit ``max_width``; its width in pixels."""
    while max_width is not None and scale > 0.25 and cv2.getTextSize(text, _FONT, scale, 1)[0][0] > max_width:
        scale -= 0.05
    cv2.putText(image, text, origin, _FONT, scale, colour, 1, cv2.LINE_AA)
    return cv2.getTextSize(text, _FONT, scale, 1)[0][0]


def colorbar(scale: Scale, width: int) -> np.ndarray:
    """The ``[SCALE_HEIGHT, width, 3]`` strip of ``scale``: its colours left (``vmin``) to right
    (``vmax``) over white, with round tick values below (one per 80 px or so)."""
    strip = np.full((SCALE_HEIGHT, width, 3), 255, np.uint8)
    margin = max(0, min(8, (width - 2) // 2))
    length = width - 2 * margin
    t = np.linspace(0.0, 1.0, length, dtype=np.float32)[None]
    if scale.kind == "depth":
        bar = colorize_depth(scale.vmin + t * (scale.vmax - scale.vmin), scale.vmin, scale.vmax)
    else:
        bar = _apply_colormap(t, np.ones_like(t, bool), cv2.COLORMAP_INFERNO)
    strip[3:13, margin : margin + length] = bar
    ticks = nice_ticks(scale.vmin, scale.vmax, max(2, min(8, width // 80)))
    for value in ticks:
        x = margin + int(round((value - scale.vmin) / (scale.vmax - scale.vmin) * (length - 1)))
        strip[13:17, x] = 0
        label = _tick_label(value, ticks)
        text_width = cv2.getTextSize(label, _FONT, 0.35, 1)[0][0]
        left = min(max(x - text_width // 2, 1), width - text_width - 1)
        _put_text(strip, label, (left, SCALE_HEIGHT - 3), 0.35, (0, 0, 0))
    return strip


def _titled(tile: np.ndarray, title: str) -> np.ndarray:
    """``tile`` under a black bar with ``title`` in white, shrunk to fit the tile's width."""
    bar = np.zeros((TITLE_HEIGHT, tile.shape[1], 3), dtype=np.uint8)
    _put_text(bar, title, (3, TITLE_HEIGHT - 5), 0.45, _WHITE, max_width=tile.shape[1] - 6)
    return np.concatenate([bar, tile], axis=0)


def _row_label(text: str, width: int) -> np.ndarray:
    bar = np.full((ROW_LABEL_HEIGHT, width, 3), 60, dtype=np.uint8)
    _put_text(bar, text, (5, ROW_LABEL_HEIGHT - 6), 0.55, _WHITE, max_width=width - 10)
    return bar


def grid(rows: Sequence[Sequence[Tile | tuple[str, np.ndarray] | None]], *, row_labels: Sequence[str] | None = None) -> np.ndarray:
    """Tile titled RGB images of one size into a grid, each row under its label.

    Args:
        rows: rows of :class:`Tile` (or ``(title, [H, W, 3] uint8)``); None, and the cells a
            shorter row leaves, are white.
        row_labels: one label per row, drawn in a bar across the row (None: no bars).

    Returns:
        ``[R (row label + TITLE_HEIGHT + H [+ SCALE_HEIGHT]), C W, 3]`` uint8 with ``C`` the longest
        row; the strip of colour bars (``SCALE_HEIGHT``) is there when any tile has a scale, white
        under the others.
    """
    cells = [[c if c is None or isinstance(c, Tile) else Tile(*c) for c in row] for row in rows]
    tiles = [c for row in cells for c in row if c is not None]
    if not tiles:
        raise ValueError("rows: expected at least one image")
    if row_labels is not None and len(row_labels) != len(cells):
        raise ValueError(f"row_labels: expected one per row ({len(cells)}), got {len(row_labels)}")
    shape = tiles[0].rgb.shape
    for tile in tiles:
        if tile.rgb.shape != shape or tile.rgb.dtype != np.uint8:
            raise ValueError(f"tile {tile.title!r}: expected uint8 {list(shape)}, got {tile.rgb.dtype} {list(tile.rgb.shape)}")
    scaled = any(t.scale is not None for t in tiles)
    columns = max(len(row) for row in cells)
    cell_height = TITLE_HEIGHT + shape[0] + (SCALE_HEIGHT if scaled else 0)
    out_rows = []
    for k, row in enumerate(cells):
        drawn = []
        for cell in list(row) + [None] * (columns - len(row)):
            if cell is None:
                drawn.append(np.full((cell_height, shape[1], 3), 255, np.uint8))
                continue
            parts = [_titled(cell.rgb, cell.title)]
            if scaled:
                strip = colorbar(cell.scale, shape[1]) if cell.scale is not None else np.full((SCALE_HEIGHT, shape[1], 3), 255, np.uint8)
                parts.append(strip)
            drawn.append(np.concatenate(parts, axis=0))
        line = np.concatenate(drawn, axis=1)
        if row_labels is not None:
            line = np.concatenate([_row_label(row_labels[k], line.shape[1]), line], axis=0)
        out_rows.append(line)
    return np.concatenate(out_rows, axis=0)


def tile_size(height: int, width: int) -> tuple[int, int]:
    """The size a panel draws an ``height x width`` image at (:data:`TILE_WIDTH_RANGE`)."""
    low, high = TILE_WIDTH_RANGE
    if width < low:
        factor = math.ceil(low / width)
        return height * factor, width * factor
    if width > high:
        return max(1, round(height * high / width)), high
    return height, width


def resized(rgb: np.ndarray, size: tuple[int, int], *, smooth: bool = False) -> np.ndarray:
    """``rgb`` at ``size`` (height, width): nearest pixel (maps keep their exact colours), or area
    averaging with ``smooth`` when reducing a photograph."""
    if rgb.shape[:2] == tuple(size):
        return rgb
    reduce = size[0] < rgb.shape[0]
    method = cv2.INTER_AREA if smooth and reduce else cv2.INTER_NEAREST
    return cv2.resize(rgb, (size[1], size[0]), interpolation=method)


def depth_panel(
    image,
    depths: Mapping[str, object],
    *,
    depth_min: float,
    depth_max: float,
    gt=None,
    hints=None,
    unit: str = "scene units",
    max_rel_error: float = MAX_REL_ERROR,
    hint_radius: int | None = None,
) -> np.ndarray:
    """The picture of one reference view: a labelled row per depth map, the reference image beside each.

    With ``gt``: a first row "ground truth" (image, GT depth, the hints over the dimmed image, or
    the dimmed image alone when there are none), then one row per entry of ``depths`` (image,
    depth, relative error against ``gt``). Without: a first row of the image and the hints (when
    ``hints`` is given), then rows of image and depth. Every depth-coloured tile has a colour bar
    in ``unit``, every error tile one in relative error; tiles are brought to
    :data:`TILE_WIDTH_RANGE` widths.

    Args:
        image: ``[3, H, W]`` float or ``[H, W, 3]`` uint8, the reference image.
        depths: row label (e.g. the checkpoint) -> ``[H, W]`` depth map.
        depth_min, depth_max: the common colour range of depth, GT and hints.
        gt: ``[H, W]`` ground truth (``<= 0`` = none), or None.
        hints: ``[H, W]`` hint map, or None (no hints row without ``gt``).
        unit: the depth unit, for titles ("m", "mm", "scene units").
        max_rel_error: saturation of the error maps (a fraction of the true depth).
        hint_radius: dilation of the hints, in pixels of the input (default :func:`default_hint_radius`).
    """
    rgb = to_rgb8(image)
    height, width = rgb.shape[:2]
    if not depths:
        raise ValueError("depths: expected at least one depth map")
    size = tile_size(height, width)
    photo = resized(rgb, size, smooth=True)
    depth_scale = Scale("depth", depth_min, depth_max)
    error_scale = Scale("error", 0.0, max_rel_error)
    radius = default_hint_radius(height, width) if hint_radius is None else hint_radius

    def coloured(values) -> np.ndarray:
        return resized(colorize_depth(values, depth_min, depth_max), size)

    def hint_tile() -> Tile:
        shown = np.zeros((height, width), np.float32) if hints is None else _as_map(hints, "hints")
        count = int((np.isfinite(shown) & (shown > 0)).sum())
        tile = resized(colorize_hints(shown, depth_min, depth_max, radius=radius, background=rgb), size)
        return Tile(f"hints ({unit}), {count} px" if count else "no hints", tile, depth_scale if count else None)

    reference = Tile("reference image", photo)
    rows: list[list[Tile]] = []
    labels: list[str] = []
    if gt is not None:
        rows.append([reference, Tile(f"ground truth ({unit})", coloured(gt), depth_scale), hint_tile()])
        labels.append("ground truth and hints" if hints is not None else "ground truth")
    elif hints is not None:
        rows.append([reference, hint_tile()])
        labels.append("hints")
    for label, depth in depths.items():
        row = [reference, Tile(f"depth ({unit})", coloured(depth), depth_scale)]
        if gt is not None:
            row.append(Tile("relative error |depth - gt| / gt", resized(colorize_error(depth, gt, max_rel_error), size), error_scale))
        rows.append(row)
        labels.append(label)
    return grid(rows, row_labels=labels)


def line_chart(
    series: Mapping[str, Sequence[tuple[float, float]]],
    *,
    x_ticks: Sequence[tuple[float, str]],
    x_label: str,
    y_label: str,
    title: str,
    colors: Mapping[str, tuple[int, int, int]],
    levels: Mapping[str, float] | None = None,
    size: tuple[int, int] = (420, 480),
) -> np.ndarray:
    """A line chart of ``series`` (name -> ``(x, y)`` points), with horizontal ``levels`` (name ->
    y, drawn across the chart) and the legend below the axes.

    Args:
        series, levels: what to draw; every name needs a colour (RGB) in ``colors``.
        x_ticks: ``(x, label)`` positions on the x axis (its range spans them).
        x_label, y_label, title: the texts; the y axis runs from 0 to the first round tick at or
            above 1.05 times the largest value.
        size: ``(height, width)`` of the picture.

    Returns:
        ``[height, width, 3]`` uint8 RGB.
    """
    levels = dict(levels or {})
    names = list(series) + [n for n in levels if n not in series]
    missing = [n for n in names if n not in colors]
    if missing:
        raise ValueError(f"colors: no colour for {missing}")
    if len(x_ticks) < 2:
        raise ValueError("x_ticks: expected at least two ticks (they set the x range)")
    height, width = size
    image = np.full((height, width, 3), 255, np.uint8)
    legend_rows = math.ceil(len(names) / 3)
    left, right, top, bottom = 58, 16, 30, 44 + 16 * legend_rows
    x0, x1 = min(x for x, _ in x_ticks), max(x for x, _ in x_ticks)
    values = [y for points in series.values() for _, y in points] + list(levels.values())
    highest = max(values + [1e-3]) * 1.05
    y_ticks = nice_ticks(0.0, highest, 6)
    step = y_ticks[1] - y_ticks[0] if len(y_ticks) > 1 else highest
    y_ticks = [k * step for k in range(math.ceil(highest / step - 1e-9) + 1)]
    y_max = y_ticks[-1]

    def point(x: float, y: float) -> tuple[int, int]:
        px = left + (x - x0) / (x1 - x0) * (width - left - right)
        py = height - bottom - y / y_max * (height - top - bottom)
        return int(round(px)), int(round(py))

    black, grey = (0, 0, 0), (200, 200, 200)
    cv2.rectangle(image, point(x0, 0), point(x1, y_max), grey, 1)
    for tick in y_ticks:
        y = point(x0, tick)[1]
        cv2.line(image, (left - 4, y), (left, y), black, 1)
        _put_text(image, _tick_label(tick, y_ticks), (left - 40, y + 4), 0.38, black)
    for x, label in x_ticks:
        px = point(x, 0)[0]
        cv2.line(image, (px, height - bottom), (px, height - bottom + 4), black, 1)
        text_width = cv2.getTextSize(label, _FONT, 0.38, 1)[0][0]
        _put_text(image, label, (px - text_width // 2, height - bottom + 17), 0.38, black)
    axis_label_width = cv2.getTextSize(x_label, _FONT, 0.42, 1)[0][0]
    _put_text(image, x_label, (left + (width - left - right - axis_label_width) // 2, height - bottom + 34), 0.42, black)
    _put_text(image, title, (left, 14), 0.48, black, max_width=width - left - 4)
    _put_text(image, y_label, (left, 27), 0.38, black, max_width=width - left - 4)
    for name, level in levels.items():
        cv2.line(image, point(x0, level), point(x1, level), colors[name][::-1], 2, cv2.LINE_AA)
    for name, points in series.items():
        drawn = [point(x, y) for x, y in points]
        for a, b in zip(drawn, drawn[1:]):
            cv2.line(image, a, b, colors[name][::-1], 2, cv2.LINE_AA)
        for p in drawn:
            cv2.circle(image, p, 3, colors[name][::-1], -1, cv2.LINE_AA)
    column = (width - left - right) // 3
    for k, name in enumerate(names):
        x = left + (k % 3) * column
        y = height - bottom + 52 + 16 * (k // 3)
        cv2.line(image, (x, y - 4), (x + 18, y - 4), colors[name][::-1], 2)
        _put_text(image, name, (x + 23, y), 0.38, black, max_width=column - 26)
    return image[:, :, ::-1].copy()  # drawn as BGR: RGB out


def save_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an ``[H, W, 3]`` uint8 RGB (or ``[H, W]`` gray) image as PNG, atomically."""
    arr = _as_numpy(rgb, "rgb")
    if arr.dtype != np.uint8 or not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[-1] == 3)):
        raise ValueError(f"rgb: expected uint8 [H, W, 3] or [H, W], got {arr.dtype} {list(arr.shape)}")
    bgr = arr[..., ::-1] if arr.ndim == 3 else arr
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(bgr))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, encoded.tobytes())


__all__ = [
    "MAX_REL_ERROR",
    "Scale",
    "Tile",
    "colorbar",
    "colorize_depth",
    "colorize_error",
    "colorize_hints",
    "default_hint_radius",
    "depth_panel",
    "dilate_hints",
    "grid",
    "line_chart",
    "nice_ticks",
    "resized",
    "save_png",
    "tile_size",
    "to_rgb8",
]
