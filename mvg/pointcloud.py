"""Point-cloud accuracy and completeness (the DTU protocol the paper reports).

* **Accuracy**: for every predicted point, the distance to the nearest reference point; averaged
  over the predicted points that are inside the observation mask / bounding box.
* **Completeness**: for every reference point, the distance to the nearest predicted point;
  averaged over the reference points inside the bounding box (and ``ref_valid``).
* **Overall**: their mean.

As in DTU's evaluation, distances are computed up to ``max_distance`` (nearer neighbours beyond
it are not searched: such a distance is set to ``max_distance``) and, when ``outlier_distance``
is given, only distances below it enter the means (DTU: 60 mm cap, 20 mm outlier threshold).
The KD-trees are built on the full clouds; the masks only select which points are averaged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name}: expected [N, 3] points, got shape {list(points.shape)}")
    if not np.issubdtype(points.dtype, np.floating):
        points = points.astype(np.float64)
    if not np.isfinite(points).all():
        raise ValueError(f"{name}: contains non-finite coordinates")
    return points


@dataclass(frozen=True)
class VoxelMask:
    """A boolean occupancy grid (DTU's ``ObsMask``).

    Attributes:
        occupancy: ``[X, Y, Z]`` bool; voxel ``(i, j, k)`` is centred at
            ``origin + voxel_size * (i, j, k)``.
        origin: ``[3]`` world coordinates of the centre of voxel ``(0, 0, 0)``.
        voxel_size: edge length, in world units.
    """

    occupancy: np.ndarray
    origin: np.ndarray
    voxel_size: float

    def __post_init__(self) -> None:
        occupancy = np.asarray(self.occupancy, dtype=bool)
        if occupancy.ndim != 3:
            raise ValueError(f"occupancy: expected an [X, Y, Z] grid, got shape {list(occupancy.shape)}")
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,):
            raise ValueError(f"origin: expected 3 coordinates, got shape {list(np.shape(self.origin))}")
        if not (self.voxel_size > 0):
            raise ValueError(f"voxel_size: expected > 0, got {self.voxel_size}")
        object.__setattr__(self, "occupancy", occupancy)
        object.__setattr__(self, "origin", origin)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``[N]`` bool: the point's nearest voxel centre is an occupied voxel of the grid."""
        points = _check_points(points, "points")
        index = np.rint((points - self.origin) / self.voxel_size).astype(np.int64)
        shape = np.array(self.occupancy.shape)
        inside = np.all((index >= 0) & (index < shape), axis=1)
        out = np.zeros(len(points), dtype=bool)
        i = index[inside]
        out[inside] = self.occupancy[i[:, 0], i[:, 1], i[:, 2]]
        return out


def in_bbox(points: np.ndarray, bbox_min: np.ndarray, bbox_max: np.ndarray) -> np.ndarray:
    """``[N]`` bool: ``bbox_min <= p <= bbox_max`` on every axis."""
    points = _check_points(points, "points")
    lo = np.asarray(bbox_min, dtype=np.float64).reshape(3)
    hi = np.asarray(bbox_max, dtype=np.float64).reshape(3)
    if np.any(lo > hi):
        raise ValueError(f"bbox: expected bbox_min <= bbox_max, got {lo.tolist()} and {hi.tolist()}")
    return np.all((points >= lo) & (points <= hi), axis=1)


def nearest_distances(
    query: np.ndarray, reference: np.ndarray, *, max_distance: float | None = None, workers: int = -1
) -> np.ndarray:
    """Distance from each query point to its nearest reference point.

    Args:
        query: ``[N, 3]``.
        reference: ``[M, 3]``.
        max_distance: neighbours farther than this are not searched; such distances (and all
            distances when ``reference`` is empty) are ``max_distance``, or inf without a cap.
        workers: threads of the search (-1: every CPU); the distances do not depend on it.

    Returns:
        ``[N]`` float64.
    """
    query = _check_points(query, "query")
    reference = _check_points(reference, "reference")
    cap = math.inf if max_distance is None else float(max_distance)
    if not (cap > 0):
        raise ValueError(f"max_distance: expected > 0 or None, got {max_distance}")
    if len(query) == 0:
        return np.zeros(0, dtype=np.float64)
    if len(reference) == 0:
        return np.full(len(query), cap, dtype=np.float64)
    tree = cKDTree(reference)
    if isinstance(workers, bool) or not isinstance(workers, int) or not (workers >= 1 or workers == -1):
        raise ValueError(f"workers: expected a thread count >= 1 or -1 (every CPU), got {workers!r}")
    dist, _ = tree.query(query, k=1, distance_upper_bound=cap, workers=workers)
    return np.minimum(np.asarray(dist, dtype=np.float64), cap)


@dataclass(frozen=True)
class CloudMetrics:
    """Accuracy, completeness and overall (in world units), plus inlier fractions.

    ``precision`` / ``recall`` / ``fscore`` are the fractions of predicted / reference points
    nearer than ``threshold`` (NaN when no threshold was given); an empty prediction has NaN
    accuracy and precision but recall and F-score 0.
    """

    accuracy: float
    completeness: float
    overall: float
    precision: float
    recall: float
    fscore: float
    num_pred: int
    num_ref: int

    def to_dict(self) -> dict[str, float]:
        return dict(self.__dict__)


def _masked_mean(dist: np.ndarray, outlier_distance: float | None) -> float:
    if outlier_distance is not None:
        dist = dist[dist < outlier_distance]
    return float(dist.mean()) if len(dist) else math.nan


def accuracy_completeness(
    pred: np.ndarray,
    ref: np.ndarray,
    *,
    max_distance: float | None = None,
    outlier_distance: float | None = None,
    threshold: float | None = None,
    bbox: tuple[np.ndarray, np.ndarray] | None = None,
    observation_mask: VoxelMask | None = None,
    ref_valid: np.ndarray | None = None,
) -> CloudMetrics:
    """Accuracy / completeness / overall between a predicted and a reference cloud.

    Args:
        pred: ``[N, 3]`` predicted points.
        ref: ``[M, 3]`` reference (ground-truth) points.
        max_distance: search cap (see :func:`nearest_distances`).
        outlier_distance: only distances below it are averaged (DTU: 20 mm).
        threshold: distance for precision / recall / F-score.
        bbox: ``(min [3], max [3])``: only points inside count (both clouds).
        observation_mask: only predicted points inside it count for accuracy.
        ref_valid: ``[M]`` bool: only these reference points count for completeness.

    Returns:
        :class:`CloudMetrics`; a mean over no point is NaN.
    """
    pred = _check_points(pred, "pred")
    ref = _check_points(ref, "ref")
    for name, value in (("outlier_distance", outlier_distance), ("threshold", threshold)):
        if value is not None and not (value > 0):
            raise ValueError(f"{name}: expected > 0 or None, got {value}")
    pred_sel = np.ones(len(pred), dtype=bool)
    ref_sel = np.ones(len(ref), dtype=bool)
    if bbox is not None:
        pred_sel &= in_bbox(pred, *bbox)
        ref_sel &= in_bbox(ref, *bbox)
    if observation_mask is not None:
        pred_sel &= observation_mask.contains(pred)
    if ref_valid is not None:
        ref_valid = np.asarray(ref_valid, dtype=bool)
        if ref_valid.shape != (len(ref),):
            raise ValueError(f"ref_valid: expected [{len(ref)}] bool, got shape {list(ref_valid.shape)}")
        ref_sel &= ref_valid
    dist_pred = nearest_distances(pred[pred_sel], ref, max_distance=max_distance)
    dist_ref = nearest_distances(ref[ref_sel], pred, max_distance=max_distance)
    accuracy = _masked_mean(dist_pred, outlier_distance)
    completeness = _masked_mean(dist_ref, outlier_distance)
    precision = recall = fscore = math.nan
    if threshold is not None:
        precision = float((dist_pred < threshold).mean()) if len(dist_pred) else math.nan
        recall = float((dist_ref < threshold).mean()) if len(dist_ref) else math.nan
        # Either fraction 0 (e.g. an empty prediction: recall 0) gives F = 0, whatever the other.
        fscore = 0.0 if precision == 0 or recall == 0 else 2 * precision * recall / (precision + recall)
    return CloudMetrics(
        accuracy=accuracy,
        completeness=completeness,
        overall=(accuracy + completeness) / 2,
        precision=precision,
        recall=recall,
        fscore=fscore,
        num_pred=int(pred_sel.sum()),
        num_ref=int(ref_sel.sum()),
    )


__all__ = ["CloudMetrics", "VoxelMask", "accuracy_completeness", "in_bbox", "nearest_distances"]
