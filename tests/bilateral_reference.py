"""An independent numpy + scipy implementation of the bilateral hint fill, to test and time the
Rust core's (:func:`mvg.hints.bilateral_fill`) against.

Vectorised over chunks of pixels: neighbours from a scipy cKDTree (``k + ties`` of them, then
ordered by squared distance and row-major hint index, the core's tie rule), weights and the
weighted least-squares plane as in the module docs of ``rust/mvg-core/src/fill.rs``, solved by
``numpy.linalg.solve``. This was the project's implementation before the core had one
(session 9); ``bench/bilateral.py`` times it as the baseline.
"""

from __future__ import annotations

import numpy as np

#: Extra neighbours asked of the tree so that ties at the k-th distance are all seen.
TIES = 24


def box_mean(image: np.ndarray, window: int) -> np.ndarray:
    """``[C,H,W]`` means over the ``window`` box around each pixel, clipped to the image (f64)."""
    image = np.asarray(image, np.float64)
    r = window // 2
    total = np.pad(image, ((0, 0), (1, 0), (1, 0))).cumsum(1).cumsum(2)
    count = np.pad(np.ones(image.shape[1:]), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    height, width = image.shape[1:]
    top, bottom = np.clip(np.arange(height) - r, 0, height), np.clip(np.arange(height) + r + 1, 0, height)
    left, right = np.clip(np.arange(width) - r, 0, width), np.clip(np.arange(width) + r + 1, 0, width)

    def box(s: np.ndarray) -> np.ndarray:
        rows = s[..., bottom, :] - s[..., top, :]
        return rows[..., right] - rows[..., left]

    return box(total) / box(count)


def fill_reference(
    hints: np.ndarray, image: np.ndarray, *, guide: np.ndarray | None = None, neighbors: int = 12,
    spatial: float = 0.4, color: float = 0.15, ridge: float = 0.01, color_window: int = 1,
    guide_sigma: float = 0.07, chunk: int = 1 << 15, ties: int = TIES,
) -> np.ndarray:  # fmt: skip
    """``[H,W]`` fill of ``[H,W]`` ``hints`` with the ``[3,H,W]`` ``image`` (and ``[H,W]`` ``guide``);
    ``ties=0`` asks the tree for ``neighbors`` hints only (its own order at ties: the session-9 code)."""
    from scipy.spatial import cKDTree

    height, width = hints.shape
    valid = np.isfinite(hints) & (hints > 0)
    v, u = np.nonzero(valid)
    if len(v) == 0:
        return np.zeros(hints.shape, np.float32)
    values = hints[v, u].astype(np.float64)
    spacing = np.sqrt(height * width / len(v))
    smooth = box_mean(image, color_window) if color_window > 1 else np.asarray(image, np.float64)
    colours = np.moveaxis(smooth, 0, -1).reshape(-1, 3)
    hint_colours = colours[v * width + u]
    if guide is not None:
        flat = guide.astype(np.float64).reshape(-1)
        guide_ok = np.isfinite(flat) & (flat > 0)
        log_guide = np.log(np.where(guide_ok, flat, 1.0))
        hint_log_guide, hint_guide_ok = log_guide[v * width + u], guide_ok[v * width + u]
    k = min(neighbors, len(v))
    asked = min(k + ties, len(v))
    tree = cKDTree(np.stack([v, u], 1))
    out = np.empty(height * width, np.float64)
    for start in range(0, height * width, chunk):
        pixels = np.arange(start, min(start + chunk, height * width))
        pv, pu = pixels // width, pixels % width
        _, idx = tree.query(np.stack([pv, pu], 1), asked)
        idx = idx.reshape(len(pixels), asked)
        d2 = (v[idx] - pv[:, None]) ** 2 + (u[idx] - pu[:, None]) ** 2
        order = np.lexsort((idx, d2), axis=-1)[:, :k]  # by squared distance, then hint index
        idx, d2 = np.take_along_axis(idx, order, 1), np.take_along_axis(d2, order, 1)
        colour_gap = ((hint_colours[idx] - colours[pixels][:, None]) ** 2).sum(-1)
        exponent = -0.5 * d2 / (spatial * spacing) ** 2 - 0.5 * colour_gap / color**2
        if guide is not None:
            both = hint_guide_ok[idx] & guide_ok[pixels][:, None]
            exponent -= 0.5 * (np.where(both, hint_log_guide[idx] - log_guide[pixels][:, None], 0.0) / guide_sigma) ** 2
        weight = np.exp(exponent) + 1e-12
        weight /= weight.sum(1, keepdims=True)
        design = np.stack([np.ones_like(weight), (u[idx] - pu[:, None]) / spacing, (v[idx] - pv[:, None]) / spacing], -1)
        system = np.einsum("nk,nki,nkj->nij", weight, design, design)
        system[:, 1, 1] += ridge
        system[:, 2, 2] += ridge
        rhs = np.einsum("nk,nki,nk->ni", weight, design, values[idx])
        out[pixels] = np.linalg.solve(system, rhs[..., None])[:, 0, 0]
    dense = np.clip(out.reshape(height, width), values.min(), values.max())
    return np.where(valid, hints, dense).astype(np.float32)
