"""From photos (or an existing COLMAP model) to an mvg scene with SfM points as depth hints.

Structure-from-Motion is done by COLMAP through its Python bindings, :mod:`pycolmap`, on the
CPU: SIFT feature extraction, matching (exhaustive for small sets, sequential for video
frames), incremental mapping and undistortion. This module only drives pycolmap and turns its
reconstruction into the MVSNet scene layout the rest of mvg reads (docs/architecture.md)::

    SCENE/images/{id:08d}.{png,jpg}   undistorted (pinhole) images, view id = line of image_names.txt
    SCENE/cams/{id:08d}_cam.txt       cam_from_world, intrinsics, depth range from the SfM points
    SCENE/pair.txt                    source views by co-visibility weighted by triangulation angle
    SCENE/hints/{id:08d}.npz          the SfM points each view observes, with their quality
    SCENE/image_names.txt             original file name of each view (not every image registers)
    SCENE/colmap/                     the COLMAP database (photos only) and sparse model used

Conventions. COLMAP puts the centre of the top-left pixel at ``(0.5, 0.5)``; mvg puts it at
``(0, 0)``. Every intrinsic matrix and every 2D observation is shifted by ``-0.5`` px on the
way out (:func:`mvg.geometry.crop_intrinsics` with a half-pixel crop). COLMAP's
``cam_from_world`` is mvg's ``cam_from_world`` (x right, y down, z forward).

``pycolmap`` (the ``sfm`` extra: ``pip install 'mvg[sfm]'``) is imported inside the functions that
need it, through :func:`mvg.extras.require`, so ``import mvg.sfm`` works (and the pure-numpy parts
are usable) without it, and a function that needs it raises
:class:`mvg.errors.MissingDependencyError` before writing anything.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm.auto import tqdm

from mvg.data.io import SparsePoints, ViewPair, read_image, write_cam_file, write_image, write_pair_file, write_sparse_points
from mvg.errors import DataError
from mvg.extras import require
from mvg.fsutil import atomic_write_bytes, atomic_write_text
from mvg.progress import track

if TYPE_CHECKING:  # pragma: no cover
    import pycolmap

log = logging.getLogger(__name__)

#: Camera models ``mvg sfm --camera-model`` accepts (COLMAP names).
CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
#: Matching strategies: ``auto`` is exhaustive up to :data:`EXHAUSTIVE_MAX_IMAGES` images.
MATCHERS = ("auto", "exhaustive", "sequential")
EXHAUSTIVE_MAX_IMAGES = 100
#: Image file suffixes read from an image folder (case-insensitive).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
#: MVSNet's view-selection prior (Yao et al. 2018, Sec. 4.1): the weight of a shared point
#: peaks at a triangulation angle of ``THETA0`` degrees, falling off with ``SIGMA1`` below it
#: and ``SIGMA2`` above it.
THETA0_DEG, SIGMA1_DEG, SIGMA2_DEG = 5.0, 1.0, 10.0
#: The half-pixel shift from COLMAP's pixel convention to mvg's.
COLMAP_TO_MVG_PX = -0.5


@dataclasses.dataclass(frozen=True)
class SfmOptions:
    """Options of the SfM pipeline and of the scene it writes.

    Attributes:
        camera_model: COLMAP camera model of the photos (one of :data:`CAMERA_MODELS`).
        single_camera: all photos share one camera (same lens and zoom).
        max_image_size: longest side, in px, of the images used for feature extraction and of
            the written (undistorted) scene images; ``None`` keeps the original size.
        matcher: ``"auto"``, ``"exhaustive"`` or ``"sequential"`` (video: frames in name order).
        sequential_overlap: neighbours each frame is matched with by the sequential matcher.
        max_num_features: SIFT features kept per image.
        refine_principal_point: let bundle adjustment refine the principal point (COLMAP keeps
            it at the image centre by default; it is poorly constrained by few views).
        min_registered: fewer registered images than this is an error (at least 2).
        min_track: hints keep points seen by at least this many images (at least 2).
        max_reproj_error: hints keep points whose mean reprojection error over their track,
            in px of the written images, is at most this (``inf``: all).
        num_source_views: source views listed per view in ``pair.txt``.
        depth_percentiles: ``(low, high)`` percentiles of a view's point depths that bound
            its depth range.
        depth_margin: the range is widened on each side by this fraction of its extent.
        num_depths: number of depth hypotheses written on the cam-file depth line.
        num_threads: CPU threads for COLMAP (``None``: all cores).
        seed: seed of COLMAP's random number generators (RANSAC, mapping).
    """

    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = False
    max_image_size: int | None = None
    matcher: str = "auto"
    sequential_overlap: int = 10
    max_num_features: int = 8192
    refine_principal_point: bool = False
    min_registered: int = 3
    min_track: int = 2
    max_reproj_error: float = math.inf
    num_source_views: int = 10
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    depth_margin: float = 0.2
    num_depths: int = 192
    num_threads: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(f"camera_model: expected one of {CAMERA_MODELS}, got {self.camera_model!r}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher: expected one of {MATCHERS}, got {self.matcher!r}")
        if self.max_image_size is not None and (int(self.max_image_size) != self.max_image_size or self.max_image_size < 16):
            raise ValueError(f"max_image_size: expected None or an integer >= 16, got {self.max_image_size!r}")
        _check_int(self.sequential_overlap, "sequential_overlap", 1)
        _check_int(self.max_num_features, "max_num_features", 16)
        _check_int(self.min_registered, "min_registered", 2)
        _check_int(self.min_track, "min_track", 2)
        _check_int(self.num_source_views, "num_source_views", 1)
        _check_int(self.num_depths, "num_depths", 2)
        if not self.max_reproj_error > 0:
            raise ValueError(f"max_reproj_error: expected a positive number of px, got {self.max_reproj_error!r}")
        low, high = self.depth_percentiles
        if not 0.0 <= low < high <= 100.0:
            raise ValueError(f"depth_percentiles: expected 0 <= low < high <= 100, got {self.depth_percentiles!r}")
        if not 0.0 <= self.depth_margin < 1.0:
            raise ValueError(f"depth_margin: expected a fraction in [0, 1), got {self.depth_margin!r}")
        if self.num_threads is not None:
            _check_int(self.num_threads, "num_threads", 1)


def _check_int(value: Any, name: str, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")


# --------------------------------------------------------------------------------------------
# The reconstruction in mvg's frame and pixel convention (pure numpy)
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SfmModel:
    """A pinhole SfM reconstruction in mvg conventions, views sorted by image name.

    ``V`` views, ``P`` 3D points, ``M`` observations (a point seen in a view).

    Attributes:
        names: ``[V]`` image file names, relative to the image folder (view id = position).
        intrinsics: ``[V,3,3]`` float64, pixel centres at integer coordinates.
        cam_from_world: ``[V,4,4]`` float64.
        image_sizes: ``[V,2]`` int64 ``(width, height)`` in px.
        points_xyz: ``[P,3]`` float64 world points.
        track_length: ``[P]`` int32 number of views that observe each point.
        obs_view: ``[M]`` int64 view of each observation.
        obs_point: ``[M]`` int64 point of each observation (row of ``points_xyz``).
        obs_uv: ``[M,2]`` float64 observed pixel ``(u, v)``, mvg convention.
    """

    names: tuple[str, ...]
    intrinsics: np.ndarray
    cam_from_world: np.ndarray
    image_sizes: np.ndarray
    points_xyz: np.ndarray
    track_length: np.ndarray
    obs_view: np.ndarray
    obs_point: np.ndarray
    obs_uv: np.ndarray

    def __post_init__(self) -> None:
        num_views, num_points, num_obs = len(self.names), len(self.points_xyz), len(self.obs_view)
        shapes = {
            "intrinsics": (self.intrinsics, (num_views, 3, 3)),
            "cam_from_world": (self.cam_from_world, (num_views, 4, 4)),
            "image_sizes": (self.image_sizes, (num_views, 2)),
            "points_xyz": (self.points_xyz, (num_points, 3)),
            "track_length": (self.track_length, (num_points,)),
            "obs_point": (self.obs_point, (num_obs,)),
            "obs_uv": (self.obs_uv, (num_obs, 2)),
        }
        for name, (array, shape) in shapes.items():
            if tuple(array.shape) != shape:
                raise ValueError(f"SfmModel.{name}: expected shape {list(shape)}, got {list(array.shape)}")
        if num_obs and (self.obs_view.min() < 0 or self.obs_view.max() >= num_views):
            raise ValueError(f"SfmModel.obs_view: expected view indices in [0, {num_views}), got out-of-range values")
        if num_obs and (self.obs_point.min() < 0 or self.obs_point.max() >= num_points):
            raise ValueError(f"SfmModel.obs_point: expected point indices in [0, {num_points}), got out-of-range values")

    @property
    def num_views(self) -> int:
        return len(self.names)

    @property
    def camera_centres(self) -> np.ndarray:
        """``[V,3]`` camera centres in world coordinates (``-R^T t``)."""
        rotation, translation = self.cam_from_world[:, :3, :3], self.cam_from_world[:, :3, 3]
        return -np.einsum("vji,vj->vi", rotation, translation)

    def observation_cam_points(self) -> np.ndarray:
        """``[M,3]`` each observed point in the coordinates of the camera that observes it."""
        pose = self.cam_from_world[self.obs_view]
        return np.einsum("mij,mj->mi", pose[:, :3, :3], self.points_xyz[self.obs_point]) + pose[:, :3, 3]

    def observation_depths(self) -> np.ndarray:
        """``[M]`` depth (camera z) of each observed point in its view."""
        return self.observation_cam_points()[:, 2]

    def observation_reproj_errors(self) -> np.ndarray:
        """``[M]`` distance in px between each observation and its point's projection (inf behind)."""
        cam_points = self.observation_cam_points()
        depth = cam_points[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = np.einsum("mij,mj->mi", self.intrinsics[self.obs_view], cam_points)
            uv = pixels[:, :2] / pixels[:, 2:3]
            error = np.linalg.norm(uv - self.obs_uv, axis=1)
        return np.where(depth > 0, error, np.inf)


def model_from_reconstruction(reconstruction: pycolmap.Reconstruction) -> SfmModel:
    """The registered images and 3D points of a *pinhole* (undistorted) pycolmap reconstruction.

    Raises:
        ValueError: a registered image's camera has distortion (undistort it first), or the
            reconstruction has no registered image.
    """
    images = sorted((image for image in reconstruction.images.values() if image.has_pose), key=lambda im: im.name)
    if not images:
        raise ValueError("reconstruction: expected at least one registered image, got none")
    point_row: dict[int, int] = {}
    points_xyz: list[np.ndarray] = []
    track_length: list[int] = []
    intrinsics, poses, sizes = [], [], []
    obs_view, obs_point, obs_uv = [], [], []
    for view, image in enumerate(images):
        camera = reconstruction.cameras[image.camera_id]
        if camera.model_name not in ("SIMPLE_PINHOLE", "PINHOLE"):
            raise ValueError(
                f"reconstruction: image {image.name!r} has a {camera.model_name} camera; expected an undistorted "
                "SIMPLE_PINHOLE or PINHOLE camera (run undistort_reconstruction first)"
            )
        intrinsics.append(colmap_to_mvg_intrinsics(camera.calibration_matrix()))
        pose = np.eye(4)
        pose[:3] = image.cam_from_world().matrix()
        poses.append(pose)
        sizes.append((camera.width, camera.height))
        for point2d in image.points2D:
            if not point2d.has_point3D():
                continue
            row = point_row.get(point2d.point3D_id)
            if row is None:
                point = reconstruction.points3D[point2d.point3D_id]
                row = point_row[point2d.point3D_id] = len(points_xyz)
                points_xyz.append(point.xyz)
                track_length.append(len({element.image_id for element in point.track.elements}))
            obs_view.append(view)
            obs_point.append(row)
            obs_uv.append(point2d.xy)
    return SfmModel(
        names=tuple(image.name for image in images),
        intrinsics=np.asarray(intrinsics, dtype=np.float64).reshape(-1, 3, 3),
        cam_from_world=np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4),
        image_sizes=np.asarray(sizes, dtype=np.int64).reshape(-1, 2),
        points_xyz=np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3),
        track_length=np.asarray(track_length, dtype=np.int32),
        obs_view=np.asarray(obs_view, dtype=np.int64),
        obs_point=np.asarray(obs_point, dtype=np.int64),
        obs_uv=np.asarray(obs_uv, dtype=np.float64).reshape(-1, 2) + COLMAP_TO_MVG_PX,
    )


def colmap_to_mvg_intrinsics(calibration: np.ndarray) -> np.ndarray:
    """``[3,3]`` COLMAP calibration (pixel centre at 0.5) to mvg intrinsics (pixel centre at 0)."""
    # lazy: torch (the rest of mvg.sfm runs without it)
    from mvg.geometry import crop_intrinsics  # the one principal-point shift

    return crop_intrinsics(np.asarray(calibration, dtype=np.float64), -COLMAP_TO_MVG_PX, -COLMAP_TO_MVG_PX)


def depth_ranges(
    model: SfmModel,
    *,
    percentiles: tuple[float, float] = (1.0, 99.0),
    margin: float = 0.2,
) -> np.ndarray:
    """``[V,2]`` ``(depth_min, depth_max)`` of each view from the depths of the points it sees.

    The range spans the ``percentiles`` of the positive depths of the view's observations,
    widened on each side by ``margin`` times its extent; ``depth_min`` never drops below half
    the low percentile (it stays positive).

    Raises:
        ValueError: a view sees no point in front of it.
    """
    depths = model.observation_depths()
    ranges = np.empty((model.num_views, 2))
    for view in range(model.num_views):
        view_depths = depths[(model.obs_view == view) & (depths > 0)]
        if view_depths.size == 0:
            raise ValueError(f"model: view {view} ({model.names[view]!r}) sees no 3D point in front of it")
        low, high = np.percentile(view_depths, percentiles)
        extent = high - low
        ranges[view] = (max(low - margin * extent, 0.5 * low), high + margin * extent)
    return ranges


def view_selection_scores(
    model: SfmModel,
    *,
    theta0_deg: float = THETA0_DEG,
    sigma1_deg: float = SIGMA1_DEG,
    sigma2_deg: float = SIGMA2_DEG,
) -> np.ndarray:
    """``[V,V]`` symmetric pair scores of MVSNet's view selection (zero diagonal).

    ``score(i, j) = sum over points p seen by both of G(theta_ij(p))``, where ``theta_ij(p)`` is
    the angle in degrees between the rays from ``p`` to the two camera centres and
    ``G(theta) = exp(-(theta - theta0)^2 / (2 sigma^2))`` with ``sigma = sigma1`` for
    ``theta <= theta0`` and ``sigma2`` above.
    """
    centres = model.camera_centres
    scores = np.zeros((model.num_views, model.num_views))
    # Group the observations by point, then treat all points of one track length at once.
    order = np.lexsort((model.obs_view, model.obs_point))
    views, points = model.obs_view[order], model.obs_point[order]
    starts = np.flatnonzero(np.r_[True, points[1:] != points[:-1]])
    lengths = np.diff(np.r_[starts, len(points)])
    for length in np.unique(lengths):
        if length < 2:
            continue
        first = starts[lengths == length]
        track_views = views[first[:, None] + np.arange(length)]  # [n, k]
        rays = centres[track_views] - model.points_xyz[points[first]][:, None, :]  # [n, k, 3]
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        cosines = np.clip(np.einsum("nid,njd->nij", rays, rays), -1.0, 1.0)
        theta = np.degrees(np.arccos(cosines))
        sigma = np.where(theta <= theta0_deg, sigma1_deg, sigma2_deg)
        weight = np.exp(-((theta - theta0_deg) ** 2) / (2.0 * sigma**2))
        rows = np.broadcast_to(track_views[:, :, None], weight.shape)
        cols = np.broadcast_to(track_views[:, None, :], weight.shape)
        np.add.at(scores, (rows.ravel(), cols.ravel()), weight.ravel())
    np.fill_diagonal(scores, 0.0)
    return scores


def select_source_views(scores: np.ndarray, num_source_views: int) -> list[ViewPair]:
    """For each view, up to ``num_source_views`` sources with a positive score, best first.

    Ties are broken by the lower view id, so the result is deterministic.
    """
    if scores.ndim != 2 or scores.shape[0] != scores.shape[1]:
        raise ValueError(f"scores: expected a square [V,V] matrix, got shape {list(scores.shape)}")
    pairs = []
    for view in range(scores.shape[0]):
        row = scores[view].copy()
        row[view] = 0.0
        order = np.lexsort((np.arange(len(row)), -row))
        best = [int(src) for src in order[:num_source_views] if row[src] > 0]
        pairs.append(ViewPair(view, tuple(best), tuple(float(row[src]) for src in best)))
    return pairs


def point_reproj_errors(model: SfmModel, obs_errors: np.ndarray | None = None) -> np.ndarray:
    """``[P]`` mean reprojection error of each point over its track, px (COLMAP's point error).

    ``obs_errors`` (``[M]``, :meth:`SfmModel.observation_reproj_errors`) can be passed to avoid
    recomputing them.
    """
    obs_errors = model.observation_reproj_errors() if obs_errors is None else obs_errors
    count = np.bincount(model.obs_point, minlength=len(model.points_xyz))
    total = np.bincount(model.obs_point, weights=obs_errors, minlength=len(model.points_xyz))
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.inf)


def view_sparse_points(
    model: SfmModel,
    view: int,
    *,
    min_track: int = 2,
    max_reproj_error: float = math.inf,
    depths: np.ndarray | None = None,
    point_errors: np.ndarray | None = None,
) -> SparsePoints:
    """The observations of ``view`` in front of the camera whose points pass the quality filter.

    A point is kept when its track length is ``>= min_track`` and its mean reprojection error
    (:func:`point_reproj_errors`) is ``<= max_reproj_error`` px. ``depths`` (``[M]``,
    :meth:`SfmModel.observation_depths`) and ``point_errors`` (``[P]``) can be passed to avoid
    recomputing them for every view.
    """
    if not 0 <= view < model.num_views:
        raise ValueError(f"view: expected an index in [0, {model.num_views}), got {view}")
    depths = model.observation_depths() if depths is None else depths
    point_errors = point_reproj_errors(model) if point_errors is None else point_errors
    seen = (model.obs_view == view) & (depths > 0)
    points = model.obs_point[seen]
    hints = SparsePoints(
        uv=model.obs_uv[seen].astype(np.float64),
        depth=depths[seen].astype(np.float32),
        track_length=model.track_length[points].astype(np.int32),
        reproj_error=point_errors[points].astype(np.float32),
    )
    return hints.select(min_track=min_track, max_reproj_error=None if math.isinf(max_reproj_error) else max_reproj_error)


# --------------------------------------------------------------------------------------------
# Writing the scene
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SfmSummary:
    """What :func:`write_scene` wrote.

    Attributes:
        scene: the scene folder.
        num_images: images given to SfM (or in the COLMAP model).
        registered: names of the registered images, in view-id order.
        unregistered: names of the images without a pose.
        num_points: 3D points in the model.
        num_hints: ``[V]`` hints written per view (after the quality filter).
        depth_ranges: ``[V,2]`` depth range of each view.
        mean_reproj_error: mean reprojection error of all observations, px of the written images.
    """

    scene: Path
    num_images: int
    registered: tuple[str, ...]
    unregistered: tuple[str, ...]
    num_points: int
    num_hints: tuple[int, ...]
    depth_ranges: np.ndarray
    mean_reproj_error: float


def _scene_image_suffix(name: str) -> str:
    return ".jpg" if Path(name).suffix.lower() in (".jpg", ".jpeg") else ".png"


def prepare_scene_dir(scene: Path, *, overwrite: bool) -> None:
    """Create ``scene``; an existing non-empty folder is an error unless ``overwrite``.

    With ``overwrite``, the files an earlier ``mvg sfm`` wrote there (views, cams, hints,
    ``pair.txt``, ``image_names.txt``, ``colmap/``) are removed first, so no stale view survives.
    """
    if scene.exists() and not scene.is_dir():
        raise NotADirectoryError(f"out: {scene} exists and is not a folder")
    if scene.is_dir() and any(scene.iterdir()):
        if not overwrite:
            raise ValueError(f"out: {scene} exists and is not empty (pass overwrite=True / --overwrite to replace it)")
        for folder, pattern in (("images", "[0-9]" * 8 + ".*"), ("cams", "[0-9]" * 8 + "_cam.txt"), ("hints", "[0-9]" * 8 + ".npz")):
            for path in (scene / folder).glob(pattern):
                path.unlink()
        for name in ("pair.txt", "image_names.txt"):
            (scene / name).unlink(missing_ok=True)
        shutil.rmtree(scene / "colmap", ignore_errors=True)
    scene.mkdir(parents=True, exist_ok=True)


def write_scene(
    model: SfmModel,
    image_dir: str | Path,
    scene: str | Path,
    options: SfmOptions = SfmOptions(),
    *,
    num_images: int | None = None,
    unregistered: Sequence[str] = (),
) -> SfmSummary:
    """Write ``model`` as an MVSNet-layout scene (see the module docstring).

    Args:
        model: a pinhole model (:func:`model_from_reconstruction`).
        image_dir: folder with the undistorted image of every view, under ``model.names``.
        scene: output folder (created; existing files with the same names are replaced).
        options: depth range, pair and hint-filter options.
        num_images: images SfM was given (for the summary; default ``model.num_views``).
        unregistered: names of images that did not register (for the summary).
    """
    image_dir, scene = Path(image_dir), Path(scene)
    ranges = depth_ranges(model, percentiles=options.depth_percentiles, margin=options.depth_margin)
    pairs = select_source_views(view_selection_scores(model), options.num_source_views)
    depths, errors = model.observation_depths(), model.observation_reproj_errors()
    point_errors = point_reproj_errors(model, errors)
    num_hints = []
    for view in track(range(model.num_views), desc="writing views", unit="view"):
        stem = f"{view:08d}"
        source = image_dir / model.names[view]
        image = read_image(source)
        width, height = (int(x) for x in model.image_sizes[view])
        if image.shape[:2] != (height, width):
            raise DataError(source, f"expected a {width}x{height} image (the camera's size), got {image.shape[1]}x{image.shape[0]}")
        target = scene / "images" / f"{stem}{_scene_image_suffix(model.names[view])}"
        if source.suffix.lower() in (".png", ".jpg", ".jpeg"):  # already encoded as wanted: no re-encoding loss
            atomic_write_bytes(target, source.read_bytes())
        else:
            write_image(target, image)
        write_cam_file(
            scene / "cams" / f"{stem}_cam.txt",
            model.cam_from_world[view],
            model.intrinsics[view],
            float(ranges[view, 0]),
            float(ranges[view, 1]),
            depth_num=options.num_depths,
        )
        points = view_sparse_points(
            model, view, min_track=options.min_track, max_reproj_error=options.max_reproj_error,
            depths=depths, point_errors=point_errors,
        )
        write_sparse_points(scene / "hints" / f"{stem}.npz", points.uv, points.depth, points.track_length, points.reproj_error)
        num_hints.append(len(points))
    write_pair_file(scene / "pair.txt", pairs)
    atomic_write_text(scene / "image_names.txt", "".join(f"{name}\n" for name in model.names))
    in_front = depths > 0
    summary = SfmSummary(
        scene=scene,
        num_images=model.num_views if num_images is None else num_images,
        registered=model.names,
        unregistered=tuple(unregistered),
        num_points=len(model.points_xyz),
        num_hints=tuple(num_hints),
        depth_ranges=ranges,
        mean_reproj_error=float(errors[in_front].mean()) if in_front.any() else float("nan"),
    )
    log.info(
        "wrote %s: %d/%d images registered, %d points, %d-%d hints per view, mean reprojection error %.2f px",
        scene, len(summary.registered), summary.num_images, summary.num_points, min(num_hints), max(num_hints),
        summary.mean_reproj_error,
    )
    return summary


# --------------------------------------------------------------------------------------------
# pycolmap: SfM from photos, loading a model, undistortion
# --------------------------------------------------------------------------------------------


def _pycolmap() -> Any:  # -> the pycolmap module
    """Import pycolmap, or raise :class:`mvg.errors.MissingDependencyError` naming ``mvg sfm``."""
    return require("pycolmap", extra="sfm", command="mvg sfm")


@contextlib.contextmanager
def _quiet_colmap() -> Iterator[None]:
    """Silence COLMAP's own (glog) INFO lines unless mvg logs at DEBUG."""
    pycolmap = _pycolmap()

    previous = pycolmap.logging.minloglevel
    if not log.isEnabledFor(logging.DEBUG):
        pycolmap.logging.minloglevel = max(previous, int(pycolmap.logging.Level.WARNING.value))
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def list_images(image_dir: str | Path) -> list[str]:
    """Sorted names of the image files (:data:`IMAGE_SUFFIXES`) directly inside ``image_dir``."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise NotADirectoryError(f"images: {image_dir} is not a folder")
    return sorted(p.name for p in image_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _num_threads(options: SfmOptions) -> int:
    return -1 if options.num_threads is None else int(options.num_threads)


def _match(database_path: Path, work_dir: Path, options: SfmOptions, num_images: int) -> None:
    """Match and geometrically verify image pairs: exhaustive for small sets, else sequential.

    The pairs are generated here and matched in chunks, so that a progress bar can follow.
    """
    pycolmap = _pycolmap()

    matcher = options.matcher
    if matcher == "auto":
        matcher = "exhaustive" if num_images <= EXHAUSTIVE_MAX_IMAGES else "sequential"
    exhaustive = pycolmap.ExhaustivePairingOptions()
    sequential = pycolmap.SequentialPairingOptions()
    sequential.overlap = int(options.sequential_overlap)
    sequential.num_threads = _num_threads(options)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = _num_threads(options)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(options.seed)
    with pycolmap.Database.open(database_path) as database:
        names = {image.image_id: image.name for image in database.read_all_images()}
        if matcher == "exhaustive":
            generator = pycolmap.ExhaustivePairGenerator(exhaustive, database)
        else:
            generator = pycolmap.SequentialPairGenerator(sequential, database)
        pairs = [(names[a], names[b]) for a, b in generator.all_pairs()]
    log.info("%s matching: %d image pairs", matcher, len(pairs))
    if any(len(name.split()) != 1 for name in names.values()):  # a pair list cannot hold such names
        with tqdm(total=len(pairs), desc="matching", unit="pair", disable=None) as bar:
            match = pycolmap.match_exhaustive if matcher == "exhaustive" else pycolmap.match_sequential
            match(
                database_path,
                matching_options=matching,
                pairing_options=exhaustive if matcher == "exhaustive" else sequential,
                verification_options=verification,
                device=pycolmap.Device.cpu,
            )
            bar.update(len(pairs))
        return
    pair_list = work_dir / "match_pairs.txt"
    chunk = 32
    with tqdm(total=len(pairs), desc="matching", unit="pair", disable=None) as bar:
        for start in range(0, len(pairs), chunk):
            block = pairs[start : start + chunk]
            pair_list.write_text("".join(f"{a} {b}\n" for a, b in block))
            pycolmap.match_image_pairs(
                database_path,
                matching_options=matching,
                pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pair_list)),
                verification_options=verification,
                device=pycolmap.Device.cpu,
            )
            bar.update(len(block))
    pair_list.unlink()


def _map(database_path: Path, image_dir: Path, sparse_dir: Path, options: SfmOptions, num_images: int) -> pycolmap.Reconstruction:
    """Incremental mapping; returns the model with the most registered images (or raises)."""
    pycolmap = _pycolmap()

    pipeline = pycolmap.IncrementalPipelineOptions()
    pipeline.num_threads = _num_threads(options)
    pipeline.random_seed = int(options.seed)
    pipeline.min_model_size = int(options.min_registered)
    pipeline.extract_colors = False
    pipeline.ba_refine_principal_point = bool(options.refine_principal_point)
    sparse_dir.mkdir(parents=True, exist_ok=True)
    with tqdm(total=num_images, desc="mapping", unit="image", disable=None) as bar:

        def registered(count: int) -> None:  # retries and extra models may overshoot: clamp
            bar.update(max(0, min(count, bar.total - bar.n)))

        models = pycolmap.incremental_mapping(
            database_path,
            image_dir,
            sparse_dir,
            pipeline,
            initial_image_pair_callback=lambda: registered(2),
            next_image_callback=lambda: registered(1),
        )
    if not models:
        raise DataError(
            image_dir,
            f"no SfM model could be built from {num_images} images (no image pair with enough verified "
            "matches and baseline); use photos with more overlap and texture, or another --camera-model",
        )
    best = models[max(models, key=lambda key: (models[key].num_reg_images(), -key))]
    if len(models) > 1:
        log.info(
            "SfM split the images into %d models (%s registered images); keeping the largest",
            len(models), ", ".join(str(m.num_reg_images()) for m in models.values()),
        )
    # Keep only the model used, as sparse/0 (what `mvg sfm --colmap` reads back).
    shutil.rmtree(sparse_dir)
    (sparse_dir / "0").mkdir(parents=True)
    best.write_binary(sparse_dir / "0")
    return best


def reconstruct_images(image_dir: str | Path, work_dir: str | Path, options: SfmOptions = SfmOptions()) -> pycolmap.Reconstruction:
    """COLMAP SfM on the photos in ``image_dir``: features, matching, incremental mapping.

    The COLMAP database is ``work_dir/database.db`` (replaced) and the models go to
    ``work_dir/sparse/N``. Returns the (distorted) model with the most registered images.

    Raises:
        DataError: fewer than 2 images, or no model could be built.
    """
    pycolmap = _pycolmap()

    image_dir, work_dir = Path(image_dir), Path(work_dir)
    names = list_images(image_dir)
    if len(names) < max(2, options.min_registered):
        needed = max(2, options.min_registered)
        raise DataError(image_dir, f"expected at least {needed} images ({', '.join(IMAGE_SUFFIXES)}), found {len(names)}")
    work_dir.mkdir(parents=True, exist_ok=True)
    database_path = work_dir / "database.db"
    database_path.unlink(missing_ok=True)
    pycolmap.set_random_seed(int(options.seed))
    with _quiet_colmap():
        pycolmap.Database.open(database_path).close()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = options.camera_model
        camera_mode = pycolmap.CameraMode.SINGLE if options.single_camera else pycolmap.CameraMode.AUTO
        pycolmap.import_images(database_path, image_dir, camera_mode, image_names=names, options=reader)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = _num_threads(options)
        extraction.max_image_size = -1 if options.max_image_size is None else int(options.max_image_size)
        extraction.sift.max_num_features = int(options.max_num_features)
        for name in track(names, desc="features", unit="image"):
            pycolmap.extract_features(
                database_path,
                image_dir,
                image_names=[name],
                camera_mode=camera_mode,
                reader_options=reader,
                extraction_options=extraction,
                device=pycolmap.Device.cpu,
            )
        _match(database_path, work_dir, options, len(names))
        return _map(database_path, image_dir, work_dir / "sparse", options, len(names))


def load_colmap_model(model_dir: str | Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model (text or binary) from ``model_dir``.

    ``model_dir`` holds ``cameras``/``images``/``points3D`` (``.bin`` or ``.txt``); a folder
    with a single model under ``sparse/0`` or ``0`` (what ``colmap mapper`` writes) also works.

    Raises:
        DataError: no model there, or it cannot be read.
    """
    pycolmap = _pycolmap()

    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise NotADirectoryError(f"colmap: {model_dir} is not a folder")

    def has_model(path: Path) -> bool:
        return all((path / f"{part}.bin").is_file() or (path / f"{part}.txt").is_file() for part in ("cameras", "images", "points3D"))

    candidates = [model_dir, model_dir / "sparse" / "0", model_dir / "0", model_dir / "sparse"]
    found = next((path for path in candidates if has_model(path)), None)
    if found is None:
        raise DataError(model_dir, "no COLMAP model here: expected cameras, images and points3D (.bin or .txt)")
    try:
        with _quiet_colmap():
            return pycolmap.Reconstruction(found)
    except Exception as exc:  # pycolmap raises ValueError/RuntimeError with its own message
        raise DataError(found, f"cannot read the COLMAP model: {exc}") from exc


def undistort_reconstruction(
    reconstruction: pycolmap.Reconstruction,
    image_dir: str | Path,
    work_dir: str | Path,
    options: SfmOptions = SfmOptions(),
) -> tuple[pycolmap.Reconstruction, Path]:
    """Undistort the registered images and the model to pinhole cameras (COLMAP's undistorter).

    The images (scaled so their longest side is at most ``options.max_image_size``) are written
    to ``work_dir/undistorted/images``; the observations of the returned model are in their
    pixels. Returns ``(pinhole reconstruction, undistorted image folder)``.

    Raises:
        DataError: a registered image is missing from ``image_dir``.
    """
    pycolmap = _pycolmap()

    image_dir, work_dir = Path(image_dir), Path(work_dir)
    names = sorted(image.name for image in reconstruction.images.values() if image.has_pose)
    missing = [name for name in names if not (image_dir / name).is_file()]
    if missing:
        raise DataError(image_dir, f"{len(missing)} image(s) of the COLMAP model are missing, e.g. {missing[0]!r}")
    distorted_dir, output_dir = work_dir / "distorted", work_dir / "undistorted"
    shutil.rmtree(output_dir, ignore_errors=True)
    distorted_dir.mkdir(parents=True, exist_ok=True)
    undistort = pycolmap.UndistortCameraOptions()
    if options.max_image_size is not None:
        undistort.max_image_size = int(options.max_image_size)
    with _quiet_colmap():
        reconstruction.write_binary(distorted_dir)
        pycolmap.undistort_images(
            output_dir,
            distorted_dir,
            image_dir,
            image_names=names,
            output_type="COLMAP",
            undistort_options=undistort,
            num_threads=_num_threads(options),
        )
        undistorted = pycolmap.Reconstruction(output_dir / "sparse")
    return undistorted, output_dir / "images"


def _check_registered(reconstruction: pycolmap.Reconstruction, all_names: Sequence[str], where: Path, options: SfmOptions) -> list[str]:
    registered = {image.name for image in reconstruction.images.values() if image.has_pose}
    unregistered = [name for name in all_names if name not in registered]
    if len(registered) < options.min_registered:
        raise DataError(
            where,
            f"only {len(registered)} of {len(all_names)} images registered (need at least {options.min_registered}); "
            "the photos need more overlap (neighbouring views ~5-20 degrees apart) and texture",
        )
    if unregistered:
        shown = ", ".join(unregistered[:8]) + (", ..." if len(unregistered) > 8 else "")
        log.warning("%d of %d images did not register: %s", len(unregistered), len(all_names), shown)
    return unregistered


def sfm_scene_from_images(
    image_dir: str | Path,
    scene: str | Path,
    options: SfmOptions = SfmOptions(),
    *,
    overwrite: bool = False,
) -> SfmSummary:
    """Photos in ``image_dir`` -> COLMAP SfM -> an mvg scene in ``scene`` with SfM-point hints.

    The COLMAP database and the (distorted) model are kept in ``scene/colmap``.
    """
    _pycolmap()  # a missing pycolmap is reported before the scene folder is touched
    image_dir, scene = Path(image_dir), Path(scene)
    names = list_images(image_dir)
    fresh = not scene.exists()
    prepare_scene_dir(scene, overwrite=overwrite)
    try:
        reconstruction = reconstruct_images(image_dir, scene / "colmap", options)
        unregistered = _check_registered(reconstruction, names, image_dir, options)
        return _undistort_and_write(reconstruction, image_dir, scene, options, num_images=len(names), unregistered=unregistered)
    except BaseException:
        if fresh:  # leave nothing half-made behind, so that a rerun needs no --overwrite
            shutil.rmtree(scene, ignore_errors=True)
        raise


def sfm_scene_from_colmap(
    model_dir: str | Path,
    image_dir: str | Path,
    scene: str | Path,
    options: SfmOptions = SfmOptions(),
    *,
    overwrite: bool = False,
) -> SfmSummary:
    """An existing COLMAP model (text or binary) and its photos -> an mvg scene in ``scene``."""
    _pycolmap()  # a missing pycolmap is reported before the scene folder is touched
    image_dir, scene = Path(image_dir), Path(scene)
    if not image_dir.is_dir():
        raise NotADirectoryError(f"images: {image_dir} is not a folder")
    reconstruction = load_colmap_model(model_dir)
    names = sorted(image.name for image in reconstruction.images.values())
    unregistered = _check_registered(reconstruction, names, Path(model_dir), options)
    fresh = not scene.exists()
    prepare_scene_dir(scene, overwrite=overwrite)
    try:
        return _undistort_and_write(reconstruction, image_dir, scene, options, num_images=len(names), unregistered=unregistered)
    except BaseException:
        if fresh:
            shutil.rmtree(scene, ignore_errors=True)
        raise


def _undistort_and_write(
    reconstruction: pycolmap.Reconstruction,
    image_dir: Path,
    scene: Path,
    options: SfmOptions,
    *,
    num_images: int,
    unregistered: Sequence[str],
) -> SfmSummary:
    with tempfile.TemporaryDirectory(prefix=".undistort.", dir=scene) as tmp:
        undistorted, undistorted_images = undistort_reconstruction(reconstruction, image_dir, tmp, options)
        model = model_from_reconstruction(undistorted)
        summary = write_scene(model, undistorted_images, scene, options, num_images=num_images, unregistered=unregistered)
    model_dir = scene / "colmap" / "sparse" / "0"
    if not model_dir.is_dir():  # from --colmap: keep a copy of the model the scene came from
        model_dir.mkdir(parents=True)
        with _quiet_colmap():
            reconstruction.write_binary(model_dir)
    return summary


__all__ = [
    "CAMERA_MODELS",
    "MATCHERS",
    "SfmModel",
    "SfmOptions",
    "SfmSummary",
    "colmap_to_mvg_intrinsics",
    "depth_ranges",
    "list_images",
    "load_colmap_model",
    "model_from_reconstruction",
    "point_reproj_errors",
    "prepare_scene_dir",
    "reconstruct_images",
    "select_source_views",
    "sfm_scene_from_colmap",
    "sfm_scene_from_images",
    "undistort_reconstruction",
    "view_selection_scores",
    "view_sparse_points",
    "write_scene",
]
