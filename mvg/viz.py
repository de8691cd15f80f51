"""Pictures: depth maps and hints in the turbo colormap, error maps, side-by-side panels.

All functions take numpy arrays or torch tensors and return ``[H, W, 3]`` uint8 **RGB** images;
:func:`save_png` converts to OpenCV's BGR and writes atomically. Depth colours use a fixed range
given by the caller (``depth_min``, ``depth_max``) so that maps of one scene are comparable:
near is red, far is blue (turbo reversed), and invalid pixels (``<= 0`` or non-finite) are black.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mvg.fsutil import atomic_write_bytes
from mvg.hints import _unit_image

#: Height in pixels of the title bar above each panel tile.
TITLE_HEIGHT = 18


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


def colorize_error(pred, gt, max_error: float) -> np.ndarray:
    """Absolute depth error ``|pred - gt|`` in the inferno colormap, saturating at ``max_error``.

    Pixels without valid GT are black; a non-finite prediction counts as the maximum error.
    """
    pred = _as_map(pred, "pred")
    gt = _as_map(gt, "gt")
    if pred.shape != gt.shape:
        raise ValueError(f"pred/gt: shapes differ: {list(pred.shape)} and {list(gt.shape)}")
    if not (np.isfinite(max_error) and max_error > 0):
        raise ValueError(f"max_error: expected a positive number, got {max_error}")
    valid = np.isfinite(gt) & (gt > 0)
    err = np.where(np.isfinite(pred), np.abs(pred - gt), np.inf)
    return _apply_colormap(np.minimum(err, max_error) / max_error, valid, cv2.COLORMAP_INFERNO)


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


def _titled(tile: np.ndarray, title: str) -> np.ndarray:
    """``tile`` under a black bar with ``title`` in white, shrunk to fit the tile's width."""
    bar = np.zeros((TITLE_HEIGHT, tile.shape[1], 3), dtype=np.uint8)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.45
    while scale > 0.2 and cv2.getTextSize(title, font, scale, 1)[0][0] > tile.shape[1] - 6:
        scale -= 0.05
    cv2.putText(bar, title, (3, TITLE_HEIGHT - 5), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([bar, tile], axis=0)


def default_hint_radius(height: int, width: int) -> int:
    """Dilation radius that keeps hints visible but separate: 1 px per 256 px of the short side."""
    return max(1, round(min(height, width) / 256))


def grid(rows: Sequence[Sequence[tuple[str, np.ndarray] | None]]) -> np.ndarray:
    """Tile titled RGB images of one size into a grid (None = an empty black cell).

    Args:
        rows: rows of ``(title, [H, W, 3] uint8)`` or None.

    Returns:
        ``[R (TITLE_HEIGHT + H), C W, 3]`` uint8 with ``C`` the longest row.
    """
    tiles = [cell for row in rows for cell in row if cell is not None]
    if not tiles:
        raise ValueError("rows: expected at least one image")
    shape = tiles[0][1].shape
    for title, tile in tiles:
        if tile.shape != shape or tile.dtype != np.uint8:
            raise ValueError(f"tile {title!r}: expected uint8 {list(shape)}, got {tile.dtype} {list(tile.shape)}")
    columns = max(len(row) for row in rows)
    blank = np.zeros(shape, dtype=np.uint8)
    out_rows = []
    for row in rows:
        cells = list(row) + [None] * (columns - len(row))
        out_rows.append(np.concatenate([_titled(c[1], c[0]) if c else _titled(blank, "") for c in cells], axis=1))
    return np.concatenate(out_rows, axis=0)


def comparison_panel(
    image,
    hints,
    unguided,
    guided,
    *,
    depth_min: float,
    depth_max: float,
    gt=None,
    max_error: float | None = None,
    hint_radius: int | None = None,
) -> np.ndarray:
    """The side-by-side picture of one reference view.

    Row 1: image, hints (dilated, over the dimmed image), ground truth (if given).
    Row 2: unguided depth, guided depth. Row 3 (with ``gt``): their error maps.

    Args:
        image: ``[3, H, W]`` float or ``[H, W, 3]`` uint8.
        hints, unguided, guided, gt: ``[H, W]`` maps.
        depth_min, depth_max: the common colour range.
        max_error: saturation of the error maps (default 5 % of the depth range).
        hint_radius: dilation of the hints (default :func:`default_hint_radius`).
    """
    rgb = to_rgb8(image)
    if hint_radius is None:
        hint_radius = default_hint_radius(*rgb.shape[:2])
    rows: list[list[tuple[str, np.ndarray] | None]] = [
        [("image", rgb), ("hints", colorize_hints(hints, depth_min, depth_max, radius=hint_radius, background=rgb))],
        [("unguided", colorize_depth(unguided, depth_min, depth_max)), ("guided", colorize_depth(guided, depth_min, depth_max))],
    ]
    if gt is not None:
        rows[0].append(("ground truth", colorize_depth(gt, depth_min, depth_max)))
        err_max = 0.05 * (depth_max - depth_min) if max_error is None else max_error
        rows.append(
            [
                (f"unguided error (0-{err_max:.3g})", colorize_error(unguided, gt, err_max)),
                (f"guided error (0-{err_max:.3g})", colorize_error(guided, gt, err_max)),
            ]
        )
    return grid(rows)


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
    "colorize_depth",
    "colorize_error",
    "colorize_hints",
    "comparison_panel",
    "default_hint_radius",
    "dilate_hints",
    "grid",
    "save_png",
    "to_rgb8",
]
