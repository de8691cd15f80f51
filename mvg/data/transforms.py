"""Resizing and cropping views to a network's input size, the stage pyramid, colour jitter.

A view is mapped from its native pixel grid to the output grid by one similarity
``u_out = scale * u_in - left``, ``v_out = scale * v_in - top`` (pixel centres at integer
coordinates). The intrinsics follow with :func:`mvg.geometry.scale_intrinsics` (first two rows
times ``scale``) and :func:`mvg.geometry.crop_intrinsics` (principal point minus the crop), and the
pixels are resampled with exactly this map, so image, depth, hints and intrinsics stay consistent.
Depth is resampled with nearest neighbours (an invalid pixel never blends into a valid one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from mvg.geometry import crop_intrinsics, scale_intrinsics

STAGE_FACTORS = (1, 2, 4, 8)


@dataclass(frozen=True)
class ViewTransform:
    """``u_out = scale * u_in - left``, ``v_out = scale * v_in - top``, output ``height x width``."""

    scale: float
    top: int
    left: int
    height: int
    width: int

    def intrinsics(self, intrinsics: np.ndarray) -> np.ndarray:
        """Intrinsics ``[..,3,3]`` of the output grid."""
        return crop_intrinsics(scale_intrinsics(intrinsics, self.scale), self.top, self.left)

    def points(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``[N,2]`` (column, row) in the output grid."""
        return uv * self.scale - np.array([self.left, self.top], dtype=uv.dtype)


def fit_transform(native_height: int, native_width: int, height: int | None, width: int | None, stride: int) -> ViewTransform:
    """The transform to ``height x width`` (a multiple of ``stride``): scale so the image covers the
    target, then crop the centre. With no target size, the native image is centre-cropped to the
    largest multiple of ``stride`` (no scaling)."""
    if (height is None) != (width is None):
        raise ValueError(f"height, width: give both or neither, got height={height}, width={width}")
    if height is None or width is None:
        height, width = (native_height // stride) * stride, (native_width // stride) * stride
        if height == 0 or width == 0:
            raise ValueError(f"stride: the image ({native_height}x{native_width}) is smaller than stride {stride}")
        return ViewTransform(1.0, (native_height - height) // 2, (native_width - width) // 2, height, width)
    for name, value in (("height", height), ("width", width)):
        if value <= 0 or value % stride:
            raise ValueError(f"{name}: expected a positive multiple of stride {stride}, got {value}")
    scale = max(height / native_height, width / native_width)
    if abs(scale - 1.0) < 1e-12:
        scale = 1.0
    top = int(math.floor((native_height * scale - height) / 2 + 1e-9))
    left = int(math.floor((native_width * scale - width) / 2 + 1e-9))
    return ViewTransform(scale, max(top, 0), max(left, 0), height, width)


def resample_image(image: np.ndarray, transform: ViewTransform) -> np.ndarray:
    """Resample ``image`` ``[h,w,C]`` (bilinear, anti-aliased when shrinking) onto the output grid."""
    t = transform
    if t.scale == 1.0:
        return np.ascontiguousarray(image[t.top : t.top + t.height, t.left : t.left + t.width])
    source = image
    if t.scale < 1.0:
        sigma = (1.0 / t.scale - 1.0) / 2.0
        source = cv2.GaussianBlur(image, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
    inverse = np.array([[1.0 / t.scale, 0.0, t.left / t.scale], [0.0, 1.0 / t.scale, t.top / t.scale]])
    out = cv2.warpAffine(source, inverse, (t.width, t.height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(t.height, t.width, *image.shape[2:])


def resample_depth(depth: np.ndarray, transform: ViewTransform) -> np.ndarray:
    """Nearest-neighbour resampling of ``depth`` ``[h,w]``: output pixel ``(u,v)`` takes input
    pixel ``round((u + left) / scale), round((v + top) / scale)``; invalid depth becomes 0."""
    t = transform
    rows = np.rint((np.arange(t.height) + t.top) / t.scale).astype(np.int64)
    cols = np.rint((np.arange(t.width) + t.left) / t.scale).astype(np.int64)
    np.clip(rows, 0, depth.shape[0] - 1, out=rows)
    np.clip(cols, 0, depth.shape[1] - 1, out=cols)
    out = depth[rows[:, None], cols[None, :]].astype(np.float32)
    out[~(np.isfinite(out) & (out > 0))] = 0.0
    return out


def rasterize_points(uv: np.ndarray, depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Depth map ``[height,width]`` of sparse points: each point goes to its nearest pixel
    (``round(u), round(v)``); where several land on one pixel the nearest depth is kept; 0 elsewhere."""
    out = np.zeros((height, width), np.float32)
    if uv.shape[0] == 0:
        return out
    # NaN, inf and far-off positions are dropped before the cast, which they would overflow.
    castable = (np.abs(uv) < 2.0**31).all(axis=1)
    cols = np.rint(np.where(castable, uv[:, 0], -1.0)).astype(np.int64)
    rows = np.rint(np.where(castable, uv[:, 1], -1.0)).astype(np.int64)
    keep = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width) & np.isfinite(depth) & (depth > 0)
    flat = rows[keep] * width + cols[keep]
    values = depth[keep].astype(np.float32)
    order = np.lexsort((values, flat))  # by pixel, then depth: the first of each pixel is the nearest
    flat, values = flat[order], values[order]
    first = np.ones(flat.shape[0], bool)
    first[1:] = flat[1:] != flat[:-1]
    out.reshape(-1)[flat[first]] = values[first]
    return out


def stage_pyramid(intrinsics: np.ndarray, depth: np.ndarray, factors: tuple[int, ...] = STAGE_FACTORS) -> dict[str, dict[str, np.ndarray]]:
    """Per-stage intrinsics ``[V,3,3]`` (scaled by ``1/s``), depth ``[H/s,W/s]`` (the lattice
    ``depth[::s, ::s]``, i.e. nearest) and mask, keyed ``"1"``, ``"2"``, ``"4"``, ``"8"``."""
    height, width = depth.shape
    stages = {}
    for s in factors:
        if height % s or width % s:
            raise ValueError(f"depth: size {height}x{width} is not divisible by stage factor {s}")
        stage_depth = np.ascontiguousarray(depth[::s, ::s])
        stages[str(s)] = {
            "intrinsics": scale_intrinsics(intrinsics, 1.0 / s).astype(np.float32),
            "depth": stage_depth,
            "mask": stage_depth > 0,
        }
    return stages


def color_jitter(images: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Per-view random brightness, contrast and saturation factors in ``[1 - strength, 1 + strength]``.

    Args:
        images: ``[V,H,W,3]`` float32 in [0,1]; not modified.

    Returns:
        ``[V,H,W,3]`` float32 in [0,1]. Geometry is untouched.
    """
    if strength <= 0:
        return images
    out = np.empty_like(images)
    luma = np.array([0.299, 0.587, 0.114], np.float32)
    for v in range(images.shape[0]):
        brightness, contrast, saturation = (1.0 + rng.uniform(-strength, strength, 3)).astype(np.float32)
        img = images[v] * brightness
        img = (img - img.mean()) * contrast + img.mean()
        grey = (img @ luma)[:, :, None]
        out[v] = np.clip((img - grey) * saturation + grey, 0.0, 1.0)
    return out


__all__ = [
    "STAGE_FACTORS",
    "ViewTransform",
    "color_jitter",
    "fit_transform",
    "rasterize_points",
    "resample_depth",
    "resample_image",
    "stage_pyramid",
]
